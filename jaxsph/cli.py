"""Command line: ``jaxsph run``, ``jaxsph info`` (and ``calibrate`` / ``sweep`` from
:mod:`inverse.cli`).

    jaxsph run CASE.toml [--out FILE.h5] [--t-end T] [--set section.key=value ...]
                         [--overwrite] [--quiet] [--resume FILE.h5] [--debug]
    jaxsph info CASE.toml [--t-end T] [--set section.key=value ...]

Bad input gives one line ``jaxsph: error: FILE: key: message`` and exit status 2.
SIGINT / SIGTERM stop the run once the frame in progress is written (a second signal
stops at once); the file is closed with every completed frame, exit status 130 / 143.
A signal ignored when the run starts (SIGINT for a script's background job) stays ignored.
``--resume FILE.h5`` continues from the file's last frame (its checkpoint, see
:meth:`jaxsph.simulate.Simulation.checkpoint`) and appends to it.
"""
from __future__ import annotations

import argparse
import atexit
import contextlib
import dataclasses
import math
import os
import re
import shlex
import signal
import sys
import threading
import time

__all__ = ["main"]


def _err(msg: str) -> int:
    print(f"jaxsph: error: {msg}", file=sys.stderr)
    return 2


class _UsageError(Exception):
    """A command-line syntax error (argparse would print usage and exit)."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``jaxsph: error: ...`` and exit status 2 from
    :func:`main` instead of a usage block and ``SystemExit``."""

    def error(self, message):
        # 'jaxsph: error: run: unrecognized arguments: spline (see jaxsph run --help)'
        sub = self.prog.split(" ", 1)[1] + ": " if " " in self.prog else ""
        raise _UsageError(f"{sub}{message}", self.prog)


def add_overrides(parser, set_help="override a scene value (TOML syntax), repeatable"):
    """--set and --unset (the scene overrides, :func:`scene_overrides`) on ``parser``."""
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help=set_help)
    parser.add_argument("--unset", action="append", default=[], metavar="SECTION.KEY",
                        help="remove a key the scene file sets (e.g. --unset time.cfl "
                             "--set time.dt=1e-5), repeatable; applied before --set")


def scene_overrides(args, extra=()) -> list:
    """The overrides of ``scene.load``: the --unset keys removed first, then --set, then
    ``extra``.  SceneError for a run's length given twice (--t-end and --set
    time.t_end: one silently won)."""
    from .scene import SceneError, parse_unset
    if getattr(args, "t_end", None) is not None and any(
            s.split("=", 1)[0].strip() == "time.t_end" for s in args.set):
        raise SceneError("--t-end and --set time.t_end both give the run's length: give "
                         "one of them")
    return [parse_unset(u) for u in args.unset] + list(args.set) + list(extra)


def scene_error(e, args) -> str:
    """A SceneError's line; where it asks to drop a key the command line did not set,
    with the --unset that does so from the command line."""
    msg = str(e)
    key = getattr(e, "key", None)
    given = {s.split("=", 1)[0].strip() for s in getattr(args, "set", ())}
    if key and "drop" in e.detail and key not in given and " " not in key and "[" not in key:
        msg += f" (from the command line: --unset {key})"
    return msg


def _parser():
    p = _Parser(prog="jaxsph", description="Differentiable SPH in JAX")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="{run,info,calibrate,sweep}")
    r = sub.add_parser("run", help="run a scene and write HDF5 frames")
    r.add_argument("scene")
    r.add_argument("--out", help="output HDF5 file (default: [output] file, or SCENE.h5)")
    r.add_argument("--t-end", type=float, help="override time.t_end")
    add_overrides(r)
    r.add_argument("--overwrite", action="store_true", help="replace an existing output")
    r.add_argument("--quiet", action="store_true", help="no progress output")
    r.add_argument("--resume", metavar="FILE.h5",
                   help="continue the run in FILE.h5 from its last frame (appends to it)")
    r.add_argument("--debug", action="store_true",
                   help="check the guards and the time-step limits after every step")
    i = sub.add_parser("info", help="print the resolved scene")
    i.add_argument("scene")
    add_overrides(i)
    i.add_argument("--t-end", type=float, help="override time.t_end")
    from inverse import cli as inverse_cli  # calibrate, sweep (the inverse package)
    inverse_cli.add_parsers(sub)
    p.subcommands = sub.choices  # name -> its parser (main's unrecognized arguments)
    return p


