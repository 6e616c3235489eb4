"""Scene files (TOML): domain, particle blocks, SPH choices, effects, time, output.

``load(path, overrides)`` reads and validates a scene and returns a :class:`Scene` with
the static :class:`~jaxsph.state.Config`, the initial :class:`~jaxsph.state.State`,
the :class:`~jaxsph.state.Params` and the run plan (dt and each criterion's limit,
frames).  Every mistake is a :class:`SceneError` that names the file, the key and the
allowed values.  The format is documented in the README; the sections are

``[scene]`` name, dim, dtype; ``[domain]`` lo, hi, periodic; ``[sph]`` kernel,
smoothing, h_factor, symmetrisation, grad_h, density, pressure_gradient, integrator,
skin, rebuild_every, neighbour_format, layout, tile_slots, h_max_factor,
newton_iterations, dx; ``[eos]`` type and constants; ``[effects]`` gravity, artificial_viscosity,
physical_viscosity, energy, shifting, density_diffusion; ``[[block]]``
particle blocks (fluid or wall: dummy or repulsive); ``[[ghost]]`` mirror walls;
``[repulsion]`` the repulsive wall force's constants; ``[time]`` t_end, dt, cfl,
adapt_dt, output_every, allow_dt_above_limit; ``[guards]`` density_range, max_neighbour_growth;
``[output]`` file.
"""
from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import _toml
from .density import DIFFUSION_FORMS
from .eos import EOS, WEAKLY_COMPRESSIBLE, sound_speed_rule
from .eos import domain_error as eos_domain_error
from .expr import ExpressionError, evaluate
from .kernels import KERNELS
from .smoothing import SYMMETRISATIONS

__all__ = ["SceneError", "Scene", "load", "loads", "parse_override"]

REQUIRED = object()


class SceneError(ValueError):
    """A scene that cannot run: the message names file, key and what is allowed."""

    def __init__(self, message: str, *, file: str | None = None, key: str | None = None):
        self.file, self.key, self.detail = file, key, message
        where = ": ".join(p for p in (file, key) if p)
        super().__init__(f"{where}: {message}" if where else message)


def _suggest(name, choices) -> str:
    choices = [str(c) for c in choices]
    close = [c for c in choices if str(name) and (c.startswith(str(name)) or str(name) in c)]
    # 0.6: 'colour' is not 'lo' (ratio 0.5); 'cubc' is 'cub'ic_spline (a shared start)
    close = close or difflib.get_close_matches(str(name), choices, n=1, cutoff=0.6)
    close = close or [c for c in choices if len(str(name)) >= 3 and c[:3] == str(name)[:3]]
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return f"{hint}; allowed: {', '.join(map(str, choices))}"


INTEGRATOR_NAMES = ("euler", "leapfrog", "predictor_corrector")
DENSITY_NAMES = ("summation", "normalised_summation", "continuity")
PRESSURE_NAMES = ("over_rho_squared", "over_rho_product")
EFFECT_NAMES = ("gravity", "artificial_viscosity", "physical_viscosity", "energy",
                "shifting", "density_diffusion")
KIND_NAMES = {"fluid": 0, "wall": 1}
SHAPES = ("box", "frame", "surface")
#: the sections of a calibration file (inverse.problem), named when one is run as a scene
CALIBRATION_SECTIONS = ("case", "parameters", "reference", "observable", "loss", "optimizer")
SIDE_AXES = {1: {"left": (0, 0), "right": (0, 1)},
             2: {"left": (0, 0), "right": (0, 1), "bottom": (1, 0), "top": (1, 1)},
             3: {"left": (0, 0), "right": (0, 1), "front": (1, 0), "back": (1, 1),
                 "bottom": (2, 0), "top": (2, 1)}}
#: a frame or surface wall's sides when the block names none: the walls and floor of a
#: tank in 2D and 3D, both ends of the tube in 1D
DEFAULT_SIDES = {1: ("left", "right"), 2: ("left", "right", "bottom"),
                 3: ("left", "right", "bottom")}
SECTIONS = ("scene", "domain", "sph", "eos", "effects", "block", "ghost", "repulsion",
            "time", "guards", "output", "resolved")  # [resolved]: written by jaxsph into output files, informative only


class _Table:
    """Typed access to one TOML table, remembering what was read (unknown keys fail)."""

    def __init__(self, data, name, file):
        if not isinstance(data, dict):
            raise SceneError(f"must be a table, got {type(data).__name__}", file=file, key=name)
        self.data, self.name, self.file, self.seen = data, name, file, set()

    def key(self, k):
        return f"{self.name}.{k}" if self.name else k

    def err(self, k, msg):
        return SceneError(msg, file=self.file, key=self.key(k))

    def get(self, k, kind, default=REQUIRED, *, choices=None, positive=False,
            nonneg=False, length=None):
        self.seen.add(k)
        if k not in self.data:
            if default is REQUIRED:
                raise self.err(k, "missing required key")
            return copy.deepcopy(default)
        v = self.data[k]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if float in kinds and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if isinstance(v, bool) and bool not in kinds:
            raise self.err(k, f"expected {_names(kinds)}, got a boolean")
        if not isinstance(v, kinds):
            raise self.err(k, f"expected {_names(kinds)}, got {type(v).__name__} {v!r}")
        if choices is not None and v not in choices:
            raise self.err(k, f"unknown value {v!r}{_suggest(v, choices)}")
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            if positive and not v > 0:
                raise self.err(k, f"must be positive, got {v}")
            if nonneg and v < 0:
                raise self.err(k, f"must be >= 0, got {v}")
            if not math.isfinite(v):
                raise self.err(k, f"must be finite, got {v}")
        if isinstance(v, list):
            if length is not None and len(v) != length:
                raise self.err(k, f"expected {length} values (one per axis), got {len(v)}")
        return v

    def vector(self, k, dim, default=REQUIRED, *, kind=float):
        v = self.get(k, list, default, length=dim)
        out = []
        for i, x in enumerate(v):
            if kind is float and isinstance(x, int) and not isinstance(x, bool):
                x = float(x)
            if not isinstance(x, kind) or isinstance(x, bool) and kind is not bool:
                raise self.err(k, f"entry {i} must be {_names((kind,))}, got {x!r}")
            if kind is float and not math.isfinite(x):
                raise self.err(k, f"entry {i} must be finite, got {x!r}")
            out.append(x)
        return out

    def finish(self):
        unknown = [k for k in self.data if k not in self.seen]
        if unknown:
            k = unknown[0]
            raise self.err(k, f"unknown key{_suggest(k, sorted(self.seen))}")


def _names(kinds):
    n = {float: "a number", int: "an integer", str: "a string", bool: "true or false",
         list: "a list", dict: "a table"}
    return " or ".join(n.get(k, k.__name__) for k in kinds)


@dataclass
class Block:
    name: str
    kind: int
    x: np.ndarray
    dx: float
    rho: np.ndarray
    v: np.ndarray
    p: np.ndarray | None
    u: np.ndarray | None
    model: Any = None  # walls.WallModel for wall blocks
    no_go: list = field(default_factory=list)  # boxes (lo, hi) fluid may not enter
    layers: int | None = None
    hydrostatic: tuple | None = None  # (surface, g, rho0, c0, gamma); None: from [eos]


