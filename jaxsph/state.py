"""The three kinds of data: particle state, parameters, static configuration.

* :class:`State` -- an immutable pytree of per-particle arrays, carried by ``lax.scan``.
* :class:`Params` -- a pytree of scalars (and the gravity vector): traced, so
  ``jax.grad`` and ``jax.vmap`` see them without recompiling.
* :class:`Config` -- hashable, frozen, fixed at trace time; a change recompiles.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields, replace
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["State", "Params", "Config", "check_state", "FLUID", "WALL", "replace", "PARAM_DOMAINS",
           "domain_error", "DOMAINS", "beyond_dtype"]

#: ``State.kind`` codes.  0 is fluid; k >= 1 is a wall particle of ``Config.walls[k-1]``
#: (fixed in space; its velocity is the wall's prescribed velocity).
FLUID = 0
WALL = 1


def _pytree(cls):
    names = [f.name for f in fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=[])


@_pytree
@dataclass(frozen=True)
class State:
    """Particle state.

    Attributes:
      x: positions, shape (N, d).
      v: velocities, shape (N, d).
      rho: density, shape (N,).
      m: mass, shape (N,).
      kind: particle kind, shape (N,) int32 (0 = fluid).
      u: specific internal energy, shape (N,), or ``None`` without an energy equation.
      h: per-particle smoothing length, shape (N,), or ``None`` when h is constant.
    """

    x: jax.Array
    v: jax.Array
    rho: jax.Array
    m: jax.Array
    kind: jax.Array
    u: Optional[jax.Array] = None
    h: Optional[jax.Array] = None

    @property
    def n(self) -> int:
        return self.x.shape[0]

    @property
    def dim(self) -> int:
        return self.x.shape[1]


@_pytree
@dataclass(frozen=True)
class Params:
    """Differentiable model constants (all traced leaves).

    Attributes:
      h_factor: ``a`` in h = a dx (constant h) or h_i = a (m_i/rho_i)^(1/d) (variable h).
      alpha, beta: Monaghan artificial-viscosity constants.
      phi_factor: phi = phi_factor * h_ij in mu_ij (0.1 in the notes).
      c0: reference sound speed [m/s].
      rho0: reference density [kg/m^d].
      gamma: polytropic exponent (Tait or gamma-law EOS).
      mu: dynamic viscosity [Pa s] for the physical viscosity term.
      gravity: body-force acceleration, shape (d,).
      gas_rt_m: R_u T / M of the relative ideal-gas EOS [m^2/s^2].
      dt: time step [s].
      wall_D, wall_r0: strength [m^2/s^2] and range [m] of Monaghan's repulsive wall force.
      shift_A: the constant A of particle shifting: D = A h |v| dt for 'lind' (Lind et al.
        2012; 2.0, the default here, as Config's default form is 'lind'), D = A (2h)^2 for
        'sun' (Sun et al. 2017; set 0.1, as a scene file does).
      delta: the delta-SPH density-diffusion coefficient (Molteni & Colagrossi 2009).
      p_background: background pressure of the Tait EOS [Pa].
    """

    h_factor: jax.Array
    alpha: jax.Array
    beta: jax.Array
    phi_factor: jax.Array
    c0: jax.Array
    rho0: jax.Array
    gamma: jax.Array
    mu: jax.Array
    gravity: jax.Array
    gas_rt_m: jax.Array
    dt: jax.Array
    wall_D: jax.Array
    wall_r0: jax.Array
    shift_A: jax.Array
    delta: jax.Array
    p_background: jax.Array

    @classmethod
    def create(cls, dim: int, dtype=jnp.float32, **values) -> "Params":
        defaults = dict(h_factor=1.3, alpha=1.0, beta=1.0, phi_factor=0.1, c0=1.0, rho0=1.0,
                        gamma=7.0, mu=0.0, gravity=[0.0] * dim, gas_rt_m=1.0, dt=1e-4,
                        wall_D=0.0, wall_r0=0.0, shift_A=2.0, delta=0.1,
                        p_background=0.0)
        unknown = set(values) - set(defaults)
        if unknown:
            raise TypeError(f"unknown parameters {sorted(unknown)}; known: {sorted(defaults)}")
        if not jnp.issubdtype(dtype, jnp.floating):  # int32 made dt and phi_factor 0
            raise TypeError(f"Params are floating-point constants, not {jnp.dtype(dtype)}")
        defaults.update(values)
        g = np.shape(defaults["gravity"])
        if g != (dim,):  # a scalar or 1-vector broadcast over every axis: a diagonal pull
            raise ValueError(f"gravity has shape (d,) = ({dim},) in {dim}D, got shape {g}")
        return cls(**{k: jnp.asarray(v, dtype) for k, v in defaults.items()})

    def replace(self, **values) -> "Params":
        """These constants with ``values`` changed, each cast to the dtype of the leaf it
        replaces and of its shape.  ``dataclasses.replace(p, mu=0.04)`` stores a weakly
        typed Python float (one more compilation of every program that takes it, and
        float64 arithmetic under x64 in a float32 run)."""
        unknown = set(values) - {f.name for f in fields(self)}
        if unknown:
            raise TypeError(f"unknown parameters {sorted(unknown)}; known: "
                            f"{sorted(f.name for f in fields(self))}")
        out = {}
        for k, v in values.items():
            old = getattr(self, k)
            if np.shape(v) != np.shape(old):
                raise ValueError(f"{k} has shape {np.shape(old)}, got shape {np.shape(v)}")
            out[k] = jnp.asarray(v, old.dtype)
        return dataclasses.replace(self, **out)


def check_state(state: "State", cfg: "Config") -> None:
    """ValueError where ``state`` does not fit ``cfg`` (every per-particle field has N
    rows, vectors have d columns, the floating type is cfg.dtype's): a v of shape (N, 3)
    in 2D, a rho of N - 1 entries or a float kind ran, or failed deep inside."""
    n, d = state.x.shape[0], cfg.dim
    want = jnp.dtype(cfg.float_dtype)
    if state.x.ndim != 2 or state.x.shape[1] != d:
        raise ValueError(f"State.x has shape {tuple(state.x.shape)}; expected (N, {d})")
    for name, shape in (("x", (n, d)), ("v", (n, d)), ("rho", (n,)), ("m", (n,)), ("kind", (n,)),
                        ("u", (n,)), ("h", (n,))):
        a = getattr(state, name)
        if a is None:
            continue
        if tuple(a.shape) != shape:
            raise ValueError(f"State.{name} has shape {tuple(a.shape)}; expected {shape}")
        if name == "kind":
            if not jnp.issubdtype(a.dtype, jnp.integer):
                raise ValueError(f"State.kind must be integer codes (0 fluid), got {a.dtype}")
        elif a.dtype != want:
            raise ValueError(
                f"State.{name} is {a.dtype}, but Config.dtype is {cfg.dtype!r}"
                + (" (float64 needs jax.config.update('jax_enable_x64', True) before "
                   "the arrays are made)" if want == jnp.float64 else ""))


#: Where each model constant is physical, as a scene file holds it ('positive': > 0,
#: 'nonneg': >= 0; the scene parser applies the same rules to the keys that set them).
#: Sweeps refuse members outside it and calibrations fit inside it: a negative alpha is
#: anti-dissipation, a negative c0 or h no model at all.  gravity and dt are not listed.
PARAM_DOMAINS = {
    "h_factor": "positive", "alpha": "nonneg", "beta": "nonneg", "phi_factor": "positive",
    "c0": "positive", "rho0": "positive", "gamma": "positive", "mu": "positive",
    "gas_rt_m": "positive", "wall_D": "positive", "wall_r0": "positive",
    "shift_A": "positive", "delta": "positive", "p_background": "nonneg",
}


#: domain -> (floor, whether the floor itself is inside, what the message says);
#: 'above_one' is gamma of the gamma-law EOS (:attr:`jaxsph.eos.EquationOfState.domains`)
DOMAINS = {"positive": (0.0, False, "positive"), "nonneg": (0.0, True, ">= 0"),
           "above_one": (1.0, False, "> 1")}


def domain_error(name: str, value, domain: Optional[str] = None) -> Optional[str]:
    """Why ``value`` (a number or array) is outside ``name``'s :data:`PARAM_DOMAINS` (or
    ``domain``, a key of :data:`DOMAINS`), or None where it is inside (or ``name`` has no
    domain)."""
    dom = domain or PARAM_DOMAINS.get(name)
    v = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(v)):
        return f"{name} must be finite, got {v[~np.isfinite(v)].flat[0]}"
    if dom is None:
        return None
    floor, closed, what = DOMAINS[dom]
    bad = v[~((v >= floor) if closed else (v > floor))]
    if bad.size:
        return f"{name} must be {what}, got {bad.flat[0]:g}"
    return None


def beyond_dtype(value, dtype, constant: bool = False) -> Optional[str]:
    """'1e+39 is beyond float32 (largest 3.403e+38)' where some entry of ``value`` (a
    number or array; NaN counts) is not held by the floating ``dtype``, else None; a
    ``constant`` also may not be a non-zero value below the dtype's smallest normal
    number ('1e-50 is below float32's smallest normal number 1.175e-38').

    A constant or field given in float64 turns to inf when the run casts it (c0 = 1e39
    in float32), and the run then fails far from the cause; a constant turns to 0 (or
    loses its digits) below the smallest normal number, and c0 = 1e-50 ran as c0 = 0,
    which a scene file refuses.  Scene files and sweeps refuse such values with these
    phrases.  (A field's tiny values, a Gaussian's tail, may round to 0 as they are.)"""
    info = np.finfo(dtype)
    big = float(info.max)
    a = np.abs(np.asarray(value, dtype=float))
    bad = a[~(a <= big)]
    if bad.size:
        return f"{float(np.max(bad)):.4g} is beyond {np.dtype(dtype).name} (largest {big:.4g})"
    small = a[(a > 0) & (a < float(info.tiny))] if constant else a[:0]
    if small.size:
        return (f"{float(np.min(small)):.4g} is below {np.dtype(dtype).name}'s smallest "
                f"normal number {float(info.tiny):.4g}")
    return None


@dataclass(frozen=True)
class Config:
    """Static configuration: every choice fixed at trace time.

    Attributes:
      dim: spatial dimension (1, 2 or 3).
      kernel: a name in :data:`jaxsph.kernels.KERNELS`.
      effects: the terms compiled into the right-hand side, in order (see
        :data:`jaxsph.rhs.TERMS`); nothing else is compiled.
      density: 'summation', 'normalised_summation' or 'continuity'.
      pressure_gradient: 'over_rho_squared' (p_i/rho_i^2 + p_j/rho_j^2) or
        'over_rho_product' ((p_i + p_j)/(rho_i rho_j)).
      eos: a name in :data:`jaxsph.eos.EOS`.
      smoothing: 'constant' or 'variable'.
      symmetrisation: 'mean', 'harmonic', 'min', 'max' or 'kernel_average'.
      grad_h: grad-h correction terms (variable h only).
      energy_form: 'asymmetric' (Monaghan 1992) or 'symmetric'.
      integrator: a name in :data:`jaxsph.integrators.INTEGRATORS`.
      lo, hi: domain bounds per axis.
      periodic: per axis.
      dx: the reference particle spacing (h = h_factor * dx for constant h).
      h_max: the largest smoothing length the neighbour cut-off allows.
      skin: neighbour-list skin (cut-off = kappa * h_max + skin).
      rebuild_every: time steps per neighbour-list block.
      neighbour_format: 'sparse' (jax-md Sparse, pairs (i, j) and segment sums) or
        'dense' (jax-md Dense, rows of neighbours and row sums).
      layout: 'soa' (gather coordinates per component) or 'aos' (rows of (N, d)).
      dtype: 'float32' or 'float64'.
      newton_iterations: Newton steps for h_i <-> rho_i with grad-h terms.
      has_walls: some particle is not fluid.
      walls: one :class:`jaxsph.walls.WallModel` per wall kind (``kind == 1 + index``);
        empty means every wall particle is an evolved dummy particle.
      ghosts: planar mirror walls (:class:`jaxsph.walls.Ghost`).
      no_go: axis-aligned boxes ((lo...), (hi...)) no fluid particle may enter (walls).
      repulsion_powers: (p1, p2) of the repulsive wall force.
      shifting: the particle-shifting form, 'lind' or 'sun' (:mod:`jaxsph.shifting`).
      diffusion_form: the delta-SPH density diffusion's form, 'fourtakas' (the
        hydrostatic part taken out where gravity acts) or 'molteni' (the plain one);
        see :mod:`jaxsph.density`.
      density_range: (rho_min, rho_max) a fluid particle's density must stay within
        (a guard flag, see :mod:`jaxsph.simulate`); () for no bound beyond rho > 0.
      tile_slots: pair slots per tile of rows of a dense list (:mod:`jaxsph.tiles`):
        None picks them (2^17 on the CPU, one tile elsewhere), 0 takes the list whole.
      cells_lo, cells_hi: per axis, how far the neighbour cells must reach to hold the
        fixed wall particles (half a cut-off beyond the outermost), where they stand
        more than one cut-off outside the domain (:func:`jaxsph.neighbours.cell_box`);
        () where none does.
    """

    dim: int
    lo: tuple
    hi: tuple
    periodic: tuple
    dx: float
    h_max: float
    kernel: str = "cubic_spline"
    effects: tuple = ("pressure",)
    density: str = "summation"
    pressure_gradient: str = "over_rho_squared"
    eos: str = "tait"
    smoothing: str = "constant"
    symmetrisation: str = "mean"
    grad_h: bool = False
    energy_form: str = "asymmetric"
    integrator: str = "euler"
    skin: float = 0.0
    rebuild_every: int = 10
    neighbour_format: str = "sparse"
    layout: str = "soa"
    dtype: str = "float32"
    newton_iterations: int = 2
    has_walls: bool = False
    walls: tuple = ()
    ghosts: tuple = ()
    no_go: tuple = ()
    repulsion_powers: tuple = (12, 4)
    shifting: str = "lind"
    diffusion_form: str = "fourtakas"
    density_range: tuple = ()
    cells_lo: tuple = ()
    cells_hi: tuple = ()
    tile_slots: Optional[int] = None

    @property
    def box(self) -> tuple:
        return tuple(h - l for l, h in zip(self.lo, self.hi))

    @property
    def float_dtype(self):
        return jnp.float64 if self.dtype == "float64" else jnp.float32

    @property
    def energy_equation(self) -> bool:
        return "energy" in self.effects

    def replace(self, **kw) -> "Config":
        return dataclasses.replace(self, **kw)
