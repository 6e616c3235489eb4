"""``jaxsph calibrate`` and ``jaxsph sweep`` (dispatched from :mod:`jaxsph.cli`).

    jaxsph calibrate CALIB.toml [--iterations N] [--t-end T] [--history FILE.json] [--set ...]
                     [--overwrite] [--quiet]
    jaxsph sweep CASE.toml --param alpha=0.1:2.0:32 [--param beta=...] [--set ...]
                 [--t-end T] [--out FILE.h5] [--observable NAME] [--member-batch B]
                 [--cpu-devices K] [--scene-dt] [--overwrite] [--quiet]

Bad input: one line ``jaxsph: error: ...`` and exit status 2, as ``jaxsph run``.
"""
from __future__ import annotations

import functools
import json
import math
import os
import signal
import sys

__all__ = ["add_parsers", "main"]

#: a history is JSON (.json) or HDF5 (.h5, .hdf5)
HISTORY_NAMES = (".json", ".h5", ".hdf5")


def _err(msg: str) -> int:
    print(f"jaxsph: error: {msg}", file=sys.stderr)
    return 2


def add_parsers(sub):
    from jaxsph.cli import add_overrides
    c = sub.add_parser("calibrate", help="fit parameters to reference data (CALIB.toml)")
    c.add_argument("calibration")
    c.add_argument("--iterations", type=int, help="override optimizer.iterations")
    c.add_argument("--t-end", type=float, help="override [case] t_end (the run's length)")
    c.add_argument("--history",
                   help="history file (.json, .h5 or .hdf5; default [output] history)")
    add_overrides(c, "scene override, applied after the file's [case] set")
    c.add_argument("--overwrite", action="store_true", help="replace an existing history")
    c.add_argument("--quiet", action="store_true", help="no progress output")
    s = sub.add_parser("sweep", help="run a vmapped batch of parameter values")
    s.add_argument("scene")
    s.add_argument("--param", action="append", required=True, metavar="NAME=LO:HI:N",
                   help="NAME=LO:HI:N (linspace) or NAME=V1,V2,...; several: the grid")
    add_overrides(s)
    s.add_argument("--t-end", type=float, help="override time.t_end")
    s.add_argument("--out", help="output HDF5 (default SCENE_sweep.h5)")
    s.add_argument("--observable", default="kinetic_energy",
                   help="summary per member: kinetic_energy, max_speed, max_density, front")
    s.add_argument("--member-batch", type=int, default=0, metavar="B",
                   help="members per vmapped batch on each device (0: all on an "
                        "accelerator, as many as fit the caches on a CPU)")
    s.add_argument("--cpu-devices", type=int, default=0, metavar="K",
                   help="split a CPU into K JAX devices, the members shared out over "
                        "them (0: one per core; 1: one device)")
    s.add_argument("--scene-dt", action="store_true",
                   help="keep the scene's automatic dt, set for its own constants (default: "
                        "lowered to cfl x the strictest member's time-step limit at the "
                        "start)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing output")
    s.add_argument("--quiet", action="store_true", help="no progress output")


def main(args) -> int:
    return {"calibrate": _calibrate, "sweep": _sweep}[args.cmd](args)


def _log(quiet):
    return (lambda m: None) if quiet else (lambda m: print(m, file=sys.stderr, flush=True))


def _mode_words(pb) -> str:
    if pb.gradient == "forward":
        return "forward-mode gradient (one jvp per fitted constant)"
    return f"reverse-mode gradient (checkpoint {pb.model.checkpoint!r})"


