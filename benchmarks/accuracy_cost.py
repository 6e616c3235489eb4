"""Accuracy against cost: error versus wall time across resolution, kernel, scheme, precision.

    python benchmarks/accuracy_cost.py [--quick] [--cases sod taylor_green poiseuille]
                                       [--out DIR] [--no-gradients] [--timeout S]
    python benchmarks/accuracy_cost.py [--quick] --only-summary | --rerun-flagged

Cases (the validation report's metrics, :mod:`benchmarks.validate`):

* ``sod``: ``cases/sod_shock_tube_1d.toml`` at t = 0.2; L1(rho) over |x| < 0.35 against
  :func:`jaxsph.exact.sample`.  Resolution: particles on the left (dx_right = 8 dx_left).
* ``taylor_green``: ``cases/taylor_green_2d.toml`` to t = 0.1 (no shifting); max over the
  frames (every 0.02) of |u_max / theory - 1| (:func:`jaxsph.exact.taylor_green_umax`).
* ``poiseuille``: ``cases/poiseuille_2d.toml`` to t = 0.1125 (0.045 with --quick); max over
  the frames (every 0.0225) of max |u - u_exact| / u_peak
  (:func:`jaxsph.exact.poiseuille_velocity`).  The plates are resized so that the dummy
  layers cover kappa h and the periodic width covers twice the support plus skin.

Plan: one factor at a time around each case's baseline (the case file), plus resolution
series (3 to 5 resolutions) for every kernel and for the schemes of interest.  Each row
runs in its own subprocess (float32 rows never see x64 mode; peak RSS is the row's own),
one after another.  A row records the error, the wall time per simulated time unit after
compilation (the compiled chunks whose result was kept, over t_end: a chunk that
overflowed the neighbour list or moved a particle past the skin is re-run by
``Simulation.run`` after a re-allocation and re-compilation, and that one-off cost goes to
``oneoff_s``; the per-frame ``Simulation.aux`` evaluation is switched off, the metrics
need only x and v, and Sod's re-summed density is evaluated once after the run), the
process CPU time likewise, the compile time, the peak RSS of the
process and XLA's estimate for the compiled chunk (temp + arguments + outputs), the
particle count and the steps.  A run that fails is a row with its error message.

Output in DIR (default ``benchmarks/accuracy``, ``benchmarks/accuracy/quick`` with
--quick): ``results.csv``, ``pareto_<case>.png``, ``gradients.md`` (the table of
``benchmarks/gradients.py``) and ``summary.md`` (convergence orders, the cheapest
configuration reaching 1%, 5%, 10% error, float64 against float32, the gradient table),
all labelled with the date, CPU model, jax version and the device JAX reports.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import re
import resource
import subprocess
import sys
import time
import traceback

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.normpath(os.path.join(HERE, ".."))
CASES_DIR = os.path.join(ROOT, "cases")
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)  # this checkout's jaxsph, not an installed one

# ------------------------------------------------------------------ cases and configurations
#: A configuration: every factor the study varies.  The case's baseline is its file.
FACTORS = ("n", "kernel", "h_factor", "smoothing", "grad_h", "density", "pgrad",
           "integrator", "dtype", "rebuild", "cfl")

CASES = {
    "sod": dict(file="sod_shock_tube_1d.toml", t_end=0.2, t_quick=0.2, every=0.2,
                metric="L1(rho), |x|<0.35",
                n_name="particles left of the membrane (a multiple of 8)",
                base=dict(n=800, kernel="cubic_spline", h_factor=2.0, smoothing="variable",
                          grad_h=False, density="summation", pgrad="over_rho_squared",
                          integrator="leapfrog", dtype="float64", rebuild=0, cfl=0.5),
                series=(200, 400, 800, 1600), kseries=(200, 400, 800),
                series_quick=(160, 240, 400)),
    "taylor_green": dict(file="taylor_green_2d.toml", t_end=0.1, t_quick=0.1, every=0.02,
                         metric="max |u_max/theory - 1|, t<=0.1", n_name="particles per side",
                         base=dict(n=50, kernel="quintic_spline", h_factor=1.3,
                                   smoothing="constant", grad_h=False, density="continuity",
                                   pgrad="over_rho_squared", integrator="leapfrog",
                                   dtype="float32", rebuild=0, cfl=1.0),
                         series=(20, 30, 50, 70, 100), kseries=(20, 30, 50),
                         series_quick=(20, 30, 50)),
    "poiseuille": dict(file="poiseuille_2d.toml", t_end=0.1125, t_quick=0.045, every=0.0225,
                       metric="max |u-u_exact|/u_peak", n_name="particles across",
                       base=dict(n=40, kernel="quintic_spline", h_factor=1.3,
                                 smoothing="constant", grad_h=False, density="summation",
                                 pgrad="over_rho_squared", integrator="leapfrog",
                                 dtype="float64", rebuild=0, cfl=1.0),
                       series=(10, 20, 40, 80), kseries=(10, 20, 40),
                       series_quick=(10, 20, 40)),
}
SKIN = 0.3  # the scene default, in units of h_max


def _kappa(kernel):
    from jaxsph.kernels import KERNELS
    return float(KERNELS[kernel].kappa)


def overrides(case: str, c: dict) -> list[str]:
    """Scene overrides for configuration ``c`` of ``case`` (geometry adapted to n)."""
    ov = [f'sph.kernel="{c["kernel"]}"', f'sph.h_factor={c["h_factor"]}',
          f'sph.smoothing="{c["smoothing"]}"', f'sph.grad_h={str(c["grad_h"]).lower()}',
          f'sph.density="{c["density"]}"', f'sph.pressure_gradient="{c["pgrad"]}"',
          f'sph.integrator="{c["integrator"]}"', f'scene.dtype="{c["dtype"]}"',
          f'sph.rebuild_every={int(c["rebuild"])}', f'time.cfl={c["cfl"]}',
          f'time.output_every={CASES[case]["every"]}']
    n = int(c["n"])
    if case == "sod":
        dxl = 0.5 / n
        ov += [f"block.0.dx={dxl!r}", f"block.1.dx={8 * dxl!r}", f"block.2.dx={dxl!r}",
               f"block.3.dx={8 * dxl!r}", "block.2.lo=[-0.525]"]
    elif case == "taylor_green":
        ov += [f"block.0.dx={1.0 / n!r}"]
    elif case == "poiseuille":
        L = 1e-3
        dx = L / n
        hmf = 1.0 if c["smoothing"] == "constant" else 1.5  # the scene's h_max_factor
        h_max = hmf * c["h_factor"] * dx
        kap = _kappa(c["kernel"])
        rows = max(1, math.ceil(kap * h_max / dx - 1e-9))
        nx = max(round(4e-4 / dx), math.ceil(2 * (kap + SKIN) * h_max / dx + 1e-9))
        W, D = nx * dx, rows * dx
        ov += [f"domain.lo=[0.0, {-D!r}]", f"domain.hi=[{W!r}, {L + D!r}]",
               f"block.0.hi=[{W!r}, {L!r}]", f"block.0.dx={dx!r}",
               f"block.1.lo=[0.0, {-D!r}]", f"block.1.hi=[{W!r}, 0.0]", f"block.1.dx={dx!r}",
               f"block.2.lo=[0.0, {L!r}]", f"block.2.hi=[{W!r}, {L + D!r}]",
               f"block.2.dx={dx!r}"]
    return ov


def label(case: str, c: dict) -> str:
    """The configuration as its differences from the case's baseline ('baseline')."""
    base = CASES[case]["base"]
    d = [f"{k}={c[k]}" for k in FACTORS if c[k] != base[k]]
    return ",".join(d) or "baseline"


