"""Calibration files -> a :class:`Problem` (a loss over named parameters).

A calibration file (TOML) names the case, the parameters to fit, the reference data
and observable, the loss, the optimiser and where the history goes; the format is in
the README ('Inverse problems').  Bad input raises :class:`CalibrationError` whose
message is one line ``FILE: key: message``.
"""
from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxsph import dependence, eos, expr
from jaxsph.exact import sample as riemann_sample
from jaxsph.scene import SceneError, load as load_scene
from jaxsph.simulate import CHECKPOINTS, describe_flags
from jaxsph.state import DOMAINS, PARAM_DOMAINS, Params, domain_error

from . import losses, observables
from .calibrate import OPTIMIZERS
from .forward import MODES, pick
from .model import make_model
from .programs import compile_hoisted
from .transforms import for_bounds

__all__ = ["CalibrationError", "Problem", "load", "loads", "PARAM_NAMES", "read_csv"]

#: the scalar Params leaves that can be fitted or swept
PARAM_NAMES = tuple(f.name for f in dataclasses.fields(Params)
                    if f.name not in ("gravity", "dt"))
SECTIONS = ("case", "parameters", "reference", "observable", "loss", "optimizer", "output")
#: the keys each section reads ([parameters] holds parameter names, checked on their own)
KEYS = {"case": ("file", "set", "t_end", "n_frames", "checkpoint", "gradient"),
        "reference": ("csv", "columns", "scale", "twin", "riemann"),
        "observable": ("type", "field", "points", "times", "point", "floor", "band",
                       "softness", "tau", "penalty", "origin"),
        "loss": ("type", "scale", "delta"),
        "optimizer": ("name", "learning_rate", "iterations", "rtol", "patience", "target",
                      "gtol"),
        "output": ("history",)}
#: observable keys that only one kind of observable reads
OBSERVABLE_KEYS = {"profile": ("points", "field"), "probe": ("times", "point", "field"),
                   "front": ("times", "floor", "band", "softness", "tau", "penalty", "origin")}
#: loss keys beyond ``type`` that each loss reads
LOSS_KEYS = {"l2": ("scale",), "l1": ("scale",), "huber": ("scale", "delta")}
PARAMETER_KEYS = ("initial", "lower", "upper", "perturb")
#: the smallest dimension each observable field needs
FIELD_DIM = {"vy": 2, "vz": 3}
STATE_FIELDS = ("x", "v", "rho", "u")


class CalibrationError(ValueError):
    def __init__(self, message, *, file=None, key=None):
        where = ": ".join(p for p in (file, key) if p)
        super().__init__(f"{where}: {message}" if where else message)


def suggest(name, choices) -> str:
    close = difflib.get_close_matches(str(name), list(choices), n=1, cutoff=0.5)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return f"{hint}; known: {', '.join(choices)}"


@dataclass
class Problem:
    """``loss_fn(theta) -> (loss, flags)`` with theta a dict name -> scalar."""

    path: str
    model: object
    names: tuple
    theta0: dict
    bounds: dict
    transforms: dict
    loss_fn: Callable
    predict: Callable  # theta -> observable values
    reference: np.ndarray
    truth: dict | None
    optimizer: str
    learning_rate: float
    iterations: int
    stop: dict
    history: str | None
    observable: str
    gradient: str = "reverse"  # how calibrate differentiates the loss (inverse.forward)


def read_csv(path, columns=None, file=None, key="reference.csv"):
    """Numeric columns of a CSV file whose comment lines start with '#'; the first
    non-comment line is the header."""
    try:
        # utf-8-sig: a spreadsheet's export starts with a byte-order mark, which read as
        # part of the first column's name ('\ufeffT')
        lines = [ln for ln in Path(path).read_text(encoding="utf-8-sig").splitlines()
                 if ln.strip() and not ln.lstrip().startswith("#")]
    except FileNotFoundError:
        raise CalibrationError(f"no such reference file {str(path)!r}", file=file,
                               key=key) from None
    except IsADirectoryError:
        raise CalibrationError(f"{str(path)!r} is a directory, not a CSV file", file=file,
                               key=key) from None
    except (OSError, UnicodeDecodeError) as e:
        raise CalibrationError(f"cannot read {str(path)!r} as text ({e})", file=file,
                               key=key) from None
    if len(lines) < 2:
        raise CalibrationError(f"{path}: no data rows (a header line, then one row per "
                               f"reference point)", file=file, key=key)
    header = [h.strip() for h in lines[0].split(",")]
    if len(header) < 2:
        raise CalibrationError(f"{path}: one column ({header[0]!r}); a reference CSV has a "
                               f"coordinate column and a value column", file=file, key=key)
    twice = [h for h in header if header.count(h) > 1]
    if twice:
        raise CalibrationError(f"{path}: column {twice[0]!r} is named twice in the header",
                               file=file, key=key)
    rows = []
    for r, ln in enumerate(lines[1:], 1):
        cells = ln.split(",")
        if len(cells) != len(header):  # np.array raised on the ragged table first
            raise CalibrationError(f"{path}: data row {r} has {len(cells)} values, the "
                                   f"header {len(header)} columns: {ln.strip()!r}",
                                   file=file, key=key)
        try:
            rows.append([float(v) for v in cells])
        except ValueError as e:
            raise CalibrationError(f"{path}: data row {r} is not numeric ({e}): "
                                   f"{ln.strip()!r}", file=file, key=key) from None
    data = np.array(rows)
    bad = np.argwhere(~np.isfinite(data))
    if bad.size:
        r, c = bad[0]
        raise CalibrationError(f"{path}: data row {r + 1}: {header[c]} is {data[r, c]}",
                               file=file, key=key)
    if columns is not None and not (isinstance(columns, list) and len(columns) == 2
                                    and all(isinstance(c, str) for c in columns)):
        raise CalibrationError(f"give two column names [coordinate, value], got {columns!r}",
                               file=file, key="reference.columns")
    columns = columns or header[:2]
    out = []
    for c in columns:
        if c not in header:
            raise CalibrationError(f"no column {c!r} in {path}{suggest(c, header)}",
                                   file=file, key="reference.columns")
        out.append(data[:, header.index(c)])
    return out


