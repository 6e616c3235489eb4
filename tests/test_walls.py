"""Wall treatments against their defining formulas and against explicit references."""
import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph import neighbours, walls
from jaxsph.kernels import get as get_kernel
from jaxsph.rhs import make_rhs
from jaxsph.scene import SceneError, loads
from jaxsph.simulate import SimulationError, Simulation
from jaxsph.state import Config, Params, State

jax.config.update("jax_enable_x64", True)


def _rhs(st, cfg, prm):
    search = neighbours.make(cfg, warn=False)
    nb = search.allocate(st.x)
    return jax.jit(make_rhs(cfg))(st, prm, nb.idx)


def _lattice(nx, ny, dx, y0=0.0):
    g = np.stack(np.meshgrid((np.arange(nx) + 0.5) * dx, y0 + (np.arange(ny) + 0.5) * dx,
                             indexing="ij"), -1).reshape(-1, 2)
    return g


def test_adami_pressure_is_exact_for_a_hydrostatic_field():
    """p_w = sum_f W (p_f + rho_f g.x_wf) / sum_f W reproduces p = rho0 g (H - y) at the
    wall particles exactly when the fluid holds that linear field (Adami et al. 2012)."""
    dx, H, g, rho0 = 0.1, 1.0, 9.81, 1000.0
    xf = _lattice(10, 10, dx)
    xw = _lattice(10, 3, dx, y0=-0.3)
    x = np.concatenate([xf, xw])
    n = len(x)
    kind = np.r_[np.zeros(len(xf), np.int32), np.ones(len(xw), np.int32)]
    # fluid density from Tait so that p_f = rho0 g (H - y) exactly
    c0, gam = 200.0, 7.0  # rho_f within 0.03% of rho0
    B = c0**2 * rho0 / gam
    pf = rho0 * g * (H - xf[:, 1])
    rhof = rho0 * (1 + pf / B) ** (1 / gam)
    rho = np.r_[rhof, np.full(len(xw), rho0)]
    st = State(x=jnp.asarray(x), v=jnp.zeros((n, 2)), rho=jnp.asarray(rho),
               m=jnp.full(n, rho0 * dx * dx), kind=jnp.asarray(kind))
    cfg = Config(dim=2, lo=(0.0, -0.3), hi=(1.0, 1.0), periodic=(True, False), dx=dx,
                 h_max=1.3 * dx, kernel="quintic_spline", density="continuity",
                 effects=("continuity", "pressure", "gravity"), skin=0.03, dtype="float64",
                 has_walls=True, walls=(walls.WallModel("dummy", "adami", "zero"),))
    prm = Params.create(2, jnp.float64, c0=c0, rho0=rho0, gamma=gam, gravity=[0.0, -g])
    _, aux = _rhs(st, cfg, prm)
    # the loop reference: the same sums written out for each wall particle, with rho_f
    kern = get_kernel("quintic_spline")
    h = 1.3 * dx
    for w in range(len(xf), n, 7):
        d = x[w] - xf
        d[:, 0] -= np.round(d[:, 0])  # periodic in x, box length 1
        r = np.linalg.norm(d, axis=1)
        W = np.asarray(kern.w(r, h, 2))
        ref = np.sum(W * (pf + rhof * (-g) * d[:, 1])) / np.sum(W)
        assert float(aux.p[w]) == pytest.approx(ref, rel=1e-12)
    # and the linear field is reproduced at every wall particle with fluid in reach
    sel = np.asarray(aux.p)[len(xf):] != 0
    # rho_f (Tait) differs from rho0 by O(p/(7B)) = 3e-4: agreement to that order
    np.testing.assert_allclose(np.asarray(aux.p)[len(xf):][sel],
                               rho0 * g * (H - xw[sel, 1]), rtol=5e-4)


_TANK = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "cases",
                     "hydrostatic_tank_2d.toml")
_GHOST_TANK_WALLS = """
[[ghost]]
side = "left"
at = 0.0
[[ghost]]
side = "right"
at = 0.1
[[ghost]]
side = "bottom"
at = 0.0

"""


def _diffusion_rates(text, sets):
    """d rho/dt of the density diffusion alone, per fluid particle, for each form (the
    rates with the term less those without it)."""
    out = {}
    for form in (None, "molteni", "fourtakas"):
        extra = (["effects.density_diffusion=false"] if form is None
                 else [f"effects.density_diffusion.form={form}"])
        sc = loads(text, overrides=sets + extra + ["scene.dtype=float64"])
        rates, _ = _rhs(sc.state, sc.cfg, sc.params)
        out[form] = np.asarray(rates.drho)[np.asarray(sc.state.kind) == 0]
    return out["molteni"] - out[None], out["fourtakas"] - out[None]


