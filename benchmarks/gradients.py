"""Time and peak memory of jax.grad through a rollout against the forward run.

    python benchmarks/gradients.py [--quick] [--n 10000] [--steps 100 1000 4000]

Case: the 2D Taylor-Green vortex (float32) at N particles (dx = 1/sqrt(N)); loss: the
final kinetic energy; gradient with respect to all Params.  Peak memory is XLA's
compiled temp + argument size (``compiled.memory_analysis()``), available without
running, so a scheme that would not fit is still reported; time is the median of
``--repeat`` runs after compilation (skipped when the estimate exceeds --max-gib).
"""
import argparse
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from jaxsph import neighbours, scene, simulate  # noqa: E402


def _mem(compiled):
    m = compiled.memory_analysis()
    return (m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes) / 2**30


def _time(fn, args, repeat):
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
    return sorted(ts)[len(ts) // 2]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--n", type=int, default=10000)
    ap.add_argument("--steps", type=int, nargs="+", default=[100, 1000, 4000])
    ap.add_argument("--schemes", nargs="+", default=["none", "step", "block", "nested"])
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--max-gib", type=float, default=8.0)
    ap.add_argument("--memory-only", action="store_true",
                    help="compile and report memory, run nothing (times print as nan)")
    a = ap.parse_args()
    if a.quick:
        a.n, a.steps = 2500, [30, 300]
    dx = 1.0 / round(math.sqrt(a.n))
    sc = scene.load("cases/taylor_green_2d.toml", [f"block.0.dx={dx}"])
    cfg, st, prm = sc.cfg, sc.state, sc.params
    search = neighbours.make(cfg, warn=False)
    nbrs = search.allocate(st.x)
    k = cfg.rebuild_every
    print(f"Taylor-Green 2D, N = {st.n}, {cfg.dtype}, rebuild_every {k}, "
          f"{jax.devices()[0].platform}")
    print("| T | scheme | forward s | grad s | grad/fwd | fwd GiB | grad GiB |")
    print("|---|---|---|---|---|---|---|")
    for T in a.steps:
        T = max(k, T // k * k)
        fwd_roll = simulate.make_rollout(cfg, search, T, checkpoint="none")

        def ke_fwd(p):
            c, f = fwd_roll(st, p, nbrs)
            return 0.5 * jnp.sum(c.state.m * jnp.sum(c.state.v ** 2, 1)), f

        with neighbours.quiet():
            fc = jax.jit(ke_fwd).lower(prm).compile()
            t_f = float("nan") if a.memory_only else _time(fc, (prm,), a.repeat)
        m_f = _mem(fc)
        for cp in a.schemes:
            roll = simulate.make_rollout(cfg, search, T, checkpoint=cp)

            def ke(p):
                c, f = roll(st, p, nbrs)
                return 0.5 * jnp.sum(c.state.m * jnp.sum(c.state.v ** 2, 1)), f

            with neighbours.quiet():
                gc = jax.jit(jax.value_and_grad(ke, has_aux=True)).lower(prm).compile()
                m_g = _mem(gc)
                run = m_g <= a.max_gib and not a.memory_only
                t_g = _time(gc, (prm,), a.repeat) if run else float("nan")
            print(f"| {T} | {cp} | {t_f:.3f} | {t_g:.3f} | {t_g / t_f:.2f} | {m_f:.3f} | "
                  f"{m_g:.3f} |", flush=True)


if __name__ == "__main__":
    main()