def load(path, overrides: dict | None = None, sets=()) -> Problem:
    """The calibration file ``path``; ``overrides`` {'section.key': value} replace its
    entries, ``sets`` (scene overrides 'SECTION.KEY=VALUE') follow its [case] set."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise CalibrationError("no such calibration file", file=str(path)) from None
    except IsADirectoryError:
        raise CalibrationError("is a directory, not a calibration file", file=str(path)) from None
    except (OSError, UnicodeDecodeError) as e:
        raise CalibrationError(f"cannot read it ({e})", file=str(path)) from None
    return loads(text, file=str(path), base=p.parent, overrides=overrides, sets=sets)


def _check_keys(tbl, allowed, file, section):
    """CalibrationError for the first key of ``tbl`` that is not in ``allowed``: a key the
    loader never reads would be a setting that does nothing (a typo, most often)."""
    if not isinstance(tbl, dict):
        raise CalibrationError(f"must be a table, got {tbl!r}", file=file, key=section)
    for k in tbl:
        if k not in allowed:
            raise CalibrationError(f"unknown key{suggest(k, allowed)}", file=file,
                                   key=f"{section}.{k}")


def _number(v, file, key) -> float:
    """v as a float, or CalibrationError naming the key (a string or a table where a
    number belongs)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise CalibrationError(f"expected a number, got {v!r}", file=file, key=key)
    if not math.isfinite(v):
        raise CalibrationError(f"must be finite, got {v}", file=file, key=key)
    return float(v)


def _get(tbl, key, kind, default=..., *, file, section, positive=False, nonneg=False):
    if key not in tbl:
        if default is ...:
            raise CalibrationError("missing", file=file, key=f"{section}.{key}")
        return default
    v = tbl[key]
    if kind is float and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    if not isinstance(v, kind) or (isinstance(v, bool) and kind is not bool):
        raise CalibrationError(f"expected {getattr(kind, '__name__', kind)}, got {v!r}",
                               file=file, key=f"{section}.{key}")
    if isinstance(v, float) and not math.isfinite(v):
        raise CalibrationError(f"must be finite, got {v}", file=file, key=f"{section}.{key}")
    if positive and not v > 0:
        raise CalibrationError(f"must be positive, got {v}", file=file, key=f"{section}.{key}")
    if nonneg and not v >= 0:
        raise CalibrationError(f"must be >= 0, got {v}", file=file, key=f"{section}.{key}")
    if kind is list and key == "set" and not all(isinstance(x, str) for x in v):
        raise CalibrationError(f"give scene overrides as strings 'SECTION.KEY=VALUE', got "
                               f"{v!r}", file=file, key=f"{section}.{key}")
    return v


def _grid(spec, dim, file, key):
    """Points from {lo, hi, n} (1D) or a list of coordinates ([x, ...] in 1D, [[x, y], ...]
    in 2D and 3D)."""
    axes = ", ".join("xyz"[:dim])
    if isinstance(spec, dict):
        if dim > 1:  # it used to pair consecutive values into points
            raise CalibrationError(f"{{lo, hi, n}} spans one axis; in {dim}D give the points "
                                   f"as a list of [{axes}]", file=file, key=key)
        _check_keys(spec, ("lo", "hi", "n"), file, key)
        lo, hi, n = spec.get("lo"), spec.get("hi"), spec.get("n")
        if lo is None or hi is None or not isinstance(n, int) or isinstance(n, bool):
            raise CalibrationError("give {lo, hi, n} (n a whole number)", file=file, key=key)
        if n < 1 or (n == 1 and lo != hi):  # n = 1 would drop hi (as a sweep refuses)
            raise CalibrationError(f"n = {n}: give n >= 2 points from lo to hi (or lo = hi "
                                   f"with n = 1)", file=file, key=key)
        return np.linspace(_number(lo, file, f"{key}.lo"), _number(hi, file, f"{key}.hi"),
                           n)[:, None]
    try:
        g = np.asarray(spec, np.float64)
    except (TypeError, ValueError):
        g = None
    if dim == 1 and g is not None and g.ndim == 1:
        g = g[:, None]
    if g is None or g.ndim != 2 or g.shape[1] != dim or g.shape[0] == 0:
        raise CalibrationError(f"give {{lo, hi, n}} (1D) or a non-empty list of points "
                               f"[{axes}], got {spec!r}", file=file, key=key)
    if not np.all(np.isfinite(g)):
        raise CalibrationError(f"points must be finite, got {spec!r}", file=file, key=key)
    return g