@pytest.mark.parametrize("walls_kind", ["adami", "ghost"])
def test_density_diffusion_leaves_a_still_tank_alone(walls_kind):
    """The hydrostatic tank's initial state (the Tait column in balance, dp/dy = -rho g),
    with Adami dummy walls or ghost planes.  Molteni's density diffusion moves its
    density at once: max |d rho/dt| / rho0 is 0.12 /s (the cut supports at the free
    surface and the walls see the hydrostatic gradient).  Fourtakas' form takes the
    hydrostatic part out; rho^H_ji = rho(p0 + rho0 g . x_ji) - rho0 weighs the pair's
    pressure difference with rho0 where the column's own density is up to g H / c0^2
    higher, so what remains falls as 1/c0^2.  Measured, max |D_fourtakas| /
    max |D_molteni|: Adami walls 1.0e-3 at c0 = 10 sqrt(g H) and 9.7e-6 at 100 sqrt(g H);
    ghosts 0.049 and 4.9e-4 (an image carries its source's density, so its hydrostatic
    part is taken at the source's position: at the image's the ratio stays at 1.0)."""
    text = open(_TANK).read().replace("[effects]",
                                      "[effects]\ndensity_diffusion = { delta = 0.1 }")
    if walls_kind == "ghost":
        i, j = text.index('[[block]]\nname = "tank"'), text.index("[time]")
        text = text[:i] + _GHOST_TANK_WALLS + text[j:]
    ratios = []
    for factor in (10.0, 100.0):
        d_m, d_f = _diffusion_rates(text, [f"eos.c0.factor={factor}"])
        ratios.append(np.abs(d_f).max() / np.abs(d_m).max())
        if factor == 10.0:
            assert np.abs(d_m).max() / 1000.0 > 0.05  # Molteni's: a real rate
    bound = 2e-3 if walls_kind == "adami" else 0.07
    assert ratios[0] < bound
    # the remainder is of order g H / c0^2: about 100 times smaller at 10 times c0
    assert ratios[1] < ratios[0] / 90.0


def _row_accelerations(path, sets, text=None):
    """dv_y / |g| of the scene's initial state (the file at ``path``, or ``text``), per
    fluid row (bottom first), averaged over the columns more than 3 dx from a side wall."""
    text = open(path).read() if text is None else text
    sc = loads(text, overrides=sets + ["scene.dtype=float64"])
    rates, _ = _rhs(sc.state, sc.cfg, sc.params)
    x, fl = np.asarray(sc.state.x), np.asarray(sc.state.kind) == 0
    y, a = x[fl, 1], np.asarray(rates.dv)[fl, 1] / 9.81
    dx = float(sc.cfg.dx)
    inner = (x[fl, 0] > x[fl, 0].min() + 3 * dx) & (x[fl, 0] < x[fl, 0].max() - 3 * dx)
    rows = np.unique(np.round(y / dx - 0.5).astype(int))
    return np.array([a[inner & (np.round(y / dx - 0.5).astype(int) == r)].mean()
                     for r in rows])


def test_walls_that_keep_their_cells_volume_hold_the_balanced_columns_floor():
    """The Tait column in balance over Adami walls, at t = 0 (2D tank, 20 rows deep, and
    the dam break's column, 40 rows).  Inside the fluid every row feels the cubic
    spline's lattice error, a_y = +0.0105 g (sum_j V_j x_ij (x) grad_i W_ij = 1.0105 I at
    h = 1.3 dx).  The bottom row feels the same only where the wall particles keep their
    cell's volume (``wall_volume = 'cell'``: they weigh rho_w V_w).  With their mass kept
    (the default), rho_w > rho_w^0 leaves the wall half of the row's support with less
    volume, and (p_i / rho_i^2) sum_j m_j grad_i W_ij pulls the row down in proportion to
    its pressure: -0.17 g at 20 rows, -0.34 g at 40 (:func:`jaxsph.walls.wall_masses`)."""
    pull = {}
    for name in ("hydrostatic_tank_2d", "dam_break_2d"):
        path = os.path.join(os.path.dirname(__file__), "..", "cases", f"{name}.toml")
        cell = _row_accelerations(path, ["block.1.wall_volume=cell"])
        interior = cell[2:-3]
        assert np.allclose(interior, 0.0105, atol=5e-4)  # the lattice's own error
        assert abs(cell[0] - interior.mean()) < 5e-4 and abs(cell[1] - interior.mean()) < 5e-4
        mass = _row_accelerations(path, [])
        np.testing.assert_allclose(mass[2:-3], interior, atol=1e-6)  # away from the wall
        pull[name] = mass[0] - interior.mean()
    assert -0.2 < pull["hydrostatic_tank_2d"] < -0.15
    # the pull grows with the pressure at the floor: twice the depth, twice the pull
    assert 1.8 < pull["dam_break_2d"] / pull["hydrostatic_tank_2d"] < 2.2