def format_duration(s: float) -> str:
    """Seconds as m:ss (h:mm:ss from an hour); '?' when not finite (an ETA before a rate)."""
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
        f" (h_factor {float(sc.params.h_factor):.4g}, dx {c.dx:.4g}"
        + (f"; pairs use the {c.symmetrisation} of h_i, h_j; grad-h "
           f"{'on' if c.grad_h else 'off'})" if c.smoothing == "variable" else ")"),
        f"neighbours   cut-off {neighbours.cutoff(c):.4g} (kappa h_max + skin {c.skin:.3g}), "
        f"{c.neighbour_format}, rebuild check every {c.rebuild_every} steps, "
        f"{'cell list' if c.dim > 1 and neighbours.uses_cell_list(c) else 'all pairs'}",
        f"density      {c.density}; pressure gradient {c.pressure_gradient}; EOS {c.eos}; "
        f"integrator {c.integrator}",
        f"terms        {', '.join(_term_names(c))}",
        *_wall_lines(sc, kinds),
        f"constants    {_constants(sc)}",
        *_initial_lines(sc),
        f"time         t_end {sc.t_end:.6g}, {_frames(sc.n_frames)}, {sc.steps_per_frame} steps per "
        f"frame, dt {sc.dt:.6g}" + _dt_rule(sc),
        "dt limits    " + ", ".join(f"{k} {v:.6g}" for k, v in sc.limits.items()
                                    if math.isfinite(v)),
    ]
    return "\n".join(lines)


def _dt_rule(sc) -> str:
    """How the run treats its dt, for ``jaxsph info``."""
    if sc.auto_cfl is None:
        return " (given)"
    lower = ("; lowered where the flow's limit falls below it" if sc.adapt_dt and
             sc.check_dt else "")
    return f" (cfl {sc.auto_cfl:g} x the smallest limit{lower})"


#: terms that come in forms, and the Config field that picks one
_TERM_FORMS = {"energy": "energy_form", "shifting": "shifting",
               "density_diffusion": "diffusion_form"}


def _term_names(cfg):
    """The compiled terms, each with its form where it has several: 'energy (symmetric)'."""
    return [f"{e} ({getattr(cfg, _TERM_FORMS[e])})" if e in _TERM_FORMS else e
            for e in cfg.effects]


def _wall_lines(sc, kinds) -> list:
    """'walls' lines: each wall block's model and particle count, each ghost plane, and
    the passes they compile (the named scopes of the step: wall_extrapolation for Adami
    pressure or velocity, ghost_walls for the mirror images)."""
    from . import walls
    c = sc.cfg
    models = c.walls or ((walls.DEFAULT_MODEL,) if c.has_walls else ())
    import numpy as np
    out = []
    v_all, kind = np.asarray(sc.state.v), np.asarray(sc.state.kind)
    for k, m in enumerate(models):
        vel = m.velocity
        if vel == "zero":  # the model's name, not the wall's speed: say which it is
            # (blocks of one model share a code: a cavity's walls and lid, each its own)
            vs = np.unique(v_all[kind == k + 1], axis=0)
            if not np.any(vs != 0):
                vel += " (its own, at rest)"
            elif len(vs) <= 3:
                vel += " (its own, " + ", ".join(
                    str([float(f"{a:.6g}") for a in u]) for u in vs) + ")"
            else:
                vel += (f" (its own, {len(vs)} velocities, up to "
                        f"{float(np.max(np.linalg.norm(vs, axis=1))):.6g})")
        what = (f"{m.type}" if m.type == "repulsive" else
                f"{m.type}, pressure {m.pressure}, velocity {vel}"
                + (f", volume {m.volume}" if m.pressure == "adami" else ""))
        out.append(f"{m.name or 'wall'!r} {what}, {kinds.get(k + 1, 0)} particles")
    for g in c.ghosts:
        v = f", moving {list(g.velocity)}" if any(g.velocity) else ""
        rep = ", repulsive" if g.repulsive else ""
        out.append(f"ghost plane {g.name or g.axis} at x[{g.axis}] = {g.at:.6g} "
                   f"({g.slip}{v}{rep})")
    passes = []
    if walls.codes(c, lambda m: m.type == "dummy" and "adami" in (m.pressure, m.velocity)):
        passes.append("wall_extrapolation")
    if c.ghosts:
        passes.append(f"ghost_walls ({len(walls.images(c))} image passes)")
    if passes:
        out.append("compiled: " + ", ".join(passes))
    return [("walls        " if i == 0 else "             ") + t for i, t in enumerate(out)]


