"""Particle-steps per second of the forward solver (2D Taylor-Green), after compilation.

    python benchmarks/throughput.py [--quick] [--steps S]

Rows: N = 2,500 and 10,000 in float32 and float64; at N = 10,000 float32 also the
neighbour format (sparse / dense), the coordinate layout (soa / aos) and one row per
effect set; at N = 10,000, 25,600 and 40,000 the pair pass in tiles of rows (the
default, :mod:`jaxsph.tiles`) against one tile.  Each row runs in its own process (so float32 rows never see x64 mode).
Compile time is reported separately; timings are wall clock on this machine (noisy:
compare ratios within one run).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
CASE = os.path.join(HERE, "..", "cases", "taylor_green_2d.toml")

EFFECTS = {
    "pressure only": ['effects={}', 'sph.density="summation"'],
    "+ continuity": ['effects={}'],
    "+ physical viscosity (case)": [],
    "+ artificial viscosity": ['effects.artificial_viscosity={alpha=0.1, beta=0.0}'],
    "+ gravity": ['effects.gravity=[0.0, -1.0]'],
}


def row(n_side: int, dtype: str, steps: int, extra: list[str]) -> dict:
    import jax
    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    from jaxsph.scene import load
    from jaxsph.simulate import Simulation
    sets = [f"block.0.dx={1.0 / n_side}", f'scene.dtype="{dtype}"'] + extra
    sc = load(CASE, sets, t_end=1.0)
    k = sc.cfg.rebuild_every  # from the scene: a block moves particles <= skin/4
    steps = -(-steps // k) * k
    t0 = time.perf_counter()
    sim = Simulation(sc.cfg, sc.state, sc.params, t_frame=steps * sc.dt, n_frames=1,
                     steps_per_frame=steps, log=lambda m: None)
    compile_s = time.perf_counter() - t0
    carry, nbrs = sim.carry, sim.nbrs
    out = sim._chunk(carry, nbrs, sim.params, 0)  # warm-up run
    jax.block_until_ready(out)
    t = time.perf_counter()
    out = sim._chunk(carry, nbrs, sim.params, 0)
    jax.block_until_ready(out)
    el = time.perf_counter() - t
    return {"N": sc.n_particles, "dtype": dtype, "steps": steps, "seconds": el,
            "rate": sc.n_particles * steps / el, "compile_s": compile_s,
            "flags": int(out[2]), "terms": ",".join(sc.cfg.effects),
            "format": sc.cfg.neighbour_format, "layout": sc.cfg.layout, "k": k}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer rows and steps")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--row", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.row:
        spec = json.loads(a.row)
        print(json.dumps(row(**spec)))
        return
    steps = 60 if a.quick else a.steps
    plan = [("baseline", n, dt, []) for n in (50, 100) for dt in ("float32", "float64")]
    if not a.quick:
        plan += [("sparse list", 100, "float32", ['sph.neighbour_format="sparse"']),
                 ("dense list", 100, "float32", ['sph.neighbour_format="dense"']),
                 ("sparse, aos layout", 100, "float32",
                  ['sph.neighbour_format="sparse"', 'sph.layout="aos"']),
                 ("dense, aos layout", 100, "float32",
                  ['sph.neighbour_format="dense"', 'sph.layout="aos"'])]
        plan += [(name, 100, "float32", extra) for name, extra in EFFECTS.items()]
        # the pair pass in tiles of rows (jaxsph.tiles, the default) or whole
        plan += [(f"{name}", n, "float32", extra) for n in (100, 160, 200)
                 for name, extra in (("tiles of rows (default)", []),
                                     ("one tile", ["sph.tile_slots=0"]))]
    import jax
    print(f"# jaxsph throughput, 2D Taylor-Green; {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, jax {jax.__version__}, {time.strftime('%Y-%m-%d')}")
    print(f"{'row':<30} {'N':>6} {'dtype':>8} {'format':>7} {'layout':>6} {'steps':>6} "
          f"{'particle-steps/s':>17} {'compile s':>10} {'flags':>5}  terms")
    for name, n, dt, extra in plan:
        spec = json.dumps({"n_side": n, "dtype": dt, "steps": steps, "extra": extra})
        r = subprocess.run([sys.executable, __file__, "--row", spec], capture_output=True,
                           text=True)
        if r.returncode:  # a failed row is shown, not hidden
            print(f"{name:<30} failed: {r.stderr.strip().splitlines()[-1]}")
            continue
        d = json.loads(r.stdout.strip().splitlines()[-1])
        print(f"{name:<30} {d['N']:>6} {d['dtype']:>8} {d['format']:>7} {d['layout']:>6} "
              f"{d['steps']:>6} {d['rate']:>17,.0f} {d['compile_s']:>10.2f} {d['flags']:>5}  "
              f"{d['terms']}",
              flush=True)


if __name__ == "__main__":
    main()
