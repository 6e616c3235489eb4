"""Time and peak memory of jax.grad through a rollout against the forward run.

    python benchmarks/gradients.py [--quick] [--n 10000] [--steps 100 1000 4000]
    python benchmarks/gradients.py --breakdown [--n 10000] [--steps 99]

Case: the 2D Taylor-Green vortex (float32) at N particles (dx = 1/sqrt(N)); loss: the
final kinetic energy; gradient with respect to all Params (reverse mode: 'none', 'step',
'block', 'nested', the checkpoint schemes), or its derivative with respect to one of them
(``--forward-param``, mu by default) in forward mode ('forward': one ``jax.jvp``, no
checkpoints, memory independent of T; k constants cost about k such passes).  Peak
memory is XLA's compiled temp + argument size (``compiled.memory_analysis()``), available without
running, so a scheme that would not fit is still reported; times are medians of
``--repeat`` rounds after compilation, each round running the forward pass and every
scheme back to back; grad/fwd is the median of the rounds' own ratios, so a drift of the
machine's speed between rounds does not enter it (a scheme whose estimate exceeds
--max-gib is not run).
"""
import argparse
import dataclasses
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from jax import lax  # noqa: E402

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
    ap.add_argument("--schemes", nargs="+",
                    default=["none", "step", "block", "nested", "forward"])
    ap.add_argument("--forward-param", default="mu",
                    help="the constant the 'forward' scheme differentiates with respect to")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--max-gib", type=float, default=8.0)
    ap.add_argument("--memory-only", action="store_true",
                    help="compile and report memory, run nothing (times print as nan)")
    ap.add_argument("--tile-slots", type=int, default=None, metavar="S",
                    help="pair slots per tile of rows (Config.tile_slots; 0: one tile; "
                         "default: jaxsph's choice)")
    ap.add_argument("--breakdown", action="store_true",
                    help="instead: where the gradient's time goes (rebuilds, forward, backward)")
    a = ap.parse_args()
    if a.quick:
        a.n, a.steps = 2500, [30, 300]
    dx = 1.0 / round(math.sqrt(a.n))
    sc = scene.load("cases/taylor_green_2d.toml", [f"block.0.dx={dx}"])
    cfg, st, prm = sc.cfg.replace(tile_slots=a.tile_slots), sc.state, sc.params
    search = neighbours.make(cfg, warn=False)
    nbrs = search.allocate(st.x)
    k = cfg.rebuild_every
    if a.breakdown:
        return breakdown(cfg, st, prm, search, nbrs, a)
    print(f"Taylor-Green 2D, N = {st.n}, {cfg.dtype}, rebuild_every {k}, "
          f"{jax.devices()[0].platform}")
    print(f"Times: median of {a.repeat} rounds; each round runs the forward pass and every "
          f"scheme back to back, and grad/fwd is the median of the rounds' own ratios (the "
          f"machine's speed drifts between rounds, by up to 1.6x on this shared CPU)")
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
        m_f = _mem(fc)
        grads, mems = {}, {}
        for cp in a.schemes:
            if cp == "forward":
                def fwd_mode(p, name=a.forward_param):
                    def of(v):
                        return ke_fwd(dataclasses.replace(p, **{name: v}))
                    v = getattr(p, name)
                    return jax.jvp(of, (v,), (jnp.ones_like(v),), has_aux=True)
                with neighbours.quiet():
                    gc = jax.jit(fwd_mode).lower(prm).compile()
            else:
                roll = simulate.make_rollout(cfg, search, T, checkpoint=cp)

                def ke(p, roll=roll):
                    c, f = roll(st, p, nbrs)
                    return 0.5 * jnp.sum(c.state.m * jnp.sum(c.state.v ** 2, 1)), f

                with neighbours.quiet():
                    gc = jax.jit(jax.value_and_grad(ke, has_aux=True)).lower(prm).compile()
            mems[cp] = _mem(gc)
            if mems[cp] <= a.max_gib and not a.memory_only:
                grads[cp] = gc
        times = {"_run": [], **{cp: [] for cp in grads}}  # "_run": the forward run
        if not a.memory_only:
            with neighbours.quiet():
                for f in (fc, *grads.values()):  # warm-up
                    jax.block_until_ready(f(prm))
                for _ in range(a.repeat):
                    for name, f in (("_run", fc), *grads.items()):
                        t = time.perf_counter()
                        jax.block_until_ready(f(prm))
                        times[name].append(time.perf_counter() - t)
        med = lambda v: sorted(v)[len(v) // 2] if v else float("nan")  # noqa: E731
        t_f = med(times["_run"])
        for cp in a.schemes:
            t_g = med(times.get(cp, []))
            ratio = med([g / f for g, f in zip(times.get(cp, []), times["_run"])])
            print(f"| {T} | {cp} | {t_f:.3f} | {t_g:.3f} | {ratio:.2f} | {m_f:.3f} | "
                  f"{mems[cp]:.3f} |", flush=True)


def breakdown(cfg, st, prm, search, nbrs, a):
    """Time per step (ms): the forward run (neighbour updates as a run does them), the
    same steps with the initial list kept (no rebuilds: the cost of the physics alone),
    and the gradients with 'step' and 'nested'.  Their differences give the rebuilds'
    share of the forward, the backward pass per step (grad 'step' - forward: one step
    recomputation + its vjp) and what 'nested' adds (its group recomputation).  Each
    round runs all four back to back; every column is the median over the rounds of that
    round's own value (the machine's speed can flip by 1.3x between rounds, and
    differences of medians taken at different speeds would mix them)."""
    init, step, _ = simulate.make_step(cfg)

    def ke(c):
        return 0.5 * jnp.sum(c.state.m * jnp.sum(c.state.v ** 2, 1))

    print(f"Where the time goes, Taylor-Green 2D, N = {st.n}, {cfg.dtype}, "
          f"rebuild_every {cfg.rebuild_every}, ms per step (median of {a.repeat} rounds)")
    print("| T | forward | fixed list | rebuilds | grad step | grad nested | backward "
          "(step - fwd) | backward / fixed | nested - step |")
    print("|---|---|---|---|---|---|---|---|---|")
    for T in a.steps:
        T = max(cfg.rebuild_every, T // cfg.rebuild_every * cfg.rebuild_every)
        rolls = {cp: simulate.make_rollout(cfg, search, T, checkpoint=cp)
                 for cp in ("none", "step", "nested")}

        def fixed(p):
            c = init(st, p, nbrs.idx)
            return ke(lax.scan(lambda c, _: (step(c, nbrs.idx, p), None), c, None,
                               length=T)[0])

        fns = {"fwd": jax.jit(lambda p: ke(rolls["none"](st, p, nbrs)[0])),
               "fixed": jax.jit(fixed)}
        for cp in ("step", "nested"):
            fns[cp] = jax.jit(jax.grad(lambda p, r=rolls[cp]: ke(r(st, p, nbrs)[0])))
        rounds = []
        with neighbours.quiet():
            for f in fns.values():  # compile and warm up
                jax.block_until_ready(f(prm))
            for _ in range(a.repeat):
                ms = {}
                for key, f in fns.items():
                    t0 = time.perf_counter()
                    jax.block_until_ready(f(prm))
                    ms[key] = 1e3 * (time.perf_counter() - t0) / T
                back = ms["step"] - ms["fwd"]
                rounds.append([ms["fwd"], ms["fixed"], 1 - ms["fixed"] / ms["fwd"], ms["step"],
                               ms["nested"], back, back / ms["fixed"],
                               ms["nested"] - ms["step"]])
        med = [sorted(col)[len(col) // 2] for col in zip(*rounds)]
        print(f"| {T} | {med[0]:.2f} | {med[1]:.2f} | {med[2]:.0%} | {med[3]:.2f} | "
              f"{med[4]:.2f} | {med[5]:.2f} | {med[6]:.2f} | {med[7]:.2f} |", flush=True)


if __name__ == "__main__":
    main()