def loads(text, *, file="<calibration>", base=None, overrides=None, sets=()) -> Problem:
    base = Path(base or ".")
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise CalibrationError(f"not valid TOML: {e}", file=file) from None
    for k in raw:
        if k not in SECTIONS:
            raise CalibrationError(f"unknown section{suggest(k, SECTIONS)}", file=file, key=k)
        if not isinstance(raw[k], dict):
            raise CalibrationError(f"must be a table [{k}], got {raw[k]!r}", file=file, key=k)
    for k, v in (overrides or {}).items():  # e.g. {"optimizer.iterations": 5}
        sec, key = k.split(".", 1)
        raw.setdefault(sec, {})[key] = v
    for sec, allowed in KEYS.items():
        _check_keys(raw.get(sec, {}), allowed, file, sec)
    g = lambda sec, key, kind, default=..., **kw: _get(  # noqa: E731
        raw.get(sec, {}), key, kind, default, file=file, section=sec, **kw)
    iterations = g("optimizer", "iterations", int, 100)
    if iterations < 0:
        raise CalibrationError(f"must be >= 0, got {iterations}", file=file,
                               key="optimizer.iterations")
    if "t_end" in raw.get("case", {}) and any(
            isinstance(s, str) and s.split("=", 1)[0].strip() == "time.t_end"
            for s in sets):
        raise CalibrationError("the run's length is [case] t_end (or --t-end) here, not "
                               "the scene's time.t_end: drop --set time.t_end", file=file,
                               key="case.t_end")

    # ---- case
    case = g("case", "file", str)
    case_path = base / case
    file_sets = g("case", "set", list, [])
    try:
        sc = load_scene(case_path, file_sets + list(sets))
    except SceneError as e:
        # the scene's own message names its file and key (an override's typo included)
        raise CalibrationError(str(e), file=file, key="[case]") from None
    t_end = g("case", "t_end", float, sc.t_end, positive=True)
    n_frames = g("case", "n_frames", int, 1, positive=True)
    checkpoint = g("case", "checkpoint", str, "block")
    if checkpoint not in CHECKPOINTS:
        raise CalibrationError(f"unknown scheme {checkpoint!r}{suggest(checkpoint, CHECKPOINTS)}",
                               file=file, key="case.checkpoint")
    gradient = _gradient_mode(raw, g, file)
    model = make_model(sc, t_end=t_end, n_frames=n_frames, checkpoint=checkpoint)
    st0, prm0, cfg = model.scene.state, model.scene.params, model.cfg

    # ---- parameters
    ptab = raw.get("parameters")
    if ptab is not None and not isinstance(ptab, dict):
        raise CalibrationError(f"must be a table of parameters, got {ptab!r}", file=file,
                               key="parameters")
    if not ptab:
        raise CalibrationError("no parameters to fit", file=file, key="parameters")
    theta0, bounds, tr, perturb, given_lower = {}, {}, {}, {}, {}
    coords = {n: np.asarray(st0.x)[:, k] for k, n in enumerate("xyz"[:cfg.dim])}
    fluid = np.asarray(st0.kind) == 0
    for name, spec in ptab.items():
        key = f"parameters.{name}"
        if not isinstance(spec, dict):
            spec = {"initial": spec}
        _check_keys(spec, PARAMETER_KEYS, file, key)
        if name in PARAM_NAMES and "perturb" in spec:  # build() would set the constant too
            raise CalibrationError(f"{name!r} is a model constant; name the perturbation's "
                                   f"amplitude otherwise (A, eps, ...)", file=file, key=key)
        if name not in PARAM_NAMES and "perturb" not in spec:
            raise CalibrationError(f"unknown parameter{suggest(name, PARAM_NAMES)} (or give "
                                   f"perturb = {{field, shape}} for an initial-state "
                                   f"perturbation)", file=file, key=key)
        init = spec.get("initial", float(getattr(prm0, name)) if name in PARAM_NAMES else 0.0)
        lo, hi = spec.get("lower"), spec.get("upper")
        given_lower[name] = lo
        for b, bn in ((lo, "lower"), (hi, "upper"), (init, "initial")):
            if b is not None and (isinstance(b, bool) or not isinstance(b, (int, float))):
                raise CalibrationError(f"{bn} must be a number, got {b!r}", file=file, key=key)
            if b is not None and math.isnan(b):
                raise CalibrationError(f"{bn} must be a number, got nan", file=file, key=key)
        if not math.isfinite(init):
            raise CalibrationError(f"initial must be finite, got {init}", file=file, key=key)
        # an infinite bound is no bound (the transform and the report take None)
        lo = None if lo is not None and lo == -math.inf else lo
        hi = None if hi is not None and hi == math.inf else hi
        given_lower[name] = lo
        if lo is not None and hi is not None and not hi > lo:
            raise CalibrationError(f"bounds: lower {lo} must be below upper {hi}",
                                   file=file, key=key)
        if name in PARAM_DOMAINS and "perturb" not in spec:  # fit where the model is physical
            dom = eos.domain(cfg.eos, name)  # narrower with some EOSs (gamma-law gamma)
            floor, _, what = DOMAINS[dom]
            if lo is not None and lo < floor:
                where = f" with the {cfg.eos!r} EOS" if dom != PARAM_DOMAINS[name] else ""
                raise CalibrationError(f"lower: {name} must be {what} (as in a scene "
                                       f"file{where}), so its lower bound too, got {lo:g}",
                                       file=file, key=key)
            for b, bn in ((hi, "upper"), (init, "initial")):
                why = b is not None and b != float("inf") and domain_error(name, b, dom)
                if why:
                    raise CalibrationError(f"{bn}: {why}", file=file, key=key)
            if lo is None:  # theta = floor + softplus(z) > floor (or upper - (...))
                if init <= floor:
                    raise CalibrationError(f"initial value {init:g} is on {name}'s limit "
                                           f"{floor:g}, where a fit that keeps it above "
                                           f"cannot start", file=file, key=key)
                lo = floor
        if (lo is not None and init <= lo) or (hi is not None and init >= hi):
            raise CalibrationError(f"initial value {init} is not strictly inside the bounds "
                                   f"[{lo}, {hi}]", file=file, key=key)
        theta0[name], bounds[name], tr[name] = float(init), (lo, hi), for_bounds(lo, hi)
        if "perturb" in spec:
            perturb[name] = _perturbation(spec["perturb"], coords, fluid, cfg, st0, file, key)

    for name in ("h_factor", "wall_r0"):
        # h_factor, constant h: above h_max/dx the run misses pairs (it stops with a guard
        # flag); variable h: a dummy wall must still fill kappa h (as the scene file
        # requires); wall_r0: not past the list's reach
        if name not in theta0 or name in perturb:
            continue
        for label, v in (("initial", theta0[name]), ("upper", bounds[name][1]),
                         ("lower", given_lower.get(name))):  # (not the domain's floor)
            why = v is not None and model.scene.value_problem(name, float(v))
            if why:
                raise CalibrationError(f"{label}: {why}", file=file, key=f"parameters.{name}")
    unread = dependence.not_read([n for n in theta0 if n in PARAM_NAMES and n not in perturb],
                                 cfg, st0, prm0, model.nbrs.idx)
    if unread:  # a zero gradient: the fit could only stall where it starts
        raise CalibrationError(dependence.explain(unread, cfg), file=file, key="parameters")

    def build(theta):
        prm = dataclasses.replace(prm0, **{n: jnp.asarray(v, prm0.alpha.dtype)
                                           for n, v in theta.items() if n in PARAM_NAMES})
        # the state the scene file gives with these constants (a fitted c0 of a
        # hydrostatic block, a fitted gamma of a gamma-law block given its pressure)
        st = model.scene.initial_state(prm)
        for n, (fld, shape) in perturb.items():  # in the field's dtype, as a constant is
            f0 = getattr(st, fld)
            st = dataclasses.replace(st, **{fld: f0 + jnp.asarray(theta[n], f0.dtype) * shape})
        return st, prm

    # ---- observable
    otab = raw.get("observable", {})
    kind = _get(otab, "type", str, "profile", file=file, section="observable")
    if kind not in observables.OBSERVABLES:
        raise CalibrationError(f"unknown observable {kind!r}{suggest(kind, observables.OBSERVABLES)}",
                               file=file, key="observable.type")
    why = observables.front_problem(cfg) if kind == "front" else None
    if why:
        raise CalibrationError(why, file=file, key="observable.type")
    only = {k for ks in OBSERVABLE_KEYS.values() for k in ks} - set(OBSERVABLE_KEYS[kind])
    for k in otab:
        if k in only:
            users = [o for o, ks in OBSERVABLE_KEYS.items() if k in ks]
            raise CalibrationError(f"a {kind} observable does not read {k!r} (only "
                                   f"{' and '.join(users)} do)", file=file,
                                   key=f"observable.{k}")
    fields = otab.get("field", "rho")
    fields = [fields] if isinstance(fields, str) else fields
    if not (isinstance(fields, list) and all(isinstance(f, str) for f in fields)):
        raise CalibrationError(f"give a field name or a list of them, got {fields!r}",
                               file=file, key="observable.field")
    if not fields:
        raise CalibrationError("give at least one field", file=file, key="observable.field")
    for f in fields:
        if f not in observables.FIELDS:
            raise CalibrationError(f"unknown field {f!r}{suggest(f, observables.FIELDS)}",
                                   file=file, key="observable.field")
        if cfg.dim < FIELD_DIM.get(f, 1):
            raise CalibrationError(f"{f!r} needs a scene of at least {FIELD_DIM[f]} "
                                   f"dimensions; this one is {cfg.dim}D", file=file,
                                   key="observable.field")

    # ---- reference
    rtab = raw.get("reference", {})
    sources = [k for k in ("csv", "twin", "riemann") if k in rtab]
    if len(sources) != 1:
        raise CalibrationError("give exactly one of csv, twin, riemann", file=file,
                               key="reference")
    src = sources[0]
    if src != "csv":  # read only with a CSV: elsewhere they would do nothing
        for k in ("columns", "scale"):
            if k in rtab:
                raise CalibrationError(f"{k} picks and scales a CSV's columns; a {src} "
                                       f"reference has none", file=file, key=f"reference.{k}")
    else:
        for k in ("points", "times"):
            if k in otab:
                raise CalibrationError(f"the CSV's coordinate column gives the {k} here",
                                       file=file, key=f"observable.{k}")
        if kind == "profile" and cfg.dim > 1:  # one coordinate column: x alone
            raise CalibrationError(f"a CSV reference gives one coordinate per row, a 1D "
                                   f"profile's x or a probe's or front's times; for a "
                                   f"{cfg.dim}D profile give the points in [observable] "
                                   f"and the values as a twin", file=file, key="reference.csv")
    coords_ref = values_ref = None
    if src == "csv":
        cols = rtab.get("columns")
        scale = rtab.get("scale", [1.0, 1.0])
        if not (isinstance(scale, list) and len(scale) == 2 and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and v != 0
                and math.isfinite(v) for v in scale)):
            raise CalibrationError(f"give two non-zero numbers [coordinate, value] to "
                                   f"multiply the columns by, got {scale!r}", file=file,
                                   key="reference.scale")
        if (isinstance(cols, list) and len(cols) == 2 and all(isinstance(c, str) for c in cols)
                and cols[0] == cols[1]):  # (other columns: read_csv says what to give)
            raise CalibrationError(f"the coordinate and the value are one column "
                                   f"({cols[0]!r}): the fit would match it against itself",
                                   file=file, key="reference.columns")
        if not isinstance(rtab["csv"], str):
            raise CalibrationError(f"give the CSV file's path as a string, got "
                                   f"{rtab['csv']!r}", file=file, key="reference.csv")
        a, b = read_csv(base / rtab["csv"], cols, file=file)
        coords_ref, values_ref = a * float(scale[0]), b * float(scale[1])
    where = otab.get("points", otab.get("times"))
    if coords_ref is None:
        if where is None:
            raise CalibrationError("give points (profile) or times (probe, front) for a "
                                   f"{src} reference", file=file, key="observable.points")
        coords_ref = _grid(where, cfg.dim if kind == "profile" else 1, file,
                           "observable.points")
        if kind != "profile":
            coords_ref = coords_ref[:, 0]
    if kind != "profile":  # the model's series exists at its frame times only
        t1 = model.steps_per_frame * float(model.scene.dt)
        t_end = model.n_frames * t1
        outside = [float(t) for t in np.ravel(coords_ref)
                   if not t1 * (1 - 1e-9) <= t <= t_end * (1 + 1e-9)]
        if outside:
            raise CalibrationError(
                f"reference time {outside[0]:.6g} is outside the model's frames "
                f"({t1:.6g} to {t_end:.6g}; {len(outside)} of {np.size(coords_ref)} outside): "
                f"the {kind} there would be the nearest frame's, held flat; raise [case] "
                f"n_frames (first frame at t_end / n_frames) or t_end", file=file,
                key="observable.times" if src != "csv" else "reference.csv")
    obs = _observable(kind, fields, cfg, coords_ref, otab, model, file)

    def predict(theta):
        st, prm = build(theta)
        traj, flags = model.run(st, prm)
        return obs(traj, prm), flags

    truth = None
    if src == "twin":
        if not isinstance(rtab["twin"], dict):
            raise CalibrationError("give the twin's parameters as a table {name = value}",
                                   file=file, key="reference.twin")
        truth = {k: _number(v, file, f"reference.twin.{k}") for k, v in rtab["twin"].items()}
        if not truth:  # the reference would be the fit's own start: loss 0 at once
            raise CalibrationError("give the twin's parameter values {name = value}",
                                   file=file, key="reference.twin")
        if all(k in theta0 and truth[k] == theta0[k] for k in truth):
            raise CalibrationError(f"the twin's values {truth} are the fit's start: the loss "
                                   f"is 0 there and the fit would stop at once", file=file,
                                   key="reference.twin")
        for k in truth:
            if k not in theta0 and k not in PARAM_NAMES:
                raise CalibrationError(f"unknown parameter{suggest(k, PARAM_NAMES)}",
                                       file=file, key=f"reference.twin.{k}")
            why = k in PARAM_DOMAINS and eos.domain_error(cfg.eos, k, truth[k])
            if not why:  # h_factor: the cut-off and (variable h) the walls; wall_r0
                why = model.scene.value_problem(k, float(truth[k]))
            if not why and k in bounds:  # the fit could never reach it
                lo, hi = bounds[k]
                if (lo is not None and truth[k] < lo) or (hi is not None and truth[k] > hi):
                    why = (f"{truth[k]:g} is outside the fit's bounds for {k} "
                           f"[{'-inf' if lo is None else f'{lo:g}'}, "
                           f"{'inf' if hi is None else f'{hi:g}'}]: the fit could never "
                           f"reach the truth")
            if why:
                raise CalibrationError(why, file=file, key=f"reference.twin.{k}")
        unread = dependence.not_read([k for k in truth if k not in theta0], cfg, st0, prm0,
                                     model.nbrs.idx)
        if unread:  # the twin would equal a run at the scene's own value
            raise CalibrationError(dependence.explain(unread, cfg), file=file,
                                   key="reference.twin")
        # (compile_hoisted: the scene's arrays as arguments, not folded constants)
        ref, flags = compile_hoisted(predict, {**theta0, **truth})({**theta0, **truth})
        if int(flags):
            raise CalibrationError(f"the twin run tripped guard flags {int(flags)} "
                                   f"({describe_flags(int(flags), cfg)}): its reference would be "
                                   f"that failed run's output{_guard_advice(int(flags))}",
                                   file=file, key="reference.twin")
        values_ref = np.asarray(ref)
        if not np.all(np.isfinite(values_ref)):  # an observable's option made it NaN
            bad = int(np.sum(~np.isfinite(values_ref)))
            raise CalibrationError(f"the twin run's {kind} is not finite ({bad} of "
                                   f"{values_ref.size} values): check the [observable] "
                                   f"options", file=file, key="reference.twin")
    elif src == "riemann":
        rs = rtab["riemann"]
        key = "reference.riemann"
        _check_keys(rs, ("left", "right", "gamma", "x0"), file, key)
        if kind != "profile" or cfg.dim != 1:
            raise CalibrationError(f"the exact Riemann solution is a 1D profile at t_end; "
                                   f"this is a {cfg.dim}D {kind}", file=file, key=key)
        if cfg.eos != "gamma_law":  # it was sampled for gamma = 1.4 whatever the gas
            other = {"ideal_gas": " (jaxsph.exact.isothermal.sample gives the isothermal "
                                  "gas's: write it to a CSV and give it as the csv "
                                  "reference)"}.get(cfg.eos, "")
            raise CalibrationError(f"the exact Riemann solution (jaxsph.exact.riemann) is "
                                   f"a gamma-law gas's, p = (gamma - 1) rho e; the scene's "
                                   f"EOS is {cfg.eos!r}: the exact solution would be "
                                   f"another problem's{other}",
                                   file=file, key=key)
        sides = []
        for side in ("left", "right"):
            v = rs.get(side)
            if not (isinstance(v, list) and len(v) == 3):
                raise CalibrationError(f"give the {side} state as [rho, u, p], got {v!r}",
                                       file=file, key=f"{key}.{side}")
            sides.append(tuple(_number(c, file, f"{key}.{side}") for c in v))
        # the scene's gamma by default; a given one must be it, unless gamma is fitted
        # (then the scene's is only the start: give the truth)
        scene_gam = float(prm0.gamma)
        if "gamma" in theta0 and "gamma" not in rs:
            raise CalibrationError("gamma is fitted, so the scene's gamma is only its start: "
                                   "give the exact solution's gamma here", file=file,
                                   key=f"{key}.gamma")
        gam = _number(rs.get("gamma", scene_gam), file, f"{key}.gamma")
        if "gamma" not in theta0 and abs(gam - scene_gam) > 1e-6 * scene_gam:
            raise CalibrationError(f"gamma = {gam:g}, but the scene's gas has gamma = "
                                   f"{scene_gam:g}: the exact solution would be another "
                                   f"gas's (drop gamma here: it defaults to the scene's)",
                                   file=file, key=f"{key}.gamma")
        x0 = _number(rs.get("x0", 0.0), file, f"{key}.x0")
        xf = np.asarray(st0.x)[fluid, 0]
        if not xf.min() < x0 < xf.max():  # one state everywhere: no Riemann problem
            raise CalibrationError(f"x0 = {x0:g} is not inside the fluid ({xf.min():.4g} to "
                                   f"{xf.max():.4g}): the exact solution would hold one "
                                   f"state everywhere", file=file, key=f"{key}.x0")
        try:
            sol = riemann_sample(*sides, coords_ref[:, 0], model.scene.t_end, gamma=gam, x0=x0)
        except ValueError as e:  # e.g. rho or p <= 0, gamma <= 1
            raise CalibrationError(str(e), file=file, key=key) from None
        # the states must be the scene's own: else it is another problem's solution
        _check_riemann_states(sides, x0, scene_gam, st0, fluid, cfg, prm0, file, key)
        names = {"rho": "rho", "vx": "u", "p": "p", "u": "e"}
        try:
            values_ref = np.concatenate([sol[names[f]] for f in fields])
        except KeyError:
            raise CalibrationError("a Riemann reference has fields rho, vx, p, u",
                                   file=file, key="observable.field") from None
    ref = jnp.asarray(values_ref, prm0.alpha.dtype)
    if src == "csv":  # one value per coordinate: the observable must give as many
        got = jax.eval_shape(lambda th: predict(th)[0], theta0).shape
        if got != ref.shape:
            raise CalibrationError(
                f"the reference holds {ref.shape[0]} values (one per row), the {kind} "
                f"observable gives {int(np.prod(got))} ({len(fields)} field(s) x "
                f"{int(np.prod(got)) // max(len(fields), 1)} point(s) or times): a CSV "
                f"reference goes with one field", file=file, key="reference.csv")

    # ---- loss, optimiser, output
    ltab = raw.get("loss", {})
    lname = _get(ltab, "type", str, "l2", file=file, section="loss")
    if lname not in losses.LOSSES:
        raise CalibrationError(f"unknown loss {lname!r}{suggest(lname, losses.LOSSES)}",
                               file=file, key="loss.type")
    lkw = {}
    for k, v in ltab.items():
        if k == "type":
            continue
        if k not in LOSS_KEYS[lname]:
            raise CalibrationError(f"the {lname} loss has no {k!r} (it reads "
                                   f"{', '.join(LOSS_KEYS[lname])})", file=file,
                                   key=f"loss.{k}")
        lkw[k] = _get(ltab, k, float, file=file, section="loss", positive=True)
    misfit = losses.get(lname, **lkw)

    def loss_fn(theta):
        pred, flags = predict(theta)
        return misfit(pred, ref), flags

    loss_fn.gradient = gradient  # the mode calibrate() takes when not told (inverse.forward)
    loss_fn.memoise = True  # its data is fixed here: fits of it may share one compiled program

    opt = g("optimizer", "name", str, "adam")
    if opt not in OPTIMIZERS:
        raise CalibrationError(f"unknown optimizer {opt!r}{suggest(opt, OPTIMIZERS)}",
                               file=file, key="optimizer.name")
    stop = dict(rtol=g("optimizer", "rtol", float, 0.0, nonneg=True),
                patience=g("optimizer", "patience", int, 5, nonneg=True),
                target=g("optimizer", "target", float, 0.0, nonneg=True),
                gtol=g("optimizer", "gtol", float, 0.0, nonneg=True))
    return Problem(path=file, model=model, names=tuple(theta0), theta0=theta0, bounds=bounds,
                   gradient=gradient,
                   transforms=tr, loss_fn=loss_fn, predict=predict, reference=np.asarray(ref),
                   truth=truth, optimizer=opt,
                   # lbfgs: a unit first step, then its line search picks the steps
                   learning_rate=g("optimizer", "learning_rate", float,
                                   1.0 if opt == "lbfgs" else 0.05, positive=True),
                   iterations=iterations,
                   stop=stop, history=g("output", "history", str, None), observable=kind)


