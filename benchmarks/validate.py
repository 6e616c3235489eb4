"""Validation report: every case against its published reference, one table.

    python benchmarks/validate.py [--quick] [--only NAME ...] [--out DIR]

For each case it prints: case, particles, metric, value, tolerance, pass, wall time, and
writes the case's comparison plot (PNG) and rows (``NAME.json``, as soon as the case
finishes) into ``DIR`` (default ``benchmarks/validation``), then ``report.md``: the
table in markdown of every case whose rows are in ``DIR``.  ``--quick``
runs the short versions (the default test suite asserts the same tolerances on them).

Cases (scene files under ``cases/``; references in ``cases/reference`` or
:mod:`jaxsph.exact`; metrics in :mod:`jaxsph.validation`):

sod, sod_3600, sod_h13, sod_liu_liu, isothermal, poiseuille, couette, taylor_green,
taylor_green_shifting, hydrostatic, dam_break_2d, dam_break_3d, cavity, boundaries.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.normpath(os.path.join(HERE, ".."))
CASES = os.path.join(ROOT, "cases")
sys.path.insert(0, ROOT)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)  # float64 cases; float32 cases cast their own

from jaxsph import exact, validation  # noqa: E402
from jaxsph.kernels import get as get_kernel  # noqa: E402
from jaxsph.scene import SceneError, load, loads  # noqa: E402
from jaxsph.simulate import Simulation, SimulationError  # noqa: E402


def case_path(name):
    return os.path.join(CASES, name)


def run(scene, record=None, check_dt=None):
    """Run a Scene as ``jaxsph run`` does (the time step re-checked against the current
    flow after every frame unless the scene allows it above the limit, or ``check_dt``
    says otherwise); returns (frames [(t, state-as-numpy, aux-as-numpy)], wall_s, error)."""
    frames = []

    def writer(s, aux, t, step):
        frames.append((t, {k: None if getattr(s, k) is None else np.asarray(getattr(s, k))
                           for k in ("x", "v", "rho", "m", "kind", "u")},
                       {k: np.asarray(getattr(aux, k)) for k in ("rho", "p", "h")}))

    sim = Simulation(scene.cfg, scene.state, scene.params, t_frame=scene.t_frame,
                     n_frames=scene.n_frames, steps_per_frame=scene.steps_per_frame,
                     log=lambda m: None,
                     check_dt=scene.check_dt if check_dt is None else check_dt)
    t0 = time.perf_counter()
    err = None
    try:
        sim.run(writer=writer)
    except SimulationError as e:
        err = str(e)
    return frames, time.perf_counter() - t0 + sim.stats.compile_s, err


def row(case, n, metric, value, tol, ok, wall, note=""):
    return dict(case=case, particles=n, metric=metric, value=value, tolerance=tol,
                passed=ok, wall_s=wall, note=note)


def _save_fig(plt, fig, out, name):
    fig.tight_layout()
    fig.savefig(os.path.join(out, name), dpi=90)
    plt.close(fig)


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


# ------------------------------------------------------------------ shock tubes
def _gamma_law(left, right):
    """The exact solution for the gamma-law tubes: (x, t, scene) -> {rho, u, p}."""
    return lambda x, t, sc: exact.sample(left, right, x, t, gamma=float(sc.params.gamma))


def _isothermal(left, right):
    """The ideal-gas (isothermal) tube: a^2 = R_u T/M, p = (rho - rho0) a^2."""
    def sol(x, t, sc):
        a2, rho0 = float(sc.params.gas_rt_m), float(sc.params.rho0)
        ex = exact.isothermal.sample(left, right, x, t, a2 ** 0.5)
        return {**ex, "p": (ex["rho"] - rho0) * a2}
    return sol


def _shock(name, path, solution, overrides, tol, out, label, extra_rows=None):
    sc = load(path, overrides)
    frames, wall, err = run(sc)
    if err:
        return [row(name, sc.n_particles, "run", err, "-", False, wall)]
    t, s, aux = frames[-1]
    f = s["kind"] == 0
    x = s["x"][f, 0]
    ex = solution(x, t, sc)
    l1 = validation.riemann_l1(x, {"rho": aux["rho"][f], "u": s["v"][f, 0],
                                   "p": aux["p"][f]}, ex)
    rows = [row(name, sc.n_particles, "L1(rho)", l1["rho"], tol,
                None if tol is None else bool(l1["rho"] <= tol), wall, label),
            row(name, sc.n_particles, "L1(u)", l1["u"], None, None, wall),
            row(name, sc.n_particles, "L1(p)", l1["p"], None, None, wall)]
    if out:
        plt = _plt()
        fig, axs = plt.subplots(1, 3, figsize=(11, 3.2))
        xs = np.linspace(-0.5, 0.5, 800)
        exs = solution(xs, t, sc)
        for axp, (k, q) in zip(axs, [("rho", aux["rho"][f]), ("u", s["v"][f, 0]),
                                     ("p", aux["p"][f])]):
            axp.plot(xs, exs[k], "k-", lw=1, label="exact")
            axp.plot(x, q, ".", ms=2, label="SPH")
            axp.set_xlim(-0.5, 0.5)
            axp.set_title(k)
        axs[0].legend()
        fig.suptitle(f"{name}: {label}, t = {t:.2f}")
        _save_fig(plt, fig, out, f"{name}.png")
    return rows


def sod(quick, out):
    return _shock("sod", case_path("sod_shock_tube_1d.toml"),
                  _gamma_law((1.0, 0.0, 1.0), (0.125, 0.0, 0.1)), [], 1.5e-3, out,
                  "900 particles, h = 2 m/rho")


def sod_3600(quick, out):
    if quick:
        return []
    dxl = 0.00015625
    ov = [f"block.0.dx={dxl}", f"block.1.dx={8 * dxl}", f"block.2.dx={dxl}",
          f"block.3.dx={8 * dxl}", "block.2.lo=[-0.525]", "time.output_every=0.2"]
    return _shock("sod_3600", case_path("sod_shock_tube_1d.toml"),
                  _gamma_law((1.0, 0.0, 1.0), (0.125, 0.0, 0.1)), ov, 4e-4, out,
                  "3,600 particles, h = 2 m/rho")


def sod_h13(quick, out):
    return _shock("sod_h13", case_path("sod_shock_tube_1d.toml"),
                  _gamma_law((1.0, 0.0, 1.0), (0.125, 0.0, 0.1)), ["sph.h_factor=1.3"], None, out,
                  "h = 1.3 m/rho, no grad-h (expect a floor near 4e-3)")


def sod_liu_liu(quick, out):
    return _shock("sod_liu_liu", case_path("sod_liu_liu_1d.toml"),
                  _gamma_law((1.0, 0.0, 1.0), (0.25, 0.0, 0.1795)), [], 0.011, out,
                  "400 particles, h = 0.015")


def isothermal(quick, out):
    return _shock("isothermal", case_path("isothermal_shock_tube_1d.toml"),
                  _isothermal((1.0, 0.0), (0.125, 0.0)), [], 3e-3, out,
                  "900 particles, ideal-gas EOS, a = 1")


# ------------------------------------------------------------------ channel flows
def _channel(name, path, profile, quick, out, overrides=(), label=""):
    times = [0.0225, 0.045, 0.1125, 0.225] + ([] if quick else [1.0])
    sc = load(path, ["time.output_every=0.0225", *overrides], t_end=times[-1])
    frames, wall, err = run(sc)
    if err:
        return [row(name, sc.n_particles, "run", err, "-", False, wall)]
    rows, curves = [], []
    peak = 1.25e-5
    for tt in times:
        t, s, _ = min(frames, key=lambda fr: abs(fr[0] - tt))
        f = s["kind"] == 0
        y = s["x"][f, 1]
        e = np.max(np.abs(s["v"][f, 0] - profile(y, t))) / peak
        rows.append(row(name, sc.n_particles, f"max|u-u_exact|/u_peak, t={t:.4g}", e,
                        0.01 if not label else None, (e <= 0.01) if not label else None,
                        wall, label))
        curves.append((t, y, s["v"][f, 0]))
    if out:
        plt = _plt()
        fig, ax = plt.subplots(figsize=(5, 3.6))
        ys = np.linspace(0, 1e-3, 200)
        for t, y, u in curves:
            ax.plot(profile(ys, t) / peak, ys * 1e3, "k-", lw=0.8)
            ax.plot(u / peak, y * 1e3, ".", ms=2, label=f"t = {t:.4g} s")
        ax.set_xlabel("u / u_peak")
        ax.set_ylabel("y [mm]")
        ax.legend(fontsize=7)
        ax.set_title(f"{name} {label}".strip())
        _save_fig(plt, fig, out, f"{name}.png")
    return rows


def poiseuille(quick, out):
    prof = lambda y, t: exact.poiseuille_velocity(y, t, 1e-3, 1e-6, 1e-4)
    rows = _channel("poiseuille", case_path("poiseuille_2d.toml"), prof, quick, out)
    if not quick:  # the notes' zero-velocity walls, for comparison
        rows += _channel("poiseuille_zero_wall_velocity", case_path("poiseuille_2d.toml"),
                         prof, quick, out, ['block.1.wall_velocity="zero"',
                                            'block.2.wall_velocity="zero"'],
                         "(walls: zero velocity)")
    return rows


def couette(quick, out):
    prof = lambda y, t: exact.couette_velocity(y, t, 1e-3, 1e-6, 1.25e-5)
    return _channel("couette", case_path("couette_2d.toml"), prof, quick, out)


# ------------------------------------------------------------------ Taylor-Green
def _tg(name, path, checks, t_end, out, every):
    sc = load(path, [f"time.output_every={every}"], t_end=t_end)
    frames, wall, err = run(sc)
    if err:
        return [row(name, sc.n_particles, "run", err, "-", False, wall)]
    ke0 = 0.5 * np.sum(frames[0][1]["m"][:, None] * frames[0][1]["v"] ** 2)
    ts, um, ke = [], [], []
    for t, s, _ in frames:
        ts.append(t)
        um.append(np.max(np.linalg.norm(s["v"], axis=1)))
        ke.append(0.5 * np.sum(s["m"][:, None] * s["v"] ** 2) / ke0)
    ts, um, ke = map(np.asarray, (ts, um, ke))
    rows = []
    for t_chk, tol in checks:
        sel = (ts > 0) & (ts <= t_chk + 1e-9)
        e = np.max(np.abs(um[sel] / exact.taylor_green_umax(ts[sel]) - 1))
        rows.append(row(name, sc.n_particles, f"max |u_max/theory - 1|, t<={t_chk:g}", e,
                        tol, e <= tol, wall))
        k = int(np.argmin(np.abs(ts - t_chk)))
        rows.append(row(name, sc.n_particles, f"|KE/theory - 1| at t={ts[k]:.3g}",
                        abs(ke[k] / exact.taylor_green_kinetic_energy_ratio(ts[k]) - 1),
                        None, None, wall))
    if out:
        plt = _plt()
        fig, ax = plt.subplots(figsize=(5, 3.4))
        tt = np.linspace(0, ts.max(), 200)
        ax.semilogy(tt, exact.taylor_green_umax(tt), "k-", lw=1, label="u_max theory")
        ax.semilogy(ts, um, "o", ms=3, label="u_max SPH")
        ax.semilogy(tt, exact.taylor_green_kinetic_energy_ratio(tt), "k--", lw=1,
                    label="KE/KE0 theory")
        ax.semilogy(ts, ke, "s", ms=3, label="KE/KE0 SPH")
        ax.set_xlabel("t")
        ax.legend(fontsize=7)
        ax.set_title(name)
        _save_fig(plt, fig, out, f"{name}.png")
    return rows


def taylor_green(quick, out):
    # to t = 0.1, where the case is accurate: without shifting the lattice squeezes, and by
    # t = 0.2 the sound speed has risen past the time-step limit (see the case file)
    return _tg("taylor_green", case_path("taylor_green_2d.toml"), [(0.1, 0.01)], 0.1, out,
               0.02 if quick else 0.01)


def taylor_green_shifting(quick, out):
    checks = [(1.0, 0.05)] + ([] if quick else [(2.0, 0.10)])
    return _tg("taylor_green_shifting", case_path("taylor_green_2d_shifting.toml"), checks,
               checks[-1][0], out, 0.1)


# ------------------------------------------------------------------ hydrostatic tank
TANK_WALLS = {
    "dummy_evolved": None,  # filled from the case file with wall_pressure = 'evolved'
    "dummy_adami": None,
    "dummy_adami_cell": None,  # ... with wall_volume = 'cell'
    "ghost": """