@pytest.mark.parametrize("pressure", ["evolved", "adami"])
def test_a_hydrostatic_wall_block_starts_the_tank_in_balance(pressure):
    """``hydrostatic`` on the wall block, as on the water's, gives its particles the
    balanced column's density continued below the floor, and the mass that goes with it:
    the bottom rows then start with the interior's lattice error only, with the wall's
    mass kept.  From walls at rho0, evolved walls hold no pressure at the start (the
    bottom row falls at 9.3 g) and Adami walls pull it down (-0.17 g)."""
    text = open(_TANK).read()
    assert text.count("density = 1000.0") == 1  # the wall block's
    hydro = text.replace("density = 1000.0", "hydrostatic = { surface = 0.1, g = 9.81 }")
    sets = [f"block.1.wall_pressure={pressure}"]
    a = _row_accelerations(None, sets, text=hydro)
    interior = a[2:-3].mean()
    assert abs(interior - 0.0105) < 5e-4
    assert abs(a[0] - interior) < 1e-3 and abs(a[1] - interior) < 1e-3
    a0 = _row_accelerations(None, sets, text=text)
    assert a0[0] < (-5.0 if pressure == "evolved" else -0.1)


def test_walls_that_keep_their_cells_volume_keep_their_density_with_summation():
    """With summation density the step would set a wall particle's state.rho to its
    extrapolated density; a wall of ``wall_volume = 'cell'`` keeps its block's, the
    reference of its volume, and its mass in the sums follows rho_w (Poiseuille flow,
    Adami walls)."""
    path = os.path.join(os.path.dirname(__file__), "..", "cases", "poiseuille_2d.toml")
    sets = ["block.1.wall_volume=cell", "block.2.wall_volume=cell", "scene.dtype=float64"]
    sc = loads(open(path).read(), overrides=sets)
    assert sc.cfg.density == "summation"
    wall = np.asarray(sc.state.kind) != 0
    rho0 = np.asarray(sc.state.rho)[wall]
    sim = Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame, n_frames=1,
                     steps_per_frame=sc.steps_per_frame, log=lambda m: None)
    sim.run()
    np.testing.assert_array_equal(np.asarray(sim.carry.state.rho)[wall], rho0)
    rho_w = np.asarray(sim.carry.aux.rho)[wall]
    assert np.abs(rho_w - rho0).max() > 1e-6  # the extrapolation moved them
    m = walls.wall_masses(sim.carry.state, sim.carry.aux.rho,
                          walls.cell_volume_codes(sc.cfg))
    np.testing.assert_allclose(np.asarray(m)[wall],
                               rho_w * np.asarray(sc.state.m)[wall] / rho0, rtol=1e-12)


def test_density_diffusion_forms_agree_without_gravity():
    """Without gravity rho^H_ji = 0: both forms are Molteni's term, and the Fourtakas
    correction is not compiled."""
    text = open(_TANK).read().replace("[effects]",
                                      "[effects]\ndensity_diffusion = { delta = 0.1 }")
    text = text.replace("gravity = [0.0, -9.81]\n", "").replace(
        'c0 = { rule = "depth", factor = 10.0 }', "c0 = 9.9").replace(  # 10 sqrt(g H)
        'hydrostatic = { surface = 0.1, g = 9.81 }', 'density = "1000 * (1 + 0.05 * x * y)"')
    d_m, d_f = _diffusion_rates(text, [])
    assert np.abs(d_m).max() / 1000.0 > 0.01  # a density field the term diffuses
    np.testing.assert_array_equal(d_f, d_m)


