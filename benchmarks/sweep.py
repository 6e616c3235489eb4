"""A 32-member vmapped sweep against 32 sequential runs of the same case (CPU target:
>= 3x faster).

    python benchmarks/sweep.py [--quick] [--members 32] [--dx 0.05] [--t-end 0.05]

Case: 2D Taylor-Green, mu swept over [0.005, 0.05].  Both sides compile once (the
sequential side reuses one compiled chunk: mu is traced); times exclude compilation.
"""
import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from inverse import sweep  # noqa: E402
from jaxsph import scene  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--members", type=int, default=32)
    ap.add_argument("--dx", type=float, default=0.05)
    ap.add_argument("--t-end", type=float, default=0.05)
    a = ap.parse_args()
    if a.quick:
        a.members, a.t_end = 8, 0.02
    sc = scene.load("cases/taylor_green_2d.toml", [f"block.0.dx={a.dx}",
                                                   f"time.output_every={a.t_end}"],
                    t_end=a.t_end)
    mus = np.linspace(0.005, 0.05, a.members)
    sweep.run_sweep(sc, {"mu": mus[:1]}, keep_frames=False)  # warm caches (imports)
    r = sweep.run_sweep(sc, {"mu": mus}, keep_frames=False)
    one = sweep.run_sweep(sc, {"mu": mus[:1]}, keep_frames=False)  # compiled once
    # sequential: one Simulation (compiled once; mu is traced), run per member
    seq = []
    from jaxsph.simulate import Simulation
    sim = Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame, n_frames=sc.n_frames,
                     steps_per_frame=sc.steps_per_frame, log=lambda m: None)
    import dataclasses
    import jax.numpy as jnp
    carry0, nbrs0 = sim.carry, sim.nbrs
    t = time.perf_counter()
    for mu in mus:
        sim.params = dataclasses.replace(sc.params, mu=jnp.asarray(mu, sc.params.mu.dtype))
        sim.carry, sim.nbrs, sim.step0 = carry0, nbrs0, 0
        s = sim.run()
        seq.append(0.5 * float(np.sum(np.asarray(s.m) * np.sum(np.asarray(s.v) ** 2, 1))))
    t_seq = time.perf_counter() - t
    seq = np.array(seq)
    err = float(np.max(np.abs(seq - r.summary) / np.abs(seq)))
    print(f"Taylor-Green 2D, N = {sc.n_particles}, {sc.n_frames * sc.steps_per_frame} steps, "
          f"{a.members} members, {jax.devices()[0].platform} x {len(jax.devices())}")
    print("| run | s (excl. compile) | per member s |")
    print("|---|---|---|")
    print(f"| vmapped sweep ({a.members} members, one program) | {r.run_s:.3f} | "
          f"{r.run_s / a.members:.4f} |")
    print(f"| {a.members} sequential runs (Simulation, compiled once) | {t_seq:.3f} | "
          f"{t_seq / a.members:.4f} |")
    print(f"| one member alone (sweep path) | {one.run_s:.3f} | {one.run_s:.4f} |")
    print(f"speed-up {t_seq / r.run_s:.2f}x; max relative difference of the final kinetic "
          f"energy {err:.1e}")


if __name__ == "__main__":
    main()