def _calibrate(args) -> int:
    from jaxsph.cli import output_problem, stop_requests
    from . import calibrate, problem
    log = _log(args.quiet)
    if args.iterations is not None and args.iterations < 0:  # not the file's key to blame
        return _err(f"--iterations must be >= 0, got {args.iterations}")
    if args.t_end is not None and not (math.isfinite(args.t_end) and args.t_end > 0):
        return _err(f"--t-end must be positive and finite, got {args.t_end:g}")
    ov = {k: v for k, v in (("optimizer.iterations", args.iterations),
                            ("case.t_end", args.t_end)) if v is not None}
    # the history's place is checked before the fit (and the command line's before a twin
    # reference runs): a long fit's history must not be lost at its end, nor an earlier
    # fit's history overwritten without --overwrite
    history_problem = functools.partial(output_problem, overwrite=args.overwrite,
                                        names=HISTORY_NAMES, what="JSON or HDF5")
    default = os.path.splitext(os.path.basename(args.calibration))[0] + "_history.json"
    from_file = None if args.history else _file_history(args.calibration)
    early = args.history or from_file or default
    why = history_problem(early)  # before the twin reference runs (minutes, for a dam break)
    if why:  # a path the file gives: named as the file's key
        return _err(f"{args.calibration}: output.history: {why}" if from_file else why)
    from jaxsph.scene import SceneError, parse_unset
    try:
        unsets = [parse_unset(u) for u in args.unset]
        pb = problem.load(args.calibration, ov, sets=unsets + list(args.set))
    except (problem.CalibrationError, SceneError, KeyError) as e:  # KeyError's str() quotes
        return _err(e.args[0] if isinstance(e, KeyError) else str(e))
    hist = args.history or pb.history or default
    why = None if hist == early else history_problem(hist)
    if why:
        return _err(why)
    log(f"jaxsph: calibrate {', '.join(pb.names)} on {pb.model.scene.name}: "
        f"{pb.model.n_steps} steps, {pb.model.scene.n_particles} particles, "
        f"{pb.optimizer} lr {pb.learning_rate}, up to {pb.iterations} iterations, "
        f"{_mode_words(pb)}")
    # SIGINT / SIGTERM end the fit after the iteration in progress, with its history and
    # report (a second signal abandons it at once, as for jaxsph run)
    with stop_requests() as stops:
        try:
            fit = calibrate.calibrate(pb.loss_fn, pb.theta0, transforms=pb.transforms,
                                      opt=calibrate.optimizer(pb.optimizer, pb.learning_rate),
                                      iterations=pb.iterations, log=log,
                                      interrupted=lambda: bool(stops),
                                      gradient=pb.gradient, **pb.stop)
        except calibrate.StartError as e:  # a start the fit could not move (its bound)
            return _err(f"{args.calibration}: parameters.{e}")
        if stops:
            log(f"\njaxsph: stopped by {signal.Signals(stops[0]).name} after iteration "
                f"{fit.iterations}; writing the best iterate so far")
        print(calibrate.report(fit, reference=pb.truth, bounds=pb.bounds))
        try:
            _write_history(hist, fit, pb)
        except OSError as e:
            return _err(f"cannot write history {hist}: {e}")
        n = len(fit.history)  # the start is iterate 0
        log(f"jaxsph: history ({n} iterate{'s' if n != 1 else ''}"
            f"{f', 0 to {n - 1}' if n > 1 else ''}) -> {hist}")
    if stops:
        return 128 + int(stops[0])
    return 0 if fit.reason != "flags" else 1


def _file_history(path):
    """The calibration file's ``[output] history`` if it reads as a string, else None
    (the loader then reports what is wrong with the file)."""
    import tomllib
    try:
        with open(path, "rb") as f:
            h = tomllib.load(f).get("output", {}).get("history")
    except (OSError, tomllib.TOMLDecodeError, AttributeError):
        return None
    return h if isinstance(h, str) else None