@dataclass
class Scene:
    """A validated scene, ready to run."""

    path: str
    raw: dict
    cfg: Any
    state: Any
    params: Any
    t_end: float
    t_frame: float
    n_frames: int
    steps_per_frame: int
    dt: float
    limits: dict
    allow_dt_above_limit: bool
    output: str | None
    blocks: list = field(default_factory=list)
    name: str = ""
    max_neighbour_growth: float | None = None  # [guards]; None: the EOS's default
    recipe: Any = None  # jaxsph.initial.Recipe: how the state follows from the constants
    #: (distance, which wall) of the first fluid row from the nearest repulsive wall
    wall_gap: tuple | None = None

    def h_factor_problem(self, h_factor: float) -> str | None:
        """Why this scene cannot run with ``h_factor`` (a sweep member, a fit's start or
        bound), as its file would refuse it, or None: a kernel support within a fluid
        block's dx, a constant h above the h_max of the neighbour cut-off, or (variable
        h) a dummy wall thinner than kappa h."""
        from .simulate import check_h_factor
        kappa = _kernel_kappa(self.cfg.kernel)
        lone = _support_below_spacing(self.blocks, kappa, h_factor, self.cfg.dx,
                                      self.cfg.smoothing)
        if lone:  # (the block and its dx: more than check_h_factor can say)
            return lone
        why = check_h_factor(h_factor, self.cfg)
        if why:
            return why
        thin = _thin_dummy_wall(self.blocks, kappa, self.cfg.h_max, h_factor,
                                self.cfg.smoothing)
        if thin:
            i, b, reach, need = thin
            return (f"h_factor {h_factor:.6g} needs {need} rows of "
                    f"dummy particles in block[{i}] ({b.name!r}) to fill kappa h = "
                    f"{reach:.4g}; it has {b.layers}")
        return None

    @property
    def adapt_dt(self) -> bool:
        """time.adapt_dt (default true, with an automatic dt only): ``jaxsph run`` lowers
        dt to time.cfl x the limit, and runs the frame again, where a frame ends with dt
        above the flow's time-step limit, instead of stopping."""
        return self.auto_cfl is not None and bool(self.raw.get("time", {}).get("adapt_dt",
                                                                               True))

    @property
    def auto_cfl(self) -> float | None:
        """time.cfl where dt is automatic (dt = cfl x the smallest initial limit of
        :attr:`limits`, then lowered to whole steps a frame), else None."""
        t = self.raw.get("time", {})
        return float(t.get("cfl", 1.0)) if t.get("dt", "auto") == "auto" else None

    def value_problem(self, name: str, value: float) -> str | None:
        """Why this scene cannot run with the constant ``name`` at ``value`` (a sweep
        member, a fit's start, bounds or twin), or None: h_factor as its file would refuse
        it (:meth:`h_factor_problem`), or a repulsive wall_r0 beyond kappa h_max, past
        which the neighbour list has no pairs, or past the first fluid row, as the file
        refuses it: the force kicks the row off the wall at the first step.  (That was
        left to the run's guards, which did not report it: a swept r0 of 1.5x the gap
        ran with a kinetic energy 1,100x its neighbour's and no flag.)"""
        if name == "h_factor":
            return self.h_factor_problem(value)
        if name == "wall_r0":
            from .simulate import check_wall_r0
            why = check_wall_r0(value, self.cfg)
            if why is None and self.wall_gap is not None:
                gap, where = self.wall_gap
                if value > gap * (1 + 1e-6):
                    why = (f"wall_r0 = {value:g} reaches past the first fluid row, {gap:g} "
                           f"from {where}: the force would kick it off the wall at the "
                           f"first step; give wall_r0 <= {gap:g}")
            return why
        return None

    def initial_state(self, params=None):
        """The initial state this scene file gives with the constants ``params`` (a
        :class:`~jaxsph.state.Params`, traced or not; default the scene's own): the
        hydrostatic density and mass, a gamma-law block's u from its pressure, and the
        variable h follow c0, rho0, gamma and h_factor (:mod:`jaxsph.initial`)."""
        if params is None or self.recipe is None:
            return self.state
        from .initial import initial_state
        return initial_state(self.current_recipe, params, self.cfg)

    @property
    def current_recipe(self):
        """The recipe around this scene's ``state`` (which a script may have replaced,
        e.g. with a perturbed velocity): the constants' effects are applied to it."""
        if self.recipe is None or self.recipe.state is self.state:
            return self.recipe
        return dataclasses.replace(self.recipe, state=self.state)

    @property
    def n_particles(self) -> int:
        return int(self.state.n)

    @property
    def check_dt(self) -> bool:
        """Whether a run re-checks dt against the current flow's time-step limit after
        every frame (``Simulation(check_dt=...)``), as ``jaxsph run`` does: always,
        unless the file sets ``time.allow_dt_above_limit``."""
        return not self.allow_dt_above_limit

    def resolved(self) -> dict:
        """The scene as run: the file's keys, the [sph] choices (kernel, smoothing, h_factor,
        symmetrisation, grad_h, density, pressure_gradient, integrator, skin,
        rebuild_every, neighbour_format, dx; not layout, tile_slots, h_max_factor or
        newton_iterations, which keep the file's value or their default), c0, the density guard,
        dt and frames, and the resolved sizes, terms and limits (README, HDF5 output)."""
        out = copy.deepcopy(self.raw)
        c = self.cfg
        out.setdefault("sph", {}).update(
            kernel=c.kernel, smoothing=c.smoothing, h_factor=_short(self.params.h_factor),
            symmetrisation=c.symmetrisation, grad_h=c.grad_h, density=c.density,
            pressure_gradient=c.pressure_gradient, integrator=c.integrator,
            skin=c.skin / max(c.h_max, 1e-300), rebuild_every=c.rebuild_every,
            neighbour_format=c.neighbour_format, dx=c.dx)
        if "c0" in EOS_KEYS[c.eos]:  # a gas has none (and would refuse one)
            out.setdefault("eos", {}).update(c0=_short(self.params.c0))
        out.setdefault("guards", {}).update(density_range=list(c.density_range))
        out.setdefault("time", {}).update(dt=self.dt, steps_per_frame=self.steps_per_frame,
                                          n_frames=self.n_frames)
        out["time"].pop("cfl", None)  # folded into dt (and refused beside a numeric dt)
        out["time"].pop("adapt_dt", None)  # (refused beside a numeric dt too)
        out["resolved"] = {"particles": self.n_particles, "h_max": c.h_max,
                           "terms": list(c.effects),
                           "limits": {k: v for k, v in self.limits.items()
                                      if math.isfinite(v)}}
        return out

    def toml(self) -> str:
        return _toml.dumps(self.resolved())


#: the scene key that sets a Params field, for messages (others: the field's name)
_PARAM_KEYS = {"h_factor": "sph.h_factor", "c0": "eos.c0", "rho0": "eos.rho0",
               "gamma": "eos.gamma", "gas_rt_m": "eos.gas_rt_m",
               "mu": "effects.physical_viscosity.mu",
               "alpha": "effects.artificial_viscosity.alpha",
               "beta": "effects.artificial_viscosity.beta", "gravity": "effects.gravity"}


#: what sets each time-step limit (jaxsph.timestep), for messages
_SETS_LIMIT = {"force": "gravity, pressures, viscosity (the accelerations), h",
               "cfl_viscous": "c0, alpha, beta, h",
               "morris": "mu, densities, h"}


def _short(a) -> float:
    """A parameter as the shortest decimal that round-trips in its own precision
    (1.3, not float32's 1.2999999523162842)."""
    return float(np.format_float_positional(np.asarray(a)[()], unique=True, trim="-"))


def parse_override(text: str):
    """'section.key=value' -> (['section', 'key'], value) with value parsed as TOML."""
    if "=" not in text:
        raise SceneError(f"--set expects section.key=value, got {text!r}")
    k, v = text.split("=", 1)
    keys = [p.strip() for p in k.strip().split(".") if p.strip()]
    if not keys:
        raise SceneError(f"--set expects section.key=value, got {text!r}")
    try:
        val = tomllib.loads(f"v = {v.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        val = v.strip()  # a bare word: a string
    return keys, val


#: the value of an override that removes its key (``jaxsph ... --unset section.key``)
UNSET = object()


def parse_unset(text: str):
    """'section.key' -> (['section', 'key'], UNSET): an override that removes the key."""
    keys = [p.strip() for p in text.strip().split(".") if p.strip()]
    if len(keys) < 2 or "=" in text:  # (a lone 'time' or 'block' removed the whole table)
        raise SceneError(f"--unset expects section.key (no value), got {text!r}")
    return keys, UNSET


def _apply_override(raw, keys, val, file):
    """Set ``keys`` (a path of tables, [[block]] entries by index or name) to ``val``
    in the parsed file ``raw``; :data:`UNSET` removes the key instead."""
    d = raw
    for n, k in enumerate(keys[:-1]):
        if isinstance(d, list) and not all(isinstance(b, dict) for b in d):  # a vector
            raise SceneError(f"{keys[n - 1]!r} is a value (a list): set it whole, e.g. "
                             f"{'.'.join(keys[:n])}=[...]", file=file, key=".".join(keys))
        if isinstance(d, list):  # [[block]] tables: by index or by name
            named = [b for b in d if isinstance(b, dict) and b.get("name") == k]
            if len(named) > 1:
                raise SceneError(f"{len(named)} blocks are named {k!r}: use the index",
                                 file=file, key=".".join(keys))
            if named:
                d = named[0]
                continue
            try:
                if int(k) < 0:  # Python's from-the-end indexing is no block number
                    raise IndexError(k)
                d = d[int(k)]
            except (ValueError, IndexError):
                names = [str(b["name"]) for b in d if isinstance(b, dict) and "name" in b]
                have = f"0 to {len(d) - 1}" + (f" or a name: {', '.join(names)}" if names else "")
                what = keys[n - 1]  # 'block' or 'ghost'
                raise SceneError(f"no {what} {k!r} ({what}s: {have})", file=file,
                                 key=".".join(keys)) from None
            continue
        if val is UNSET and k not in d:
            raise SceneError("nothing to unset: the scene has no such key", file=file,
                             key=".".join(keys))
        d = d.setdefault(k, {})
        if not isinstance(d, (dict, list)):
            raise SceneError(f"{k!r} is a value, not a table", file=file,
                             key=".".join(keys))
    if isinstance(d, list) and not all(isinstance(b, dict) for b in d):  # a vector
        raise SceneError(f"{keys[-2]!r} is a value (a list): set it whole, e.g. "
                         f"{'.'.join(keys[:-1])}=[...]", file=file, key=".".join(keys))
    if isinstance(d, list) and (keys[-1].isdigit() or any(
            isinstance(b, dict) and b.get("name") == keys[-1] for b in d)):
        raise SceneError(f"cannot {'unset' if val is UNSET else 'set'} a whole "
                         f"{keys[-2]}", file=file, key=".".join(keys))
    if isinstance(d, list):  # block.dx: which block?
        raise SceneError(f"name the {keys[-2]}: {'.'.join(keys[:-1])}.0.{keys[-1]} (its "
                         f"index) or {'.'.join(keys[:-1])}.NAME.{keys[-1]}", file=file,
                         key=".".join(keys))
    if val is UNSET:
        if keys[-1] not in d:
            raise SceneError("nothing to unset: the scene has no such key", file=file,
                             key=".".join(keys))
        del d[keys[-1]]
        return
    d[keys[-1]] = val


def load(path, overrides=(), *, t_end: float | None = None) -> Scene:
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise SceneError("no such scene file", file=str(path)) from None
    except (OSError, UnicodeDecodeError) as e:
        raise SceneError(f"cannot read scene file: {e}", file=str(path)) from None
    return loads(text, file=str(path), overrides=overrides, t_end=t_end, base=p.parent)


def loads(text: str, *, file: str = "<scene>", overrides=(), t_end=None, base=None) -> Scene:
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"not valid TOML: {e}", file=file) from None
    for ov in overrides:
        keys, val = parse_override(ov) if isinstance(ov, str) else ov
        _apply_override(raw, keys, val, file)
    if t_end is not None:
        raw.setdefault("time", {})["t_end"] = float(t_end)
    return _build(raw, file)


