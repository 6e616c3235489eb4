"""Walls: dummy particles, repulsive boundary particles and ghost (mirror) images.

Three boundary treatments, chosen per wall in the scene file (Sobieski 2024,
'Warunki brzegowe'; symbols: ``x_ij = x_i - x_j``, ``W_ij``, ``p`` pressure, ``rho``
density, ``g`` gravity, ``v_w`` the wall's prescribed velocity):

* **dummy** (quasi-fluid) particles: fixed rows that fill the kernel support and carry
  the same fields as the fluid, so a fluid particle near the wall sees a full support.
  Their pressure is either

  - ``'evolved'``: their density follows the same density equation as the fluid (the
    notes' version; Dalrymple & Knio 2001), or
  - ``'adami'``: extrapolated from the fluid each step (Adami, Hu & Adams 2012,
    J. Comput. Phys. 231, eq. 27), a_w = 0 for a wall at rest::

        p_w = [sum_f p_f W_wf + (g - a_w) . sum_f rho_f x_wf W_wf] / sum_f W_wf,
        rho_w = EOS^-1(p_w);

  and (``wall_volume``) they keep either their mass (``'mass'``) or their lattice
  cell's volume, weighing rho_w V_w in the sums (``'cell'``, :func:`wall_masses`);
  and their velocity in the viscous term either ``'zero'`` (the wall's own, prescribed
  velocity: the notes' version, a slip of order dx at the wall) or ``'adami'`` (no-slip
  that holds: ``v_w* = 2 v_w - sum_f v_f W_wf / sum_f W_wf``, Adami et al. 2012 eq. 22).

* **repulsive** boundary particles on the wall line (Monaghan 1994, J. Comput. Phys.
  110, sec. 5): a fluid particle i within r0 of boundary particle j feels::

        dv_i/dt += D [(r0/r_ij)^p1 - (r0/r_ij)^p2] x_ij / r_ij^2,   r_ij <= r0,

  p1 = 12, p2 = 4, D ~ v_max^2 or g H (``Params.wall_D``, ``Params.wall_r0``).  The
  boundary particles take no part in the SPH sums.

* **ghost** (mirror) images across a planar wall: every fluid particle j has an image
  j' = M x_j across the plane (and across two or three planes at a corner), with the same
  m, rho, u, the velocity 2 v_w - v_j (no-slip) or only its normal component reversed
  (free-slip), and under gravity the hydrostatic pressure p_j' = p_j + rho_j g.(x_j' - x_j)
  (without it the bottom row sinks through a floor of images: measured on the
  hydrostatic tank, a particle crossed at t = 0.71 s).  For fluid particles i and j on the fluid side,
  |x_i - M x_j| >= |x_i - x_j|, so every image within the support of i is the image of a
  neighbour already in i's list: an image pass reuses the neighbour list (plus i's own
  image), costs one more pair pass per image, and needs no extra particles.  Ghosts may
  be combined with the plane's repulsive force (``repulsive = true``).

No fluid particle may cross a wall: each wall contributes axis-aligned no-go boxes
(:attr:`Config.no_go`), and a fluid particle inside one raises the ``CROSSING`` guard:
for dummy walls the box spanned by the centres of the wall's particle rows (a fluid
particle that reached the first row has gone through), for repulsive walls the far side
of the particle line, for ghost walls the far side of the plane.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, replace

import jax.numpy as jnp
import numpy as np

from .state import FLUID
from .terms import Contribution

__all__ = ["WallModel", "Ghost", "WALL_TYPES", "WALL_VOLUMES", "model_of", "codes", "is_code",
           "adami_fields", "cell_volume_codes", "wall_masses", "images", "mirror",
           "wall_repulsion", "crossing_mask"]

WALL_TYPES = ("dummy", "repulsive")
WALL_PRESSURES = ("evolved", "adami")
WALL_VELOCITIES = ("zero", "adami")
#: what an extrapolated-pressure wall particle keeps (:func:`wall_masses`): its mass
#: ('mass', the default) or its lattice cell's volume ('cell')
WALL_VOLUMES = ("mass", "cell")
SLIPS = ("no_slip", "free_slip")


@dataclass(frozen=True)
class WallModel:
    """How one wall block's particles act (static).  ``State.kind == 1 + index``."""

    type: str = "dummy"
    pressure: str = "evolved"
    velocity: str = "zero"
    name: str = ""
    volume: str = "mass"  # 'adami' pressure: what the particle keeps (WALL_VOLUMES)