def series_key(case: str, c: dict) -> str:
    """What a resolution series holds fixed: the label without n."""
    base = CASES[case]["base"]
    d = [f"{k}={c[k]}" for k in FACTORS if k != "n" and c[k] != base[k]]
    return ",".join(d) or "baseline"


# ------------------------------------------------------------------ one row (subprocess)
def _metric(case, frames, sc):
    from jaxsph import exact, validation
    if case == "sod":
        t, s, aux = frames[-1]
        f = s["kind"] == 0
        x = s["x"][f, 0]
        ex = exact.sample((1.0, 0.0, 1.0), (0.125, 0.0, 0.1), x, t,
                          gamma=float(sc.params.gamma))
        return validation.riemann_l1(x, {"rho": aux["rho"][f]}, ex)["rho"]
    if case == "taylor_green":
        ts = np.array([fr[0] for fr in frames])
        um = np.array([np.max(np.linalg.norm(fr[1]["v"], axis=1)) for fr in frames])
        sel = ts > 0
        return float(np.max(np.abs(um[sel] / exact.taylor_green_umax(ts[sel]) - 1)))
    if case == "poiseuille":
        peak, e = 1.25e-5, 0.0
        for t, s, _ in frames[1:]:
            f = s["kind"] == 0
            y = s["x"][f, 1]
            ue = exact.poiseuille_velocity(y, t, 1e-3, 1e-6, 1e-4)
            e = max(e, float(np.max(np.abs(s["v"][f, 0] - ue)) / peak))
        return e
    raise ValueError(case)