def _initial_lines(sc) -> list:
    """An 'initial' line when constants also set the initial state (a sweep member or
    a fitted iterate with another value starts from another state)."""
    from .initial import depends
    why = depends(sc.recipe, sc.cfg) if sc.recipe is not None else {}
    if not why:
        return []
    groups = {}  # reason -> names, in order
    for n, w in why.items():
        groups.setdefault(w, []).append(n)
    return ["initial      set by " + "; ".join(f"{', '.join(ns)} ({w})"
                                             for w, ns in groups.items())]


def _constants(sc) -> str:
    """The Params the compiled step reads, with their values (what sweep and calibrate
    can vary), from the traced step itself (jaxsph.dependence)."""
    import numpy as np

    from . import neighbours
    from .dependence import params_read
    search = neighbours.make(sc.cfg, warn=False)
    with neighbours.quiet():
        read = params_read(sc.cfg, sc.state, sc.params, search.allocate(sc.state.x).idx)
    def fmt(a):  # the shortest decimal that round-trips in the run's precision
        def one(b):  # positional (0.0001, 1300), scientific beyond (1e-30, not 0.00...01)
            fmt = (np.format_float_positional if b == 0 or 1e-4 <= abs(b) < 1e16 else
                   np.format_float_scientific)
            return fmt(b, unique=True, trim="-")
        return one(a[()]) if a.ndim == 0 else "[" + ", ".join(one(b) for b in a) + "]"
    return ", ".join(f"{f.name} {fmt(np.asarray(getattr(sc.params, f.name)))}"
                     for f in dataclasses.fields(sc.params) if f.name in read)


#: the file names each kind of output is written under (HDF5 frames; a history also JSON)
HDF5_NAMES = (".h5", ".hdf5")


def output_problem(path: str, overwrite: bool, names: tuple = HDF5_NAMES,
                   what: str = "HDF5", sidecar: str | None = None) -> str | None:
    """Why ``path`` cannot take a new output file ('FILE: message'), or None.  ``names``:
    the endings its format goes under (a run's frames under 'x.json' would be HDF5);
    ``sidecar``: the ending of a file written beside it (a run's '.xdmf'), checked too,
    so that a run does not fail after writing its frames."""
    if not path:
        return "--out: give a file name (an empty one was given)"
    parent = os.path.dirname(os.path.abspath(path))
    side = os.path.splitext(path)[0] + sidecar if sidecar else None
    if side and os.path.isdir(side):
        return f"{path}: cannot write output: its {sidecar} file {side} is a directory"
    if os.path.isdir(path):
        return f"{path}: cannot write output: it is a directory"
    if not path.lower().endswith(names):
        return (f"{path}: this output is written as {what}: give a file name ending in "
                f"{' or '.join(names)}")
    if os.path.exists(path) and not overwrite:
        return f"{path}: output file exists; pass --overwrite to replace it"
    if not os.path.isdir(parent):
        return f"{path}: cannot write output: directory {parent} does not exist"
    if not os.access(parent, os.W_OK):
        return f"{path}: cannot write output: directory {parent} is not writable"
    return None


def entry():
    """The console script: :func:`main`, leaving at once (``os._exit``) after a second
    stop signal: the frame still computing would otherwise hold the interpreter's exit
    until it is done (184 s for a 500,000-step frame).  A reader of stdout that goes away
    (``jaxsph info CASE | head``) ends the command quietly, with status 1, where Python
    printed a BrokenPipeError traceback.  Python warnings (the all-pairs list of a narrow
    domain, jax-md's none in 1D) print as one ``jaxsph: warning:`` line, not with the
    solver's source line under them."""
    import warnings
    warnings.formatwarning = lambda message, category, *rest, **kw: (
        f"jaxsph: warning: {message}\n")
    try:
        code = main(exit_at_once=True)
        sys.stdout.flush()  # inside the try: a closed pipe fails here, not at exit
    except BrokenPipeError:
        # Python's advice: point stdout at devnull so that the interpreter's own flush
        # at exit does not fail again
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        code = 1
    except KeyboardInterrupt:
        # Ctrl-C before a run's own stop handling starts (loading the scene): it printed
        # JAX's traceback
        print("jaxsph: interrupted (SIGINT)", file=sys.stderr)
        code = 130
    # the command has said what it did: a Ctrl-C at exit (a second one arriving late)
    # would only interrupt JAX's atexit clean-up with a KeyboardInterrupt traceback.
    # Registered last, this runs first at exit (and changes nothing for a caller that
    # goes on, as the tests calling entry() do)
    atexit.register(_ignore_sigint)
    sys.exit(code)