def _gradient_mode(raw, g, file) -> str:
    """[case] gradient: 'reverse' or 'forward' (:mod:`inverse.forward`); by default
    forward mode for up to two fitted scalars (faster, and its memory does not grow with
    the run; :func:`inverse.forward.pick`), reverse mode for more, or wherever the file
    names a checkpoint scheme."""
    mode = g("case", "gradient", str, None)
    if mode is not None and mode not in MODES:
        raise CalibrationError(f"unknown mode {mode!r}{suggest(mode, MODES)}", file=file,
                               key="case.gradient")
    named = "checkpoint" in raw.get("case", {})
    if mode == "forward" and named:
        raise CalibrationError("a checkpoint scheme is how reverse mode stores the run; "
                               "forward mode (gradient = 'forward') stores nothing: leave "
                               "one of the two out of the file (or override "
                               "case.gradient = 'reverse')", file=file, key="case.checkpoint")
    if mode is None:
        mode = "reverse" if named else pick(len(raw.get("parameters") or {}))
    return mode


def _check_riemann_states(sides, x0, gamma, st0, fluid, cfg, prm, file, key):
    """CalibrationError unless every fluid particle farther than 2 kappa h_i (its own
    smoothing length) from x0 holds its side's [rho, u, p] (``sides``): rho and p to 1e-3
    of their own size, u to 1e-3 of the side's sound speed sqrt(gamma p / rho); and
    unless each side has such a particle.  (A median per side let a wrong x0 pass, one
    tolerance for all three let p = 1000 hide rho 1.9 for 1, and a margin of 2 kappa
    h_max, the coarsest side's, left no particle to check on a short coarse tube.)"""
    from jaxsph.kernels import get as get_kernel
    from jaxsph.smoothing import particle_h
    xf = np.asarray(st0.x)[fluid, 0]
    rho = np.asarray(st0.rho)[fluid]
    have = np.stack([rho, np.asarray(st0.v)[fluid, 0],
                     (gamma - 1.0) * rho * np.asarray(st0.u)[fluid]], -1)
    h = np.broadcast_to(np.asarray(particle_h(st0.m, st0.rho, prm, cfg)), st0.rho.shape)
    margin = 2.0 * get_kernel(cfg.kernel).kappa * h[fluid]
    for side, given, dist in (("left", sides[0], x0 - xf), ("right", sides[1], xf - x0)):
        part = dist > margin
        if not np.any(part):
            raise CalibrationError(
                f"the {side} state cannot be checked against the scene: no fluid particle "
                f"{side} of x0 = {x0:g} lies beyond 2 kappa h of it (2 kappa h = "
                f"{float(np.min(margin[dist > 0])):.4g} there, the farthest particle at "
                f"{float(np.max(dist)):.4g}); a longer tube or a finer dx on that side "
                f"gives it some", file=file, key=f"{key}.{side}")
        g = np.asarray(given, float)
        c = np.sqrt(gamma * abs(g[2]) / max(abs(g[0]), 1e-300))
        tol = 1e-3 * np.array([abs(g[0]), c, abs(g[2])])
        off = np.any(np.abs(have[part] - g) > tol, axis=-1)
        if np.any(off):
            i = int(np.flatnonzero(off)[0])
            at = [float(f"{v:.6g}") for v in have[part][i]]
            raise CalibrationError(
                f"the {side} state [rho, u, p] = {list(given)} is not the scene's: "
                f"{int(np.sum(off))} of its {int(np.sum(part))} fluid particles {side} of "
                f"x0 = {x0:g} (beyond 2 kappa h) differ, the first at x = {xf[part][i]:.6g} "
                f"with {at}: the exact solution would be another problem's", file=file,
                key=f"{key}.{side}")


