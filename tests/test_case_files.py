"""Every scene file under cases/ loads and runs its first output frame as ``jaxsph run``
runs it: guards on and the time step re-checked against the flow at the frame's end
(unless the file allows dt above the limit).  Before 2026-12-18 two files stopped there
(Liu & Liu's tube at step 11, dt 1.05x the limit once the shock formed; the cavity at
t = 0.5, 1.08x), while the validation, which did not re-check dt, passed them."""
import glob
import os

import numpy as np
import pytest

from jaxsph.scene import load
from jaxsph.simulate import Simulation

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENES = sorted(p for p in glob.glob(os.path.join(ROOT, "cases", "*.toml"))
                if not os.path.basename(p).startswith("calibrate_"))
#: a first frame that costs a minute or more on the 2-core CI machine (the rest: 4 to 14 s)
SLOW = {"dam_break_3d.toml", "rarefaction_collision_1d.toml"}


@pytest.mark.parametrize("path", [pytest.param(p, marks=pytest.mark.slow)
                                  if os.path.basename(p) in SLOW else p for p in SCENES],
                         ids=[os.path.basename(p)[:-5] for p in SCENES])
def test_scene_runs_its_first_frame_as_jaxsph_run_does(path):
    sc = load(path)
    sim = Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame, n_frames=1,
                     steps_per_frame=sc.steps_per_frame, log=lambda m: None,
                     check_dt=sc.check_dt)
    s = sim.run()  # raises SimulationError on any guard or a dt above the limit
    assert sim.stats.steps == sc.steps_per_frame
    assert np.all(np.isfinite(np.asarray(s.x))) and np.all(np.isfinite(np.asarray(s.v)))
    if sc.check_dt:
        assert 0.0 < sim.stats.max_dt_ratio <= 1.0


def test_every_scene_keeps_its_own_name(capsys):
    """The name in [scene] is what run, sweep, calibrate and info print. From 46e9c2e to
    this test every scene was called 'energy': a loop over the initial fields reused the
    variable that held the name."""
    import tomllib

    from helpers import jaxsph_main
    for path in SCENES:
        with open(path, "rb") as f:
            want = tomllib.load(f)["scene"]["name"]
        assert load(path).name == want, path
    rc, out, _ = jaxsph_main(capsys, "info", SCENES[0])
    with open(SCENES[0], "rb") as f:
        assert rc == 0 and f"scene        {tomllib.load(f)['scene']['name']} (" in out