# --------------------------------------------------------------------------------------
def _build(raw: dict, file: str) -> Scene:
    for k in raw:
        if k not in SECTIONS:
            if k in CALIBRATION_SECTIONS:  # `jaxsph run CALIB.toml`
                raise SceneError("unknown section in a scene file: this looks like a "
                                 "calibration file; run it with jaxsph calibrate",
                                 file=file, key=k)
            raise SceneError(f"unknown section{_suggest(k, SECTIONS)}", file=file, key=k)
    sc = _Table(raw.get("scene", {}), "scene", file)
    name = sc.get("name", str, Path(file).stem)
    sc.get("description", str, "")
    dim = sc.get("dim", int, choices=(1, 2, 3))
    dtype = sc.get("dtype", str, "float32", choices=("float32", "float64"))
    sc.finish()

    dom = _Table(raw.get("domain", {}), "domain", file)
    lo = dom.vector("lo", dim)
    hi = dom.vector("hi", dim)
    periodic = dom.vector("periodic", dim, [False] * dim, kind=bool)
    dom.finish()
    for a in range(dim):
        if not hi[a] > lo[a]:
            raise SceneError(f"hi[{a}] = {hi[a]} must exceed lo[{a}] = {lo[a]}",
                             file=file, key="domain.hi")

    eos_t = _Table(raw.get("eos", {}), "eos", file)
    eos_name = eos_t.get("type", str, choices=tuple(EOS))

    blocks_raw = raw.get("block")
    if not blocks_raw:
        raise SceneError("a scene needs at least one [[block]] of particles", file=file,
                         key="block")
    if not isinstance(blocks_raw, list):
        raise SceneError("write particle blocks as [[block]]", file=file, key="block")

    sph = _Table(raw.get("sph", {}), "sph", file)
    kernel = sph.get("kernel", str, "cubic_spline", choices=tuple(KERNELS))
    smoothing = sph.get("smoothing", str, "constant", choices=("constant", "variable"))
    h_factor = sph.get("h_factor", float, DEFAULT_H_FACTOR, positive=True)
    symm = sph.get("symmetrisation", str, "mean", choices=tuple(SYMMETRISATIONS))
    if symm != "mean" and smoothing == "constant":  # one h for all: nothing to symmetrise
        raise sph.err("symmetrisation", f"{symm!r} pairs two smoothing lengths; with "
                                        f"smoothing = 'constant' every pair has one h")
    grad_h = sph.get("grad_h", bool, False)
    density = sph.get("density", str, "summation", choices=DENSITY_NAMES)
    pgrad = sph.get("pressure_gradient", str, "over_rho_squared", choices=PRESSURE_NAMES)
    integrator = sph.get("integrator", str, "euler", choices=INTEGRATOR_NAMES)
    skin_h = sph.get("skin", float, 0.3, nonneg=True)
    rebuild = sph.get("rebuild_every", int, 0, nonneg=True)
    nformat = sph.get("neighbour_format", str, "dense", choices=("sparse", "dense"))
    layout = sph.get("layout", str, "soa", choices=("soa", "aos"))
    tile_slots = sph.get("tile_slots", int, None, nonneg=True)  # None: jaxsph.tiles picks
    h_max_factor = sph.get("h_max_factor", float, default_h_max_factor(smoothing),
                           positive=True)
    newton_given = "newton_iterations" in sph.data
    newton = sph.get("newton_iterations", int, 2, nonneg=True)
    dx_ref = sph.get("dx", float, None, positive=True)
    sph.finish()
    if grad_h and (smoothing != "variable" or density != "summation"):
        # the grad-h Newton solve is rho_i = sum_j m_j W(r_ij, h_i) itself (Price 2012):
        # with another density it would silently replace the one asked for
        raise SceneError("grad-h terms need smoothing = 'variable' and density = "
                         f"'summation' (they solve h and the plain sum together), not "
                         f"{smoothing!r} / {density!r}", file=file, key="sph.grad_h")
    if grad_h and pgrad != "over_rho_squared":
        # the grad-h momentum equation is its own form (Price 2012, eq. 3.12), derived
        # with p/(Omega rho^2): another form would be silently replaced by it
        raise SceneError("grad-h terms have their own pressure gradient, "
                         "p/(Omega rho^2) per particle (Price 2012): drop "
                         f"sph.pressure_gradient = {pgrad!r} or sph.grad_h",
                         file=file, key="sph.pressure_gradient")
    if newton_given and not grad_h:
        raise SceneError("only the grad-h terms iterate (their Newton solve of h and rho); "
                         "without sph.grad_h = true this has no effect: drop it",
                         file=file, key="sph.newton_iterations")

    eff = _Table(raw.get("effects", {}), "effects", file)
    for k in eff.data:
        if k not in EFFECT_NAMES:
            raise SceneError(f"unknown effect{_suggest(k, EFFECT_NAMES)}", file=file,
                             key=f"effects.{k}")
    gravity = eff.vector("gravity", dim, None) if "gravity" in eff.data else None
    if gravity is not None and not any(gravity):  # a compiled term that adds nothing
        raise eff.err("gravity", f"{list(map(float, gravity))} adds no force: drop the key "
                      f"(the step would carry a gravity term that does nothing)")
    av = _effect_table(eff, "artificial_viscosity", file)
    pv = _effect_table(eff, "physical_viscosity", file)
    en = _effect_table(eff, "energy", file)
    sh = _effect_table(eff, "shifting", file)
    shift_form = "lind"
    dd = _effect_table(eff, "density_diffusion", file)
    diffusion_form = "fourtakas"
    eff.finish()

    # ---- particles
    blocks = [_block(b, i, dim, lo, hi, periodic, eos_name, file) for i, b in
              enumerate(blocks_raw)]
    fluid_blocks = [b for b in blocks if b.kind == 0]
    if not fluid_blocks:
        raise SceneError("no fluid block", file=file, key="block")
    if dx_ref is None:
        dx_ref = max(b.dx for b in fluid_blocks)  # coarsest spacing: every particle has neighbours
    ghosts = _ghosts(raw.get("ghost", []), dim, lo, hi, periodic, file)
    x = np.concatenate([b.x for b in blocks])
    _check_particles(x, blocks, dim, lo, hi, periodic, dx_ref, file, ghosts)
    _check_precision(x, blocks, lo, hi, dtype, file)

    # ---- EOS constants
    for k in eos_t.data:
        if k != "type" and k in EOS_KEYS_ALL and k not in EOS_KEYS[eos_name]:
            raise eos_t.err(k, f"EOS {eos_name!r} does not use {k} (it reads "
                               f"{', '.join(sorted(EOS_KEYS[eos_name]))}): it would have "
                               f"no effect")
    prm = {}
    needs_u = EOS[eos_name].needs_energy
    gas = eos_name in ("gamma_law", "ideal_gas")
    prm["rho0"] = eos_t.get("rho0", float, 1.0 if gas else 1000.0, positive=True)
    prm["gamma"] = eos_t.get("gamma", float, 1.4 if needs_u else 7.0, positive=True)
    why = eos_domain_error(eos_name, "gamma", prm["gamma"])
    if why:  # gamma-law: gamma = 1 gives p = 0 and c = 0 whatever u
        raise SceneError(f"{why} with the {eos_name!r} EOS (p = (gamma - 1) rho u)",
                         file=file, key="eos.gamma")
    prm["gas_rt_m"] = eos_t.get("gas_rt_m", float, 1.0, positive=True)
    if eos_name == "tait":
        prm["p_background"] = eos_t.get("p_background", float, 0.0, nonneg=True)
    c0 = eos_t.get("c0", (float, dict), 1.0 if gas else REQUIRED)
    if isinstance(c0, dict):
        c0 = _sound_speed(c0, gravity, blocks, file)
    elif not c0 > 0:
        raise SceneError(f"must be positive, got {c0}", file=file, key="eos.c0")
    prm["c0"] = c0
    eos_t.finish()
    for i, b in enumerate(blocks):
        if b.hydrostatic is not None:
            _hydrostatic_gravity(b.hydrostatic[1], gravity, dim, i, file)
            _hydrostatic(b, i, eos_name, prm, file)
    if needs_u and en is None:
        raise SceneError(f"EOS {eos_name!r} needs the internal energy: add "
                         f"[effects.energy] (form = 'asymmetric' or 'symmetric')",
                         file=file, key="effects.energy")
    if en is not None and not needs_u:
        raise SceneError(f"the energy equation is only used with an EOS that needs internal "
                         f"energy (gamma_law), not {eos_name!r}", file=file, key="effects.energy")
    energy_form = "asymmetric"
    if en is not None:
        energy_form = en.get("form", str, "asymmetric", choices=("asymmetric", "symmetric"))
        en.finish()
    if av is not None:
        prm["alpha"] = av.get("alpha", float, 1.0, nonneg=True)
        prm["beta"] = av.get("beta", float, 1.0, nonneg=True)
        prm["phi_factor"] = av.get("phi_factor", float, 0.1, positive=True)
        av.finish()
    if pv is not None:
        prm["mu"] = pv.get("mu", float, positive=True)
        pv.finish()
    if gravity is not None:
        prm["gravity"] = gravity
    if sh is not None:
        shift_form = sh.get("form", str, "sun", choices=("sun", "lind"))
        prm["shift_A"] = sh.get("A", float, 2.0 if shift_form == "lind" else 0.1,
                                positive=True)
        sh.finish()
    if dd is not None:
        if density != "continuity":
            raise SceneError("density diffusion is a term of the continuity equation: set "
                             "sph.density = 'continuity'", file=file,
                             key="effects.density_diffusion")
        if eos_name not in WEAKLY_COMPRESSIBLE:
            # 2 delta h c0 sum_j ...: c0 is the reference sound speed of a weakly
            # compressible EOS; a gas has none (its c follows rho and u)
            raise SceneError(f"density diffusion (delta-SPH) is for weakly compressible "
                             f"flow: its coefficient uses eos.c0, which EOS {eos_name!r} "
                             f"does not have (use 'tait' or 'linear')", file=file,
                             key="effects.density_diffusion")
        prm["delta"] = dd.get("delta", float, 0.1, positive=True)
        diffusion_form = dd.get("form", str, "fourtakas", choices=DIFFUSION_FORMS)
        dd.finish()
    h0 = h_factor * dx_ref
    h_max = h_max_factor * h0
    if smoothing == "variable":
        # the largest h the initial state needs, times the allowed growth
        m_all = np.concatenate([b.rho * b.dx**dim for b in blocks])
        rho_all = np.concatenate([b.rho for b in blocks])
        h_max = h_max_factor * h_factor * float(np.max((m_all / rho_all) ** (1.0 / dim)))
    # before anything measures distances at kappa h (the repulsive gap below)
    kappa = _kernel_kappa(kernel)
    lone = _support_below_spacing(blocks, kappa, h_factor, dx_ref, smoothing)
    if lone:
        raise SceneError(lone, file=file, key="sph.h_factor")
    rep_blocks = [i for i, b in enumerate(blocks)
                  if b.model is not None and b.model.type == "repulsive"]
    repulsive = bool(rep_blocks) or any(g.repulsive for g in ghosts)
    rep_t = _Table(raw.get("repulsion", {}), "repulsion", file)
    powers = (12, 4)
    wall_gap = None  # (first fluid row's distance from a repulsive wall, which wall)
    if repulsive:
        fl = np.concatenate([b.x for b in fluid_blocks])
        g_h = (float(np.linalg.norm(gravity)) * float(np.ptp(fl[:, -1])) if gravity else 0.0)
        D = rep_t.get("D", (float, str), "auto")
        if D == "auto":
            v0 = _max_speed(fluid_blocks)
            D = max(g_h, v0 * v0)
            if not D > 0:
                raise SceneError("D = 'auto' is g H or v_max^2, and both are zero here: "
                                 "give a number", file=file, key="repulsion.D")
        elif isinstance(D, str) or not D > 0:
            raise SceneError(f"expected a positive number or 'auto', got {D!r}", file=file,
                             key="repulsion.D")
        prm["wall_D"] = D
        # "put the wall line r0 from the first fluid row": a repulsive ghost plane's line
        # is the plane itself, which the first row faces from dx/2 on a lattice
        gaps = [(float(np.min(np.abs(fl[:, g.axis] - g.at))), "a repulsive ghost plane")
                for g in ghosts if g.repulsive]
        # a repulsive wall block's line is its particles: the nearest fluid particle
        # within kappa h_max (the farthest a pair is sure to be in the neighbour list)
        for i in rep_blocks:
            d = _min_distance(fl, blocks[i].x, kappa * h_max,
                              (lo, hi, periodic))
            if d is not None:
                gaps.append((d, f"the particles of block[{i}] ({blocks[i].name!r})"))
        gap, where = min(gaps) if gaps else (None, "")
        wall_gap = (gap, where) if gap is not None else None
        r0 = rep_t.get("r0", float, dx_ref if gap is None else min(dx_ref, gap), positive=True)
        if rep_blocks and r0 > kappa * h_max * (1 + 1e-9):  # (a ghost plane needs no list)
            raise rep_t.err("r0", f"{r0:g} is beyond the kernel support kappa h_max = "
                                  f"{kappa * h_max:.4g}: the neighbour list holds no pair "
                                  f"that far, so the force would stop there, not at r0; "
                                  f"give r0 <= {kappa * h_max:.4g}")
        if gap is not None and r0 > gap * (1 + 1e-6):
            raise rep_t.err("r0", f"{r0:g} reaches past the first fluid row, {gap:g} from "
                                  f"{where}: the force would kick it off the wall at the "
                                  f"first step; give r0 <= {gap:g} (the default is "
                                  f"{min(dx_ref, gap):g})")
        prm["wall_r0"] = r0
        powers = (rep_t.get("p1", int, 12, positive=True), rep_t.get("p2", int, 4, positive=True))
        if not powers[0] > powers[1]:
            raise SceneError(f"p1 = {powers[0]} must exceed p2 = {powers[1]}", file=file,
                             key="repulsion.p1")
    elif rep_t.data:
        raise SceneError("the [repulsion] constants are for repulsive walls (a wall block "
                         "with boundary = 'repulsive', or a [[ghost]] with repulsive = "
                         "true), and this scene has none: drop the table", file=file,
                         key=f"repulsion.{next(iter(rep_t.data))}")
    rep_t.finish()

    effects = []
    if density == "continuity":
        effects.append("continuity")
    effects.append("pressure")
    if av is not None:
        effects.append("artificial_viscosity")
    if pv is not None:
        effects.append("physical_viscosity")
    if gravity is not None:
        effects.append("gravity")
    if en is not None:
        effects.append("energy")
    if repulsive:
        effects.append("wall_repulsion")
    if sh is not None:
        effects.append("shifting")
    if dd is not None:
        effects.append("density_diffusion")

    # ---- time
    tt = _Table(raw.get("time", {}), "time", file)
    t_end = tt.get("t_end", float, positive=True)
    dt_given = tt.get("dt", (float, str), "auto")
    if isinstance(dt_given, str) and dt_given != "auto":
        raise SceneError(f"expected a number or 'auto', got {dt_given!r}", file=file,
                         key="time.dt")
    if isinstance(dt_given, float) and not dt_given > 0:
        raise SceneError(f"must be positive, got {dt_given}", file=file, key="time.dt")
    if "cfl" in tt.data and dt_given != "auto":
        raise tt.err("cfl", f"cfl scales the automatic time step (dt = cfl x the smallest "
                            f"limit); with dt = {dt_given:g} given it has no effect: drop "
                            f"one of the two")
    cfl = tt.get("cfl", float, 1.0, positive=True)
    if "adapt_dt" in tt.data and dt_given != "auto":
        raise tt.err("adapt_dt", f"adapt_dt lowers the automatic time step where the flow's "
                                 f"limit falls below it; with dt = {dt_given:g} given the "
                                 f"run keeps it (and stops where it is above the limit): "
                                 f"drop one of the two")
    tt.get("adapt_dt", bool, True)  # read through Scene.adapt_dt
    out_every = tt.get("output_every", float, t_end / 20.0, positive=True)
    allow = tt.get("allow_dt_above_limit", bool, False)
    if cfl > 1.0 and not allow:  # dt = cfl x the smallest limit: above 1 is above it
        raise tt.err("cfl", f"{cfl:g} would put dt above the time-step limit (dt = cfl x the "
                            f"smallest limit); give cfl <= 1 or set "
                            f"time.allow_dt_above_limit = true")
    tt.get("steps_per_frame", int, 0)  # written by resolved(); recomputed here
    tt.get("n_frames", int, 0)
    tt.finish()
    if out_every > t_end * (1 + 1e-12):
        out_every = t_end
    n_frames = t_end / out_every
    if not n_frames <= MAX_FRAMES:  # each frame is a write and a trip to the host
        raise tt.err("output_every", f"{out_every:g} gives {n_frames:.3g} frames to t_end = "
                                     f"{t_end:g}, more than {MAX_FRAMES:,}: every frame is "
                                     f"written to the output file; raise output_every")
    n_frames = max(1, int(round(n_frames)))
    t_frame = t_end / n_frames

    out_t = _Table(raw.get("output", {}), "output", file)
    output = out_t.get("file", str, None)
    out_t.finish()

    thin = _thin_dummy_wall(blocks, kappa, h_max, h_factor, smoothing)
    if thin:
        i, b, reach, need = thin
        shape_i = blocks_raw[i].get("shape")
        if shape_i == "surface":  # it ran, and the fluid leaked through the one row
            fix = (f"a surface is one row of particles, for repulsive walls; use shape = "
                   f"'frame' with layers = {need} (or boundary = 'repulsive')")
        elif "layers" in blocks_raw[i] or shape_i == "frame":
            fix = f"use layers = {need}"
        else:
            fix = f"make the box {need} rows of dx thick"
        rows, verb = ("1 row", "does") if b.layers == 1 else (f"{b.layers} rows", "do")
        raise SceneError(f"{rows} of dummy particles (depth {b.layers * b.dx:.4g}) {verb} "
                         f"not fill the kernel support kappa h = {reach:.4g}: {fix}",
                         file=file, key=f"block[{i}]" + (
                             ".layers" if "use layers" in fix else
                             ".shape" if shape_i == "surface" else ""))
    if ghosts and grad_h:
        raise SceneError("ghost walls are not implemented with grad-h terms", file=file,
                         key="ghost")
    for a in range(dim):
        if periodic[a] and (hi[a] - lo[a]) < 2.0 * (kappa * h_max + skin_h * h_max):
            raise SceneError(
                f"periodic axis {a} is {hi[a] - lo[a]:.4g} long, shorter than twice the "
                f"kernel support plus skin ({2 * (kappa + skin_h) * h_max:.4g}): enlarge "
                f"the domain, or lower sph.h_factor or the blocks' dx (h_max {h_max:.4g})",
                file=file, key="domain.hi")

    density_range, growth = _density_range(raw, eos_name, prm["rho0"], blocks, file)
    raw_copy = copy.deepcopy(raw)
    scene = _prepare(raw_copy, file, name, dim, dtype, lo, hi, periodic, blocks, dx_ref,
                    h_max, kernel, tuple(effects), density, pgrad, eos_name, smoothing,
                    symm, grad_h, energy_form, integrator, skin_h * h_max, rebuild, nformat,
                    layout, newton, h_factor, prm, t_end, t_frame, n_frames, dt_given, cfl,
                    allow, output, ghosts, powers, shift_form)
    scene.cfg = scene.cfg.replace(density_range=density_range, tile_slots=tile_slots,
                                  diffusion_form=diffusion_form)
    scene.max_neighbour_growth = growth
    scene.wall_gap = wall_gap
    return scene