def test_adami_velocity_is_twice_the_wall_velocity_minus_the_shepard_mean():
    dx = 0.1
    xf = _lattice(10, 6, dx)
    xw = _lattice(10, 3, dx, y0=-0.3)
    x = np.concatenate([xf, xw])
    n = len(x)
    vw = np.array([0.3, 0.0])
    v = np.r_[np.stack([xf[:, 1] ** 2, 0.1 * xf[:, 0]], 1), np.tile(vw, (len(xw), 1))]
    kind = np.r_[np.zeros(len(xf), np.int32), np.ones(len(xw), np.int32)]
    st = State(x=jnp.asarray(x), v=jnp.asarray(v), rho=jnp.ones(n), m=jnp.full(n, dx * dx),
               kind=jnp.asarray(kind))
    cfg = Config(dim=2, lo=(0.0, -0.3), hi=(1.0, 0.6), periodic=(True, False), dx=dx,
                 h_max=1.3 * dx, kernel="cubic_spline", density="continuity",
                 effects=("continuity", "pressure"), skin=0.03, dtype="float64",
                 has_walls=True, walls=(walls.WallModel("dummy", "evolved", "adami"),))
    prm = Params.create(2, jnp.float64, c0=1.0, rho0=1.0)
    search = neighbours.make(cfg, warn=False)
    nb = search.allocate(st.x)
    from jaxsph.pairs import Pairs
    from jaxsph.smoothing import pair_kernel
    pairs = Pairs.build(st.x, nb.idx, cfg)
    w, _ = pair_kernel(get_kernel(cfg.kernel), pairs.r, 0.13, 0.13, cfg)
    _, _, v_visc = walls.adami_fields(pairs, w, st, st.rho, st.rho, prm, cfg,
                                      __import__("jaxsph.eos", fromlist=["get"]).get("tait"))
    kern = get_kernel("cubic_spline")
    for k in range(len(xf), n, 5):
        d = x[k] - xf
        d[:, 0] -= np.round(d[:, 0])
        W = np.asarray(kern.w(np.linalg.norm(d, axis=1), 0.13, 2))
        if W.sum() == 0:
            np.testing.assert_allclose(np.asarray(v_visc[k]), vw)
            continue
        vt = (W[:, None] * v[: len(xf)]).sum(0) / W.sum()
        np.testing.assert_allclose(np.asarray(v_visc[k]), 2 * vw - vt, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(np.asarray(v_visc[: len(xf)]), v[: len(xf)])


@pytest.mark.parametrize("slip", ["no_slip", "free_slip"])
@pytest.mark.parametrize("density", ["summation", "normalised_summation", "continuity"])
def test_ghost_images_equal_explicit_mirror_particles(slip, density):
    """Ghost passes over the neighbour list give the same rates on the fluid as an
    explicit copy of every fluid particle mirrored across the wall (y = 0)."""
    rng = np.random.default_rng(3)
    dx = 0.05
    xf = _lattice(20, 8, dx) + rng.uniform(-0.15, 0.15, (160, 2)) * dx
    xf[:, 1] = np.abs(xf[:, 1])  # all on the fluid side
    n = len(xf)
    vf = rng.normal(size=(n, 2))
    rho = 1.0 + 0.01 * rng.normal(size=n)
    effects = (("continuity",) if density == "continuity" else ()) + (
        "pressure", "artificial_viscosity", "physical_viscosity")
    base = dict(dim=2, lo=(0.0, -0.5), hi=(1.0, 0.5), periodic=(True, False), dx=dx,
                h_max=1.3 * dx, kernel="quintic_spline", density=density, effects=effects,
                skin=0.02, dtype="float64", neighbour_format="sparse")
    prm = Params.create(2, jnp.float64, c0=10.0, rho0=1.0, mu=0.01, alpha=0.5, beta=0.5)
    st = State(x=jnp.asarray(xf), v=jnp.asarray(vf), rho=jnp.asarray(rho),
               m=jnp.full(n, dx * dx), kind=jnp.zeros(n, jnp.int32))
    ghost = walls.Ghost(axis=1, at=0.0, side=1, slip=slip)
    r_g, aux_g = _rhs(st, Config(**base, ghosts=(ghost,)), prm)
    xm = xf * np.array([1.0, -1.0])
    vm = -vf if slip == "no_slip" else vf * np.array([1.0, -1.0])
    st2 = State(x=jnp.asarray(np.r_[xf, xm]), v=jnp.asarray(np.r_[vf, vm]),
                rho=jnp.asarray(np.r_[rho, rho]), m=jnp.full(2 * n, dx * dx),
                kind=jnp.zeros(2 * n, jnp.int32))
    r_e, aux_e = _rhs(st2, Config(**base), prm)
    np.testing.assert_allclose(np.asarray(aux_g.rho), np.asarray(aux_e.rho)[:n], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(r_g.dv), np.asarray(r_e.dv)[:n], rtol=1e-9,
                               atol=1e-9 * np.abs(np.asarray(r_e.dv)).max())
    if density == "continuity":
        np.testing.assert_allclose(np.asarray(r_g.drho), np.asarray(r_e.drho)[:n],
                                   rtol=1e-9, atol=1e-9 * np.abs(np.asarray(r_e.drho)).max())


def test_repulsive_force_is_monaghans_formula():
    """dv_i = D [(r0/r)^12 - (r0/r)^4] x_ij / r^2 from a boundary particle within r0,
    nothing beyond r0, and no SPH coupling to the boundary particle: the pair has a
    pressure (rho = 1.05 rho0), approaches (artificial viscosity acts) and has a density
    rate under continuity, all of which act when the second particle is fluid."""
    D, r0 = 2.0, 0.1
    for r in (0.06, 0.09, 0.11):
        x = np.array([[0.5, 0.5 + r], [0.5, 0.5]])
        cfg = Config(dim=2, lo=(0.0, 0.0), hi=(1.0, 1.0), periodic=(False, False), dx=0.1,
                     h_max=0.13, effects=("pressure", "continuity", "artificial_viscosity",
                                          "wall_repulsion"), skin=0.03,
                     dtype="float64", has_walls=True, density="continuity",
                     walls=(walls.WallModel("repulsive"),))
        prm = Params.create(2, jnp.float64, wall_D=D, wall_r0=r0, c0=1.0, rho0=1.0,
                            alpha=1.0, beta=2.0)
        q = r0 / r
        expect = D * (q**12 - q**4) / r**2 * r if r < r0 else 0.0
        rates = {}
        for kinds in ([0, 1], [0, 0]):
            st = State(x=jnp.asarray(x), v=jnp.asarray([[0.0, -0.3], [0.0, 0.0]]),
                       rho=jnp.full(2, 1.05), m=jnp.full(2, 0.01),
                       kind=jnp.asarray(kinds, jnp.int32))
            rates[kinds[1]], _ = _rhs(st, cfg, prm)
        # the same pair between two fluid particles: pressure, viscosity and continuity act
        assert abs(float(rates[0].dv[0, 1])) > 1e-2 and abs(float(rates[0].drho[0])) > 1e-3
        np.testing.assert_allclose(np.asarray(rates[1].dv[0]), [0.0, expect], rtol=1e-12,
                                   atol=1e-14)
        assert float(rates[1].drho[0]) == 0.0


TANK = """
[scene]
dim = 2
[domain]
lo = [-0.1, -0.1]
hi = [1.1, 1.0]
[sph]
density = "continuity"
integrator = "leapfrog"
[eos]
type = "tait"
rho0 = 1.0
c0 = 10.0
[effects]
{effects}
[[block]]
lo = [0.3, 0.2]
hi = [0.6, 0.5]
dx = 0.05
density = 1.0
velocity = [0.0, {vy}]
{walls}
[time]
t_end = 0.2
dt = 5e-4
"""

FRAME = """
[[block]]
kind = "wall"
shape = "frame"
lo = [0.0, 0.0]
hi = [1.0, 0.8]
dx = 0.05
density = 1.0
layers = {layers}
{extra}
"""


def test_a_particle_through_a_wall_stops_the_run_with_its_index():
    """No pressure coupling to the wall particles' far side: particles thrown at the floor
    at 10 m/s must either be stopped by the wall or reported; here (no wall model force
    beyond the dummy particles' pressure, dt large) they go through and the run says so."""
    sc = loads(TANK.format(effects="", vy=-10.0, walls=FRAME.format(layers=3, extra="")),
               file="thrown.toml")
    sim = Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame, n_frames=sc.n_frames,
                     steps_per_frame=sc.steps_per_frame, log=lambda m: None)
    with pytest.raises(SimulationError, match=r"crossed a wall; \d+ particle\(s\): #\d+") as e:
        sim.run()
    assert sim.stats.crossings > 0
    assert e.value.time < 0.2


