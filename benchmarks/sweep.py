"""A 32-member vmapped sweep against 32 sequential runs of the same case (CPU target:
>= 3x faster).

    python benchmarks/sweep.py [--quick] [--members 32] [--dx 0.1 0.05] [--t-end 0.05]
                               [--repeat 3] [--sod] [--loop] [--processes]
                               [--cpu-devices K]

Case: 2D Taylor-Green, mu swept over [0.005, 0.05].  The CPU is split into K JAX devices
first (``inverse.sweep.split_cpu``; 0, the default: one per core, as ``jaxsph sweep``
does).  Main table: the sweep as ``jaxsph sweep`` runs it (members sharded over the
devices, the member batch size it picks, ``run_sweep(member_batch=0)``), the same on one
device, and on one device with all members in one vmapped batch, against sequential runs
(on one device); both sides compile
once (the sequential side reuses one compiled chunk: mu is traced); times exclude
compilation; both run the scene's dt (``fit_dt=False``: a swept alpha would otherwise
lower the sweep's).  Second table: one time step inside a scan (no rebuilds, no per-call
dispatch), per member: one member / the sweep's batch vmapped / all members vmapped /
the members as one flat system (the most batching the arithmetic can give).  --loop:
compile included, one process, a new ``Simulation`` per member (a Python loop over the
public API; the first compiles, the others reuse its memoised programs).  --processes:
one ``jaxsph sweep`` against one ``jaxsph run`` per member.
"""
import argparse
import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from inverse import sweep  # noqa: E402
from jaxsph import scene  # noqa: E402


#: main-table cases: (scene file, --set overrides, swept parameter, its range)
CASES = {
    "taylor_green": ("cases/taylor_green_2d.toml", [], "mu", (0.005, 0.05)),
    "sod": ("cases/sod_shock_tube_1d.toml", [], "alpha", (0.1, 2.0)),
    # notebook 07's strong blast: 98 particles (1/10 of the tube's resolution), 400 steps
    "blast": ("cases/sod_shock_tube_1d.toml",
              [f"block.{i}.dx={10 * dx}" for i, dx in enumerate((0.000625, 0.005) * 2)]
              + ["block.0.pressure=1000.0", "block.2.pressure=1000.0",
                 "sph.rebuild_every=5"], "alpha", (0.5, 3.0)),
}


def measure(case, extra, members, t_end, repeat=3):
    """(N, steps, sweep s, its member batch, sweep s on one device, sweep s on one device
    with all members in one batch, sequential s, one member s, max rel. KE difference);
    each time is the fastest of ``repeat`` runs."""
    path, sets, name, (lo, hi) = CASES[case]
    sc = scene.load(path, sets + extra + [f"time.output_every={t_end}"], t_end=t_end)
    vals = np.linspace(lo, hi, members)
    dev1 = jax.devices()[:1]
    sweep.run_sweep(sc, {name: vals[:1]}, keep_frames=False, fit_dt=False)  # warm caches (imports)
    # all devices, member batches picked for the machine
    r = min((sweep.run_sweep(sc, {name: vals}, keep_frames=False, fit_dt=False)
             for _ in range(repeat)), key=lambda x: x.run_s)
    r_1 = min((sweep.run_sweep(sc, {name: vals}, keep_frames=False, devices=dev1, fit_dt=False)
               for _ in range(repeat)), key=lambda x: x.run_s)  # one device
    r_all = min((sweep.run_sweep(sc, {name: vals}, keep_frames=False, member_batch=members,
                                 devices=dev1, fit_dt=False)
                 for _ in range(repeat)), key=lambda x: x.run_s)  # all members at once
    one = min((sweep.run_sweep(sc, {name: vals[:1]}, keep_frames=False, devices=dev1, fit_dt=False)
               for _ in range(repeat)), key=lambda x: x.run_s)
    # sequential: one Simulation (compiled once; the parameter is traced), run per
    # member, each from its own initial carry (the leapfrog's first rates depend on it)
    from jaxsph.simulate import Simulation
    sim = Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame, n_frames=sc.n_frames,
                     steps_per_frame=sc.steps_per_frame, log=lambda m: None)
    from jaxsph.simulate import initial_carry
    init = lambda st, p, idx: initial_carry(sim.cfg, st, p, idx)  # noqa: E731
    nbrs0 = sim.nbrs
    dtype = getattr(sc.params, name).dtype
    t_seq = np.inf
    for _ in range(repeat):
        seq = []
        t = time.perf_counter()
        for v in vals:
            sim.params = dataclasses.replace(sc.params, **{name: jnp.asarray(v, dtype)})
            sim.carry, sim.nbrs, sim.step0 = init(sc.state, sim.params, nbrs0.idx), nbrs0, 0
            s = sim.run()
            fluid = np.asarray(s.kind) == 0
            seq.append(0.5 * float(np.sum((np.asarray(s.m) * np.sum(np.asarray(s.v) ** 2, 1))
                                          [fluid])))
        t_seq = min(t_seq, time.perf_counter() - t)
    seq = np.array(seq)
    err = float(np.max(np.abs(seq - r.summary) / np.abs(seq)))
    err = max(err, float(np.max(np.abs(r_1.summary - r.summary) / np.abs(seq))))
    return (sc.n_particles, sc.n_frames * sc.steps_per_frame, r.run_s, r.member_batch,
            r_1.run_s, r_all.run_s, t_seq, one.run_s, err)