def _ignore_sigint():
    with contextlib.suppress(ValueError):  # not the main thread
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def out_of_memory(e: BaseException) -> "str | None":
    """The one-line message for an allocation that failed (XLA's RESOURCE_EXHAUSTED, or
    numpy's MemoryError), or None for any other error."""
    text = str(e)
    if not (isinstance(e, MemoryError) or (type(e).__name__ == "JaxRuntimeError"
                                           and "RESOURCE_EXHAUSTED" in text)):
        return None
    # XLA's CPU and GPU allocators ('allocating N bytes', 'allocate N bytes',
    # 'request for 35.25GiB'), numpy's ('allocate 3.2 GiB')
    size = re.search(r"allocat\w* (\d+) bytes", text) or re.search(
        r"(\d+(?:\.\d+)?) ?(GiB|MiB|KiB)\b", text)
    asked = ""
    if size and size.lastindex == 1:
        asked = f" ({int(size.group(1)) / 2**30:.3g} GiB in one allocation)"
    elif size:
        asked = f" ({size.group(1)} {size.group(2)} in one allocation)"
    return (f"out of memory{asked}: the scene is too large for the memory of this machine "
            f"(or its accelerator); a coarser dx (fewer particles), fewer members or a "
            f"smaller --member-batch for a sweep, or more memory")


def main(argv=None, *, exit_at_once: bool = False) -> int:
    try:
        return _main(argv, exit_at_once)
    except (MemoryError, RuntimeError) as e:  # JaxRuntimeError is a RuntimeError
        why = out_of_memory(e)
        if why is None:
            raise
        return _err(why)


def _main(argv, exit_at_once: bool) -> int:
    given = sys.argv[1:] if argv is None else list(argv)
    try:
        parser = _parser()
        args, extra = parser.parse_known_args(given)
        if extra:  # named by the subcommand's parser, whose --help lists its options
            msg = f"unrecognized arguments: {' '.join(extra)}"
            # a bare word right after a --set value: the value's second word
            after_set = [a for k, a in enumerate(given[2:], 2)
                         if a in extra and not a.startswith("-")
                         and given[k - 2] in ("--set", "--unset")]
            if after_set:
                msg += " (a --set value with spaces needs quotes: --set 'KEY=VALUE')"
            parser.subcommands[args.cmd].error(msg)
    except _UsageError as e:
        msg, prog = e.args
        return _err(f"{msg} (see {prog} --help)")
    if args.cmd in ("calibrate", "sweep"):
        from inverse import cli as inverse_cli
        return inverse_cli.main(args)
    from .scene import SceneError, load
    t0 = time.perf_counter()
    if getattr(args, "out", None) is not None and not getattr(args, "resume", None):
        # fail before compiling
        problem = output_problem(args.out, args.overwrite, sidecar=".xdmf")
        if problem:
            return _err(problem)
    resume_sets = (_resume_frame_sets(args.resume, list(args.set))
                   if getattr(args, "resume", None) else [])
    try:
        sc = load(args.scene, scene_overrides(args, resume_sets), t_end=args.t_end)
    except SceneError as e:
        return _err(scene_error(e, args))
    if args.cmd == "info":
        print(_info(sc))
        return 0
    return _run(sc, args, t0, exit_at_once)


class _Stopped(Exception):
    """A stop request (SIGINT / SIGTERM) honoured after a completed frame."""

    def __init__(self, signum):
        super().__init__(signum)
        self.signum = signum


@contextlib.contextmanager
def stop_requests(signals=(signal.SIGINT, signal.SIGTERM)):
    """Within the block the first SIGINT or SIGTERM is recorded in the yielded list (the
    run stops once the frame in progress is written); a second one raises
    ``KeyboardInterrupt`` at once.  The previous handlers are restored on exit.  Outside
    the main thread (where handlers cannot be installed) nothing is changed.  A signal
    ignored when the block starts stays ignored: a non-interactive shell starts its
    background jobs (``jaxsph run ... &`` in a script) with SIGINT ignored, so that a
    Ctrl-C meant for the script does not stop them."""
    got: list = []

    def handler(signum, frame):
        if got:
            raise KeyboardInterrupt
        got.append(signum)

    if threading.current_thread() is not threading.main_thread():
        yield got
        return
    old = {sig: signal.signal(sig, handler) for sig in signals
           if signal.getsignal(sig) is not signal.SIG_IGN}
    try:
        yield got
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