@pytest.mark.parametrize("walls_text, match", [
    (FRAME.format(layers=1, extra=""),
     r"block\[1\].layers: 1 row of dummy particles \(depth 0.05\) does not fill"),
    (FRAME.format(layers=3, extra='boundary = "ghost"'),
     r"block\[1\].boundary: unknown value 'ghost'.*allowed: dummy, repulsive"),
    (FRAME.format(layers=3, extra='wall_pressure = "adamy"'),
     r"did you mean 'adami'"),
    (FRAME.format(layers=3, extra='boundary = "repulsive"\nwall_velocity = "adami"'),
     r"wall_pressure and wall_velocity are for dummy walls"),
    # a dummy surface: one row, accepted, and the fluid leaked through it (a crossing at
    # step 131 of the tank)
    (FRAME.replace('shape = "frame"', 'shape = "surface"').replace("layers = {layers}\n", "")
     .format(extra=""), r"block\[1\].shape: 1 row of dummy particles .* a surface is one "
                        r"row of particles, for repulsive walls; use shape = 'frame'"),
    (FRAME.format(layers=3, extra='wall_volume = "cell"'),
     r"block\[1\].wall_volume: is for dummy walls with wall_pressure = 'adami'"),
    ('[[ghost]]\nside = "bottom"\nat = 0.3', r"fluid particle\(s\) inside a wall"),
    ('[[ghost]]\nside = "botom"', r"ghost\[0\].side: unknown value 'botom' \(did you mean 'bottom'\?\)"),
    ('[[ghost]]\nside = "bottom"\nvelocity = [0.0, 1.0]', r"moves only along itself"),
    # two planes on one side counted the images twice (bottom rho 1235 for 998), exit 0
    ('[[ghost]]\nside = "bottom"\n[[ghost]]\nside = "bottom"\nat = 0.1',
     r"ghost\[1\].side: ghost\[0\] already stands on the bottom side: one ghost plane per "
     r"side"),
    # a plane through a row of centres: each there is its own image (a crossing at step 2)
    ('[[ghost]]\nside = "bottom"\nat = 0.225', r"block\[0\]: 6 fluid particle\(s\) on the "
     r"plane of ghost\[0\]"),
    # free slip mirrors the tangential velocity unchanged: a wall velocity did nothing
    ('[[ghost]]\nside = "bottom"\nslip = "free_slip"\nvelocity = [1.0, 0.0]',
     r"ghost\[0\].velocity: a free-slip wall exerts no tangential stress"),
    ('[[block]]\nkind = "wall"\nlo = [0.41, 0.0]\nhi = [0.51, 0.3]\ndx = 0.05\ndensity = 1.0',
     r"block\[0\]: \d+ fluid particle\(s\) inside a wall"),
])
def test_bad_walls(walls_text, match):
    with pytest.raises(SceneError, match=match):
        loads(TANK.format(effects="", vy=0.0, walls=walls_text), file="walls.toml")


BOX_BEYOND = ('[[block]]\nkind = "wall"\nlo = [-0.4, 0.0]\nhi = [-0.1, 0.8]\ndx = 0.05\n'
              'density = 1.0')


@pytest.mark.parametrize("walls_text", [FRAME.format(layers=8, extra=""), BOX_BEYOND],
                         ids=["frame_8_layers", "box_beyond_the_domain"])
