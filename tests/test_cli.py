"""`jaxsph run` / `jaxsph info` as a user runs them: output layout, errors, exit codes."""
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

from jaxsph.cli import main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TG = os.path.join(ROOT, "cases", "taylor_green_2d.toml")


def test_run_writes_the_documented_layout(tmp_path, capsys):
    out = tmp_path / "tg.h5"
    rc = main(["run", TG, "--out", str(out), "--t-end", "0.02",
               "--set", "time.output_every=0.01", "--set", "block.0.dx=0.05",
               "--set", "sph.rebuild_every=1000"])
    assert rc == 0
    err = capsys.readouterr().err
    assert "steps/s" in err and "ETA" in err
    # a rebuild interval longer than a frame is cut to the frame: said, not silent
    assert "rebuild_every = 1000 is longer than a frame; the neighbour list is checked " \
           "every" in err
    with h5py.File(out, "r") as f:
        assert f.attrs["dim"] == 2 and "jaxsph_version" in f.attrs
        assert "[sph]" in f.attrs["config"]
        n = f["mass"].shape[0]
        assert n == 400
        assert f["position"].shape == (3, n, 2) and f["velocity"].shape == (3, n, 2)
        assert f["density"].shape == (3, n) and f["pressure"].shape == (3, n)
        assert "energy" not in f
        np.testing.assert_allclose(f["time"][:], [0.0, 0.01, 0.02], rtol=1e-9)
        assert f["kind"][:].sum() == 0
        assert f["position"].compression == "gzip"
    assert (tmp_path / "tg.xdmf").exists()
    # the resolved scene in the file runs again
    cfg = tmp_path / "again.toml"
    with h5py.File(out, "r") as f:
        cfg.write_text(f.attrs["config"])
    assert main(["info", str(cfg)]) == 0


def test_existing_output_refused_without_overwrite(tmp_path, capsys):
    out = tmp_path / "x.h5"
    out.write_bytes(b"")
    rc = main(["run", TG, "--out", str(out), "--t-end", "0.01", "--set", "block.0.dx=0.05"])
    assert rc == 2
    assert "--overwrite" in capsys.readouterr().err


# the bad-input table (exit status 2, one line, exact messages) is tests/test_bad_input.py