def _perturbation(spec, coords, fluid, cfg, st0, file, key):
    _check_keys(spec, ("field", "shape"), file, f"{key}.perturb")
    fld = spec.get("field")
    if fld not in STATE_FIELDS or getattr(st0, fld) is None:
        raise CalibrationError(f"perturb.field must be one of {STATE_FIELDS} present in the "
                               f"case, got {fld!r}", file=file, key=key)
    shape = spec.get("shape")
    comps = shape if isinstance(shape, list) else [shape]
    target = getattr(st0, fld)
    need = 1 if target.ndim == 1 else cfg.dim
    if shape is None or len(comps) != need:
        raise CalibrationError(f"perturb.shape needs {need} component(s) for {fld!r} (an "
                               f"expression in {', '.join('xyz'[:cfg.dim])} each), got "
                               f"{shape!r}", file=file, key=key)
    try:
        arr = np.stack([expr.evaluate(str(c), coords) for c in comps], -1)
    except expr.ExpressionError as e:
        raise CalibrationError(f"perturb.shape: {e}", file=file, key=key) from None
    if target.ndim == 1:
        arr = arr[:, 0]
    with np.errstate(invalid="ignore"):  # NaN * 0 at a wall particle is NaN: masked below
        arr = np.where(fluid[:, None] if arr.ndim == 2 else fluid, arr, 0.0)
    bad = ~np.isfinite(arr).reshape(len(arr), -1).all(-1)
    if np.any(bad):  # it was blamed on the twin run's guard ('non-finite value')
        i = int(np.flatnonzero(bad)[0])
        at = ", ".join(f"{n} = {c[i]:.6g}" for n, c in coords.items())
        raise CalibrationError(f"not finite at {int(np.sum(bad))} fluid particle(s), the "
                               f"first at {at}: {shape!r}", file=file,
                               key=f"{key}.perturb.shape")
    return fld, jnp.asarray(arr, target.dtype)