def test_walls_beyond_the_domains_margin_get_cells_of_their_own(walls_text):
    """Wall particles 0.275 outside the domain, past the one cut-off (0.1495) of cells
    beyond it: jax-md folded them onto the cells across the box, which filled up
    (layers = 100 on the dam break: 9 GB and 50 s to allocate). The cells now reach
    them: every particle is inside the cell box, a cell holds no more than a lattice's
    share, and the list has exactly the pairs within its radius."""
    sc = loads(TANK.format(effects="", vy=0.0, walls=walls_text), file="walls.toml")
    assert sc.cfg.cells_lo
    search = neighbours.make(sc.cfg, warn=False)
    xs = np.asarray(search.shift(sc.state.x))
    assert np.all(xs >= 0) and np.all(xs < neighbours.cell_box(sc.cfg))
    with neighbours.quiet():
        nb = search.allocate(sc.state.x)
    # a cell of the box holds at most a lattice's share of the dx = 0.05 particles
    box = neighbours.cell_box(sc.cfg)
    cell = box / np.floor(box / neighbours.cutoff(sc.cfg))
    assert nb.cell_list_capacity <= int(np.prod(np.floor(cell / 0.05) + 1) * 1.25)
    x, n = np.asarray(sc.state.x, np.float64), sc.state.n
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    r = get_kernel(sc.cfg.kernel).kappa * sc.cfg.h_max + sc.cfg.skin
    idx = np.asarray(nb.idx)
    got = np.zeros((n, n), bool)
    rows = np.repeat(np.arange(n), idx.shape[1])
    keep = idx.ravel() < n
    got[rows[keep], idx.ravel()[keep]] = True
    clear = np.abs(d - r) > 1e-5 * r  # pairs on the radius itself: float32 decides
    np.testing.assert_array_equal(got[clear], ((d < r) & ~np.eye(n, dtype=bool))[clear])


def test_a_cut_off_far_below_the_domain_is_refused_before_it_fills_the_memory():
    """h_factor 1e-4 (a typo for 1.3) asked for a 1.9e9-cell list: out of memory, with a
    traceback; h_factor 1e-30 a jax-md ValueError. Both are refused at load: their
    support does not reach a neighbour. A domain of 1e5 x 1e5 around a small block, at a
    sound h, would need 4e11 cells: refused too."""
    for hf in (1e-4, 1e-30):
        with pytest.raises(SceneError, match=r"sph.h_factor: h_factor .* gives a kernel "
                                             r"support kappa h = .*, no more than"):
            loads(TANK.format(effects="", vy=0.0, walls="").replace(
                '[sph]\n', f'[sph]\nh_factor = {hf}\n'), file="walls.toml")
    with pytest.raises(SceneError, match=r"domain: the domain spans .* cells of the "
                                         r"neighbour cut-off"):
        loads(TANK.format(effects="", vy=0.0, walls="").replace(
            "hi = [1.1, 1.0]", "hi = [1e5, 1e5]").replace("[scene]\n", '[scene]\ndtype = "float64"\n'),
            file="walls.toml")


def test_fluid_blocks_have_no_boundary_model():
    text = TANK.format(effects="", vy=0.0, walls="").replace(
        "velocity = [0.0, 0.0]", 'velocity = [0.0, 0.0]\nboundary = "dummy"')
    with pytest.raises(SceneError, match=r"block\[0\].boundary: only wall blocks"):
        loads(text, file="walls.toml")


def test_ghost_on_a_periodic_axis_is_refused():
    text = TANK.format(effects="", vy=0.0, walls='[[ghost]]\nside = "left"').replace(
        "hi = [1.1, 1.0]", "hi = [1.1, 1.0]\nperiodic = [true, false]")
    with pytest.raises(SceneError, match=r"ghost\[0\].side: axis 0 is periodic"):
        loads(text, file="walls.toml")


@pytest.mark.parametrize("variant, present", [
    ("", set()),
    ('wall_pressure = "adami"', {"wall_extrapolation"}),
    ('boundary = "repulsive"', {"wall_repulsion"}),
    ("ghost", {"ghost_walls"}),
    ("ghost_repulsive", {"ghost_walls", "wall_repulsion"}),
])
def test_wall_terms_are_compiled_only_when_named(variant, present):
    """The step of a scene with dummy walls holds no extrapolation, repulsion or image
    pass; each wall model adds exactly its own (read from the jaxpr's named scopes)."""
    from test_effects import _scopes
    if variant.startswith("ghost"):
        rep = "\nrepulsive = true" if variant == "ghost_repulsive" else ""
        w = "".join(f'[[ghost]]\nside = "{s}"{rep}\n' for s in ("left", "right", "bottom"))
        w += "[repulsion]\nD = 1.0\n" if rep else ""
    else:
        w = FRAME.format(layers=3, extra=variant)
        w += "[repulsion]\nD = 1.0\n" if "repulsive" in variant else ""
    sc = loads(TANK.format(effects="", vy=0.0, walls=w), file="walls.toml")
    search = neighbours.make(sc.cfg, warn=False)
    idx = search.allocate(sc.state.x).idx
    jaxpr = jax.make_jaxpr(lambda s: make_rhs(sc.cfg)(s, sc.params, idx))(sc.state).jaxpr
    scopes = _scopes(jaxpr)
    for name in ("wall_extrapolation", "wall_repulsion", "ghost_walls"):
        assert (name in scopes) == (name in present), (name, variant)