#: [guards] density_range default, in units of rho0, for the weakly compressible EOSs
DENSITY_RANGE_WCSPH = (0.5, 2.0)


def _density_range(raw, eos_name, rho0, blocks, file):
    """(density range, max_neighbour_growth) from ``[guards]``.

    ``max_neighbour_growth``: how many times its initial need the neighbour list may
    grow before a run stops as clumping (``Simulation(max_neighbour_growth=...)``;
    None: the EOS's default, :data:`jaxsph.simulate.MAX_NEIGHBOUR_GROWTH`).

    ``density_range = [min, max]`` (absolute; ``[]`` for none).  Default:
    [0.5, 2] rho0 for 'tait' and 'linear' (at Mach 0.1 the density varies by ~1%; a
    particle at half or twice rho0 means the run has failed), none for gas EOSs (a
    strong shock compresses 6-fold, a rarefaction approaches vacuum)."""
    g = _Table(raw.get("guards", {}), "guards", file)
    default = ([f * rho0 for f in DENSITY_RANGE_WCSPH] if eos_name in WEAKLY_COMPRESSIBLE
               else [])
    rng = g.get("density_range", list, default)
    growth = g.get("max_neighbour_growth", float, None, positive=True)
    g.finish()
    if growth is not None and not growth >= 1.0:
        raise g.err("max_neighbour_growth", f"{growth:g} is below 1: the list must hold "
                                            f"at least the initial neighbours")
    if not rng:
        return (), growth
    if (len(rng) != 2 or not all(isinstance(r, (int, float)) and not isinstance(r, bool)
                                 for r in rng) or not 0 <= rng[0] < rng[1]):
        raise SceneError(f"expected [min, max] with 0 <= min < max, got {rng!r}", file=file,
                         key="guards.density_range")
    lo, hi = float(rng[0]), float(rng[1])
    for i, b in enumerate(blocks):
        if b.kind == 0 and b.rho.size and (b.rho.min() < lo or b.rho.max() > hi):
            raise SceneError(f"the initial density ({b.rho.min():.5g} .. {b.rho.max():.5g}) "
                             f"is outside guards.density_range [{lo:.5g}, {hi:.5g}]",
                             file=file, key=f"block[{i}]")
    return (lo, hi), growth