@dataclass(frozen=True)
class Ghost:
    """A planar mirror wall x[axis] = at; the fluid lies on the side ``side`` (+1: above)."""

    axis: int
    at: float
    side: int
    slip: str = "no_slip"
    velocity: tuple = ()
    repulsive: bool = False
    name: str = ""


DEFAULT_MODEL = WallModel()


def model_of(cfg, code: int) -> WallModel:
    """The model of the particles with ``kind == code`` (>= 1)."""
    if not cfg.walls:
        return DEFAULT_MODEL
    return cfg.walls[code - 1]


def codes(cfg, pred) -> tuple:
    """Kind codes whose wall model satisfies ``pred(model)``."""
    if not cfg.walls:
        return (1,) if cfg.has_walls and pred(DEFAULT_MODEL) else ()
    return tuple(k + 1 for k, m in enumerate(cfg.walls) if pred(m))


def is_code(kind, cs):
    """kind in cs, elementwise (cs a static tuple)."""
    out = jnp.zeros(kind.shape, bool)
    for c in cs:
        out = out | (kind == c)
    return out


def repulsive_codes(cfg):
    return codes(cfg, lambda m: m.type == "repulsive")


# ---------------------------------------------------------------------------- dummy
def adami_fields(pairs, W, state, rho, p, params, cfg, eos):
    """Extrapolated wall pressure, density and viscous velocity (Adami et al. 2012).

    Returns (rho, p, v_visc) at the pairs' receivers (all particles, or a tile's rows):
    ``rho`` and ``p`` with the 'adami'-pressure wall entries replaced, ``v_visc`` (N, d)
    the velocity the viscous term uses (fluid: v; walls with 'adami' velocity:
    2 v_w - v~; other walls: v_w).
    """
    own = pairs.own
    fluid_j = pairs.at_j(state.kind == FLUID)
    wf = jnp.where(fluid_j, W, 0.0)
    pc = codes(cfg, lambda m: m.type == "dummy" and m.pressure == "adami")
    vc = codes(cfg, lambda m: m.type == "dummy" and m.velocity == "adami")
    # every sum of the pass in one reduction (Pairs.sums): sum_j W, the pressure
    # numerator, sum_j W v_j per component
    qs = [wf]
    if pc:
        g_dot_x = sum(params.gravity[k] * pairs.dx[k] for k in range(cfg.dim))
        qs.append(wf * (pairs.at_j(p) + pairs.at_j(rho) * g_dot_x))
    if vc:
        qs.extend(wf * pairs.at_j(state.v[:, k]) for k in range(cfg.dim))
    sums = pairs.sums(qs)
    den = sums[0]
    has = den > 0
    safe = jnp.where(has, den, 1.0)
    kind, v_own = own(state.kind), own(state.v)
    rho_own, p_own, v = own(rho), own(p), v_own
    if pc:
        pw = sums[1] / safe
        sel = is_code(kind, pc) & has  # a wall particle with no fluid near keeps its own
        u = None if state.u is None else own(state.u)
        p_own = jnp.where(sel, pw, p_own)
        rho_own = jnp.where(sel, eos.density(pw, u, params), rho_own)
    if vc:
        vt = jnp.stack(sums[len(sums) - cfg.dim:], 1)
        vt = jnp.where(has[:, None], vt / safe[:, None], v_own)
        sel = is_code(kind, vc)[:, None]
        v = jnp.where(sel, 2.0 * v_own - vt, v_own)
    return rho_own, p_own, v


def cell_volume_codes(cfg) -> tuple:
    """Codes of the extrapolated-pressure walls that keep their cell's volume."""
    return codes(cfg, lambda m: m.type == "dummy" and m.pressure == "adami"
                 and m.volume == "cell")