def test_a_box_wall_too_thin_for_the_kernel_is_refused():
    """Box-shaped dummy walls (channel plates) must also fill the support: 2 rows of the
    quintic spline's 3.9 dx."""
    with pytest.raises(SceneError, match=r"block\[1\]: 2 rows of dummy particles .* make the "
                                         r"box 4 rows of dx thick"):
        from jaxsph.scene import load
        load("cases/poiseuille_2d.toml", ["block.1.lo=[0.0, -5.0e-5]",
                                          "domain.lo=[0.0, -5.0e-5]"])


def test_repulsive_ghosts_reach_the_first_row_and_no_further():
    """The first fluid row is dx/2 from a ghost plane: the default r0 is that gap (sph.dx
    kicked the row off the wall: an overflow, two skin halvings, then a density stop);
    an r0 reaching past it is refused, naming the gap."""
    w = "".join(f'[[ghost]]\nside = "{s}"\nat = {at}\nrepulsive = true\n'
                for s, at in (("left", 0.3), ("right", 0.6), ("bottom", 0.2)))  # the block's edges
    sc = loads(TANK.format(effects="", vy=0.0, walls=w + "[repulsion]\nD = 1.0\n"),
               file="walls.toml")
    assert float(sc.params.wall_r0) == pytest.approx(0.5 * sc.cfg.dx)
    with pytest.raises(SceneError, match=r"repulsion.r0: .* reaches past the first fluid row, "
                                         r".* from a repulsive ghost plane"):
        loads(TANK.format(effects="", vy=0.0,
                          walls=w + f"[repulsion]\nD = 1.0\nr0 = {sc.cfg.dx}\n"),
              file="walls.toml")


REPULSIVE_FLOOR = """
[[block]]
kind = "wall"
shape = "surface"
boundary = "repulsive"
lo = [0.2, 0.2]
hi = [0.7, 0.8]
dx = 0.025
sides = ["bottom"]
[repulsion]
D = 1.0
"""


def test_a_repulsive_wall_blocks_r0_reaches_the_first_row_and_no_further():
    """The floor's particles stand 0.025 below the first fluid row (dx = 0.05): the
    default r0 is that gap, as for a repulsive ghost plane. A larger r0 kicked the row at
    the first step (the force limit on dt fell 2x); an r0 beyond kappa h_max = 0.13 gave a
    force cut at the neighbour list's reach and a dt of 5e-9 s (r0 = 0.3): both refused."""
    sc = loads(TANK.format(effects="", vy=0.0, walls=REPULSIVE_FLOOR), file="walls.toml")
    assert float(sc.params.wall_r0) == pytest.approx(0.025)
    with pytest.raises(SceneError, match=r"repulsion.r0: 0.05 reaches past the first fluid "
                                         r"row, 0.025 from the particles of block\[1\]"):
        loads(TANK.format(effects="", vy=0.0, walls=REPULSIVE_FLOOR + "r0 = 0.05"),
              file="walls.toml")
    with pytest.raises(SceneError, match=r"repulsion.r0: 0.3 is beyond the kernel support "
                                         r"kappa h_max = 0.13"):
        loads(TANK.format(effects="", vy=0.0, walls=REPULSIVE_FLOOR + "r0 = 0.3"),
              file="walls.toml")


def test_min_distance_matches_all_pairs():
    from jaxsph.scene import _min_distance
    rng = np.random.default_rng(0)
    for dim in (1, 2, 3):
        a, b = rng.uniform(0, 1, (300, dim)), rng.uniform(0.5, 1.5, (200, dim))
        d = np.min(np.linalg.norm(a[:, None] - b[None], axis=-1))
        for r in (0.5 * d, 1.01 * d, 0.3):
            got = _min_distance(a, b, r)
            assert (got is None) if d >= r else got == pytest.approx(d, rel=1e-12)


def test_min_distance_takes_the_minimum_image_on_periodic_axes():
    """A wall block's particles near one face of a periodic axis are close to fluid near
    the other face: the minimum image, against all pairs by brute force, with the
    corners of two periodic axes; a non-periodic axis keeps plain distances."""
    from jaxsph.scene import _min_distance
    rng = np.random.default_rng(1)
    for periodic, b_lo in (((True, False), (0.93, 0.0)), ((True, True), (0.93, 0.93))):
        L = np.array([1.0, 1.0])
        a = rng.uniform(0.0, 0.08, (50, 2))  # near the lower faces
        b = rng.uniform(b_lo, np.add(b_lo, 0.07), (40, 2))  # close through the upper ones
        d = a[:, None] - b[None]
        per = np.array(periodic)
        d = np.where(per, d - L * np.round(d / L), d)
        want = np.min(np.linalg.norm(d, axis=-1))
        got = _min_distance(a, b, 0.3, ((0.0, 0.0), (1.0, 1.0), periodic))
        assert got == pytest.approx(want, rel=1e-12)
        assert want < np.min(np.linalg.norm(a[:, None] - b[None], axis=-1))