def _effect_table(eff, k, file):
    if k not in eff.data:
        return None
    eff.seen.add(k)
    v = eff.data[k]
    if v is True or v == {}:
        return _Table({}, f"effects.{k}", file)
    if v is False:
        return None
    return _Table(v, f"effects.{k}", file)


def _kernel_kappa(kernel: str) -> float:
    from .kernels import get as get_kernel
    return get_kernel(kernel).kappa


def _cell_pairs(a, b, r: float):
    """Yield (i, j) index arrays of the pairs (a_i, b_j) of two point sets (n, d) and
    (m, d) in the same or adjacent cells of size ``r``, one neighbour-cell offset at a
    time: every pair closer than r is among them, and no pair is measured twice."""
    lo = np.minimum(a.min(0), b.min(0))
    ca = np.floor((a - lo) / r).astype(np.int64) + 1
    cb = np.floor((b - lo) / r).astype(np.int64) + 1
    dims = tuple(int(v) for v in np.maximum(ca.max(0), cb.max(0)) + 2)
    kb = np.ravel_multi_index(cb.T, dims)
    order = np.argsort(kb, kind="stable")
    kb = kb[order]
    for off in np.ndindex(*(3,) * a.shape[1]):
        k = np.ravel_multi_index((ca + np.asarray(off) - 1).T, dims)
        s, e = np.searchsorted(kb, k, "left"), np.searchsorted(kb, k, "right")
        n = e - s
        if n.any():
            i = np.repeat(np.arange(len(a)), n)
            yield i, order[np.repeat(s, n) + np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)]


def _min_distance(a, b, r: float, box=None):
    """The smallest distance |a_i - b_j| below ``r`` between two point sets, or None when
    no pair is that close (:func:`_cell_pairs`).  ``box`` = (lo, hi, periodic): on a
    periodic axis the minimum image counts (b's points within r of a face are also
    taken one period over, corners included)."""
    if not len(a) or not len(b):
        return None
    if box is not None:
        lo, hi, periodic = box
        for ax in (k for k, p in enumerate(periodic) if p):
            shift = np.zeros(b.shape[1])
            shift[ax] = hi[ax] - lo[ax]
            b = np.concatenate([b, b[b[:, ax] < lo[ax] + r] + shift,
                                b[b[:, ax] > hi[ax] - r] - shift])
    best = min((float(np.min(np.linalg.norm(a[i] - b[j], axis=1)))
                for i, j in _cell_pairs(a, b, r)), default=np.inf)
    return best if best < r else None


def _max_speed(blocks) -> float:
    """max_i |v_i| over the blocks' particles."""
    return max(float(np.linalg.norm(b.v, axis=-1).max()) for b in blocks)


def _sound_speed(spec, gravity, blocks, file):
    t = _Table(spec, "eos.c0", file)
    rule = t.get("rule", str, choices=("velocity", "depth"))
    factor = t.get("factor", float, 10.0, positive=True)
    fluid = [b for b in blocks if b.kind == 0]
    if rule == "depth":
        if gravity is None:
            raise SceneError("rule 'depth' needs [effects] gravity", file=file, key="eos.c0")
        g = float(np.linalg.norm(gravity))
        ys = np.concatenate([b.x[:, -1] for b in fluid])
        # the column's height: particle centres span depth - dx
        dxs = min(b.dx for b in fluid)
        depth = t.get("depth", float, float(ys.max() - ys.min()) + dxs, positive=True)
        t.finish()
        return sound_speed_rule("depth", g=g, depth=depth, factor=factor)
    # the largest initial speed |v_i| (not a velocity component)
    given = "v_max" in t.data
    vmax = t.get("v_max", float, _max_speed(fluid), nonneg=True)
    t.finish()
    if not vmax > 0:
        why = "" if given else " (the initial velocity is zero: give v_max)"
        raise SceneError(f"rule 'velocity' needs v_max > 0{why}", file=file,
                         key="eos.c0.v_max")
    return sound_speed_rule("velocity", v_max=vmax, factor=factor)


#: the most particles one block may hold (and cells the neighbour search may have):
#: beyond it a typo in dx or h (1e-6 for 1e-2) would exhaust the memory, not run
MAX_PARTICLES = 10**8
MAX_CELLS = 10**8
#: ``sph.h_factor`` when not given (h = 1.3 dx)
DEFAULT_H_FACTOR = 1.3


def default_h_max_factor(smoothing: str) -> float:
    """``sph.h_max_factor`` when not given: 1 for constant h, 1.5 (room for h to grow)
    for variable h."""
    return 1.0 if smoothing == "constant" else 1.5


def _sides(t, dim) -> list:
    """A frame or surface wall's ``sides`` (default :data:`DEFAULT_SIDES`), not empty."""
    sides = t.get("sides", list, list(DEFAULT_SIDES[dim]))
    if not sides:
        raise t.err("sides", "no sides: the wall would have no particles")
    twice = [sd for sd in sides if sides.count(sd) > 1]
    if twice:  # a typo for another side, most often: that side would have no wall
        raise t.err("sides", f"side {twice[0]!r} is given twice")
    return sides


def _lattice(lo, hi, dx):
    counts = [(b - a) / dx for a, b in zip(lo, hi)]
    if float(np.prod(counts)) > MAX_PARTICLES:
        raise ValueError(f"{float(np.prod(counts)):.3g} particles, more than {MAX_PARTICLES:.0e}")
    axes = []
    for a, b in zip(lo, hi):
        n = int(round((b - a) / dx))
        if n < 1 or abs(n * dx - (b - a)) > 1e-6 * max(dx, abs(b - a)):
            return None
        axes.append(a + (np.arange(n) + 0.5) * dx)
    grids = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.ravel() for g in grids], axis=1)


def _field(t, k, coords, n, default, file, *, positive=False, dim=None):
    if k not in t.data:
        t.seen.add(k)
        if default is None:
            return None
        return np.broadcast_to(np.asarray(default, float), (n,) if dim is None else (n, dim)).copy()
    v = t.data[k]
    t.seen.add(k)
    def one(item, key):
        if isinstance(item, bool):
            raise SceneError(f"expected a number or an expression, got {item!r}", file=file, key=key)
        if isinstance(item, (int, float)):
            return np.full(n, float(item))
        if isinstance(item, str):
            try:
                return evaluate(item, coords)
            except ExpressionError as e:
                raise SceneError(str(e), file=file, key=key) from None
        raise SceneError(f"expected a number or an expression, got {item!r}", file=file, key=key)
    key = t.key(k)
    if dim is None:
        out = one(v, key)
    else:
        if not isinstance(v, list) or len(v) != dim:
            raise SceneError(f"expected {dim} values (one per axis)", file=file, key=key)
        out = np.stack([one(item, key) for item in v], axis=1)
    if not np.all(np.isfinite(out)):
        raise SceneError("evaluates to non-finite values", file=file, key=key)
    if positive and not np.all(out > 0):
        raise SceneError(f"must be positive (min {out.min():.4g})", file=file, key=key)
    return out