def test_unreadable_toml_names_the_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[scene]\ndim = 2\nname = \n")
    r = subprocess.run([sys.executable, "-m", "jaxsph.cli", "info", str(bad)],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert "line 3" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("sets,term", [
    ([], "density_diffusion (fourtakas)"),
    (["effects.density_diffusion.form=molteni"], "density_diffusion (molteni)")])
def test_info_names_the_form_of_a_term_that_has_several(capsys, sets, term):
    """The terms line listed 'density_diffusion' (and 'energy', 'shifting') without the
    form the step compiles."""
    case = os.path.join(ROOT, "cases", "dam_break_2d_low_viscosity.toml")
    assert main(["info", case, *[a for s in sets for a in ("--set", s)]]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("terms"))
    assert line == ("terms        continuity, pressure, artificial_viscosity, gravity, "
                    + term)


def test_info_lists_terms_and_limits(capsys):
    assert main(["info", TG]) == 0
    out = capsys.readouterr().out
    assert "terms        continuity, pressure, physical_viscosity" in out
    assert "morris" in out and "cfl_viscous" in out
    # the constants the compiled step reads (no alpha, beta: no artificial viscosity)
    const = next(line for line in out.splitlines() if line.startswith("constants"))
    assert const.startswith("constants    h_factor 1.3, c0 10, rho0 1, gamma 7, mu 0.01, dt ")
    assert "alpha" not in const and "beta" not in const
    assert "walls" not in out
    assert "initial " not in out  # no constant sets its initial state



def test_a_reader_that_goes_away_ends_the_command_quietly():
    """``jaxsph info CASE | head``: when stdout's reader has gone, the command stops with
    status 1 and nothing on stderr (it printed a BrokenPipeError traceback). Here the
    pipe's read end is closed before the command starts, so its first print fails."""
    r, w = os.pipe()
    os.close(r)
    try:
        p = subprocess.run([sys.executable, "-m", "jaxsph.cli", "info",
                            os.path.join(ROOT, "cases", "taylor_green_2d.toml")],
                           stdout=w, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                           env={**os.environ, "PYTHONPATH": ROOT}, timeout=300)
    finally:
        os.close(w)
    assert p.returncode == 1 and "Traceback" not in p.stderr and "Error" not in p.stderr, p.stderr

def test_warnings_print_as_one_jaxsph_line(tmp_path):
    """The all-pairs warning of a narrow domain printed as a Python RuntimeWarning with
    the solver's source line under it (jaxsph/simulate.py:561: ... self.search = ...)."""
    p = subprocess.run([sys.executable, "-m", "jaxsph.cli", "run", TG, "--set",
                        "block.0.dx=0.1", "--t-end", "0.01", "--quiet", "--out",
                        str(tmp_path / "w.h5")], capture_output=True, text=True, cwd=ROOT,
                       env={**os.environ, "PYTHONPATH": ROOT}, timeout=300)
    assert p.returncode == 0, p.stderr
    assert p.stderr.splitlines() == [
        "jaxsph: warning: the domain is narrower than 3 neighbour cut-offs (0.429) on some "
        "axis, so the neighbour list is built from all pairs (time and memory ~ N^2 per "
        "rebuild)"], p.stderr


def test_ctrl_c_while_the_scene_loads_is_one_line_and_status_130(monkeypatch, capsys):
    """SIGINT before the run's own stop handling (loading, compiling: seconds for a large
    scene) printed JAX's KeyboardInterrupt traceback and died by the signal."""
    import jaxsph.scene
    from jaxsph import cli

    def interrupted(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(jaxsph.scene, "load", interrupted)
    monkeypatch.setattr(sys, "argv", ["jaxsph", "info",
                                      os.path.join(ROOT, "cases", "taylor_green_2d.toml")])
    with pytest.raises(SystemExit) as e:
        cli.entry()
    assert e.value.code == 130
    assert capsys.readouterr().err.strip().splitlines() == ["jaxsph: interrupted (SIGINT)"]


@pytest.mark.parametrize("case,line", [
    ("hydrostatic_tank_2d", "initial      set by c0, rho0, gamma (hydrostatic density and mass)"),
    ("sod_shock_tube_1d", "initial      set by gamma (u = p / ((gamma - 1) rho) from the "
                          "blocks' pressure); h_factor (variable h)")])
def test_info_names_the_constants_that_set_the_initial_state(capsys, case, line):
    """What a sweep member or a fitted iterate with another value starts from differs
    (jaxsph.initial): info says which constants do that, and why."""
    assert main(["info", os.path.join(ROOT, "cases", case + ".toml")]) == 0
    assert line in capsys.readouterr().out.splitlines()


def test_info_lists_wall_models_ghost_planes_and_their_passes(tmp_path, capsys):
    """info names every pass the step compiles beyond the terms: the Adami extrapolation
    of dummy walls, and the image passes of ghost planes (with slip and wall velocity)."""
    assert main(["info", os.path.join(ROOT, "cases", "poiseuille_2d.toml")]) == 0
    out = capsys.readouterr().out
    assert ("walls        'bottom plate+top plate' dummy, pressure adami, velocity adami, "
            "volume mass, 128 particles\n             compiled: wall_extrapolation\n") in out
    scene = tmp_path / "ghosts.toml"
    scene.write_text("""[scene]
name = "ghosts"
dim = 2
[domain]
lo = [0.0, 0.0]
hi = [1.0, 1.0]
periodic = [true, false]
[eos]
type = "tait"
rho0 = 1.0
c0 = 10.0
[effects]
physical_viscosity = { mu = 0.01 }
[[block]]
lo = [0.0, 0.0]
hi = [1.0, 1.0]
dx = 0.05
density = 1.0
[[ghost]]
side = "bottom"
[[ghost]]
side = "top"
velocity = [1.0, 0.0]
[time]
t_end = 0.01
""")
    assert main(["info", str(scene)]) == 0
    out = capsys.readouterr().out
    assert ("walls        ghost plane bottom at x[1] = 0 (no_slip)\n"
            "             ghost plane top at x[1] = 1 (no_slip, moving [1.0, 0.0])\n"
            "             compiled: ghost_walls (2 image passes)\n") in out


@pytest.mark.parametrize("case", ["sod_shock_tube_1d", "isothermal_shock_tube_1d",
                                  "poiseuille_2d", "taylor_green_2d"])
def test_the_resolved_scene_loads_again_for_every_eos(case):
    """The config an output file holds (Scene.toml) is a scene file itself: one case per
    EOS (gamma_law, ideal_gas, linear, tait) loads from it to the same particles, dt and
    constants."""
    from jaxsph.scene import load, loads
    sc = load(os.path.join(ROOT, "cases", f"{case}.toml"))
    again = loads(sc.toml())
    assert again.dt == sc.dt and again.steps_per_frame == sc.steps_per_frame
    np.testing.assert_array_equal(np.asarray(again.state.x), np.asarray(sc.state.x))
    for name in ("c0", "rho0", "gamma", "alpha", "beta", "h_factor"):
        assert float(getattr(again.params, name)) == float(getattr(sc.params, name)), name


def test_a_file_from_before_cfl_was_folded_into_dt_still_resumes():
    """Output files written before 12-18 hold time.cfl beside the dt it set; the resolved
    scene now drops it (cfl is refused beside a numeric dt), and a resume compares dt."""
    import tomllib

    from jaxsph.cli import config_mismatch
    from jaxsph import _toml
    from jaxsph.scene import load
    sc = load(os.path.join(ROOT, "cases", "sod_shock_tube_1d.toml"))
    now = sc.toml()
    assert "cfl" not in tomllib.loads(now)["time"]
    old = tomllib.loads(now)
    old["time"]["cfl"] = 0.5
    assert config_mismatch(_toml.dumps(old), now) is None
    old["time"]["dt"] = 2 * sc.dt  # another cfl gave another dt: that is still refused
    assert config_mismatch(_toml.dumps(old), now).startswith("time.dt: ")


def test_the_progress_line_is_redrawn_whole_and_ended_before_a_message():
    """On a terminal the progress line is redrawn in place: a shorter line is padded
    over the longer one's end (it left 'ETA 0:000' on the screen), and a message first
    ends the line (a run's overflow note and its final error were glued onto it)."""
    import io
    from jaxsph.cli import _StatusLine
    buf = io.StringIO()
    st = _StatusLine(buf)
    st.show("step 1  ETA 0:100")
    st.show("step 2  ETA 0:9")
    st.end()
    st.end()  # nothing open: nothing written
    st.show("step 3")
    st.show("step 4", final=True)
    st.end()
    st.show("x")  # a line of its own: nothing to pad over
    assert buf.getvalue() == ("\rstep 1  ETA 0:100" "\rstep 2  ETA 0:9  " "\n"
                              "\rstep 3" "\rstep 4\n" "\rx")