def wall_masses(state, rho, cc):
    """Masses of the right-hand side's sums: rho_w V_w for the walls of codes ``cc``.

    A wall particle with ``volume = 'cell'`` keeps the volume of its lattice cell,
    V_w = m_w / rho_w^0 (its block's mass and density: ``state.rho`` of such a particle
    is never integrated), whatever density rho_w its pressure is extrapolated to, and
    weighs m_w* = rho_w V_w in the sums (Adami et al. 2012 write their walls with
    volumes, not masses).  With m_w kept instead (``'mass'``, the default),
    V_w = m_w / rho_w shrinks where the fluid presses on the wall (rho_w > rho_w^0): a
    fluid particle next to it sees less volume in the wall half of its support than in
    the fluid half, sum_j V_j grad_i W_ij no longer vanishes, and the pressure term
    (p_i / rho_i^2) sum_j m_j grad_i W_ij, of order p_i / dx rather than rho g, pulls the
    first fluid row towards the wall.  Measured at the balanced column's start (cubic
    spline, h = 1.3 dx; the interior's own lattice error is +0.011 g): the 2D tank's bottom
    row -0.17 g (20 rows deep), the dam break's -0.34 g (40 rows), growing with the
    depth in particles; with ``'cell'`` +0.011 g.  What each gives once the tank has
    settled is in the README (Validation, the still tank row by row).  These masses
    enter the forces pass (pressure, viscosity, continuity, diffusion); a summation
    density, which the extrapolation needs first, counts m_w."""
    return jnp.where(is_code(state.kind, cc), rho * (state.m / state.rho), state.m)


def images(cfg) -> tuple:
    """Every combination of at most one ghost wall per axis (the corner images too)."""
    per_axis = {}
    for g in cfg.ghosts:
        per_axis.setdefault(g.axis, []).append(g)
    axes = sorted(per_axis)
    out = []
    for combo in itertools.product(*[[None] + per_axis[a] for a in axes]):
        chosen = tuple(g for g in combo if g is not None)
        if chosen:
            out.append(chosen)
    return tuple(out)


def mirror(x, v, image, dim):
    """Positions and velocities of the images of all particles across ``image``'s planes.

    No-slip: v' = 2 v_w - v; free-slip: v'_n = 2 v_w,n - v_n, tangential unchanged.
    """
    x = [x[:, k] for k in range(dim)]
    v = [v[:, k] for k in range(dim)]
    for g in image:
        x[g.axis] = 2.0 * g.at - x[g.axis]
        vw = g.velocity or (0.0,) * dim
        if g.slip == "no_slip":
            v = [2.0 * vw[k] - v[k] for k in range(dim)]
        else:
            v[g.axis] = 2.0 * vw[g.axis] - v[g.axis]
    return jnp.stack(x, 1), jnp.stack(v, 1)


# ------------------------------------------------------------------------- repulsion
def wall_repulsion(ctx) -> Contribution:
    """Monaghan's wall force from repulsive boundary particles and repulsive ghost planes."""
    cfg, prm = ctx.cfg, ctx.params
    p1, p2 = cfg.repulsion_powers
    D, r0 = prm.wall_D, prm.wall_r0
    fluid = ctx.state.kind == FLUID
    x = None
    rc = repulsive_codes(cfg)
    if rc:
        pairs = ctx.pairs
        rep_j = pairs.at_j(is_code(ctx.state.kind, rc)) & pairs.at_i(fluid)
        r = pairs.r
        near = rep_j & (r > 0) & (r < r0)
        q = r0 / jnp.where(near, r, 1.0)
        x = jnp.where(near, D * (q**p1 - q**p2) / jnp.where(near, pairs.r2, 1.0), 0.0)
    accel = None
    planes = [g for g in cfg.ghosts if g.repulsive]
    if planes:
        own = ctx.pairs.own  # the receivers: all particles, or a tile's rows
        cols = [jnp.zeros_like(own(ctx.m)) for _ in range(cfg.dim)]
        for g in planes:
            d = g.side * (own(ctx.state.x[:, g.axis]) - g.at)
            near = own(fluid) & (d > 0) & (d < r0)
            q = r0 / jnp.where(near, d, 1.0)
            f = jnp.where(near, D * (q**p1 - q**p2) / jnp.where(near, d, 1.0), 0.0)
            cols[g.axis] = cols[g.axis] + g.side * f
        accel = jnp.stack(cols, 1)
    return Contribution(x=x, accel=accel)


# -------------------------------------------------------------------------- crossings
def crossing_mask(x, kind, cfg):
    """Fluid particles strictly inside a wall's no-go box (a crossing), shape (N,)."""
    out = jnp.zeros(kind.shape, bool)
    for lo, hi in cfg.no_go:
        inside = jnp.ones(kind.shape, bool)
        for k in range(cfg.dim):
            if lo[k] > -np.inf:
                inside = inside & (x[:, k] > lo[k])
            if hi[k] < np.inf:
                inside = inside & (x[:, k] < hi[k])
        out = out | inside
    return out & (kind == FLUID)