def _block(b, i, dim, lo, hi, periodic, eos_name, file):
    t = _Table(b, f"block[{i}]", file)
    name = t.get("name", str, f"block{i}")
    kind = KIND_NAMES[t.get("kind", str, "fluid", choices=tuple(KIND_NAMES))]
    shape = t.get("shape", str, "box", choices=SHAPES)
    model = None
    if kind != 0:
        from .walls import WALL_PRESSURES, WALL_TYPES, WALL_VELOCITIES, WALL_VOLUMES, WallModel
        btype = t.get("boundary", str, "dummy", choices=WALL_TYPES)
        wp = t.get("wall_pressure", str, "evolved", choices=WALL_PRESSURES)
        wv = t.get("wall_velocity", str, "zero", choices=WALL_VELOCITIES)
        wvol = t.get("wall_volume", str, "mass", choices=WALL_VOLUMES)
        if btype == "repulsive" and (wp != "evolved" or wv != "zero"):
            raise t.err("boundary", "wall_pressure and wall_velocity are for dummy walls; "
                        "repulsive boundary particles take no part in the SPH sums")
        if wvol != "mass" and wp != "adami":
            raise t.err("wall_volume", "is for dummy walls with wall_pressure = 'adami' "
                        "(an evolved wall's density follows its own mass)")
        model = WallModel(btype, wp, wv, volume=wvol)
    else:
        for k in ("boundary", "wall_pressure", "wall_velocity", "wall_volume"):
            if k in t.data:
                raise t.err(k, "only wall blocks (kind = 'wall') have a boundary model")
    if shape != "box" and kind == 0:
        raise t.err("shape", f"shape {shape!r} is for wall blocks; fluid blocks are boxes")
    no_go, layers = [], None
    dx = t.get("dx", float, positive=True)
    blo = t.vector("lo", dim)
    bhi = t.vector("hi", dim)
    for a in range(dim):
        if not bhi[a] > blo[a]:
            raise t.err("hi", f"hi[{a}] = {bhi[a]} must exceed lo[{a}] = {blo[a]}")
    if shape != "frame" and "layers" in t.data:  # said "unknown key" on a fluid block
        raise t.err("layers", f"layers are for shape = 'frame' walls (rows of dummy "
                    f"particles around lo..hi); this block is a {shape!r}"
                    + (" of fluid" if kind == 0 else ""))
    if shape == "box" and "sides" in t.data:
        raise t.err("sides", "sides are for shape = 'frame' or 'surface' (particles "
                    "around or on the box); a 'box' wall fills lo..hi")
    if shape == "box":
        try:
            x = _lattice(blo, bhi, dx)
        except ValueError as e:
            raise t.err("dx", f"the box {blo}..{bhi} at dx = {dx} would hold {e}") from None
        if x is None:
            raise t.err("dx", f"the box {blo}..{bhi} is not a whole number of spacings dx = {dx}")
        no_go = [(tuple(blo), tuple(bhi))] if kind != 0 else []
    elif shape == "surface":  # particles on the sides of the box (repulsive wall lines)
        sides = _sides(t, dim)
        names = list(SIDE_AXES[dim])
        for sd in sides:
            if sd not in names:
                raise t.err("sides", f"unknown side {sd!r}{_suggest(sd, names)}")
        pts = []
        counts = [np.prod([(bhi[b_] - blo[b_]) / dx + 1 for b_ in range(dim) if b_ != a])
                  for a, _ in (SIDE_AXES[dim][sd] for sd in sides)]
        if float(np.sum(counts)) > MAX_PARTICLES:
            raise t.err("dx", f"the surface of {blo}..{bhi} at dx = {dx} would hold "
                        f"{float(np.sum(counts)):.3g} particles, more than {MAX_PARTICLES:.0e}")
        for sd in sides:
            a, hi_side = SIDE_AXES[dim][sd]
            axes = []
            for b_ in range(dim):
                if b_ == a:
                    axes.append(np.array([bhi[a] if hi_side else blo[a]]))
                else:
                    n_ = int(round((bhi[b_] - blo[b_]) / dx))
                    if n_ < 1 or abs(n_ * dx - (bhi[b_] - blo[b_])) > 1e-6 * dx:
                        raise t.err("dx", f"the side {sd!r} is not a whole number of dx = {dx}")
                    axes.append(blo[b_] + np.arange(n_ + 1) * dx)
            g_ = np.meshgrid(*axes, indexing="ij")
            pts.append(np.stack([c.ravel() for c in g_], axis=1))
            box_lo = [-np.inf if (b_ == a and not hi_side) else
                      (bhi[a] if b_ == a else blo[b_]) for b_ in range(dim)]
            box_hi = [np.inf if (b_ == a and hi_side) else
                      (blo[a] if b_ == a else bhi[b_]) for b_ in range(dim)]
            no_go.append((tuple(box_lo), tuple(box_hi)))
        x = np.concatenate(pts)
        _, keep = np.unique(np.round(x / (1e-6 * dx)).astype(np.int64), axis=0, return_index=True)
        x = x[np.sort(keep)]
    else:  # frame: `layers` rows of particles outside the box lo..hi on the given sides
        layers = t.get("layers", int, 3, positive=True)
        shape_layers = layers
        sides = _sides(t, dim)
        names = {1: ["left", "right"], 2: ["left", "right", "bottom", "top"],
                 3: ["left", "right", "front", "back", "bottom", "top"]}[dim]
        for s in sides:
            if s not in names:
                raise t.err("sides", f"unknown side {s!r}{_suggest(s, names)}")
        olo = [a - layers * dx for a in blo]
        ohi = [a + layers * dx for a in bhi]
        try:  # the frame is cut from the lattice of the box it surrounds, layers included
            x = _lattice(olo, ohi, dx)
        except ValueError as e:
            thick = layers * dx > max(b - a for a, b in zip(blo, bhi))  # layers the cause
            raise t.err("layers" if thick else "dx",
                        f"the frame around {blo}..{bhi} ({layers} layers at dx = {dx}) is "
                        f"cut from a lattice of {e}") from None
        if x is None:
            raise t.err("dx", f"the frame around {blo}..{bhi} is not a whole number of dx = {dx}")
        axis_of = {1: {"left": (0, 0), "right": (0, 1)},
                   2: {"left": (0, 0), "right": (0, 1), "bottom": (1, 0), "top": (1, 1)},
                   3: {"left": (0, 0), "right": (0, 1), "front": (1, 0), "back": (1, 1),
                       "bottom": (2, 0), "top": (2, 1)}}[dim]
        inside = np.all((x > np.array(blo)) & (x < np.array(bhi)), axis=1)
        keep = np.zeros(len(x), bool)
        for s in sides:
            a, hi_side = axis_of[s]
            keep |= (x[:, a] > bhi[a]) if hi_side else (x[:, a] < blo[a])
        # a side's rows only span the box's extent on the other axes, plus the corners
        # shared with another selected side
        ok = np.ones(len(x), bool)
        for a in range(dim):
            below, above = x[:, a] < blo[a], x[:, a] > bhi[a]
            sel_lo = any(axis_of[s] == (a, 0) for s in sides)
            sel_hi = any(axis_of[s] == (a, 1) for s in sides)
            if not sel_lo:
                ok &= ~below
            if not sel_hi:
                ok &= ~above
        x = x[keep & ok & ~inside]
        for sd in sides:
            a, hi_side = axis_of[sd]
            box_lo = [(bhi[a] if hi_side else olo[a]) if b_ == a else
                      (olo[b_] if any(axis_of[q] == (b_, 0) for q in sides) else blo[b_])
                      for b_ in range(dim)]
            box_hi = [(ohi[a] if hi_side else blo[a]) if b_ == a else
                      (ohi[b_] if any(axis_of[q] == (b_, 1) for q in sides) else bhi[b_])
                      for b_ in range(dim)]
            no_go.append((tuple(box_lo), tuple(box_hi)))
    if shape != "surface":
        # a crossing is a fluid particle past the centres of a wall's first row of particles
        no_go = [(tuple(q + 0.5 * dx for q in lo_), tuple(q - 0.5 * dx for q in hi_))
                 for lo_, hi_ in no_go]
    n = len(x)
    coords = {c: x[:, a] for a, c in enumerate("xyz"[:dim])}
    rho = _field(t, "density", coords, n, None, file, positive=True)
    p = _field(t, "pressure", coords, n, None, file)
    u = _field(t, "energy", coords, n, None, file, positive=False)
    v = _field(t, "velocity", coords, n, [0.0] * dim, file, dim=dim)
    hydro = t.get("hydrostatic", dict, None)
    t.finish()
    if hydro is not None:
        if rho is not None:  # the hydrostatic profile would silently replace it
            raise t.err("hydrostatic", "give either density or hydrostatic, not both")
        ht = _Table(hydro, f"block[{i}].hydrostatic", file)
        surface = ht.get("surface", float)
        g = ht.get("g", float, positive=True)
        rho0 = ht.get("rho0", float, None, positive=True)
        c0 = ht.get("c0", float, None, positive=True)
        gam = ht.get("gamma", float, None, positive=True)
        ht.finish()
        if len(x) and surface < float(np.min(x[:, -1])):  # p = 0 everywhere: rho0, no balance
            raise ht.err("surface", f"{surface:g} is below the block's lowest particle "
                                    f"({float(np.min(x[:, -1])):.4g}): no particle is under "
                                    f"it, so the density would be rho0 everywhere")
        hydro = (surface, g, rho0, c0, gam)
        rho = np.full(len(x), np.nan)  # filled in by _hydrostatic once the EOS is known
    if rho is None and model is not None and model.type == "repulsive":
        rho = np.ones(n)  # boundary particles take no part in the SPH sums
    if rho is None:
        raise t.err("density", "missing required key (a number, an expression, or "
                    "[block.hydrostatic])")
    if u is not None and p is not None:
        raise t.err("energy", "give either pressure or energy, not both")
    if model is not None:
        model = dataclasses.replace(model, name=name)
    if shape == "frame":
        rows = shape_layers
    elif shape == "surface":  # one row (a dummy surface is refused as too thin)
        rows = 1
    elif shape == "box" and kind != 0:  # rows across the box's thinnest axis
        rows = int(round(min(b_ - a_ for a_, b_ in zip(blo, bhi)) / dx))
    else:
        rows = None
    return Block(name, kind, x, dx, rho, v, p, u, model, no_go, rows, hydro)


def _thin_dummy_wall(blocks, kappa, h_max, h_factor, smoothing):
    """(index, block, kappa h, rows needed) of the first dummy wall thinner than the
    kernel support it must fill, or None: kappa h_max (constant h), or kappa times the
    initial h of its own spacing, h_factor dx (variable h; the flow may raise it later)."""
    for i, b in enumerate(blocks):
        reach = kappa * (h_max if smoothing == "constant" else h_factor * b.dx)
        if (b.layers is not None and b.model.type == "dummy"
                and b.layers * b.dx < reach * (1 - 1e-9)):
            return i, b, reach, math.ceil(reach / b.dx - 1e-9)
    return None


def _support_below_spacing(blocks, kappa, h_factor, dx_ref, smoothing):
    """Why the kernel support kappa h cannot reach a fluid block's nearest lattice
    neighbours (dx away, where W = 0), or None.  Every SPH sum would hold only each
    particle itself: the density stays put and no force acts (h_factor 0.3 with the cubic
    spline ran 0.05 s of the tensile-instability scene at rho 0.98 everywhere, exit 0)."""
    for i, b in enumerate(blocks):
        h = h_factor * (dx_ref if smoothing == "constant" else b.dx)
        if b.kind == 0 and kappa * h <= b.dx * (1 + 1e-9):
            return (f"h_factor {h_factor:.6g} gives a kernel support kappa h = "
                    f"{kappa * h:.4g}, no more than block[{i}]'s spacing dx = {b.dx:.4g}: "
                    f"no particle would reach a neighbour, so every SPH sum would hold the "
                    f"particle alone; take h_factor well above 1/kappa = {1 / kappa:.3g} "
                    f"(1.2 to 1.5 is usual)")
    return None


