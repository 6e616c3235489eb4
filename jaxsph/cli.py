"""Command line: ``jaxsph run``, ``jaxsph info`` (and ``calibrate`` / ``sweep`` from
:mod:`inverse.cli`).

    jaxsph run CASE.toml [--out FILE.h5] [--t-end T] [--set section.key=value ...]
                         [--overwrite] [--quiet]
    jaxsph info CASE.toml [--set ...]

Bad input gives one line ``jaxsph: error: FILE: key: message`` and exit status 2.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time

__all__ = ["main"]


def _err(msg: str) -> int:
    print(f"jaxsph: error: {msg}", file=sys.stderr)
    return 2


def _parser():
    p = argparse.ArgumentParser(prog="jaxsph", description="Differentiable SPH in JAX")
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run a scene and write HDF5 frames")
    r.add_argument("scene")
    r.add_argument("--out", help="output HDF5 file (default: [output] file, or SCENE.h5)")
    r.add_argument("--t-end", type=float, help="override time.t_end")
    r.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a scene value (TOML syntax), repeatable")
    r.add_argument("--overwrite", action="store_true", help="replace an existing output")
    r.add_argument("--quiet", action="store_true", help="no progress output")
    i = sub.add_parser("info", help="print the resolved scene")
    i.add_argument("scene")
    i.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    i.add_argument("--t-end", type=float)
    from inverse import cli as inverse_cli  # calibrate, sweep (the inverse package)
    inverse_cli.add_parsers(sub)
    return p


def _fmt_time(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = int(round(s))
    return f"{s // 3600:d}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60:d}:{s % 60:02d}"


def _info(sc) -> str:
    from . import neighbours
    c = sc.cfg
    kinds = {}
    import numpy as np
    for k in np.asarray(sc.state.kind):
        kinds[int(k)] = kinds.get(int(k), 0) + 1
    names = {0: "fluid", 1: "wall"}
    lines = [
        f"scene        {sc.name} ({sc.path})",
        f"particles    {sc.n_particles} (" + ", ".join(f"{names.get(k, k)} {n}" for k, n in sorted(kinds.items())) + ")",
        f"dimension    {c.dim}D, {c.dtype}, periodic {list(c.periodic)}",
        f"kernel       {c.kernel}, h {'= %.4g' % (float(sc.params.h_factor) * c.dx) if c.smoothing == 'constant' else 'variable, h_max %.4g' % c.h_max}"
        f" (h_factor {float(sc.params.h_factor):.4g}, dx {c.dx:.4g})",
        f"neighbours   cut-off {neighbours.cutoff(c):.4g} (kappa h_max + skin {c.skin:.3g}), "
        f"{c.neighbour_format}, rebuild check every {c.rebuild_every} steps, "
        f"{'cell list' if c.dim > 1 and neighbours.uses_cell_list(c) else 'all pairs'}",
        f"density      {c.density}; pressure gradient {c.pressure_gradient}; EOS {c.eos}; "
        f"integrator {c.integrator}",
        f"terms        {', '.join(c.effects)}",
        f"time         t_end {sc.t_end:.6g}, {sc.n_frames} frames, {sc.steps_per_frame} steps per "
        f"frame, dt {sc.dt:.6g}",
        "dt limits    " + ", ".join(f"{k} {v:.6g}" for k, v in sc.limits.items()
                                    if math.isfinite(v)),
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.cmd in ("calibrate", "sweep"):
        from inverse import cli as inverse_cli
        return inverse_cli.main(args)
    from .scene import SceneError, load
    t0 = time.perf_counter()
    try:
        sc = load(args.scene, args.set, t_end=args.t_end)
    except SceneError as e:
        return _err(str(e))
    if args.cmd == "info":
        print(_info(sc))
        return 0
    return _run(sc, args, t0)


def _run(sc, args, t0) -> int:
    import numpy as np

    from . import __version__
    from .output import FrameWriter, OutputExistsError
    from .simulate import Simulation, SimulationError

    out = args.out or sc.output or os.path.splitext(os.path.basename(sc.path))[0] + ".h5"
    quiet = args.quiet
    log = (lambda m: None) if quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    try:
        writer = FrameWriter(out, dim=sc.cfg.dim, n=sc.n_particles, config_toml=sc.toml(),
                             mass=np.asarray(sc.state.m), kind=np.asarray(sc.state.kind),
                             energy=sc.state.u is not None, version=__version__,
                             overwrite=args.overwrite,
                             extra_fields={"h": ()} if sc.cfg.smoothing == "variable" else None)
    except OutputExistsError as e:
        return _err(str(e))
    except OSError as e:
        return _err(f"cannot write output {out}: {e}")

    def write(state, aux, t, step):
        extra = {"h": np.asarray(aux.h)} if sc.cfg.smoothing == "variable" else {}
        writer.append(time=t, step=step, position=np.asarray(state.x),
                      velocity=np.asarray(state.v), density=np.asarray(aux.rho),
                      pressure=np.asarray(aux.p),
                      energy=None if state.u is None else np.asarray(state.u), **extra)

    tty = sys.stderr.isatty()
    last = [0.0]

    def progress(step, t, rate, eta):
        now = time.perf_counter()
        final = t >= sc.t_end * (1 - 1e-9)
        if quiet or (not final and not tty and now - last[0] < 2.0):
            return
        last[0] = now
        line = (f"step {step:>8d}  t {t:.5g}/{sc.t_end:.5g}  {rate:,.0f} steps/s  "
                f"{rate * sc.n_particles:,.3g} particle-steps/s  ETA {_fmt_time(eta)}")
        print(("\r" + line) if tty else line, end="" if tty and not final else "\n",
              file=sys.stderr, flush=True)

    try:
        log(f"jaxsph: {sc.name}: {sc.n_particles} particles, {sc.n_frames} frames x "
            f"{sc.steps_per_frame} steps, dt {sc.dt:.4g} -> {out}")
        sim = Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame,
                         n_frames=sc.n_frames, steps_per_frame=sc.steps_per_frame, log=log)
        log(f"jaxsph: compiled in {sim.stats.compile_s:.2f} s (start-up "
            f"{time.perf_counter() - t0:.2f} s)")
        sim.run(writer=write, progress=progress)
    except SimulationError as e:
        writer.close()
        return _err(f"{sc.path}: {e}")
    except KeyboardInterrupt:
        writer.close()
        print(f"\njaxsph: interrupted; {writer.n_frames} frames kept in {out}", file=sys.stderr)
        return 130
    writer.close()
    log(f"jaxsph: wrote {writer.n_frames} frames to {out} "
        f"({sim.stats.steps} steps in {sim.stats.run_s:.2f} s)")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