def run_row(spec: dict) -> dict:
    """Run one configuration in this process; returns the row (never raises)."""
    case, c, quick = spec["case"], spec["config"], spec.get("quick", False)
    out = dict(case=case, label=label(case, c), series=series_key(case, c), **c,
               particles="", fluid="", steps="", dt="", t_end="", error="", wall_s="",
               wall_per_t="", cpu_s="", cpu_per_t="", reallocs="", k0="", oneoff_s="",
               compile_s="", rss_mib="", xla_mib="", k_used="", status="ok",
               message="")
    import warnings
    caught = warnings.catch_warnings(record=True)
    ws = caught.__enter__()
    warnings.simplefilter("always")
    try:
        import jax
        if c["dtype"] == "float64":
            jax.config.update("jax_enable_x64", True)
        from jaxsph.scene import SceneError, load
        from jaxsph.simulate import Simulation, SimulationError
        t_end = CASES[case]["t_quick" if quick else "t_end"]
        out["t_end"] = t_end
        try:
            sc = load(os.path.join(CASES_DIR, CASES[case]["file"]), overrides(case, c),
                      t_end=t_end)
        except SceneError as e:
            out.update(status="scene_error", message=str(e))
            return out
        out.update(particles=sc.n_particles, fluid=int(np.sum(np.asarray(sc.state.kind) == 0)),
                   dt=float(sc.dt))
        frames = []

        def writer(s, aux, t, step):
            frames.append((t, {"x": np.asarray(s.x), "v": np.asarray(s.v),
                               "kind": np.asarray(s.kind)}, None))

        sim = Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame,
                         n_frames=sc.n_frames, steps_per_frame=sc.steps_per_frame,
                         log=lambda m: None)
        try:
            m = sim._chunk.memory_analysis()
            out["xla_mib"] = round((m.temp_size_in_bytes + m.argument_size_in_bytes
                                    + m.output_size_in_bytes) / 2**20, 3)
        except Exception:  # not every backend reports it
            pass
        # Simulation.run evaluates aux() (a neighbour update and a density/pressure pass,
        # not compiled as one) for every frame; at these sizes that costs more than the
        # frame's steps, so it is left out of the timed run and done once at the end.
        sim.aux = lambda state: None
        # Time only the compiled chunks whose result was kept: a chunk that overflowed the
        # neighbour list (or moved a particle past the skin) is re-run after a
        # re-allocation and re-compilation; that one-off cost is recorded apart.
        import jax as _jax
        from jaxsph.simulate import OVERFLOW, SKIN as SKIN_FLAG
        kept = [0.0, 0.0]
        advance = sim._advance

        def timed(step, dt):
            w, c = time.perf_counter(), time.process_time()
            res = _jax.block_until_ready(advance(step, dt))
            if not int(res[2]) & (OVERFLOW | SKIN_FLAG):
                kept[0] += time.perf_counter() - w
                kept[1] += time.process_time() - c
            return res

        sim._advance = timed
        k0 = int(sim.cfg.rebuild_every)
        w0, cpu0 = time.perf_counter(), time.process_time()
        try:
            sim.run(writer=writer)
        except SimulationError as e:
            out.update(status="simulation_error", message=str(e).splitlines()[0][:300])
        st = sim.stats
        run_s = kept[0]
        out.update(steps=st.steps, compile_s=round(st.compile_s, 3), wall_s=round(run_s, 4),
                   cpu_s=round(kept[1], 4), reallocs=st.reallocations, k0=k0,
                   k_used=int(sim.cfg.rebuild_every),
                   oneoff_s=round(time.perf_counter() - w0 - run_s, 3))
        if out["status"] == "ok" and case == "sod":  # the density re-summed at the end
            aux = Simulation.aux(sim, sim.carry.state)
            frames[-1] = (frames[-1][0], frames[-1][1], {"rho": np.asarray(aux.rho)})
        if out["status"] == "ok":
            out["wall_per_t"] = run_s / t_end
            out["cpu_per_t"] = out["cpu_s"] / t_end
            err = _metric(case, frames, sc)
            out["error"] = err if np.isfinite(err) else ""
            if not np.isfinite(err):
                out.update(status="nan", message="non-finite error")
    except Exception as e:  # a row is a row, not a crash
        out.update(status="exception", message=f"{type(e).__name__}: {e}"[:300])
        traceback.print_exc()
    caught.__exit__(None, None, None)
    notes = sorted({str(w.message).split(" (")[0][:90] for w in ws
                    if issubclass(w.category, RuntimeWarning)})
    if notes and out["status"] == "ok":
        out["message"] = "warning: " + "; ".join(notes)
    out["rss_mib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    return out


def run_subprocess(spec: dict, timeout: float) -> dict:
    try:
        r = subprocess.run([sys.executable, os.path.abspath(__file__), "--row",
                            json.dumps(spec)], capture_output=True, text=True,
                           timeout=timeout, cwd=ROOT)
        lines = [ln for ln in r.stdout.strip().splitlines() if ln.startswith("{")]
        if lines:
            return json.loads(lines[-1])
        msg = (r.stderr.strip().splitlines() or ["no output"])[-1]
    except subprocess.TimeoutExpired:
        msg = f"timed out after {timeout:.0f} s"
    c = spec["config"]
    return dict(case=spec["case"], label=label(spec["case"], c),
                series=series_key(spec["case"], c), **c, status="crash", message=msg[:300])


# ------------------------------------------------------------------ the plan
def plan(case: str, quick: bool) -> list[dict]:
    """One factor at a time around the baseline plus resolution series (no duplicates)."""
    from jaxsph.kernels import KERNELS
    info = CASES[case]
    base = dict(info["base"])
    series = info["series_quick" if quick else "series"]
    lo3 = info["kseries"]
    cfgs = []

    def add(**kw):
        c = dict(base, **kw)
        if c not in cfgs:
            cfgs.append(c)

    for n in series:  # baseline resolution series
        add(n=n)
    other_dtype = "float32" if base["dtype"] == "float64" else "float64"
    if quick:
        for n in series:
            add(n=n, dtype=other_dtype)
        add(kernel="cubic_spline" if base["kernel"] != "cubic_spline" else "quintic")
        add(integrator="euler")
        return cfgs
    for k in KERNELS:  # every kernel: a resolution series
        for n in (lo3 if k != base["kernel"] else ()):
            add(n=n, kernel=k)
    for n in series[:4]:  # precision: a resolution series
        add(n=n, dtype=other_dtype)
    # schemes of interest: a resolution series each
    alt_density = "continuity" if base["density"] != "continuity" else "summation"
    for n in lo3:
        add(n=n, density=alt_density)
        add(n=n, integrator="predictor_corrector")
    # one factor at a time at the baseline resolution
    for hf in (1.0, 1.3, 1.6, 2.0, 2.5):
        add(h_factor=hf)
    add(smoothing="variable" if base["smoothing"] == "constant" else "constant")
    add(smoothing="variable", density="summation", grad_h=True)
    for d in ("summation", "normalised_summation", "continuity"):
        add(density=d)
    add(pgrad="over_rho_product")
    for i in ("euler", "leapfrog", "predictor_corrector"):
        add(integrator=i)
    for k in (1, 5, 20):
        add(rebuild=k)
    for f in (0.25, 0.5, 1.0):
        add(cfl=f)
    return cfgs


# ------------------------------------------------------------------ analysis
def pareto_front(cost, err) -> np.ndarray:
    """Boolean mask of the points not dominated: no other point has cost <= and error <=
    with one of them strictly smaller.  NaNs are never on the front."""
    cost, err = np.asarray(cost, float), np.asarray(err, float)
    ok = np.isfinite(cost) & np.isfinite(err)
    front = np.zeros(len(cost), bool)
    for i in np.flatnonzero(ok):
        dom = ok & (cost <= cost[i]) & (err <= err[i]) & ((cost < cost[i]) | (err < err[i]))
        front[i] = not dom.any()
    return front


def convergence_order(dx, err) -> float:
    """p in err ~ C dx^p: least-squares slope of log err against log dx (NaN if < 2)."""
    dx, err = np.asarray(dx, float), np.asarray(err, float)
    ok = np.isfinite(dx) & np.isfinite(err) & (dx > 0) & (err > 0)
    if ok.sum() < 2 or np.unique(dx[ok]).size < 2:
        return float("nan")
    return float(np.polyfit(np.log(dx[ok]), np.log(err[ok]), 1)[0])


def dx_of(case: str, n) -> float:
    return {"sod": 0.5, "taylor_green": 1.0, "poiseuille": 1e-3}[case] / float(n)


def _f(x):
    try:
        return float(x)
    except (TypeError, ValueError):
        return float("nan")


COLUMNS = ["case", "label", "series", *FACTORS, "status", "error", "wall_per_t", "wall_s",
           "cpu_per_t", "cpu_s", "oneoff_s", "reallocs", "k0", "compile_s", "rss_mib", "xla_mib", "particles", "fluid", "steps", "dt", "t_end",
           "k_used", "message"]


def write_csv(rows, path):
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in COLUMNS})