def _cells_for_walls(cfg, x, kind):
    """``cfg`` with its neighbour cells widened (``cells_lo``/``cells_hi``) to hold the
    fixed wall particles that stand more than one cut-off outside the domain on a free
    axis (a thick frame, a wall block beyond [domain]), with half a cut-off to spare.
    jax-md folds a position outside the cell box onto the cells across it: the pairs
    stay right, but those cells fill up and every particle's candidates with them
    (``layers = 100`` on the 2D dam break: 42,800 particles, 9 GB and 50 s to allocate
    the list, against 0.6 GB and 6.5 s in a domain that holds the wall)."""
    from .neighbours import cell_box, cell_origin, cutoff
    walls = x[np.asarray(kind) != 0]
    if cfg.dim == 1 or not len(walls):
        return cfg  # 1D: all pairs, nothing folds
    rc = cutoff(cfg)
    lo = cell_origin(cfg)
    hi = lo + cell_box(cfg)
    free = ~np.asarray(cfg.periodic)
    w_lo, w_hi = walls.min(0), walls.max(0)
    if not np.any(free & ((w_lo < lo) | (w_hi >= hi))):
        return cfg
    c_lo = np.where(free, np.minimum(lo, w_lo - 0.5 * rc), lo)
    c_hi = np.where(free, np.maximum(hi, w_hi + 0.5 * rc), hi)
    return cfg.replace(cells_lo=tuple(float(v) for v in c_lo),
                       cells_hi=tuple(float(v) for v in c_hi))


def _hydrostatic_gravity(g, gravity, dim, i, file):
    """The profile p = rho0 g (surface - y) balances [effects] gravity = (0, .., -g) only:
    another gravity (or none) would start the block out of balance, silently."""
    want = [0.0] * (dim - 1) + [-g]
    if gravity is None or not np.allclose(gravity, want, rtol=1e-9, atol=1e-12 * g):
        have = "no gravity" if gravity is None else f"gravity {list(map(float, gravity))}"
        raise SceneError(f"the profile is in balance with gravity {want} (g = {g:g} down the "
                         f"last axis), but [effects] has {have}", file=file,
                         key=f"block[{i}].hydrostatic.g")


def _hydrostatic(b, i, eos_name, prm, file):
    """rho of a block in hydrostatic balance, dp/dy = -rho g with the Tait EOS:
    rho0 [1 + (gamma - 1) g (surface - y) / c0^2]^(1/(gamma - 1))
    (:func:`jaxsph.exact.hydrostatic_density_tait`; rho0, c0 and gamma default to the
    scene's [eos])."""
    if eos_name != "tait":
        raise SceneError("a hydrostatic block needs the Tait EOS", file=file,
                         key=f"block[{i}].hydrostatic")
    surface, g, rho0, c0, gam = b.hydrostatic
    rho0 = prm["rho0"] if rho0 is None else rho0
    c0 = prm["c0"] if c0 is None else c0
    gam = prm["gamma"] if gam is None else gam
    from .exact import hydrostatic_density_tait
    b.rho = hydrostatic_density_tait(b.x[:, -1], surface, rho0, g, c0, gam)


def _ghosts(raw, dim, lo, hi, periodic, file):
    """[[ghost]] tables -> walls.Ghost planes at the domain's sides (or ``at``)."""
    from .walls import SLIPS, Ghost
    if isinstance(raw, dict) or not isinstance(raw, list):
        raise SceneError("write ghost walls as [[ghost]]", file=file, key="ghost")
    out = []
    for i, g in enumerate(raw):
        t = _Table(g, f"ghost[{i}]", file)
        names = list(SIDE_AXES[dim])
        side = t.get("side", str, choices=tuple(names))
        a, hi_side = SIDE_AXES[dim][side]
        if periodic[a]:
            raise t.err("side", f"axis {a} is periodic: a wall cannot stand across it")
        at = t.get("at", float, hi[a] if hi_side else lo[a])
        slip = t.get("slip", str, "no_slip", choices=SLIPS)
        vel = t.vector("velocity", dim, [0.0] * dim)
        if vel[a] != 0.0:
            raise t.err("velocity", "a ghost wall moves only along itself (normal "
                        "component must be 0)")
        if slip == "free_slip" and any(vel):
            raise t.err("velocity", "a free-slip wall exerts no tangential stress, so its "
                        "velocity has no effect (its images keep the fluid's tangential "
                        "velocity): use slip = 'no_slip' for a moving wall, or drop velocity")
        rep_ = t.get("repulsive", bool, False)
        t.finish()
        for j, o in enumerate(out):  # a second plane on one side mirrors the fluid twice
            if o.axis == a and o.side == (-1 if hi_side else 1):
                raise t.err("side", f"ghost[{j}] already stands on the {side} side: one "
                            f"ghost plane per side (two would count the images twice)")
        out.append(Ghost(a, float(at), -1 if hi_side else 1, slip,
                         tuple(float(c) for c in vel), rep_, side))
    return tuple(out)


def _ghost_no_go(g, dim):
    lo = [-np.inf] * dim
    hi = [np.inf] * dim
    if g.side > 0:
        hi[g.axis] = g.at
    else:
        lo[g.axis] = g.at
    return (tuple(lo), tuple(hi))


#: the [eos] constants each EOS reads (rho0 also sets the weakly compressible EOSs'
#: density guard); any other one given is refused as having no effect
EOS_KEYS = {"tait": {"rho0", "c0", "gamma", "p_background"}, "linear": {"rho0", "c0"},
            "gamma_law": {"gamma"}, "ideal_gas": {"rho0", "gas_rt_m"}}
EOS_KEYS_ALL = set().union(*EOS_KEYS.values())

#: the most steps a run may take (its step counter is an int32)
MAX_STEPS = 2**31 - 1

#: frames a scene may write (t_end / output_every); more is a typo for a larger interval
#: (output_every = 1e-9 gave 10 million frames, each one a write and a trip to the host)
MAX_FRAMES = 1_000_000

#: the coarsest position resolution (ulp at the domain's largest |coordinate|) a scene
#: may have, as a fraction of its finest particle spacing
RESOLUTION = 0.01


def _check_precision(x, blocks, lo, hi, dtype, file):
    """Refuse coordinates the dtype cannot resolve: at |x| = 1e6 a float32 ulp is 0.06,
    so a lattice of dx = 0.05 there collapses onto 289 places for 400 particles, and
    each step's displacement (a few percent of dx) is rounded away.  The limit is one
    ulp <= RESOLUTION x the finest dx (float32: |x| up to 84,000 to 168,000 dx, as the
    spacing steps by powers of two)."""
    dx_min = min(b.dx for b in blocks)
    big = float(max(np.max(np.abs(lo)), np.max(np.abs(hi)), np.max(np.abs(x))))
    ulp = float(np.spacing(np.asarray(big, dtype)))
    if ulp > RESOLUTION * dx_min:
        raise SceneError(
            f"coordinates up to {big:.6g} are resolved to {ulp:.3g} in {dtype}, more than "
            f"{RESOLUTION:g} of the finest particle spacing {dx_min:.6g}: positions and "
            f"each step's displacement would be rounded away; move the origin into the "
            f"domain (e.g. lo = 0) or set scene.dtype = 'float64'", file=file, key="domain")


def _check_particles(x, blocks, dim, lo, hi, periodic, dx_ref, file, ghosts=()):
    lo_a, hi_a = np.array(lo), np.array(hi)
    boxes = [bx for b in blocks for bx in b.no_go] + [_ghost_no_go(g, dim) for g in ghosts]
    for i, b in enumerate(blocks):
        if b.kind != 0:
            continue
        for blo_, bhi_ in boxes:
            inside = np.all((b.x > np.array(blo_)) & (b.x < np.array(bhi_)), axis=1)
            if inside.any():
                k = int(np.flatnonzero(inside)[0])
                raise SceneError(f"{int(inside.sum())} fluid particle(s) inside a wall, first "
                                 f"at {np.array2string(b.x[k], precision=5)}", file=file,
                                 key=f"block[{i}]")
    for i, b in enumerate(blocks):  # on a ghost plane, a particle would be its own image
        if b.kind != 0:
            continue
        for j, g in enumerate(ghosts):
            on = np.abs(b.x[:, g.axis] - g.at) <= 1e-6 * b.dx
            if on.any():
                k = int(np.flatnonzero(on)[0])
                raise SceneError(f"{int(on.sum())} fluid particle(s) on the plane of "
                                 f"ghost[{j}], first at {np.array2string(b.x[k], precision=5)}"
                                 f": put the plane half a spacing beyond the fluid's last "
                                 f"row", file=file, key=f"block[{i}]")
    per = np.asarray(periodic, bool)
    for i, b in enumerate(blocks):
        # fluid must start inside the domain; a wall may lie beyond it, but not across a
        # periodic axis, which would wrap it into [lo, hi), onto the fluid
        beyond = (b.x < lo_a - 1e-12) | (b.x > hi_a + 1e-12)
        out = np.any(beyond if b.kind == 0 else beyond & per, axis=1)
        if not out.any():
            continue
        k = int(np.flatnonzero(out)[0])
        first = np.array2string(b.x[k], precision=5)
        if b.kind == 0:
            raise SceneError(f"{int(out.sum())} particle(s) outside the domain, first at "
                             f"{first}", file=file, key=f"block[{i}]")
        a = int(np.flatnonzero(beyond[k] & per)[0])
        raise SceneError(f"{int(out.sum())} wall particle(s) beyond the domain on periodic "
                         f"axis {a}, first at {first}: the axis would wrap them into the "
                         f"fluid (a wall cannot stand across a periodic axis; drop its sides "
                         f"on that axis)", file=file, key=f"block[{i}]")
    # coincident particles (sort on a rounded key: exact duplicates within 1e-9 dx)
    key = np.round(x / (1e-6 * dx_ref)).astype(np.int64)
    _, idx, counts = np.unique(key, axis=0, return_index=True, return_counts=True)
    if np.any(counts > 1):
        k = idx[np.flatnonzero(counts > 1)[0]]
        raise SceneError(f"two particles at the same place {np.array2string(x[k], precision=5)} "
                         f"(overlapping blocks?)", file=file, key="block")
    hit = _overlapping_fluid(blocks, dim)
    if hit:
        a, b, where, r = hit
        raise SceneError(f"fluid blocks {a} and {b} overlap: particles closer than half the "
                         f"finest fluid spacing ({r:.4g}) near {np.array2string(where, precision=5)}"
                         f" (the overlap would hold twice the mass)", file=file,
                         key=f"block[{b}]")