[[ghost]]
side = "left"
at = 0.0
[[ghost]]
side = "right"
at = 0.1
[[ghost]]
side = "bottom"
at = 0.0
""",
    "ghost_repulsive": """
[[ghost]]
side = "left"
at = 0.0
repulsive = true
[[ghost]]
side = "right"
at = 0.1
repulsive = true
[[ghost]]
side = "bottom"
at = 0.0
repulsive = true
[repulsion]
r0 = 0.0025
""",
    "repulsive": """
[[block]]
name = "tank"
kind = "wall"
boundary = "repulsive"
shape = "surface"
sides = ["left", "right", "bottom"]
lo = [{g}, {g}]
hi = [{gh}, 0.1275]
dx = 0.0025
[repulsion]
r0 = {r0}
""",
}


def tank_scene(wall, t_end, gap=1.0):
    """The hydrostatic tank with one wall type; ``gap`` = fluid-wall gap / dx."""
    text = open(case_path("hydrostatic_tank_2d.toml")).read()
    i = text.index('[[block]]\nname = "tank"')
    j = text.index("[time]")
    dx = 0.005
    if wall in ("dummy_evolved", "dummy_adami", "dummy_adami_cell"):
        block = text[i:j]
        if wall == "dummy_evolved":
            block = block.replace('wall_pressure = "adami"', 'wall_pressure = "evolved"')
        if wall == "dummy_adami_cell":
            block = block.replace('wall_pressure = "adami"',
                                  'wall_pressure = "adami"\nwall_volume = "cell"')
        # move the frame so its first row is gap*dx from the fluid's first row
        off = (gap - 1.0) * dx
        block = block.replace("lo = [0.0, 0.0]", f"lo = [{-off}, {-off}]").replace(
            "hi = [0.1, 0.13]", f"hi = [{0.1 + off}, {0.13 - off}]")
        new = text[:i] + block + text[j:]
    else:
        g = -(gap - 0.5) * dx
        # the force's range stays the particle spacing; the wall line moves
        walls = TANK_WALLS[wall].format(g=g, gh=0.1 - g, r0=dx)
        new = text[:i] + walls.strip() + "\n\n" + text[j:]
    return loads(new, file=f"hydrostatic_tank[{wall}, gap {gap} dx]", t_end=t_end)


def _tank_metrics(frames, c0):
    """(mean bottom-row p over the second half / the Tait column's p there - 1, max |v| /
    sqrt(g H)); the column in balance (:func:`jaxsph.exact.hydrostatic_pressure_tait`)
    is 0.49% above rho0 g (H - y) at the floor at c0 = 10 sqrt(g H)."""
    H, g, rho0 = 0.1, 9.81, 1000.0
    late = frames[len(frames) // 2:]
    pb, vn = [], []
    for t, s, aux in late:
        f = s["kind"] == 0
        bot = f & (s["x"][:, 1] < 0.005)
        pb.append(aux["p"][bot].mean())
        vn.append(np.max(np.linalg.norm(s["v"][f], axis=1)) / np.sqrt(g * H))
    ref = exact.hydrostatic_pressure_tait(0.0025, H, rho0, g, c0, 7.0)
    return np.mean(pb) / ref - 1.0, max(vn)


def _row_errors(frames, c0, rows=4):
    """p / the Tait column's p - 1 of the ``rows`` fluid rows nearest the floor (rows by
    their initial lattice index), each averaged over the second half of the frames."""
    H, g, rho0, dx = 0.1, 9.81, 1000.0, 0.005
    f0 = frames[0][1]["kind"] == 0
    k = np.floor(frames[0][1]["x"][:, 1] / dx).astype(int)
    out = []
    for r in range(rows):
        sel = f0 & (k == r)
        out.append(np.mean([aux["p"][sel].mean() / exact.hydrostatic_pressure_tait(
            s["x"][sel, 1], H, rho0, g, c0, 7.0).mean() - 1.0
            for _, s, aux in frames[len(frames) // 2:]]))
    return out


def _min_wall_distance(frames):
    """The smallest distance between a fluid and a wall particle over the frames."""
    best = np.inf
    for _, s, _ in frames:
        f, w = s["x"][s["kind"] == 0], s["x"][s["kind"] != 0]
        for a in range(0, len(f), 256):
            d = np.linalg.norm(f[a:a + 256, None] - w[None], axis=-1)
            best = min(best, float(d.min()))
    return best


def hydrostatic(quick, out):
    t_end = 0.5 if quick else 1.0
    sc = tank_scene("dummy_adami", t_end)
    frames, wall, err = run(sc)
    if err:
        return [row("hydrostatic", sc.n_particles, "run", err, "-", False, wall)]
    e, vn = _tank_metrics(frames, float(sc.params.c0))
    gap = _min_wall_distance(frames) / 0.005
    rows = [row("hydrostatic", sc.n_particles, "bottom p / Tait column's - 1 (2nd half)", abs(e),
                0.01, abs(e) <= 0.01, wall),
            row("hydrostatic", sc.n_particles, "max |v| / sqrt(g H) (2nd half)", vn, None,
                None, wall),
            # a crossing stops the run (the row above would be the error); this is how
            # close the fluid came to the wall particles, against the initial dx
            row("hydrostatic", sc.n_particles, "min fluid-wall distance / dx (all frames)",
                gap, 0.8, gap >= 0.8, wall)]
    if out:
        plt = _plt()
        t, s, aux = frames[-1]
        f = s["kind"] == 0
        fig, ax = plt.subplots(figsize=(4, 3.4))
        ys = np.linspace(0, 0.1, 50)
        ax.plot(exact.hydrostatic_pressure_tait(ys, 0.1, 1000.0, 9.81, float(sc.params.c0), 7.0),
                ys, "k-", label="Tait column in balance")
        ax.plot(aux["p"][f], s["x"][f, 1], ".", ms=2, label=f"SPH, t = {t:.2f} s")
        ax.set_xlabel("p [Pa]")
        ax.set_ylabel("y [m]")
        ax.legend(fontsize=7)
        _save_fig(plt, fig, out, "hydrostatic.png")
    return rows


def boundaries(quick, out):
    """One case (the tank) with each wall type, and the initial fluid-wall gap."""
    t_end = 0.3 if quick else 1.0
    rows, bars = [], []
    for wall in TANK_WALLS:
        sc = tank_scene(wall, t_end)
        frames, wall_s, err = run(sc)
        if err:
            rows.append(row(f"boundary:{wall}", sc.n_particles, "run", err.split(";")[0],
                            None, None, wall_s))
            continue
        e, vn = _tank_metrics(frames, float(sc.params.c0))
        note = f"max|v|/sqrt(gH) {vn:.2e}"
        if wall.startswith("dummy"):  # the rows above the floor's (an odd-even pattern?)
            note += "; rows 0-3: " + " ".join(f"{100 * r:+.2f}%" for r in
                                              _row_errors(frames, float(sc.params.c0)))
        rows.append(row(f"boundary:{wall}", sc.n_particles, "bottom p error", e, None, None,
                        wall_s, note))
        bars.append((wall, e, vn))
    gaps = (0.5, 1.0, 2.0) if quick else (0.5, 1.0, 1.5, 2.0)  # whole lattices of dx/2
    for wall in ("dummy_adami", "repulsive"):
        for gap in gaps:
            try:
                sc = tank_scene(wall, t_end, gap)
            except SceneError as e:  # r0 = dx past a first row 0.5 dx off: refused
                rows.append(row(f"gap:{wall}", "-", f"gap {gap} dx: scene",
                                str(e).split(": ", 2)[-1].split(": the force")[0], None,
                                None, None))
                continue
            # a study of wrong gaps: how far the fluid falls, which the time-step re-check
            # would stop first (the falling fluid's speed raises the viscous term)
            frames, wall_s, err = run(sc, check_dt=False)
            if err:
                rows.append(row(f"gap:{wall}", sc.n_particles, f"gap {gap} dx: run",
                                err.split(";")[0].split(". ")[0], None, None, wall_s))
                continue
            f = frames[0][1]["kind"] == 0
            y0 = frames[0][1]["x"][f, 1]
            bot = y0 < 0.005
            dy = np.mean(frames[-1][1]["x"][f, 1][bot] - y0[bot]) / 0.005
            vmax = max(np.max(np.linalg.norm(s["v"][s["kind"] == 0], axis=1))
                       for _, s, _ in frames) / np.sqrt(9.81 * 0.1)
            rows.append(row(f"gap:{wall}", sc.n_particles,
                            f"gap {gap} dx: bottom row drift / dx", dy, None, None, wall_s,
                            f"max|v|/sqrt(gH) {vmax:.2e}"))
    if out and bars:
        plt = _plt()
        fig, ax = plt.subplots(figsize=(6, 3))
        ax.bar([b[0] for b in bars], [100 * b[1] for b in bars])
        ax.set_ylabel("bottom pressure error [%]")
        ax.tick_params(axis="x", labelsize=7)
        _save_fig(plt, fig, out, "boundaries.png")
    return rows


# ------------------------------------------------------------------ dam break
def _dam(name, path, quick, out):
    a, g = 0.05715, 9.81
    t_end = 3.05 / np.sqrt(2 * g / a)
    sc = load(path, ["time.output_every=0.0025"], t_end=t_end)
    frames, wall, err = run(sc)
    if err:
        return [row(name, sc.n_particles, "run", err, "-", False, wall)]
    ref = validation.read_reference(os.path.join(CASES, "reference",
                                                 "martin_moyce_1952_front_n2_2.csv"), ["T", "Z"])
    T = np.array([t * np.sqrt(2 * g / a) for t, _, _ in frames])
    Z = np.array([validation.surge_front(s["x"][s["kind"] == 0]) / a for _, s, _ in frames])
    m = validation.front_vs_reference(T, Z, ref["T"], ref["Z"])
    # raw: 0.082 (2D) and 0.073 (3D) measured; gravity 10% too strong gives 0.20 (2D)
    rows = [row(name, sc.n_particles, "mean |Z - Z_MM|, T in [0.5, 3]", m["raw"], 0.15,
                m["raw"] <= 0.15 and m["ahead"] > 0, wall, f"ahead by {m['ahead']:+.3f}"),
            row(name, sc.n_particles, f"after best shift dT = {m['shift']:.3f}", m["shifted"],
                0.08, m["shifted"] <= 0.08, wall)]
    if out:
        plt = _plt()
        fig, ax = plt.subplots(figsize=(4.5, 3.4))
        ax.plot(ref["T"], ref["Z"], "ks", ms=4, label="Martin & Moyce 1952")
        ax.plot(T, Z, "-", label="SPH")
        ax.plot(T + m["shift"], Z, "--", label=f"SPH, T + {m['shift']:.2f}")
        ax.set_xlabel("T = t sqrt(2g/a)")
        ax.set_ylabel("Z = z/a")
        ax.set_xlim(0, 3.2)
        ax.legend(fontsize=7)
        ax.set_title(name)
        _save_fig(plt, fig, out, f"{name}.png")
    return rows


def dam_break_2d(quick, out):
    return _dam("dam_break_2d", case_path("dam_break_2d.toml"), quick, out)


def dam_break_3d(quick, out):
    if quick:
        return []
    return _dam("dam_break_3d", case_path("dam_break_3d.toml"), quick, out)


# ------------------------------------------------------------------ cavity
def cavity(quick, out):
    ov = ["time.output_every=1.0"]
    if quick:  # 20 x 20 to t = 5
        ov += ["block.0.dx=0.05", "block.1.dx=0.05", "block.2.dx=0.05",
               "block.2.lo=[-0.2, 1.0]", "block.2.hi=[1.2, 1.2]", "domain.lo=[-0.2, -0.2]",
               "domain.hi=[1.2, 1.2]"]
    sc = load(case_path("lid_driven_cavity_2d.toml"), ov, t_end=5.0 if quick else 10.0)
    frames, wall, err = run(sc)
    if err:
        return [row("cavity", sc.n_particles, "run", err, "-", False, wall)]
    ref = validation.read_reference(os.path.join(CASES, "reference",
                                                 "ghia_1982_re100_u_vertical_centreline.csv"),
                                    ["y", "u"])
    t, s, aux = frames[-1]
    f = s["kind"] == 0
    kern = get_kernel(sc.cfg.kernel)
    h = float(sc.params.h_factor) * sc.cfg.dx
    inside = (ref["y"] > 0) & (ref["y"] < 1)
    pts = np.stack([np.full(inside.sum(), 0.5), ref["y"][inside]], 1)
    u = validation.shepard(pts, s["x"][f], s["v"][f, 0], s["m"][f] / aux["rho"][f], h, kern, 2)
    rms = float(np.sqrt(np.mean((u - ref["u"][inside]) ** 2)))
    tol = 0.03
    rows = [row("cavity", sc.n_particles, f"RMS u(x=0.5) vs Ghia, t={t:g}", rms, tol,
                rms <= tol, wall)]
    if out:
        plt = _plt()
        fig, ax = plt.subplots(figsize=(4, 3.6))
        ys = np.linspace(0.01, 0.99, 99)
        uu = validation.shepard(np.stack([np.full_like(ys, 0.5), ys], 1), s["x"][f],
                                s["v"][f, 0], s["m"][f] / aux["rho"][f], h, kern, 2)
        ax.plot(ref["u"], ref["y"], "ks", ms=4, label="Ghia et al. 1982")
        ax.plot(uu, ys, "-", label=f"SPH, t = {t:g}")
        ax.set_xlabel("u")
        ax.set_ylabel("y")
        ax.legend(fontsize=7)
        _save_fig(plt, fig, out, "cavity.png")
    return rows


REGISTRY = {f.__name__: f for f in (sod, sod_3600, sod_h13, sod_liu_liu, isothermal,
                                    poiseuille, couette,
                                    taylor_green, taylor_green_shifting, hydrostatic,
                                    dam_break_2d, dam_break_3d, cavity, boundaries)}


def _fmt(v):
    if isinstance(v, (float, np.floating)):
        return f"{v:.3g}"
    return "-" if v is None else str(v)


def table(rows, md=False):
    cols = ["case", "particles", "metric", "value", "tolerance", "passed", "wall_s", "note"]
    body = [[_fmt(r[c]) if c != "wall_s" or r[c] is None else f"{r[c]:.1f}" for c in cols]
            for r in rows]  # (a scene refused at load has no wall time)
    if md:
        out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        out += ["| " + " | ".join(b) + " |" for b in body]
        return "\n".join(out)
    w = [max(len(c), *(len(b[i]) for b in body)) for i, c in enumerate(cols)]
    lines = ["  ".join(c.ljust(w[i]) for i, c in enumerate(cols))]
    lines += ["  ".join(b[i].ljust(w[i]) for i in range(len(cols))) for b in body]
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="the short versions")
    ap.add_argument("--only", nargs="+", choices=list(REGISTRY), help="run only these cases")
    ap.add_argument("--out", default=os.path.join(HERE, "validation"), help="plots and report")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    head = (f"Validation ({'quick' if args.quick else 'full'}), {time.strftime('%Y-%m-%d')}, "
            f"{_cpu()}, jax {jax.__version__}, {jax.devices()[0].platform}")
    rows = []
    for name in args.only or REGISTRY:
        t0 = time.perf_counter()
        print(f"validate: {name} ...", file=sys.stderr, flush=True)
        new = REGISTRY[name](args.quick, args.out)
        rows += new
        print(f"validate: {name} done in {time.perf_counter() - t0:.1f} s", file=sys.stderr,
              flush=True)
        _save(args.out, name, head, new)  # each case as it finishes: nothing lost
    print(table(rows))
    merged = _merge(args.out, head)  # with earlier cases' files (e.g. an --only re-run)
    with open(os.path.join(args.out, "report.md"), "w") as fh:
        fh.write(f"{head}\n\n{table(merged, md=True)}\n")
    failed = [r for r in rows if r["passed"] is False]
    return 1 if failed else 0


def _cpu():
    try:
        for ln in open("/proc/cpuinfo"):
            if ln.startswith("model name"):
                return ln.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _save(out, name, head, rows):
    with open(os.path.join(out, f"{name}.json"), "w") as fh:
        json.dump({"header": head, "rows": rows}, fh, indent=1,
                  default=lambda o: o.item() if hasattr(o, "item") else str(o))


def _merge(out, head):
    rows = []
    for name in REGISTRY:
        p = os.path.join(out, f"{name}.json")
        if os.path.exists(p):
            rows += json.load(open(p))["rows"]
    return rows


if __name__ == "__main__":
    sys.exit(main())