def _inside(points, cfg, file, key):
    """CalibrationError for the first point outside the scene's domain: SPH interpolation
    there has no particles and gives 0 whatever the parameters, a loss term that cannot
    move."""
    lo, hi = np.asarray(cfg.lo), np.asarray(cfg.hi)
    for pt in np.asarray(points, np.float64).reshape(-1, cfg.dim):
        if np.any(pt < lo) or np.any(pt > hi):
            raise CalibrationError(f"point {pt.tolist()} is outside the domain {lo.tolist()}.."
                                   f"{hi.tolist()}, where no particle is", file=file, key=key)


def _observable(kind, fields, cfg, where, otab, model, file):
    if kind == "profile":
        _inside(where, cfg, file, "observable.points")
        obs = [observables.profile(cfg, f, where) for f in fields]
        return lambda traj, prm: jnp.concatenate([o(traj, prm) for o in obs])
    if kind == "probe":
        point = otab.get("point")
        if point is None:
            raise CalibrationError("a probe needs point = [...]", file=file,
                                   key="observable.point")
        if not (isinstance(point, list) and len(point) == cfg.dim and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                for v in point)):
            raise CalibrationError(f"give the probe's {cfg.dim} coordinates, got {point!r}",
                                   file=file, key="observable.point")
        _inside([point], cfg, file, "observable.point")
        obs = [observables.probe(cfg, f, point, where) for f in fields]
        return lambda traj, prm: jnp.concatenate([o(traj, prm) for o in obs])
    kw = {k: _number(otab[k], file, f"observable.{k}")
          for k in ("floor", "band", "softness", "tau", "penalty", "origin") if k in otab}
    for k in ("band", "softness", "tau", "penalty"):  # lengths (m): a zero tau divides
        if k in kw and not kw[k] > 0:
            raise CalibrationError(f"must be a positive length, got {kw[k]:g}", file=file,
                                   key=f"observable.{k}")
    for k, ax in (("floor", cfg.dim - 1), ("origin", 0)):
        if k in kw and not cfg.lo[ax] <= kw[k] <= cfg.hi[ax]:
            raise CalibrationError(f"{kw[k]:g} is outside the domain along axis {ax} "
                                   f"({cfg.lo[ax]:g} to {cfg.hi[ax]:g})", file=file,
                                   key=f"observable.{k}")
    return observables.front(cfg, where, state=model.scene.state, **kw)


def _guard_advice(flags: int) -> str:
    """What to change where a fit's run trips a guard that ``jaxsph run`` would have
    handled: the run is traced once, with its neighbour blocks and list capacity fixed."""
    from jaxsph.simulate import DT_LIMIT, OVERFLOW, SKIN
    tips = []
    if flags & DT_LIMIT:
        tips.append("the run's dt is the scene's, set for its own constants: lower "
                    "time.cfl (or time.dt) in [case] set, or narrow the bounds of what "
                    "tightens the limit (viscosity, sound speed, velocities, a smaller h)")
    if flags & SKIN:
        tips.append("a fit's run keeps its neighbour blocks (jaxsph run would shorten "
                    "them): set a smaller sph.rebuild_every or a larger sph.skin in "
                    "[case] set")
    if flags & OVERFLOW:
        tips.append("a fit's run keeps the list capacity it starts with (1.5x the initial "
                    "need), and this flow needs more")
    return "; " + "; ".join(tips) if tips else ""