def step_ceiling(dx, members, batch, repeat=5, n_steps=30):
    """One time step inside a scan of ``n_steps`` (fixed list: no rebuilds, no per-call
    dispatch), us per member: one member; ``batch`` and ``members`` members vmapped; the
    members as one flat system of members * N particles (neighbour indices offset by
    member * N), the most any batching of the arithmetic could give.  On one device."""
    from jaxsph import neighbours
    from jaxsph.simulate import initial_carry, make_step
    sc = scene.load("cases/taylor_green_2d.toml", [f"block.0.dx={dx}"])
    cfg, n = sc.cfg, sc.n_particles
    search = neighbours.make(cfg, warn=False)
    nb = neighbours.allocate_with_room(search, sc.state.x, 1.25)
    _, step, _ = make_step(cfg)
    idx = nb.idx

    def scan(c, i, p):
        return jax.lax.scan(lambda c, _: (step(c, i, p), None), c, None, length=n_steps)[0]

    bcast = lambda t, b: jax.tree_util.tree_map(  # noqa: E731
        lambda a: jnp.broadcast_to(a, (b,) + a.shape), t)
    if cfg.neighbour_format == "dense":  # (N, K) rows of j
        off = (jnp.arange(members) * n)[:, None, None]
        idx_f = jnp.where(idx[None] < n, idx[None] + off, members * n).reshape(members * n, -1)
    else:  # (2, M) pairs (i, j)
        off = (jnp.arange(members) * n)[:, None]
        idx_f = jnp.stack([jnp.where(q[None] < n, q[None] + off, members * n).reshape(-1)
                           for q in idx])
    flat = jax.tree_util.tree_map(lambda a: jnp.concatenate([a] * members), sc.state)
    carry = initial_carry(cfg, sc.state, sc.params, idx)
    carry_f = initial_carry(cfg, flat, sc.params, idx_f)

    def best(f, *args):
        jax.block_until_ready(f(*args))
        ts = []
        for _ in range(repeat):
            t = time.perf_counter()
            jax.block_until_ready(f(*args))
            ts.append(time.perf_counter() - t)
        return 1e6 * min(ts) / n_steps

    t1 = best(jax.jit(scan), carry, idx, sc.params)
    vm = jax.jit(jax.vmap(scan))
    tb = best(vm, bcast(carry, batch), bcast(idx, batch), bcast(sc.params, batch)) / batch
    tv = best(vm, bcast(carry, members), bcast(idx, members),
              bcast(sc.params, members)) / members
    tf = best(jax.jit(scan), carry_f, idx_f, sc.params) / members
    return n, t1, tb, tv, tf


def api_loop(dx, members, t_end):
    """Whole in-process times, compilation included: one ``run_sweep`` against one
    ``Simulation`` per member, as a Python loop over jaxsph's public API runs them
    (notebook 04's loop).  The memoised programs are cleared before each side, so the
    first Simulation compiles and the others reuse its programs (same configuration)."""
    from jaxsph.simulate import Simulation
    clear_caches = sweep.clear_caches
    sets = [f"block.0.dx={dx}", f"time.output_every={t_end}"]
    mus = np.linspace(0.005, 0.05, members)
    sc = scene.load("cases/taylor_green_2d.toml", sets, t_end=t_end)
    sweep.run_sweep(sc, {"mu": mus[:1]}, keep_frames=False, fit_dt=False)  # imports warm
    clear_caches()
    t = time.perf_counter()
    sc = scene.load("cases/taylor_green_2d.toml", sets, t_end=t_end)
    sweep.run_sweep(sc, {"mu": mus}, keep_frames=False, fit_dt=False)
    t_sweep = time.perf_counter() - t
    clear_caches()
    t = time.perf_counter()
    for mu in mus:
        sc = scene.load("cases/taylor_green_2d.toml",
                        sets + [f"effects.physical_viscosity.mu={mu}"], t_end=t_end)
        Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame, n_frames=sc.n_frames,
                   steps_per_frame=sc.steps_per_frame, log=lambda m: None).run()
    return t_sweep, time.perf_counter() - t