def _strict(x):
    """``x`` with every non-finite float as None: strict JSON has no NaN or Infinity."""
    if isinstance(x, dict):
        return {k: _strict(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_strict(v) for v in x]
    return None if isinstance(x, float) and not math.isfinite(x) else x


def _write_history(path, fit, pb):
    """The same record in either format: JSON keys, or HDF5 attributes (scalars, the
    fitted values as ``fitted_NAME``, the twin's as ``truth_NAME``) and ``history/KEY``
    datasets (one entry per iteration)."""
    d = fit.as_dict()
    d.update(calibration=pb.path, truth=pb.truth, parameters=list(pb.names))
    if path.lower().endswith((".h5", ".hdf5")):
        import h5py
        import numpy as np
        with h5py.File(path, "w") as f:
            for k in fit.history[0] if fit.history else []:
                f[f"history/{k}"] = np.array([h[k] for h in fit.history])
            for k, v in fit.theta.items():
                f.attrs[f"fitted_{k}"] = v
            for k, v in (pb.truth or {}).items():
                f.attrs[f"truth_{k}"] = v
            for k, v in (fit.failed or {}).items():  # the iterate a guard stopped
                f.attrs[f"failed_{k}"] = v
            f.attrs["parameters"] = list(pb.names)
            for k in ("loss", "reason", "iterations", "best_iteration", "initial_loss",
                      "compile_s", "run_s", "calibration", "gradient"):
                f.attrs[k] = d[k]
        return
    with open(path, "w") as f:
        json.dump(_strict(d), f, indent=1, allow_nan=False)


def _sweep(args) -> int:
    from jaxsph.cli import count, output_problem, scene_error, scene_overrides, stop_requests
    from jaxsph.scene import SceneError, load
    from . import sweep
    log = _log(args.quiet)
    try:
        sweep.split_cpu(args.cpu_devices)  # before the scene makes any JAX array
        values = sweep.grid([sweep.parse_param(p) for p in args.param])
        sweep.check_values(values)
        sc = load(args.scene, scene_overrides(args), t_end=args.t_end)
        # the EOS's own ranges (gamma-law gamma) and what the run's dtype holds
        sweep.check_values(values, sc.cfg.eos, sc.cfg.dtype)
        sweep.check_observable(args.observable, sc.cfg)
        sweep.check_read(values, sc)  # before the output's check: what to fix first
    except SceneError as e:
        return _err(scene_error(e, args))
    except sweep.SweepError as e:
        return _err(str(e))
    out = (args.out if args.out is not None else
           os.path.splitext(os.path.basename(sc.path))[0] + "_sweep.h5")
    why = output_problem(out, args.overwrite)  # before the sweep runs, not after it
    if why:
        return _err(why)
    m = len(next(iter(values.values())))

    def started(spf):  # once the sweep's own checks have passed
        log(f"jaxsph: sweep {sc.name}: {count(m, 'member')} x {sc.n_particles} particles, "
            f"{sc.n_frames} frames x {spf} steps -> {out}")
        if "h_factor" in values:  # the file's config alone derives another cut-off
            a = float(values["h_factor"][0])
            fh = sweep.member_h_max_factor(sc, 1.0)
            log(f"jaxsph: the members share the scene's cut-off h_max = {sc.cfg.h_max:.6g}; "
                f"a member's jaxsph run of the file's config keeps it with sph.h_max_factor "
                f"= {fh:g} / its h_factor (member 0: --set sph.h_factor={a!r} --set "
                f"sph.h_max_factor={sweep.member_h_max_factor(sc, a)!r})")

    # SIGINT / SIGTERM end the sweep after the frame in progress, and the frames done
    # are written (a second signal abandons it at once)
    with stop_requests() as stops:
        try:
            r = sweep.run_sweep(sc, values, observable=args.observable,
                                member_batch=args.member_batch, log=log,
                                interrupted=lambda: bool(stops), fit_dt=not args.scene_dt,
                                started=started)
        except sweep.SweepError as e:
            return _err(str(e))
        sweep.write_hdf5(out, r, config_toml=sweep.scene_as_run(sc, r).toml(),
                         overwrite=args.overwrite)
    print(sweep.summary_table(r))
    advice = sweep.dt_advice(r, sc)
    if advice:
        log(f"jaxsph: {advice}")
    grown = f", grown {r.reallocations} time(s)" if r.reallocations else ""
    log(f"jaxsph: {count(m, 'member')} on {r.devices} device(s), {r.member_batch} per "
        f"vmapped batch, neighbour capacity {r.capacity}{grown}: compile {r.compile_s:.2f} s, "
        f"run {r.run_s:.2f} s -> {out}")
    if stops:
        log(f"jaxsph: stopped by {signal.Signals(stops[0]).name} after frame "
            f"{len(r.times) - 1} of {sc.n_frames} (t = {r.times[-1]:.6g}); the summary is "
            f"at that time")
        return 128 + int(stops[0])
    bad = [i for i in range(m) if sweep.member_flags(r, i) != "ok"]
    if bad:
        log(f"jaxsph: {len(bad)} of {m} member(s) flagged ({', '.join(map(str, bad[:10]))}"
            f"{', ...' if len(bad) > 10 else ''}): see the table's flags column")
        return 1
    return 0