def _overlapping_fluid(blocks, dim):
    """(block a, block b, position, r) for the first two particles of different fluid
    blocks closer than r = half the finest fluid dx, or None.  Blocks that only touch are
    (dx_a + dx_b)/2 apart; overlapping lattices come closer (:func:`_cell_pairs`)."""
    fl = [(i, b) for i, b in enumerate(blocks) if b.kind == 0]
    if len(fl) < 2:
        return None
    x = np.concatenate([b.x for _, b in fl])
    bid = np.concatenate([np.full(len(b.x), i) for i, b in fl])
    r = 0.5 * min(b.dx for _, b in fl)
    for q, j in _cell_pairs(x, x, r):
        close = (bid[q] != bid[j]) & (np.linalg.norm(x[q] - x[j], axis=1) < r)
        if close.any():
            k, m = q[close][0], j[close][0]
            return (int(min(bid[k], bid[m])), int(max(bid[k], bid[m])), x[k], r)
    return None


def _prepare(raw, file, name, dim, dtype, lo, hi, periodic, blocks, dx_ref, h_max, kernel,
             effects, density, pgrad, eos_name, smoothing, symm, grad_h, energy_form,
             integrator, skin, rebuild, nformat, layout, newton, h_factor, prm, t_end,
             t_frame, n_frames, dt_given, cfl, allow, output, ghosts=(), powers=(12, 4),
             shift_form="lind") -> Scene:
    """Build State/Params/Config (imports JAX), evaluate the time-step limits."""
    import jax
    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from . import eos as eos_mod, neighbours, timestep
    from .simulate import initial_carry, plan_steps
    from .state import Config, Params, State, beyond_dtype

    f = jnp.float64 if dtype == "float64" else jnp.float32
    x = np.concatenate([b.x for b in blocks])
    v = np.concatenate([b.v for b in blocks])
    rho = np.concatenate([b.rho for b in blocks])
    m = np.concatenate([b.rho * b.dx**dim for b in blocks])
    # one kind code per distinct wall model: kind = 1 + index into cfg.walls
    models, codes = [], []
    for b in blocks:
        if b.model is None:
            codes.append(0)
            continue
        key = dataclasses.replace(b.model, name="")
        found = [k for k, mo in enumerate(models) if dataclasses.replace(mo, name="") == key]
        if found:
            k = found[0]
            models[k] = dataclasses.replace(models[k], name=models[k].name + "+" + b.model.name)
        else:
            models.append(b.model)
            k = len(models) - 1
        codes.append(k + 1)
    kind = np.concatenate([np.full(len(b.x), c, np.int32) for b, c in zip(blocks, codes)])
    has_walls = bool(np.any(kind != 0))
    no_go = tuple(bx for b in blocks for bx in b.no_go) + tuple(_ghost_no_go(g, dim)
                                                              for g in ghosts)
    for pname, val in {"h_factor": h_factor, **prm}.items():  # (not `name`: the scene's)
        # c0 = 1e39 is inf in float32 (and mu = 1e300 in any), 1e-50 is 0
        why = beyond_dtype(val, f, constant=True)
        if why:
            raise SceneError(f"{pname} = {why}; " + ("set scene.dtype = 'float64' or rescale"
                                                     if dtype == "float32" else "rescale"),
                             file=file, key=_PARAM_KEYS.get(pname, pname))
    params = Params.create(dim, f, h_factor=h_factor, **prm)
    eos = eos_mod.get(eos_name)
    u = None
    if not eos.needs_energy:
        for i, b in enumerate(blocks):
            for key, val in (("pressure", b.p), ("energy", b.u)):
                if val is not None:  # p follows from rho here; nothing would read it
                    raise SceneError(f"EOS {eos_name!r} has no internal energy and sets p "
                                     f"from the density: give the block's density (or "
                                     f"hydrostatic) instead", file=file,
                                     key=f"block[{i}].{key}")
    if eos.needs_energy:
        us = []
        for b in blocks:
            if b.u is not None:
                us.append(b.u)
            elif b.p is not None:
                us.append(b.p / ((float(params.gamma) - 1.0) * b.rho))
            else:
                raise SceneError(f"EOS {eos_name!r} needs 'pressure' or 'energy' in every "
                                 f"block", file=file, key=f"block[{blocks.index(b)}]")
        for i, (b, ub) in enumerate(zip(blocks, us)):
            if np.any(ub < 0):
                src = "energy" if b.u is not None else "pressure"
                raise SceneError(f"gives a negative internal energy (min {ub.min():.4g}); "
                                 f"u must be >= 0", file=file, key=f"block[{i}].{src}")
        u = np.concatenate(us)
    hvals = None
    if smoothing == "variable":
        hvals = h_factor * (m / rho) ** (1.0 / dim)
    for what, a in (("velocity", v), ("density", rho), ("mass", m), ("energy", u)):
        why = None if a is None else beyond_dtype(a, f)
        if why:
            raise SceneError(f"initial {what} up to {why}; set scene.dtype = 'float64' or "
                             f"rescale", file=file, key="block")
    state = State(x=jnp.asarray(x, f), v=jnp.asarray(v, f), rho=jnp.asarray(rho, f),
                  m=jnp.asarray(m, f), kind=jnp.asarray(kind),
                  u=None if u is None else jnp.asarray(u, f),
                  h=None if hvals is None else jnp.asarray(hvals, f))
    cfg = Config(dim=dim, lo=tuple(lo), hi=tuple(hi), periodic=tuple(periodic), dx=dx_ref,
                 h_max=h_max, kernel=kernel, effects=effects, density=density,
                 pressure_gradient=pgrad, eos=eos_name, smoothing=smoothing,
                 symmetrisation=symm, grad_h=grad_h, energy_form=energy_form,
                 integrator=integrator, skin=skin, rebuild_every=max(rebuild, 1),
                 neighbour_format=nformat, layout=layout, dtype=dtype,
                 newton_iterations=newton, has_walls=has_walls, walls=tuple(models),
                 ghosts=tuple(ghosts), no_go=no_go, repulsion_powers=tuple(powers),
                 shifting=shift_form)
    cfg = _cells_for_walls(cfg, x, kind)
    from .neighbours import cell_box, cutoff
    cells = float(np.prod(np.maximum(1.0, cell_box(cfg) / cutoff(cfg))))
    if dim > 1 and cells > MAX_CELLS:  # the cell list would not fit in memory
        raise SceneError(f"the domain spans {cells:.3g} cells of the neighbour cut-off "
                         f"{cutoff(cfg):.4g} (kappa h_max + skin), more than "
                         f"{MAX_CELLS:.0e}: h is too small for the domain, or the domain too "
                         f"large (check sph.h_factor, sph.dx and [domain])", file=file,
                         key="domain")
    from .simulate import check_h_factor
    why = check_h_factor(h_factor, cfg)  # a Simulation would refuse it: so do info and run
    if why:
        raise SceneError(why, file=file, key="sph.h_max_factor")
    # time-step limits from the initial state
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        search = neighbours.make(cfg, warn=False)
    # the list and the first carry as the Simulation makes them: one program for both
    nbrs = neighbours.allocate_with_room(search, state.x)
    with neighbours.quiet():
        carry0 = initial_carry(cfg, state, params, nbrs.idx)
    rates, aux = carry0.rates, carry0.aux
    limits = timestep.limits(state, params, rates, aux, cfg)
    dt_lim = min(limits.values())
    if not math.isfinite(dt_lim):
        dt_lim = None
    if dt_given == "auto":
        if dt_lim is None:
            raise SceneError("no time-step criterion applies (no forces, no sound speed): "
                             "give time.dt", file=file, key="time.dt")
        dt_target = cfl * dt_lim
    else:
        dt_target = dt_given
        if dt_lim is not None and dt_given > dt_lim * (1 + 1e-9) and not allow:
            crit = min(limits, key=limits.get)
            raise SceneError(
                f"dt = {dt_given:.6g} is above the {crit} limit {limits[crit]:.6g} "
                f"(limits: {', '.join(f'{k} {v:.4g}' for k, v in limits.items() if math.isfinite(v))}); "
                f"lower it or set time.allow_dt_above_limit = true", file=file, key="time.dt")
    # the step counter is an int32 in the compiled loop: a run longer than 2^31 - 1 steps
    # (e.g. c0 = 1e8 at dt 1e-11) would wrap it, and would not end in any case
    n_total = t_end / dt_target if dt_target > 0 else math.inf
    if not n_total <= MAX_STEPS:
        crit = min(limits, key=limits.get) if dt_lim is not None else None
        why = (f" (the {crit} limit {limits[crit]:.4g} x cfl {cfl:g})"
               if dt_given == "auto" and crit else "")
        raise SceneError(f"dt = {dt_target:.4g}{why} gives {n_total:.3g} steps to t_end = "
                         f"{t_end:g}, more than {MAX_STEPS:,}: check the constants that "
                         f"set it ({_SETS_LIMIT.get(crit, 'c0, densities, h')}) or shorten "
                         f"t_end", file=file,
                         key="time.dt")
    # steps per neighbour block: particles may move skin/4 per block
    vmax0 = float(np.max(np.linalg.norm(v, axis=1))) if len(v) else 0.0
    c_scale = float(np.max(np.asarray(aux.c)))
    g = float(np.linalg.norm(prm.get("gravity", [0.0]))) if "gravity" in prm else 0.0
    heights = x[:, -1].max() - x[:, -1].min()
    v_scale = max(vmax0, math.sqrt(2 * g * heights), 0.1 * c_scale if eos_name in
                  WEAKLY_COMPRESSIBLE else c_scale, 1e-30)
    k = rebuild if rebuild > 0 else int(max(1, min(50, math.floor(0.25 * skin / (v_scale * dt_target)))))
    spf, k, dt = plan_steps(t_frame, dt_target, k)
    cfg = cfg.replace(rebuild_every=k)
    params = Params(**{**params.__dict__, "dt": jnp.asarray(dt, f)})
    from .initial import recipe
    rec = recipe(blocks, state, params, dim, eos.needs_energy)
    return Scene(path=file, raw=raw, cfg=cfg, state=state, params=params, t_end=t_end,
                 t_frame=t_frame, n_frames=n_frames, steps_per_frame=spf, dt=dt,
                 limits=limits, allow_dt_above_limit=allow, output=output, blocks=blocks,
                 name=name, recipe=rec)
