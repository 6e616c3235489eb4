"""Time to a first frame: what a user waits for before ``jaxsph run`` shows a result.

    python benchmarks/startup.py [--cases NAME ...] [--root PATH ...] [--repeat R]

Each (root, case) runs in a fresh process, as ``jaxsph run`` does: import jaxsph, load
the scene file (which evaluates the time-step limits on the initial state), build the
Simulation (the neighbour list and the compiled chunk), then run one output frame with a
writer (which takes the output fields of the initial state and of the frame, as
``jaxsph run``'s does; the file itself is not written).
Most of it is XLA compilation, which is why it is measured apart from the throughput
(benchmarks/throughput.py).  ``--root`` names checkouts to compare (default: this
one); rows from several roots in one run are the comparison to trust (these machines
drift).  The table gives seconds per phase and the XLA compilations counted.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
CASES = ["dam_break_2d", "lid_driven_cavity_2d", "hydrostatic_tank_2d", "taylor_green_2d",
         "sod_shock_tube_1d"]

CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
import jax
n = [0]
jax.monitoring.register_event_duration_secs_listener(
    lambda e, s, **k: n.__setitem__(0, n[0] + 1) if e.endswith("backend_compile_duration") else None)
from jaxsph.scene import load
from jaxsph.simulate import Simulation
t1 = time.perf_counter()
sc = load(sys.argv[1])
t2 = time.perf_counter()
sim = Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame, n_frames=1,
                 steps_per_frame=sc.steps_per_frame, log=lambda m: None, check_dt=sc.check_dt)
t3 = time.perf_counter()
s = sim.run(writer=lambda *a: None)  # a writer, as jaxsph run has: output fields per frame
jax.block_until_ready(s.x)
t4 = time.perf_counter()
print(json.dumps({"import": t1 - t0, "load": t2 - t1, "build": t3 - t2, "frame": t4 - t3,
                  "total": t4 - t0, "compiles": n[0], "steps": sc.steps_per_frame}))
"""


def measure(root: str, case: str) -> dict:
    env = dict(os.environ, PYTHONPATH=os.path.abspath(root))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)  # every process compiles from scratch
    path = os.path.join(ROOT, "cases", case + ".toml")
    r = subprocess.run([sys.executable, "-c", CHILD, path], capture_output=True, text=True,
                       env=env, cwd=os.path.abspath(root))
    if r.returncode:
        raise SystemExit(f"{case} ({root}) failed:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=CASES)
    ap.add_argument("--root", nargs="+", default=[ROOT], help="checkouts to compare")
    ap.add_argument("--repeat", type=int, default=1, help="runs per row (the median kept)")
    a = ap.parse_args()
    print(f"{'case':22s} {'root':18s} {'import':>7} {'load':>6} {'build':>6} {'frame':>6} "
          f"{'total':>6} {'compiles':>8} {'steps':>6}")
    for case in a.cases:
        for root in a.root:
            runs = sorted((measure(root, case) for _ in range(a.repeat)),
                          key=lambda d: d["total"])
            d = runs[len(runs) // 2]
            print(f"{case:22s} {os.path.basename(os.path.abspath(root))[:18]:18s} "
                  f"{d['import']:7.2f} {d['load']:6.2f} {d['build']:6.2f} {d['frame']:6.2f} "
                  f"{d['total']:6.2f} {d['compiles']:8d} {d['steps']:6d}", flush=True)


if __name__ == "__main__":
    main()