# cfl: files before 12-18 kept it beside the dt it had set; dt itself is compared
_IGNORED_ON_RESUME = (("time", "t_end"), ("time", "n_frames"), ("time", "cfl"))


def _flat(d, prefix=()):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, prefix + (k,)))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for i, x in enumerate(v):
                out.update(_flat(x, prefix + (k, str(i))))
        else:
            out[prefix + (k,)] = v
    return out


def _file_frame(config: dict) -> float | None:
    """The frame length t_end / n_frames of a resolved scene (a file's config)."""
    t = config.get("time", {})
    try:
        return float(t["t_end"]) / int(t["n_frames"])
    except (KeyError, TypeError, ValueError, ZeroDivisionError):
        return None


def _resume_frame_sets(path, sets) -> list:
    """``--set time.output_every=...`` that keeps the file's frame length unless the
    command line gives output_every: the default, t_end / 20, and an output_every above
    t_end (clipped to one frame of t_end) would move with a new --t-end, and dt with it,
    and the resume was refused as another scene."""
    import tomllib
    given = [s.split("=", 1)[1] for s in sets if "=" in s
             and s.split("=", 1)[0].strip() == "time.output_every"]
    try:
        import h5py
        with h5py.File(path, "r") as f:
            config = f.attrs["config"]
        config = tomllib.loads(config.decode() if isinstance(config, bytes) else str(config))
    except Exception:  # noqa: BLE001 -- _resume_plan reports an unreadable file
        return []
    frame = _file_frame(config)
    if frame is None:
        return []
    if given:  # the first command's output_every, repeated: kept where it was clipped
        try:
            t_file, v = float(config["time"]["t_end"]), float(given[-1])
        except (KeyError, TypeError, ValueError):
            return []
        one_frame = abs(frame - t_file) <= 1e-12 * t_file  # the first run's single frame
        if not (one_frame and v >= t_file * (1 - 1e-12)):
            return []
    stored = config.get("time", {}).get("output_every")
    if isinstance(stored, float) and _same_dt(stored, frame):
        frame = stored  # 0.05, not t_end / n_frames = 0.049999999999999996 in the new config
    return [f"time.output_every={frame!r}"]


#: the keys that follow from the frame length: a t_end between the file's frames (one the
#: file already reaches, so nothing runs) sets others, which say nothing of the scene
#: (rebuild_every is capped at the steps of a frame)
_FRAME_KEYS = (("time", "steps_per_frame"), ("time", "dt"), ("time", "output_every"),
               ("sph", "rebuild_every"))


def config_mismatch(file_config: str, scene_config: str,
                    frame_free: bool = False) -> str | None:
    """The first difference between two resolved scenes (TOML text) that forbids a
    resume, as 'key: A in the file, B here', or None.  ``time.t_end`` (and the frame
    count it implies) may differ: a resume may run further than the first run;
    ``frame_free``: so may the frame length's keys (:data:`_FRAME_KEYS`)."""
    import tomllib
    a, b = _flat(tomllib.loads(file_config)), _flat(tomllib.loads(scene_config))
    # the dtype first (it changes how every number prints), then user keys, then dt
    # (which follows from them: a new output_every named dt instead), then resolved
    for k in sorted(set(a) | set(b), key=lambda k: (k != ("scene", "dtype"),
                                                     k[0] == "resolved",
                                                     k == ("time", "dt"), k)):
        if k in _IGNORED_ON_RESUME or a.get(k) == b.get(k) or (frame_free
                                                                and k in _FRAME_KEYS):
            continue
        if k == ("time", "dt") and _same_dt(a.get(k), b.get(k)):
            continue  # another t_end can round t_end / n_frames differently (an ulp)
        if k == ("eos", "c0") and k not in b:  # files before 12-18 gave gases a c0 they
            continue                           # never read; the run is the same
        if k == ("time", "output_every") and _same_dt(
                _file_frame(tomllib.loads(file_config)), b.get(k)):
            continue  # the file's frame length, kept by _resume_frame_sets

        missing = "(absent)"
        return (f"{'.'.join(k)}: {a.get(k, missing)!r} in the file, "
                f"{b.get(k, missing)!r} here")
    return None


def _same_dt(a, b) -> bool:
    """dt within a relative 1e-12: t_frame = t_end / n_frames, so extending a run with
    another t_end (0.45 / 9 against 0.3 / 6) can move dt by an ulp; the resumed part
    then runs with the file's dt (:func:`_with_file_dt`)."""
    return (isinstance(a, float) and isinstance(b, float)
            and abs(a - b) <= 1e-12 * max(abs(a), abs(b)))


