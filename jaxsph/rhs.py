"""The right-hand side, composed from the terms a scene names and nothing else.

``make_rhs(cfg)`` returns ``rhs(state, params, idx) -> (Rates, Aux)``.  The pair passes
are: summation density (two for the normalised one), the extrapolation of dummy walls
(scope ``wall_extrapolation``) and the terms; each needs the one before it at every
neighbour.  In the last, every term in ``cfg.effects`` adds its share inside
``jax.named_scope(term_name)`` (so a test can read from the jaxpr what was compiled),
and each output field is summed onto particles once.  Ghost walls add one pair pass per
mirror image over the same list (scope ``ghost_walls``).  A long dense list goes through
each pass a tile of rows at a time (:mod:`jaxsph.tiles`, W_ij and F_ij computed per
tile and pass); otherwise the passes share one W_ij and F_ij.

Terms (``TERMS``; the scene's ``[effects]`` names them):

=======================  ==========================================================
``pressure``             pressure gradient (:mod:`jaxsph.pressure`)
``artificial_viscosity`` Monaghan Pi_ij (:mod:`jaxsph.viscosity`)
``physical_viscosity``   Morris et al. 1997 laminar viscosity (:mod:`jaxsph.viscosity`)
``gravity``              body force (:mod:`jaxsph.body_force`)
``energy``               energy equation (:mod:`jaxsph.energy`)
``continuity``           continuity density rate (:mod:`jaxsph.density`), added by the
                         scene when ``density = 'continuity'``
``wall_repulsion``       Monaghan's repulsive wall force (:mod:`jaxsph.walls`), added
                         by the scene for repulsive walls
``shifting``             particle shifting (:mod:`jaxsph.shifting`)
``density_diffusion``    delta-SPH density diffusion (:mod:`jaxsph.density`)
=======================  ==========================================================
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Optional

import jax
import jax.numpy as jnp

from . import (body_force, density, energy, eos as eos_mod, kernels, pressure, shifting,
               smoothing, tiles, viscosity, walls)
from .pairs import Pairs
from .smoothing import pair_kernel, particle_h
from .state import FLUID, Config, Params, State
from .terms import Context

__all__ = ["TERMS", "Rates", "Aux", "make_rhs", "check_config"]

TERMS = {
    "pressure": pressure.pressure,
    "artificial_viscosity": viscosity.artificial,
    "physical_viscosity": viscosity.morris,
    "gravity": body_force.gravity,
    "energy": energy.energy,
    "continuity": density.continuity,
    "wall_repulsion": walls.wall_repulsion,
    "shifting": shifting.shifting,
    "density_diffusion": density.diffusion,
}

#: Terms that act per particle (or only between real particles): not run on ghost images.
PER_PARTICLE = frozenset({"gravity", "wall_repulsion"})


def _pytree(cls):
    from dataclasses import fields
    return jax.tree_util.register_dataclass(
        cls, data_fields=[f.name for f in fields(cls)], meta_fields=[])


@_pytree
@dataclass(frozen=True)
class Rates:
    """Time derivatives: dv/dt (N, d); d rho/dt and du/dt (N,) or None; and the
    particle-shifting displacement of this step (N, d) or None."""

    dv: jax.Array
    drho: Optional[jax.Array] = None
    du: Optional[jax.Array] = None
    shift: Optional[jax.Array] = None  # particle-shifting displacement (N, d) per step


@_pytree
@dataclass(frozen=True)
class Aux:
    """Fields computed along the way: density (summed or carried), pressure, sound
    speed, smoothing length per particle, and max mu_ij (time-step criterion)."""

    rho: jax.Array
    p: jax.Array
    c: jax.Array
    h: jax.Array
    mu_max: jax.Array


def _kernel(kern, pairs, h, cfg):
    """Symmetrised W_ij, F_ij for a set of pairs (i's and j's h for variable h)."""
    hi = pairs.at_i(h) if cfg.smoothing == "variable" else h
    hj = pairs.at_j(h) if cfg.smoothing == "variable" else h
    return pair_kernel(kern, pairs.r, hi, hj, cfg)


def _grad_h_kernel(pairs, state, params, cfg, kern):
    """rho, h, W_ij, F_ij, F_i, F_j, Omega with grad-h terms (Price 2012)."""
    m = state.m
    h0 = state.h if state.h is not None else particle_h(m, state.rho, params, cfg)
    h, rho, omega, w_i, f_i = density.solve_h_and_density(pairs, kern, m, h0, params, cfg)
    # the kernel of j's own h seen from i: W(r_ij, h_j); symmetric uses average both
    hj = pairs.at_j(h)
    w_j = kern.w(pairs.r, hj, cfg.dim)
    rs = jnp.where(pairs.r > 0, pairs.r, 1.0)
    f_j = jnp.where(pairs.r > 0, kern.dw_dr(rs, hj, cfg.dim) / rs, 0.0)
    return rho, h, 0.5 * (w_i + w_j), 0.5 * (f_i + f_j), f_i, f_j, omega


#: Config fields chosen from a fixed set (the registries they index)
CHOICES = {
    "density": ("continuity", *density.SUMMATIONS),
    "pressure_gradient": tuple(pressure.FORMS),
    "smoothing": ("constant", "variable"),
    "symmetrisation": tuple(smoothing.SYMMETRISATIONS),
    "energy_form": tuple(energy.FORMS),
    "neighbour_format": ("sparse", "dense"),
    "layout": ("soa", "aos"),
    "dtype": ("float32", "float64"),
    "diffusion_form": density.DIFFUSION_FORMS,
    "shifting": tuple(shifting.FORMS),
}


def check_config(cfg: Config) -> None:
    """ValueError for a Config that names no registered choice or whose geometry does
    not hang together, before a term indexes a registry with it: a misspelt density
    ('sph') froze the density (any unknown name fell through to carrying it), others
    failed deep inside with a KeyError or a broadcasting error."""
    for name, allowed in CHOICES.items():
        v = getattr(cfg, name)
        if v not in allowed:
            raise ValueError(f"Config.{name} = {v!r}; choose one of {', '.join(allowed)}")
    if cfg.dim not in (1, 2, 3):
        raise ValueError(f"Config.dim = {cfg.dim!r}; jaxsph runs in 1, 2 or 3 dimensions")
    for name in ("lo", "hi", "periodic", "effects"):
        v = getattr(cfg, name)
        if not isinstance(v, tuple):
            raise ValueError(f"Config.{name} must be a tuple (the Config is hashed), got "
                             f"{type(v).__name__} {v!r}")
    for name in ("lo", "hi", "periodic"):
        if len(getattr(cfg, name)) != cfg.dim:
            raise ValueError(f"Config.{name} has {len(getattr(cfg, name))} entries for "
                             f"dim = {cfg.dim}")
    if not all(h > l for l, h in zip(cfg.lo, cfg.hi)):
        raise ValueError(f"Config.hi {cfg.hi} must be above Config.lo {cfg.lo} on every axis")
    if not (isinstance(cfg.rebuild_every, int) and cfg.rebuild_every >= 1):
        raise ValueError(f"Config.rebuild_every = {cfg.rebuild_every!r}; give a whole "
                         f"number of steps >= 1")
    if cfg.density == "continuity" and "continuity" not in cfg.effects:
        raise ValueError("Config.density = 'continuity' integrates d rho/dt: add "
                         "'continuity' to Config.effects (the scene loader does)")
    if cfg.density != "continuity" and "continuity" in cfg.effects:
        raise ValueError(f"Config.effects has 'continuity', but Config.density = "
                         f"{cfg.density!r} sums the density")
    if cfg.grad_h and (cfg.smoothing != "variable" or cfg.density != "summation"):
        # (the scene loader refuses these with a file/key message; a hand-built Config
        # failed with an IndexError deep in the Newton solve, or ran another density)
        raise ValueError(f"Config.grad_h needs smoothing = 'variable' and density = "
                         f"'summation' (the grad-h terms solve h and the plain sum "
                         f"together), not {cfg.smoothing!r} / {cfg.density!r}")
    if cfg.grad_h and cfg.pressure_gradient != "over_rho_squared":
        raise ValueError(f"Config.grad_h has its own pressure gradient, p/(Omega rho^2) "
                         f"(Price 2012); Config.pressure_gradient = "
                         f"{cfg.pressure_gradient!r} would be silently replaced by it")
    if "energy" in cfg.effects and "pressure" not in cfg.effects:
        raise ValueError("Config.effects has 'energy' without 'pressure': the energy "
                         "equation's pressure work is the pressure force's counterpart "
                         "(without the force it would heat or cool the gas for nothing)")
    for k, model in enumerate(cfg.walls):
        for name, allowed in (("type", walls.WALL_TYPES), ("pressure", walls.WALL_PRESSURES),
                              ("velocity", walls.WALL_VELOCITIES),
                              ("volume", walls.WALL_VOLUMES)):
            v = getattr(model, name)
            if v not in allowed:
                raise ValueError(f"Config.walls[{k}].{name} = {v!r}; choose one of "
                                 f"{', '.join(allowed)}")
        if model.volume == "cell" and (model.type, model.pressure) != ("dummy", "adami"):
            raise ValueError(f"Config.walls[{k}].volume = 'cell' is for dummy walls with "
                             f"pressure = 'adami', not {model.type} / {model.pressure}")


@functools.lru_cache(maxsize=64)
def make_rhs(cfg: Config, remat: bool = False):
    """rhs(state, params, idx) -> (Rates, Aux) for the static configuration ``cfg``.

    ``remat=True``: every pair pass is remat'ed in reverse mode, also a list taken in one
    tile (:func:`jaxsph.tiles.map_rows`), so that the derivative keeps only per-particle
    arrays of a step, never its per-pair ones (the 'block' and 'nested' checkpoint
    schemes, which then need no remat of their own per step).

    Memoised on ``cfg`` (a pure function of it): equal configurations get the same
    function, so JAX's compilation caches serve every program built on it."""
    check_config(cfg)
    kern = kernels.get(cfg.kernel)
    eos = eos_mod.get(cfg.eos)
    unknown = [e for e in cfg.effects if e not in TERMS]
    if unknown:
        raise KeyError(f"unknown effects {unknown}; known: {', '.join(TERMS)}")
    terms = [(name, TERMS[name]) for name in cfg.effects]
    image_terms = [(n, t) for n, t in terms if n not in PER_PARTICLE]
    rep = walls.repulsive_codes(cfg)
    adami = bool(walls.codes(cfg, lambda m: m.type == "dummy" and "adami" in
                             (m.pressure, m.velocity)))
    cell_walls = walls.cell_volume_codes(cfg)
    fixed_rho = walls.codes(cfg, lambda m: m.type == "repulsive" or m.pressure == "adami")
    imgs = walls.images(cfg)
    if imgs and cfg.grad_h:
        raise ValueError("ghost walls are not implemented with grad-h terms")
    if adami and eos.density is None:
        raise ValueError(f"extrapolated wall pressure needs an invertible EOS, not {cfg.eos!r}")

    def rhs(state: State, params: Params, idx) -> tuple[Rates, Aux]:
        m = state.m
        fluid = state.kind == FLUID
        n = state.n
        dense = cfg.neighbour_format == "dense"
        # a dense list's pair passes go a tile of rows at a time (jaxsph.tiles); grad-h's
        # Newton solve needs every particle's h in each iteration, so it takes one (a
        # sparse list, (2, M), is one tile too: its leading axis is not the particles')
        rows = idx.shape[0] if cfg.grad_h or not dense else tiles.tile_rows(
            n, idx.shape[1], cfg.tile_slots)
        h = None
        if not cfg.grad_h:
            # h from the density at hand (lagged by one step for summation density),
            # capped at the h_max the neighbour cut-off was built for (flagged)
            h = particle_h(m, state.rho, params, cfg)
            if cfg.smoothing == "variable":
                h = jnp.minimum(h, cfg.h_max)
        r_mask = walls.is_code(state.kind, rep) if rep else None
        mirrors = [walls.mirror(state.x, state.v, image, cfg.dim) for image in imgs]
        # the untiled pass's geometry, built once for all passes (each remat'ed pass
        # builds its own)
        whole = None if remat else {}

        def geometry(start, it):
            """Pairs, W_ij, F_ij (grad-h: and rho, h, F_i, F_j, Omega) and the ghost
            passes of the rows ``it`` from ``start`` (None: the whole list)."""
            if start is None and whole:
                return whole
            g = {}
            with jax.named_scope("pairs"):
                pairs = Pairs.build(state.x, it, cfg, start=start)
            with jax.named_scope("density"):
                g.update(F_i=None, F_j=None, omega=None, h=h)
                if cfg.grad_h:
                    rho_g, h_g, w, f, f_i, f_j, omega = _grad_h_kernel(pairs, state, params,
                                                                      cfg, kern)
                    g.update(rho=rho_g, h=h_g, F_i=f_i, F_j=f_j, omega=omega)
                else:
                    w, f = _kernel(kern, pairs, h, cfg)
                if rep:
                    # repulsive boundary particles take no part in the SPH sums
                    sph = ~(pairs.at_i(r_mask) | pairs.at_j(r_mask))
                    w, f = jnp.where(sph, w, 0.0), jnp.where(sph, f, 0.0)
                ghosts = []
                if imgs:
                    with jax.named_scope("ghost_walls"):
                        for gi, (xg, vg) in enumerate(mirrors):
                            for ix in (it, pairs.self_index(cfg)):
                                pg = Pairs.build(state.x, ix, cfg, xj=xg, start=start)
                                pg = pg.masked(pg.at_i(fluid) & pg.at_j(fluid))
                                wg, fg = _kernel(kern, pg, h, cfg)
                                ghosts.append((pg, wg, fg, vg, gi))
            g.update(pairs=pairs, W=w, F=f, ghosts=ghosts)
            if start is None and whole is not None:
                whole.update(g)
            return g

        def row_pass(fn):
            """fn(geometry of a tile) -> (per-row outputs, per-tile maxima), over all rows."""
            return tiles.map_rows(lambda start, it: fn(geometry(start, it)), idx, rows,
                                  remat)

        if cfg.grad_h:  # one pass (one tile), remat'ed like the others where asked
            (rho, h), _ = row_pass(lambda g: ((g["rho"], g["h"]), ()))
        elif cfg.density in density.SUMMATIONS:
            w_self = kern.w(jnp.zeros_like(m), h, cfg.dim)

            def kernel_sum(g, q):
                images = None
                if g["ghosts"]:  # an image carries its source's field: q_j at the image
                    images = lambda q: sum(pg.sum(pg.at_j(q) * wg)  # noqa: E731
                                           for pg, wg, *_ in g["ghosts"])
                return density.kernel_sum(g["pairs"], q, g["W"], w_self, images)

            with jax.named_scope("density"):
                rho = density.SUMMATIONS[cfg.density](
                    lambda q: row_pass(lambda g: (kernel_sum(g, q), ()))[0], m)
        else:
            rho = state.rho
        with jax.named_scope("eos"):
            p = eos.pressure(rho, state.u, params)
        v_visc = None
        if adami:
            with jax.named_scope("wall_extrapolation"):
                (rho, p, v_visc), _ = row_pass(
                    lambda g: (walls.adami_fields(g["pairs"], g["W"], state, rho, p, params,
                                                  cfg, eos), ()))
        # walls that keep their lattice cell's volume weigh rho_w V_w (walls.wall_masses)
        m_sums = walls.wall_masses(state, rho, cell_walls) if cell_walls else m
        with jax.named_scope("eos"):
            c = eos.sound_speed(rho, state.u, params)
        common = dict(cfg=cfg, params=params, state=state, rho=rho, p=p, c=c, h=h,
                      v_visc=v_visc, m=m_sums)
        image_fields = [None] * len(mirrors)
        if mirrors and "gravity" in cfg.effects:
            # g . (x_j' - x_j) per particle and image, once (not per tile): the
            # hydrostatic image pressure p_j' = p_j + rho_j g . (x_j' - x_j), and the
            # image's shift for the density diffusion's hydrostatic part
            for gi, (xg, _) in enumerate(mirrors):
                shift = sum(params.gravity[k] * (xg[:, k] - state.x[:, k])
                            for k in range(cfg.dim))
                image_fields[gi] = {"p": p + rho * shift, "g_image_shift": shift}

        def forces(g):
            """The terms' rates at a tile's rows, and its max mu_ij."""
            passes = [(Context(pairs=g["pairs"], W=g["W"], F=g["F"], F_i=g["F_i"],
                               F_j=g["F_j"], omega=g["omega"], **common), terms)]
            for pg, wg, fg, vg, gi in g["ghosts"]:
                passes.append((Context(pairs=pg, W=wg, F=fg, v_j=vg, image=True,
                                       j_fields=image_fields[gi], **common), image_terms))
            own_m = g["pairs"].own(m)
            dv = [jnp.zeros_like(own_m) for _ in range(cfg.dim)]
            drho = du = accel = shift = None
            mu_max = jnp.zeros((), m.dtype)
            for ctx, tl in passes:
                cx = cv = crho = cu = cs = None
                for name, term in tl:
                    with jax.named_scope(name):
                        out = term(ctx)
                    cx, cv = _add(cx, out.x), _add(cv, out.v)
                    crho, cu, cs = _add(crho, out.rho), _add(cu, out.u), _add(cs, out.shift)
                    accel = _add(accel, out.accel)
                with jax.named_scope("reduce"):
                    # every field of the pass summed onto i in one reduction
                    pr = ctx.pairs
                    fields = {}
                    for k in range(cfg.dim):
                        q = None if cx is None else cx * pr.dx[k]
                        fields[("dv", k)] = q if cv is None else _add(q, cv * ctx.dv_visc[k])
                    for k in range(cfg.dim if cs is not None else 0):
                        fields[("shift", k)] = cs * pr.dx[k]
                    fields.update(drho=crho, du=cu)
                    fields = {f: q for f, q in fields.items() if q is not None}
                    s = dict(zip(fields, pr.sums(list(fields.values()))))
                    dv = [_add(dv[k], s.get(("dv", k))) for k in range(cfg.dim)]
                    if cs is not None:
                        shift = _add(shift, jnp.stack([s[("shift", k)]
                                                       for k in range(cfg.dim)], 1))
                    drho, du = _add(drho, s.get("drho")), _add(du, s.get("du"))
                if "mu_ij" in ctx.shared:
                    mu_max = jnp.maximum(mu_max, jnp.max(jnp.abs(ctx.shared["mu_ij"])))
            dv = jnp.stack(dv, axis=1)
            if accel is not None:
                dv = dv + accel
            return (dv, drho, du, shift), mu_max

        (dv, drho, du, shift), mu_max = row_pass(forces)
        if drho is not None and fixed_rho:
            drho = jnp.where(walls.is_code(state.kind, fixed_rho), 0.0, drho)
        if shift is not None:
            shift = shifting.displacement(shift, state, h, params, cfg)
        hp = h if cfg.smoothing == "variable" else jnp.full_like(m, h)
        return Rates(dv, drho, du, shift), Aux(rho, p, c, hp, mu_max)

    return rhs


def _add(a, b):
    if a is None:
        return b
    if b is None:
        return a
    return a + b
