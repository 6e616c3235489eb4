"""The pair pass taken a tile of rows at a time (jaxsph.tiles) gives the rates, fields
and gradients of the whole pass, for every family of terms, walls and density forms."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph import neighbours, tiles
from jaxsph.rhs import make_rhs
from jaxsph.scene import load, loads
from test_walls import FRAME, TANK

F64 = ["scene.dtype='float64'"]


def _tank(walls, effects, density="continuity"):
    text = TANK.format(effects=effects, vy=-0.5, walls=walls)
    text = text.replace("[scene]\n", "[scene]\ndtype = 'float64'\n").replace(
        'density = "continuity"', f'density = "{density}"')
    return loads(text, file="tank.toml")


GHOSTS = "".join(f'[[ghost]]\nside = "{s}"\n' for s in ("left", "right", "bottom"))
SCENES = {
    # continuity, pressure, Morris viscosity, shifting
    "taylor_green_shifting": lambda: load("cases/taylor_green_2d_shifting.toml", F64),
    # adami pressure walls, gravity, artificial viscosity, summation density
    "dam_break": lambda: load("cases/dam_break_2d.toml",
                              F64 + ["sph.density='summation'"]),
    "dam_break_normalised": lambda: load("cases/dam_break_2d.toml",
                                         F64 + ["sph.density='normalised_summation'"]),
    # adami pressure and velocity walls, shifting, physical viscosity
    "lid_driven_cavity": lambda: load("cases/lid_driven_cavity_2d.toml", F64),
    # variable h, energy equation, AV (1D)
    "sod_variable_h": lambda: load("cases/sod_shock_tube_1d.toml",
                                   ["sph.neighbour_format='dense'"]),
    "sod_symmetric_energy": lambda: load("cases/sod_liu_liu_1d.toml",
                                         ["sph.neighbour_format='dense'"]),
    # mirror images (with gravity: the hydrostatic image pressure), summation density
    "ghost_walls": lambda: _tank(GHOSTS, "gravity = [0.0, -9.81]\n"
                                 "artificial_viscosity = {alpha = 0.1}", "summation"),
    # repulsive particles in a frame
    "repulsive_walls": lambda: _tank(FRAME.format(layers=3, extra='boundary = "repulsive"')
                                     + "[repulsion]\nD = 1.0\n", "gravity = [0.0, -9.81]"),
}


def _setup(name):
    sc = SCENES[name]()
    cfg = sc.cfg
    assert cfg.neighbour_format == "dense" and cfg.dtype == "float64"
    nb = neighbours.make(cfg, warn=False).allocate(sc.state.x)
    # a velocity field with no symmetry, so every pair term is exercised
    rng = np.random.default_rng(0)
    v = sc.state.v + 0.1 * jnp.asarray(rng.normal(size=sc.state.v.shape))
    return sc, cfg, dataclasses.replace(sc.state, v=v), nb.idx


def _outputs(cfg, state, params, idx):
    rates, aux = jax.jit(make_rhs(cfg))(state, params, idx)
    return {k: v for k, v in {**vars(rates), **vars(aux)}.items() if v is not None}


@pytest.mark.parametrize("name", sorted(SCENES))
def test_tiles_give_the_whole_passes_rates(name):
    """Rates and fields (rho, p, c, h, max mu_ij) of the tiled pass equal the untiled
    pass's to 1e-12 (float64), for tiles that divide N and for a last tile that
    overlaps the one before it."""
    sc, cfg, state, idx = _setup(name)
    n, k = idx.shape
    ref = _outputs(cfg.replace(tile_slots=0), state, sc.params, idx)
    # tiles of about N/3 rows (a last tile that overlaps), and of a divisor of N
    # below 2 * ROW_MULTIPLE (taken as it is) where N has one
    third = -(-(n // 3 + 1) // 16) * 16
    third += 16 if n % third == 0 else 0
    every = [third * k] + [d * k for d in range(2, 2 * tiles.ROW_MULTIPLE) if n % d == 0][-1:]
    assert n % tiles.tile_rows(n, k, every[0])
    for slots in every:
        rows = tiles.tile_rows(n, k, slots)
        assert rows < n
        out = _outputs(cfg.replace(tile_slots=slots), state, sc.params, idx)
        for key, a in ref.items():
            scale = float(jnp.max(jnp.abs(a))) or 1.0
            err = float(jnp.max(jnp.abs(out[key] - a))) / scale
            assert err < 1e-12, (name, rows, key, err)


@pytest.mark.parametrize("name", ["dam_break", "ghost_walls", "sod_variable_h",
                                  "taylor_green_shifting"])
def test_tiles_give_the_whole_passes_gradient(name):
    """d/d(x, v, params) of a scalar of the rates: tiled (each tile remat'ed) against
    the untiled pass, to 1e-10 (float64)."""
    sc, cfg, state, idx = _setup(name)
    n, k = idx.shape

    def loss(cfg):
        rhs = make_rhs(cfg)

        def f(x, v, params):
            rates, aux = rhs(dataclasses.replace(state, x=x, v=v), params, idx)
            out = jnp.sum(rates.dv ** 2) + jnp.sum(aux.p * aux.rho)
            if rates.du is not None:
                out = out + jnp.sum(rates.du ** 2)
            return out

        return jax.jit(jax.grad(f, argnums=(0, 1, 2)))(state.x, state.v, sc.params)

    ref = jax.tree_util.tree_leaves(loss(cfg.replace(tile_slots=0)))
    got = jax.tree_util.tree_leaves(loss(cfg.replace(tile_slots=(n // 3 + 1) * k)))
    for a, b in zip(ref, got):
        scale = float(jnp.max(jnp.abs(a))) or 1.0
        assert float(jnp.max(jnp.abs(a - b))) / scale < 1e-10


def test_tile_rows():
    """One tile below twice the slots, for tile_slots = 0, and off the CPU by default."""
    assert tiles.tile_rows(1000, 50, 0) == 1000
    assert tiles.tile_rows(1000, 50, 30_000) == 1000  # 50,000 slots < 2 * 30,000
    assert tiles.tile_rows(1000, 50, 10_000) == 192  # 200 rounded down to 16 rows
    assert tiles.tile_rows(1000, 50, 1_000) == 20  # below 2 * 16 rows: as it is
    assert tiles.tile_rows(10_000, 75, None) == (
        1744 if jax.default_backend() == "cpu" else 10_000)


def test_tiles_under_vmap_and_jvp():
    """A sweep's vmapped members and forward mode (jax.jvp) see the same tiled pass:
    each member's rates equal its own untiled rates, and the tangent the untiled one."""
    sc, cfg, state, idx = _setup("dam_break")
    n, k = idx.shape
    tiled = make_rhs(cfg.replace(tile_slots=(n // 3 + 5) * k))
    whole = make_rhs(cfg.replace(tile_slots=0))
    alphas = jnp.array([0.02, 0.3])
    params = jax.vmap(lambda a: dataclasses.replace(sc.params, alpha=a))(alphas)
    dv = jax.jit(jax.vmap(lambda p: tiled(state, p, idx)[0].dv))(params)
    for m in range(2):
        ref = whole(state, dataclasses.replace(sc.params, alpha=alphas[m]), idx)[0].dv
        assert float(jnp.max(jnp.abs(dv[m] - ref)) / jnp.max(jnp.abs(ref))) < 1e-12

    def tangent(rhs):
        f = lambda a: rhs(state, dataclasses.replace(sc.params, alpha=a), idx)[0].dv  # noqa: E731
        return jax.jit(lambda a: jax.jvp(f, (a,), (jnp.ones_like(a),))[1])(alphas[1])

    t_tiled, t_whole = tangent(tiled), tangent(whole)
    assert float(jnp.max(jnp.abs(t_whole))) > 0
    assert float(jnp.max(jnp.abs(t_tiled - t_whole)) / jnp.max(jnp.abs(t_whole))) < 1e-10