def _with_file_dt(sc, config: str):
    """The scene with the dt (and frame length) of the file it resumes, so the resumed
    steps are the ones the first run would have taken."""
    import dataclasses
    import tomllib
    dt = float(tomllib.loads(config)["time"]["dt"])
    if dt == sc.dt:
        return sc
    import jax.numpy as jnp
    old = sc.params.dt
    return dataclasses.replace(sc, dt=dt, t_frame=dt * sc.steps_per_frame,
                               params=dataclasses.replace(
                                   sc.params, dt=jnp.asarray(dt, jnp.asarray(old).dtype)))


def _nothing_to_do(path, done: int, t_done: float, t_end: float) -> str:
    return (f"jaxsph: {path} already holds {_frames(done)} after the initial one, to t = "
            f"{t_done:.6g} (t_end here {t_end:.6g}); nothing to do: give a later --t-end "
            f"to extend it")


class _AlreadyDone(Exception):
    """A resume whose t_end the file already reaches (the message says so; exit 0)."""


def _resume_plan(sc, path):
    """(checkpoint, frames left, the scene with the file's dt) for ``--resume path``, or
    raise ValueError('why'), or _AlreadyDone('what the file holds')."""
    import numpy as np

    from .output import read_checkpoint
    if not os.path.exists(path):
        raise ValueError("no such file")
    try:
        import h5py
        with h5py.File(path, "r") as f:
            config = f.attrs["config"]
            config = config.decode() if isinstance(config, bytes) else str(config)
            mass, kind, steps = f["mass"][()], f["kind"][()], f["step"][()]
    except (OSError, KeyError) as e:
        raise ValueError(f"not a jaxsph output file ({e})") from None
    if mass.shape[0] != sc.n_particles:
        raise ValueError(f"the file holds {mass.shape[0]} particles, the scene "
                         f"{sc.n_particles}")
    import tomllib
    frame = _file_frame(tomllib.loads(config))
    already = None  # the file reaches t_end: said once the scene is known to be the file's
    if frame and abs(sc.t_frame - frame) > 1e-9 * frame:
        k = sc.t_end / frame  # the frames must stay the file's: dt and steps with them
        done = len(steps) - 1
        whole = abs(k - round(k)) <= 1e-9 * max(1.0, k)
        if not whole and k <= done:  # between frames the file holds: nothing to run
            already = _nothing_to_do(path, done, done * frame, sc.t_end)
        elif not whole:
            near = [q * frame for q in (math.floor(k), math.ceil(k)) if q > done]
            raise ValueError(f"t_end = {sc.t_end:.6g} is not a whole number of the file's "
                             f"frames ({frame:.6g} each): give --t-end "
                             + " or ".join(f"{t:.6g}" for t in near))
    diff = config_mismatch(config, sc.toml(), frame_free=already is not None)
    if diff:
        raise ValueError(f"the file was written for another scene: {diff}")
    if not (np.array_equal(mass, np.asarray(sc.state.m))
            and np.array_equal(kind, np.asarray(sc.state.kind))):
        raise ValueError("the particle masses or kinds differ from the scene's")
    if already:
        raise _AlreadyDone(already)
    ck = read_checkpoint(path)
    sc = _with_file_dt(sc, config)
    done = ck["frames"] - 1
    lowered = "steps_per_frame" in ck["attrs"]  # its dt was lowered: frames of more steps
    if steps[0] != 0 or (ck["step"] < done * sc.steps_per_frame if lowered else
                         ck["step"] != done * sc.steps_per_frame):
        raise ValueError(f"frame steps {steps[0]}..{ck['step']} do not match "
                         f"{sc.steps_per_frame} steps per frame from step 0")
    return ck, sc.n_frames - done, sc


def _checkpoint_payload(sim):
    c = sim.checkpoint()
    c.pop("step")  # the writer records each frame's step itself
    arrays = {f"carry.{k}": v for k, v in c.pop("carry").items()}
    arrays.update({f"nbrs.{k}": v for k, v in c.pop("nbrs").items()})
    return arrays, c


def _resume_dict(ck):
    arrays, attrs = ck["arrays"], ck["attrs"]
    return {"carry": {k[6:]: v for k, v in arrays.items() if k.startswith("carry.")},
            "nbrs": {k[5:]: v for k, v in arrays.items() if k.startswith("nbrs.")},
            "step": ck["step"], **{k: attrs[k] for k in
                                   ("rebuild_every", "capacity_multiplier",
                                    "cell_list_capacity")},
            # a run whose automatic dt was lowered (Simulation(adapt_cfl=...))
            **{k: attrs[k] for k in ("steps_per_frame", "dt", "t_frame", "dt_since_step",
                                     "dt_since_time") if k in attrs},
            # files written before the clumping bound's reference was kept lack it
            "initial_occupancy": int(attrs.get("initial_occupancy", -1))}