def read_csv(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def ok_rows(rows, case):
    return [r for r in rows if r["case"] == case and r.get("status") == "ok"
            and np.isfinite(_f(r.get("error"))) and np.isfinite(_f(r.get("wall_per_t")))]


def plot_pareto(rows, case, path, header):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rs = ok_rows(rows, case)
    if not rs:
        return False
    cost = np.array([_f(r["wall_per_t"]) for r in rs])
    err = np.array([max(_f(r["error"]), 1e-12) for r in rs])
    front = pareto_front(cost, err)
    fig, ax = plt.subplots(figsize=(9, 6.5))
    kinds = sorted({r["series"].split("=")[0].split(",")[0] for r in rs})
    cmap = plt.get_cmap("tab20")
    colour = {k: cmap((2 * i) % 20 + (i >= 10)) for i, k in enumerate(kinds)}
    for r, c_, e_, fr in zip(rs, cost, err, front):
        k = r["series"].split("=")[0].split(",")[0]
        ax.loglog(c_, e_, "o" if r["dtype"] == "float64" else "s", ms=5, color=colour[k],
                  mfc="none" if not fr else colour[k], alpha=0.85)
        if fr or r["label"] == "baseline":
            ax.annotate(f'{r["label"]} (N={r["particles"]})' if r["label"] != "baseline" or True
                        else r["label"], (c_, e_), fontsize=6, xytext=(3, 2),
                        textcoords="offset points")
    o = np.argsort(cost[front])
    ax.loglog(cost[front][o], err[front][o], "k-", lw=1, label="Pareto front")
    for k in kinds:
        ax.plot([], [], "o", color=colour[k], label=k)
    ax.plot([], [], "ks", mfc="none", label="float32 (square)")
    ax.plot([], [], "ko", mfc="none", label="float64 (circle)")
    for lev in (0.01, 0.05, 0.10):
        ax.axhline(lev, color="0.7", lw=0.6, ls=":")
    ax.set_xlabel("wall time per simulated time unit [s] (after compilation)")
    ax.set_ylabel(CASES[case]["metric"])
    ax.set_title(f"{case}: error against cost; filled = on the Pareto front\n{header}",
                 fontsize=8)
    ax.legend(fontsize=6, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return True


def cheapest(rows, case, level):
    rs = [r for r in ok_rows(rows, case) if _f(r["error"]) <= level]
    return min(rs, key=lambda r: _f(r["wall_per_t"])) if rs else None


def orders(rows, case):
    """{series: (order, [n...], [err...])} for series with >= 3 resolutions."""
    out = {}
    rs = ok_rows(rows, case)
    for s in sorted({r["series"] for r in rs}):
        sr = sorted((r for r in rs if r["series"] == s), key=lambda r: _f(r["n"]))
        if len({r["n"] for r in sr}) >= 3:
            dx = [dx_of(case, r["n"]) for r in sr]
            e = [_f(r["error"]) for r in sr]
            out[s] = (convergence_order(dx, e), [int(_f(r["n"])) for r in sr], e)
    return out


def precision_ratios(rows, case):
    """[(config-without-dtype, N, wall t64/t32, err32, err64, compile ratio, cpu ratio)]."""
    rs = ok_rows(rows, case)
    by = {}
    for r in rs:
        key = tuple((k, r[k]) for k in FACTORS if k != "dtype")
        by.setdefault(key, {})[r["dtype"]] = r
    out = []
    for key, d in by.items():
        if "float32" in d and "float64" in d:
            a, b = d["float32"], d["float64"]
            out.append((b["label"].replace("dtype=float64", "").strip(",") or "baseline",
                        int(_f(a["particles"])), _f(b["wall_per_t"]) / _f(a["wall_per_t"]),
                        _f(a["error"]), _f(b["error"]),
                        _f(b["compile_s"]) / max(_f(a["compile_s"]), 1e-9),
                        _f(b.get("cpu_per_t")) / _f(a.get("cpu_per_t"))))
    return sorted(out, key=lambda x: x[1])


LEVELS = (0.002, 0.005, 0.01, 0.05, 0.10)


def _order_pair(case, ns, es):
    """The local order from the two finest resolutions."""
    if len(ns) < 2 or not (es[-1] > 0 and es[-2] > 0):
        return float("nan")
    return math.log(es[-1] / es[-2]) / math.log(dx_of(case, ns[-1]) / dx_of(case, ns[-2]))


def _median(xs):
    xs = [x for x in xs if np.isfinite(x)]
    return float(np.median(xs)) if xs else float("nan")


def grad_ratios(table: str) -> dict:
    """{T: {scheme: (grad/fwd, grad GiB)}} from gradients.py's markdown table."""
    out = {}
    for ln in table.splitlines():
        c = [x.strip() for x in ln.strip().strip("|").split("|")]
        if len(c) == 7 and c[0].isdigit():
            try:
                out.setdefault(int(c[0]), {})[c[1]] = (float(c[4]), float(c[6]))
            except ValueError:
                pass
    return out


def summary(rows, header, mode, grad_table, out_dir, wall_total):
    ran = sum(r.get("status") == "ok" for r in rows)
    L = [f"# Accuracy against cost ({mode})", "", header, "",
         f"Rows: {len(rows)} ({ran} ran to the end, {len(rows) - ran} did not); study wall "
         f"time {wall_total / 60:.1f} min.  Cost = wall seconds per simulated time unit after "
         "compilation (re-compilations after a neighbour-list growth excluded), on the device "
         "above; 'cpu' = the process's CPU seconds likewise.  The 2 cores are shared with "
         "other work (see the load average), so single timings scatter by up to 2x: compare "
         "ratios and medians.  A one-off neighbour-list re-allocation (with its "
         "re-compilation and the re-run chunk) is in the CSV's `oneoff_s`, not in the "
         "per-unit cost.  Files: [results.csv](results.csv)"
         + (", [gradients.md](gradients.md)" if grad_table else "") + ".", ""]
    # headline
    H = ["## Key numbers", "", "| case | baseline order p (fit / finest pair) | cheapest "
         "<= 1% | cheapest <= 5% | cheapest <= 10% | float64/float32 time (median, wall / "
         "cpu) |", "|---|---|---|---|---|---|"]
    body = []
    for case in CASES:
        if not any(r["case"] == case for r in rows):
            continue
        info = CASES[case]
        od = orders(rows, case)
        pr = precision_ratios(rows, case)
        b = od.get("baseline")
        cells = []
        for lev in (0.01, 0.05, 0.10):
            r = cheapest(rows, case, lev)
            cells.append("none" if r is None else
                         f"{r['label']} (N={r['particles']}, {_f(r['wall_per_t']):.3g} s)")
        H.append(f"| {case} | " + (f"{b[0]:.2f} / {_order_pair(case, b[1], b[2]):.2f}"
                                    if b else "-") + " | " + " | ".join(cells) + " | "
                 + (f"{_median([p[2] for p in pr]):.2f} / {_median([p[6] for p in pr]):.2f}"
                    if pr else "-") + " |")
        body += [f"## {case}", "", f"Metric: {info['metric']}; resolution n = {info['n_name']}; "
                 f"baseline: `cases/{info['file']}` "
                 f"({', '.join(f'{k}={v}' for k, v in info['base'].items())}); labels give "
                 "what differs from it.", ""]
        if os.path.exists(os.path.join(out_dir, f"pareto_{case}.png")):
            body += [f"![{case}](pareto_{case}.png)", ""]
        if od:
            body += ["Measured convergence order p (error ~ dx^p): least squares over the "
                     "series, and from its two finest resolutions:", "",
                     "| series | p (fit) | p (finest pair) | n | error |", "|---|---|---|---|---|"]
            for s, (p, ns, es) in od.items():
                body.append(f"| {s} | {p:.2f} | {_order_pair(case, ns, es):.2f} | "
                            f"{' '.join(map(str, ns))} | {' '.join(f'{e:.3g}' for e in es)} |")
            body.append("")
        body += ["Cheapest configuration reaching each error level (in this case's metric):",
                 "", "| error <= | configuration | N | error | s per time unit | compile s |",
                 "|---|---|---|---|---|---|"]
        for lev in LEVELS:
            r = cheapest(rows, case, lev)
            body.append(f"| {lev:.1%} | none reached |  |  |  |  |" if r is None else
                        f"| {lev:.1%} | {r['label']} | {r['particles']} | {_f(r['error']):.3g} "
                        f"| {_f(r['wall_per_t']):.3g} | {_f(r['compile_s']):.1f} |")
        body.append("")
        if pr:
            body += ["float64 against float32 (same configuration otherwise):", "",
                     "| configuration | N | wall f64/f32 | cpu f64/f32 | compile f64/f32 | "
                     "error f32 | error f64 |", "|---|---|---|---|---|---|---|"]
            for lab, n, ratio, e32, e64, cr, cpu in pr:
                body.append(f"| {lab} | {n} | {ratio:.2f} | {cpu:.2f} | {cr:.2f} | {e32:.3g} | "
                            f"{e64:.3g} |")
            body.append("")
        rs = ok_rows(rows, case)
        front = pareto_front([_f(r["wall_per_t"]) for r in rs], [_f(r["error"]) for r in rs])
        body += ["Pareto front (cheapest first):", "",
                 "| configuration | N | error | s per time unit | cpu s per time unit | steps |"
                 " peak RSS MiB |", "|---|---|---|---|---|---|---|"]
        for r in sorted((r for r, f in zip(rs, front) if f), key=lambda r: _f(r["wall_per_t"])):
            body.append(f"| {r['label']} | {r['particles']} | {_f(r['error']):.3g} | "
                        f"{_f(r['wall_per_t']):.3g} | {_f(r.get('cpu_per_t')):.3g} | "
                        f"{r['steps']} | {r['rss_mib']} |")
        body.append("")
        bad = [r for r in rows if r["case"] == case and r.get("status") != "ok"]
        if bad:
            body += ["Runs that did not finish (a row each, not a crash):", "",
                     "| configuration | status | message |", "|---|---|---|"]
            for r in bad:
                msg = str(r.get("message", "")).replace("|", "/")[:200]
                body.append(f"| {r['label']} | {r['status']} | {msg} |")
            body.append("")
    L += H + [""]
    if grad_table:
        g = grad_ratios(grad_table)
        if g:
            T = max(g)
            L += [f"Gradient of the loss against the forward run (T = {T} steps, "
                  "`benchmarks/gradients.py`, last section): " + ", ".join(
                      (f"{k} {v[0]:.1f}x time, {v[1]:.3g} GiB" if np.isfinite(v[0]) else
                       f"{k} not timed ({v[1]:.3g} GiB estimated, over --max-gib)")
                      for k, v in g[T].items()) + ".",
                  ""]
    L += body
    if grad_table:
        L += ["## Gradients against the forward run", "",
              "From `benchmarks/gradients.py` (2D Taylor-Green, float32, loss = final kinetic "
              "energy, gradient with respect to all Params); checkpointing schemes none / "
              "step / block / nested; GiB = XLA's compiled estimate (temp + arguments + "
              "outputs).", "", grad_table, ""]
    return "\n".join(L) + "\n"


def _config(r: dict) -> dict:
    """A configuration dict from a CSV row."""
    c = {k: r[k] for k in FACTORS}
    c["n"], c["rebuild"] = int(_f(c["n"])), int(_f(c["rebuild"]))
    c["h_factor"], c["cfl"] = _f(c["h_factor"]), _f(c["cfl"])
    c["grad_h"] = str(c["grad_h"]) in ("True", "true", "1")
    return c


def _k0(case: str, c: dict) -> int:
    """The rebuild interval the scene starts with."""
    from jaxsph.scene import load
    sc = load(os.path.join(CASES_DIR, CASES[case]["file"]), overrides(case, c),
              t_end=CASES[case]["t_end"])
    return int(sc.cfg.rebuild_every)


def header_line():
    import jax
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next(ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    d = jax.devices()[0]
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    return (f"{time.strftime('%Y-%m-%d %H:%M %Z')}; CPU: {cpu}, {os.cpu_count()} cores "
            f"(load average at start {load}); jax {jax.__version__}; device: {d.platform} "
            f"({d.device_kind})")


def gradients_table(quick, timeout):
    args = ["--n", "625", "--steps", "20", "100"] if quick else \
        ["--n", "2500", "--steps", "30", "300", "--max-gib", "4"]
    try:
        r = subprocess.run([sys.executable, os.path.join(HERE, "gradients.py"), *args],
                           capture_output=True, text=True, cwd=ROOT, timeout=timeout)
        out = r.stdout.strip()
        if r.returncode:
            out += "\n\n(gradients.py failed: " + (r.stderr.strip().splitlines() or ["?"])[-1] + ")"
    except subprocess.TimeoutExpired as e:
        out = (e.stdout or b"").decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        out += f"\n\n(gradients.py stopped after {timeout} s; rows above finished)"
    return f"`python benchmarks/gradients.py {' '.join(args)}`\n\n" + out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a few minutes: fewer rows")
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--out", default=None)
    ap.add_argument("--timeout", type=float, default=900.0, help="per row, seconds")
    ap.add_argument("--no-gradients", action="store_true")
    ap.add_argument("--only-summary", action="store_true",
                    help="re-plot and re-summarise an existing results.csv")
    ap.add_argument("--rerun-flagged", action="store_true",
                    help="re-run rows of an existing results.csv that re-allocated the "
                         "neighbour list or shortened the rebuild interval, timed the old "
                         "way (no oneoff_s column), then re-summarise")
    ap.add_argument("--limit", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--row", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.row:
        print(json.dumps(run_row(json.loads(a.row))))
        return 0
    sys.path.insert(0, ROOT)
    out = a.out or os.path.join(HERE, "accuracy", "quick" if a.quick else "")
    os.makedirs(out, exist_ok=True)
    mode = "--quick" if a.quick else "full"
    header = header_line()
    csv_path = os.path.join(out, "results.csv")
    t0 = time.perf_counter()
    if a.only_summary or a.rerun_flagged:
        rows = read_csv(csv_path)
    if a.rerun_flagged:  # rows timed before one-off costs were kept apart (no oneoff_s)
        for i, r in enumerate(rows):
            if r.get("oneoff_s", "") != "" or r.get("status") != "ok":
                continue
            cfg = _config(r)
            if int(_f(r["reallocs"]) or 0) > 0 or int(_f(r["k_used"])) < _k0(r["case"], cfg):
                sp = dict(case=r["case"], config=cfg, quick=a.quick)
                rows[i] = run_subprocess(sp, a.timeout)
                write_csv(rows, csv_path)
                print(f"re-ran {r['case']} {r['label']}: t/T {_f(r['wall_per_t']):.3g} -> "
                      f"{_f(rows[i].get('wall_per_t')):.3g} s", flush=True)
    elif not a.only_summary:
        specs = [dict(case=c, config=cfg, quick=a.quick) for c in a.cases
                 for cfg in plan(c, a.quick)]
        if a.limit:
            specs = specs[:a.limit]
        print(f"# {header}\n# {len(specs)} rows, {mode}", flush=True)
        rows = []
        for i, sp in enumerate(specs):
            r = run_subprocess(sp, a.timeout)
            rows.append(r)
            write_csv(rows, csv_path)  # partial results survive an interruption
            print(f"[{i + 1}/{len(specs)} {time.perf_counter() - t0:6.0f}s] {r['case']:<13} "
                  f"{r['label']:<45} N={r.get('particles', '')!s:<6} {r.get('status')} "
                  f"err={_f(r.get('error')):.3g} t/T={_f(r.get('wall_per_t')):.3g}s "
                  f"compile={_f(r.get('compile_s')):.1f}s {r.get('message', '')[:80]}",
                  flush=True)
    rows = [{k: ("" if v is None else v) for k, v in r.items()} for r in rows]
    # normalise types as read back from CSV
    for r in rows:
        for k in ("h_factor", "cfl"):
            r[k] = _f(r[k])
        for k in ("n", "rebuild"):
            r[k] = int(_f(r[k]))
        r["grad_h"] = str(r["grad_h"]) in ("True", "true", "1")
        r["label"], r["series"] = label(r["case"], r), series_key(r["case"], r)
    spath = os.path.join(out, "summary.md")
    previous = None
    if (a.only_summary or a.rerun_flagged) and os.path.exists(spath):
        previous = open(spath).read()  # keep the measured run's header and duration
        if previous.count("\n\n") >= 2:
            header = previous.split("\n\n", 2)[1]
    for case in a.cases:
        plot_pareto(rows, case, os.path.join(out, f"pareto_{case}.png"), header)
    grad = None
    gpath = os.path.join(out, "gradients.md")
    if not (a.no_gradients or a.only_summary or a.rerun_flagged):
        grad = gradients_table(a.quick, 1800)
        with open(gpath, "w") as fh:
            fh.write(f"# Gradient against forward cost\n\n{header}\n\n{grad}\n")
    elif os.path.exists(gpath):
        grad = open(gpath).read().split("\n\n", 2)[-1].strip()
    wall_total = time.perf_counter() - t0
    if previous is not None:
        m = re.search(r"study wall time ([0-9.]+) min", previous)
        wall_total = (float(m.group(1)) * 60 if m else float("nan")) + \
            (wall_total if a.rerun_flagged else 0.0)
    with open(spath, "w") as fh:
        fh.write(summary(rows, header, mode, grad, out, wall_total))
    print(f"wrote {out}/results.csv, summary.md, pareto_*.png", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