def processes(dx, members, t_end, tmp):
    """Whole-process wall times, compile and start-up included: ``jaxsph sweep`` once
    against ``jaxsph run`` once per member (what a user without the sweep would do)."""
    import subprocess
    common = ["--set", f"block.0.dx={dx}", "--set", f"time.output_every={t_end}",
              "--t-end", str(t_end), "--quiet", "--overwrite"]
    mus = np.linspace(0.005, 0.05, members)
    t = time.perf_counter()
    subprocess.run(["jaxsph", "sweep", "cases/taylor_green_2d.toml", "--param",
                    f"mu=0.005:0.05:{members}", "--out", os.path.join(tmp, "s.h5"), *common],
                   check=True, capture_output=True)
    t_sweep = time.perf_counter() - t
    t = time.perf_counter()
    for mu in mus:
        subprocess.run(["jaxsph", "run", "cases/taylor_green_2d.toml", "--set",
                        f"effects.physical_viscosity.mu={mu}", "--out",
                        os.path.join(tmp, "r.h5"), *common], check=True, capture_output=True)
    return t_sweep, time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--members", type=int, default=32)
    ap.add_argument("--dx", type=float, nargs="+", default=[0.1, 0.05])
    ap.add_argument("--t-end", type=float, default=0.05)
    ap.add_argument("--repeat", type=int, default=3, help="fastest of this many runs")
    ap.add_argument("--sod", action="store_true",
                    help="also the 1D strong blast (98 particles, t_end 0.01) and the Sod "
                         "shock tube (float64, 980 particles), alpha swept "
                         "(run last: it turns on float64)")
    ap.add_argument("--loop", action="store_true",
                    help="also time, in one process and compile included, one sweep against "
                         "one Simulation per member")
    ap.add_argument("--processes", action="store_true",
                    help="also time whole CLI processes: one sweep against one run per member")
    ap.add_argument("--cpu-devices", type=int, default=0, metavar="K",
                    help="split a CPU into K devices first (0: one per core; 1: one device)")
    a = ap.parse_args()
    sweep.split_cpu(a.cpu_devices)  # before JAX runs anything
    if a.quick:
        a.members, a.t_end, a.dx = 8, 0.02, [0.1]
    print(f"Taylor-Green 2D, mu swept, {a.members} members, t_end = {a.t_end}, "
          f"{jax.devices()[0].platform} x {len(jax.devices())}, {os.cpu_count()} cores")
    nd = len(jax.devices())

    def header():
        print(f"| case | N | steps | sweep s ({nd} devices, batches of B) | B | sweep s, one "
              f"device | sweep s, one device, all {a.members} in one batch | sequential s | "
              "one member s | speed-up | speed-up, one device | speed-up, one batch | "
              "max rel. KE difference |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")

    header()

    batches = []

    def row(case, extra, t_end=None):
        n, steps, t_vm, b, t_1, t_all, t_seq, t_one, err = measure(
            case, extra, a.members, t_end or a.t_end, a.repeat)
        batches.append(b)
        print(f"| {case} | {n} | {steps} | {t_vm:.3f} | {b} | {t_1:.3f} | {t_all:.3f} | "
              f"{t_seq:.3f} | {t_one:.4f} | {t_seq / t_vm:.2f}x | {t_seq / t_1:.2f}x | "
              f"{t_seq / t_all:.2f}x | {err:.1e} |", flush=True)

    for dx in a.dx:
        row("taylor_green", [f"block.0.dx={dx}"])
    print(f"Times exclude compilation (fastest of {a.repeat}); the sequential runs reuse "
          "one compiled chunk.")
    print()
    print(f"One time step inside a scan of 30 (fixed list, fastest of 5), us per member, "
          f"on one device: what batching the arithmetic can give")
    print(f"| N | one member | B vmapped | {a.members} vmapped | {a.members} as one flat "
          f"system | one / B vmapped | one / {a.members} vmapped | one / flat |")
    print("|---|---|---|---|---|---|---|---|")
    for dx, b in zip(a.dx, batches):
        n, t1, tb, tv, tf = step_ceiling(dx, a.members, b)
        print(f"| {n} | {t1:.1f} | {tb:.1f} (B = {b}) | {tv:.1f} | {tf:.1f} | {t1 / tb:.2f}x | "
              f"{t1 / tv:.2f}x | {t1 / tf:.2f}x |")
    if a.loop:
        print()
        print(f"| N | `run_sweep` s | {a.members} x `Simulation(...).run()` s | speed-up |")
        print("|---|---|---|---|")
        for dx in a.dx:
            n = scene.load("cases/taylor_green_2d.toml", [f"block.0.dx={dx}"]).n_particles
            t_sweep, t_loop = api_loop(dx, a.members, a.t_end)
            print(f"| {n} | {t_sweep:.2f} | {t_loop:.2f} | {t_loop / t_sweep:.2f}x |")
        print("One process, scene loading and compilation included on both sides.")
    if a.processes:
        import tempfile
        print()
        print("| N | `jaxsph sweep` (one process) s | `jaxsph run` x members s | speed-up |")
        print("|---|---|---|---|")
        with tempfile.TemporaryDirectory() as tmp:
            for dx in a.dx:
                n = scene.load("cases/taylor_green_2d.toml", [f"block.0.dx={dx}"]).n_particles
                t_sweep, t_runs = processes(dx, a.members, a.t_end, tmp)
                print(f"| {n} | {t_sweep:.1f} | {t_runs:.1f} | {t_runs / t_sweep:.2f}x |")
        print("Whole processes: start-up, compilation and output included.")
    if a.sod:  # last: it turns on float64 for the rest of the process
        jax.config.update("jax_enable_x64", True)
        print()
        header()
        row("blast", [], t_end=0.01)
        row("sod", [])


if __name__ == "__main__":
    main()