class _StatusLine:
    """A progress line redrawn in place on a terminal ("\\r", padded over a longer last
    line) that any other message first ends, so no message is glued onto it."""

    def __init__(self, stream):
        self.stream, self.width, self.open = stream, 0, False

    def show(self, line: str, final: bool = False):
        pad = " " * max(0, self.width - len(line))
        self.stream.write("\r" + line + pad + ("\n" if final else ""))
        self.stream.flush()
        self.width, self.open = (0, False) if final else (len(line), True)

    def end(self):
        """End an open progress line (before a message of its own)."""
        if self.open:
            self.stream.write("\n")
            self.stream.flush()
            self.open, self.width = False, 0


def _run(sc, args, t0, exit_at_once=False) -> int:
    import numpy as np

    from . import __version__
    from .output import FrameWriter, OutputExistsError
    from .simulate import Simulation, SimulationError

    quiet = args.quiet
    status = _StatusLine(sys.stderr)

    def log(m):
        if not quiet:
            status.end()
            print(m, file=sys.stderr, flush=True)
    resume = None
    if args.resume:
        out = args.resume
        if args.out and os.path.abspath(args.out) != os.path.abspath(out):
            return _err(f"{out}: --resume appends to its file; --out {args.out} differs")
        try:
            ck, n_left, sc = _resume_plan(sc, out)
        except ValueError as e:
            return _err(f"{out}: cannot resume: {e}")
        except _AlreadyDone as e:
            log(str(e))
            return 0
        if n_left <= 0:
            done = ck["frames"] - 1
            log(_nothing_to_do(out, done, done * sc.t_frame, sc.t_end))
            return 0
        resume = _resume_dict(ck)
        try:
            writer = FrameWriter.reopen(out, config_toml=sc.toml())
        except OSError as e:
            return _err(f"{out}: cannot resume: cannot open for writing: {e}")
    else:
        n_left = sc.n_frames
        out = (args.out if args.out is not None else
               sc.output or os.path.splitext(os.path.basename(sc.path))[0] + ".h5")
        problem = output_problem(out, args.overwrite, sidecar=".xdmf")
        if problem:
            return _err(problem)
        try:
            writer = FrameWriter(out, dim=sc.cfg.dim, n=sc.n_particles,
                                 config_toml=sc.toml(), mass=np.asarray(sc.state.m),
                                 kind=np.asarray(sc.state.kind),
                                 energy=sc.state.u is not None, version=__version__,
                                 overwrite=args.overwrite,
                                 extra_fields={"h": ()} if sc.cfg.smoothing == "variable"
                                 else None)
        except OutputExistsError as e:
            return _err(f"{e.path}: output file exists; pass --overwrite to replace it")
        except OSError as e:
            return _err(f"{out}: cannot write output: {e}")

    n_before = writer.n_frames  # a resumed file's frames (0 for a new file)
    sim_box = []  # the Simulation, once built (the writer stores its checkpoint)
    last_frame = [None, None]  # step, time of the last frame written

    def write(state, aux, t, step):
        extra = {"h": np.asarray(aux.h)} if sc.cfg.smoothing == "variable" else {}
        arrays, attrs = _checkpoint_payload(sim_box[0])
        writer.write_checkpoint(step, arrays, attrs)
        writer.append(time=t, step=step, position=np.asarray(state.x),
                      velocity=np.asarray(state.v), density=np.asarray(aux.rho),
                      pressure=np.asarray(aux.p),
                      energy=None if state.u is None else np.asarray(state.u), **extra)
        last_frame[:] = [step, t]
        if stops:
            raise _Stopped(stops[0])

    tty = sys.stderr.isatty()
    last = [0.0]

    def progress(step, t, rate, eta):
        now = time.perf_counter()
        final = t >= sc.t_end * (1 - 1e-9)
        if quiet or (not final and not tty and now - last[0] < 2.0):
            return
        last[0] = now
        line = (f"step {step:>8d}  t {t:.5g}/{sc.t_end:.5g}  {rate:,.0f} steps/s  "
                f"{rate * sc.n_particles:,.3g} particle-steps/s  ETA {format_duration(eta)}")
        if tty:
            status.show(line, final)
        else:
            print(line, file=sys.stderr, flush=True)

    def interrupted(signum):
        writer.close()
        name = signal.Signals(signum).name
        where = (f" after step {last_frame[0]} (t = {last_frame[1]:.6g})"
                 if last_frame[0] is not None else "")
        # the same --t-end and --set: without them a resume ran to the scene file's t_end
        again = "".join([f" --t-end {args.t_end!r}" if args.t_end is not None else "",
                         *(f" --unset {shlex.quote(x)}" for x in args.unset),
                         *(f" --set {shlex.quote(x)}" for x in args.set)])
        status.open = False  # the message's own newline ends it (after the terminal's ^C)
        print(f"\njaxsph: stopped by {name}{where}; {_frames(writer.n_frames)} kept in {out} "
              f"(continue with: jaxsph run {shlex.quote(args.scene)} --resume "
              f"{shlex.quote(out)}{again})", file=sys.stderr, flush=True)
        return 128 + int(signum)

    with stop_requests() as stops:
        try:
            what = "resuming" if resume else "running"
            spf, dt = sc.steps_per_frame, sc.dt
            if resume and "steps_per_frame" in resume:  # the dt the run was lowered to
                spf, dt = int(resume["steps_per_frame"]), float(resume["dt"])
            log(f"jaxsph: {sc.name}: {what} {sc.n_particles} particles, {_frames(n_left)} x "
                f"{spf} steps, dt {dt:.4g} -> {out}")
            asked = sc.raw.get("sph", {}).get("rebuild_every", 0)
            if isinstance(asked, int) and asked > sc.cfg.rebuild_every:
                log(f"jaxsph: rebuild_every = {asked} is longer than a frame; the "
                    f"neighbour list is checked every {sc.cfg.rebuild_every} steps")
            sim = Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame,
                             n_frames=n_left, steps_per_frame=sc.steps_per_frame, log=log,
                             resume=resume, **_guard_options(sc, args))
            sim_box.append(sim)
            log(f"jaxsph: compiled in {sim.stats.compile_s:.2f} s (start-up "
                f"{time.perf_counter() - t0:.2f} s)")
            sim.run(writer=write, progress=progress, write_initial=resume is None)
        except SimulationError as e:
            writer.close()
            status.end()
            return _err(f"{sc.path}: {e}")
        except _Stopped as e:
            return interrupted(e.signum)
        except KeyboardInterrupt:
            rc = interrupted(stops[0] if stops else signal.SIGINT)
            if exit_at_once:  # the file is closed; the frame in flight is abandoned
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(rc)
            return rc
        finally:
            writer.close()
            status.end()  # an error raised past here (out of memory) gets a line of its own
    ratio = (f"; largest dt / time-step limit {sim.stats.max_dt_ratio:.3g}"
             if sim.check_dt else "")
    if sim.dt_changes:
        ratio += (f"; dt lowered {count(len(sim.dt_changes), 'time')}, "
                  f"{sim.dt_changes[0][2]:.4g} -> {sim.dt:.4g}")
    walls = ", wall crossings: 0" if sc.cfg.no_go else ""
    total = f" ({writer.n_frames} in all)" if n_before else ""
    log(f"jaxsph: wrote {_frames(writer.n_frames - n_before)} to {out}{total} "
        f"({sim.stats.steps} steps in {sim.stats.run_s:.2f} s{ratio}{walls})")
    return 0


def count(n: int, noun: str) -> str:
    """'1 frame', '2 frames'."""
    return f"{n} {noun}" + ("" if n == 1 else "s")


def _frames(n: int) -> str:
    return count(n, "frame")


def _guard_options(sc, args) -> dict:
    """Simulation keywords for the run-time guards: the time-step re-check unless the
    scene sets ``time.allow_dt_above_limit`` (with the smallest initial limit an
    automatic dt was set from, for its advice); per-step checks with ``--debug``; the
    neighbour list's growth bound from ``guards.max_neighbour_growth``; an automatic dt
    lowered where the flow's limit falls below it, unless ``time.adapt_dt = false``."""
    auto = sc.auto_cfl is not None and sc.limits
    return {"check_dt": sc.check_dt, "debug": bool(args.debug),
            "max_neighbour_growth": sc.max_neighbour_growth,
            "dt_basis": min(sc.limits.values()) if auto else None,
            "adapt_cfl": sc.auto_cfl if auto and sc.adapt_dt else None}


if __name__ == "__main__":  # pragma: no cover
    entry()