@pytest.mark.parametrize("shape, boundary, rows", [("frame", "dummy", 3),
                                                    ("surface", "repulsive", 1)])
def test_a_1d_wall_without_sides_closes_both_ends(shape, boundary, rows):
    """In 1D a frame or surface wall that names no sides stands at both ends of the tube.
    The 2D and 3D default, left, right and bottom, has no 'bottom' in 1D, and such a
    wall was refused ('unknown side').  A frame has its rows of dummy particles beyond
    each end; a surface has one particle on each end."""
    text = f"""
[scene]
dim = 1
[domain]
lo = [-0.5]
hi = [1.5]
[sph]
density = "continuity"
integrator = "leapfrog"
[eos]
type = "tait"
rho0 = 1.0
c0 = 10.0
[[block]]
lo = [0.0]
hi = [1.0]
dx = 0.05
density = 1.0
[[block]]
kind = "wall"
shape = "{shape}"
boundary = "{boundary}"
lo = [0.0]
hi = [1.0]
dx = 0.05
density = 1.0
REPULSION
[time]
t_end = 0.001
dt = 1e-4
"""
    # at rest and without gravity D = 'auto' has no scale: give one
    sc = loads(text.replace("REPULSION", "[repulsion]\nD = 1.0" if boundary == "repulsive"
                            else ""), file="tube.toml")
    x = np.asarray(sc.state.x)[np.asarray(sc.state.kind) != 0, 0]
    assert np.sum(x <= 1e-4) == rows and np.sum(x >= 1.0 - 1e-4) == rows, x


def test_a_wall_r0_past_the_lists_reach_is_refused_in_sweeps_and_flagged_in_runs():
    """wall_r0 is a Params leaf, so a sweep member or a fit can set it past kappa h_max
    (0.13 here), where the force would stop at the neighbour list's reach without a word.
    A sweep refuses such a member as the scene file does, a Simulation given one refuses
    it, and a rollout flags it (H_RANGE)."""
    import dataclasses

    from inverse import sweep
    from jaxsph.simulate import H_RANGE, make_rollout
    sc = loads(TANK.format(effects="", vy=0.0, walls=REPULSIVE_FLOOR), file="walls.toml")
    assert sc.value_problem("wall_r0", 0.025) is None  # the gap to the first row
    assert "reaches past the first fluid row" in sc.value_problem("wall_r0", 0.13)
    with pytest.raises(sweep.SweepError, match=r"--param wall_r0 0.3 is beyond the kernel "
                                               r"support kappa h_max = 0.13"):
        sweep.run_sweep(sc, {"wall_r0": np.array([0.02, 0.3])}, keep_frames=False)
    prm = dataclasses.replace(sc.params, wall_r0=jnp.asarray(0.3, sc.params.wall_r0.dtype))
    with pytest.raises(SimulationError, match=r"wall_r0 0.3 is beyond the kernel support"):
        Simulation(sc.cfg, sc.state, prm, t_frame=sc.t_frame, n_frames=1,
                   steps_per_frame=sc.steps_per_frame, log=lambda m: None)
    # a rollout (what a fit runs) flags every step it takes with such an r0
    search = neighbours.make(sc.cfg, warn=False)
    nbrs = neighbours.allocate_with_room(search, sc.state.x)
    k = sc.cfg.rebuild_every
    roll = make_rollout(sc.cfg, search, k, checkpoint="none")
    weak = dataclasses.replace(prm, wall_D=jnp.asarray(1e-12, prm.wall_D.dtype))
    assert int(roll(sc.state, weak, nbrs)[1]) == H_RANGE
    assert int(roll(sc.state, dataclasses.replace(weak, wall_r0=sc.params.wall_r0),
                    nbrs)[1]) == 0


def test_a_fits_wall_r0_bound_past_the_lists_reach_is_refused(tmp_path, capsys):
    from helpers import jaxsph_main
    scene = tmp_path / "floor.toml"
    scene.write_text(TANK.format(effects="", vy=0.0, walls=REPULSIVE_FLOOR))
    calib = tmp_path / "c.toml"
    calib.write_text(f'[case]\nfile = "{scene}"\nt_end = 0.002\n'
                     '[parameters]\nwall_r0 = {{ initial = 0.02, upper = 0.3 }}\n'
                     '[reference]\ntwin = {{ wall_r0 = 0.022 }}\n'
                     '[observable]\nfield = "vy"\npoints = [[0.45, 0.3]]\n'.replace("{{", "{")
                     .replace("}}", "}"))
    rc, _, err = jaxsph_main(capsys, "calibrate", str(calib))
    assert rc == 2 and "parameters.wall_r0: upper: wall_r0 0.3 is beyond the kernel " \
                       "support kappa h_max = 0.13" in err, err
