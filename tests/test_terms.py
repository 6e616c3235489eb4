"""Each term on a few particles against a direct, loop-by-loop evaluation of the formula."""
import dataclasses
import math

import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph import kernels
from jaxsph.rhs import make_rhs
from jaxsph.state import Params
from helpers import cfg_for, neighbour_idx, random_cloud

H = 0.4


def _loops(state, prm, cfg):
    """Reference rates by explicit double loops (the formulas of the lecture notes)."""
    k = kernels.get(cfg.kernel)
    x, v, rho, m = (np.asarray(a) for a in (state.x, state.v, state.rho, state.m))
    u = None if state.u is None else np.asarray(state.u)
    n, d = x.shape
    a = float(prm.h_factor)
    if cfg.smoothing == "constant":
        hp = np.full(n, a * cfg.dx)
    else:
        hp = np.minimum(a * (m / rho) ** (1.0 / d), cfg.h_max)
    sym = {"mean": lambda p, q: 0.5 * (p + q), "harmonic": lambda p, q: 2 * p * q / (p + q),
           "min": min, "max": max}

    def W(r, i=0, j=0):
        if cfg.symmetrisation == "kernel_average" and cfg.smoothing == "variable":
            return 0.5 * (float(k.w(jnp.asarray(r), hp[i], d)) + float(k.w(jnp.asarray(r), hp[j], d)))
        hij = sym[cfg.symmetrisation](hp[i], hp[j])
        return float(k.w(jnp.asarray(r), hij, d))

    def dW(r, i=0, j=0):
        if cfg.symmetrisation == "kernel_average" and cfg.smoothing == "variable":
            return 0.5 * (float(k.dw_dr(jnp.asarray(r), hp[i], d)) + float(k.dw_dr(jnp.asarray(r), hp[j], d)))
        hij = sym[cfg.symmetrisation](hp[i], hp[j])
        return float(k.dw_dr(jnp.asarray(r), hij, d))

    if cfg.density == "summation":
        rho = np.array([sum(m[j] * W(np.linalg.norm(x[i] - x[j]), i, j) for j in range(n))
                        for i in range(n)])
    elif cfg.density == "normalised_summation":
        rho_t = np.array([sum(m[j] * W(np.linalg.norm(x[i] - x[j]), i, j) for j in range(n))
                          for i in range(n)])
        rho = np.array([rho_t[i] / sum(m[j] / rho_t[j] * W(np.linalg.norm(x[i] - x[j]), i, j)
                                       for j in range(n)) for i in range(n)])
    g, c0, rho0, gam = float(prm.gamma), float(prm.c0), float(prm.rho0), float(prm.gamma)
    if cfg.eos == "tait":
        B = c0**2 * rho0 / gam
        p = B * ((rho / rho0) ** gam - 1)
        c = c0 * (rho / rho0) ** ((gam - 1) / 2)
    else:  # gamma_law
        p = (gam - 1) * rho * u
        c = np.sqrt(gam * (gam - 1) * u)
    dv = np.zeros((n, d)); drho = np.zeros(n); du = np.zeros(n)
    alpha, beta = float(prm.alpha), float(prm.beta)
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            xij = x[i] - x[j]; r = np.linalg.norm(xij)
            h = 0.5 * (hp[i] + hp[j])  # the mean h of Pi_ij and of Morris' eta
            gradW = dW(r, i, j) * xij / r
            vij = v[i] - v[j]
            if "pressure" in cfg.effects:
                if cfg.pressure_gradient == "over_rho_squared":
                    dv[i] -= m[j] * (p[i] / rho[i]**2 + p[j] / rho[j]**2) * gradW
                else:
                    dv[i] -= m[j] * (p[i] + p[j]) / (rho[i] * rho[j]) * gradW
            Pi = 0.0
            if "artificial_viscosity" in cfg.effects and vij @ xij < 0:
                phi = 0.1 * h
                mu = h * (vij @ xij) / (r * r + phi * phi)
                Pi = (-alpha * 0.5 * (c[i] + c[j]) * mu + beta * mu * mu) / (0.5 * (rho[i] + rho[j]))
                dv[i] -= m[j] * Pi * gradW
            if "physical_viscosity" in cfg.effects:
                mu_d = float(prm.mu)
                dv[i] += m[j] * 2 * mu_d * (xij @ gradW) / (rho[i] * rho[j] * (r * r + 0.01 * h * h)) * vij
            if "continuity" in cfg.effects:
                drho[i] += m[j] * vij @ gradW
            if "density_diffusion" in cfg.effects:
                # 2 delta h c0 sum_j (rho_j - rho_i - rho^H_ji) x_ji . grad_i W / r^2 V_j
                # (Molteni & Colagrossi 2009; rho^H_ji of Fourtakas et al. 2019, Tait)
                rho_h = 0.0
                if cfg.diffusion_form == "fourtakas" and "gravity" in cfg.effects:
                    rho0, g = float(prm.rho0), np.asarray(prm.gravity)
                    B = float(prm.c0) ** 2 * rho0 / float(prm.gamma)
                    rho_h = rho0 * ((1 + rho0 * g @ (x[j] - x[i]) / B)
                                    ** (1 / float(prm.gamma)) - 1)
                drho[i] += (2 * float(prm.delta) * h * float(prm.c0)
                            * (rho[j] - rho[i] - rho_h) * (-xij @ gradW) / r**2
                            * m[j] / rho[j])
            if "energy" in cfg.effects:  # the pressure form's own work (Liu & Liu 2003)
                if cfg.pressure_gradient == "over_rho_squared":
                    own, both = p[i] / rho[i]**2, p[i] / rho[i]**2 + p[j] / rho[j]**2
                else:
                    own, both = p[i] / (rho[i] * rho[j]), (p[i] + p[j]) / (rho[i] * rho[j])
                if cfg.energy_form == "asymmetric":
                    du[i] += m[j] * (own + 0.5 * Pi) * vij @ gradW
                else:
                    du[i] += 0.5 * m[j] * (both + Pi) * vij @ gradW
        if "gravity" in cfg.effects:
            dv[i] += np.asarray(prm.gravity)
    return dv, drho, du, rho, p


CASES = [
    dict(kernel="cubic_spline", effects=("pressure",), density="summation", eos="tait"),
    dict(kernel="quintic", effects=("pressure",), density="summation", eos="tait",
         pressure_gradient="over_rho_product"),
    dict(kernel="quintic_spline", effects=("continuity", "pressure", "artificial_viscosity",
                                           "gravity"), density="continuity", eos="tait"),
    dict(kernel="bell", effects=("continuity", "pressure", "physical_viscosity"),
         density="continuity", eos="tait"),
    dict(kernel="cubic_spline", effects=("continuity", "pressure", "gravity",
                                         "density_diffusion"), density="continuity",
         eos="tait", diffusion_form="fourtakas", c0=30.0),
    dict(kernel="cubic_spline", effects=("continuity", "pressure", "gravity",
                                         "density_diffusion"), density="continuity",
         eos="tait", diffusion_form="molteni", c0=30.0),
    dict(kernel="gaussian", effects=("pressure", "artificial_viscosity", "energy"),
         density="summation", eos="gamma_law"),
    dict(kernel="quadratic", effects=("pressure", "artificial_viscosity", "energy"),
         density="summation", eos="gamma_law", energy_form="symmetric"),
    dict(kernel="cubic_spline", effects=("pressure", "artificial_viscosity"),
         density="normalised_summation", eos="tait"),
    dict(kernel="cubic_spline", effects=("pressure", "artificial_viscosity", "energy"),
         density="summation", eos="gamma_law", pressure_gradient="over_rho_product"),
    dict(kernel="cubic_spline", effects=("pressure", "artificial_viscosity", "energy"),
         density="summation", eos="gamma_law", pressure_gradient="over_rho_product",
         energy_form="symmetric"),
] + [
    dict(kernel="cubic_spline", effects=("pressure", "artificial_viscosity", "energy"),
         density="summation", eos="gamma_law", smoothing="variable", symmetrisation=s)
    for s in ("mean", "harmonic", "min", "max", "kernel_average")
] + [
    dict(kernel="quintic", effects=("continuity", "pressure", "physical_viscosity"),
         density="continuity", eos="tait", smoothing="variable", symmetrisation="harmonic"),
]


@pytest.mark.parametrize("fmt", ["sparse", "dense"])
@pytest.mark.parametrize("case", CASES, ids=lambda c: "-".join(
    [c["kernel"], c["density"], c.get("symmetrisation", "const"), *c["effects"],
     *([c["pressure_gradient"]] if "pressure_gradient" in c else []),
     *([c["energy_form"]] if "energy_form" in c else []),
     *([c["diffusion_form"]] if "diffusion_form" in c else [])]))
def test_rates_match_loops(case, fmt):
    # c0 = 30 where g . x_ji is in the formula: it keeps 1 + rho0 g . x_ji / B > 0
    case = dict(case)
    c0 = case.pop("c0", 3.0)
    energy = case["eos"] == "gamma_law"
    state = random_cloud(n=14, energy=energy)
    cfg = cfg_for(h=H, neighbour_format=fmt, **case)
    prm = Params.create(2, jnp.float64, h_factor=1.3, c0=c0, rho0=1.0,
                        gamma=1.4 if energy else 7.0, alpha=0.8, beta=1.5, mu=0.05,
                        gravity=[0.0, -9.81])
    rates, aux = make_rhs(cfg)(state, prm, neighbour_idx(state, cfg))
    dv, drho, du, rho, p = _loops(state, prm, cfg)
    np.testing.assert_allclose(np.asarray(aux.rho), rho, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(aux.p), p, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(rates.dv), dv, rtol=1e-10, atol=1e-10)
    if "continuity" in cfg.effects:
        np.testing.assert_allclose(np.asarray(rates.drho), drho, rtol=1e-10, atol=1e-12)
    if "energy" in cfg.effects:
        np.testing.assert_allclose(np.asarray(rates.du), du, rtol=1e-10, atol=1e-12)


def test_two_particles_by_hand():
    """Two particles at distance 0.5 h, cubic spline, 1D, linear EOS: numbers by hand."""
    h = 1.0
    from jaxsph.state import Config, State
    st = State(x=jnp.array([[0.0], [0.5]]), v=jnp.zeros((2, 1)), rho=jnp.ones(2),
               m=jnp.array([1.0, 1.0]), kind=jnp.zeros(2, jnp.int32))
    cfg = Config(dim=1, lo=(-5.0,), hi=(5.0,), periodic=(False,), dx=1.0, h_max=h,
                 effects=("pressure",), density="summation", eos="linear", dtype="float64")
    prm = Params.create(1, jnp.float64, h_factor=1.0, c0=1.0)
    rates, aux = make_rhs(cfg)(st, prm, neighbour_idx(st, cfg))
    # W(0) = 2/3, W(0.5) = 2/3 - 1/4 + 1/16 = 0.4791666..; rho = 2/3 + 0.47916 = 1.14583
    rho = 2 / 3 + (2 / 3 - 0.25 + 0.0625)
    assert float(aux.rho[0]) == pytest.approx(rho, rel=1e-14)
    # dW/dr(0.5) = -2q + 1.5 q^2 = -1 + 0.375 = -0.625; grad_0 W_01 = dW/dr * (x0-x1)/r = +0.625
    p = rho  # c = 1
    a0 = -1.0 * (2 * p / rho**2) * 0.625
    assert float(rates.dv[0, 0]) == pytest.approx(a0, rel=1e-13)
    assert float(rates.dv[1, 0]) == pytest.approx(-a0, rel=1e-13)


def test_grad_h_density_is_self_consistent():
    """With grad-h terms, rho_i = sum_j m_j W(r_ij, h_i) and h_i = a (m_i/rho_i)^(1/d)
    hold together after the Newton steps (Omega_i is checked through the equations it
    enters, in the test below)."""
    state = random_cloud(n=40, spread=1.0, seed=4, energy=True)
    cfg = cfg_for(h=0.6, smoothing="variable", grad_h=True, newton_iterations=8,
                  effects=("pressure", "energy"), density="summation", eos="gamma_law")
    prm = Params.create(2, jnp.float64, h_factor=1.3, gamma=1.4)
    rates, aux = make_rhs(cfg)(state, prm, neighbour_idx(state, cfg))
    k = kernels.get(cfg.kernel)
    x, m = np.asarray(state.x), np.asarray(state.m)
    h, rho = np.asarray(aux.h), np.asarray(aux.rho)
    resid6 = np.max(np.abs(h / (1.3 * (m / rho) ** 0.5) - 1))
    # from a cold start (h from an input density 2.5x off; steps are capped at +-30%)
    assert resid6 < 1e-10
    _, aux2 = make_rhs(cfg.replace(newton_iterations=2))(state, prm, neighbour_idx(state, cfg))
    resid2 = np.max(np.abs(np.asarray(aux2.h) / (1.3 * (m / np.asarray(aux2.rho)) ** 0.5) - 1))
    assert resid6 < 0.1 * resid2  # Newton converges
    r = np.linalg.norm(x[:, None] - x[None], axis=-1)
    direct = np.array([np.sum(m * np.asarray(k.w(jnp.asarray(r[i]), h[i], 2))) for i in range(len(m))])
    np.testing.assert_allclose(rho, direct, rtol=1e-10)


def test_grad_h_force_and_energy_rate_are_the_derivatives_of_the_thermal_energy():
    """With grad-h terms (Price 2012, sec. 3.2) the SPH equations are the Euler-Lagrange
    equations of L = sum_j m_j (v_j^2/2 - u_j(rho_j)) with rho_j the self-consistent
    density of the h-rho solve and u_j = K_j rho_j^(gamma-1)/(gamma-1) at fixed entropy K_j.
    So, independently of the formulas in pressure.py and energy.py:

    * m_i dv_i/dt = -dE/dx_i with E(x) = sum_j m_j u_j(rho_j(x)) (central differences of
      positions), and
    * du_i/dt = p_i/rho_i^2 d rho_i/dt along the motion x + t v (central differences in t).

    Both hold only with Omega_i = 1 + h_i/(d rho_i) sum_j m_j dW(r_ij, h_i)/dh_i: without
    it (Omega = 1) the energy rate is off by more than 5% for most particles here."""
    state = random_cloud(n=40, spread=1.0, seed=4, energy=True)
    cfg = cfg_for(h=0.6, smoothing="variable", grad_h=True, newton_iterations=30,
                  effects=("pressure", "energy"), density="summation", eos="gamma_law")
    gam = 1.4
    prm = Params.create(2, jnp.float64, h_factor=1.3, gamma=gam)
    rhs = make_rhs(cfg)
    idx = neighbour_idx(state, cfg)  # skin 0, a support of 2 h_max: all pairs listed
    rates, aux = rhs(state, prm, idx)
    rho0, p0, m = np.asarray(aux.rho), np.asarray(aux.p), np.asarray(state.m)
    assert np.max(np.asarray(aux.h)) < 0.99 * cfg.h_max  # no particle's h is capped
    K = p0 / rho0**gam  # each particle's entropy, held fixed

    def rho_at(x):
        st = dataclasses.replace(state, x=jnp.asarray(x), rho=jnp.asarray(rho0))
        return np.asarray(rhs(st, prm, idx)[1].rho)

    energy_at = lambda x: float(np.sum(m * K * rho_at(x) ** (gam - 1) / (gam - 1)))  # noqa: E731
    x0, eps = np.asarray(state.x), 1e-6
    force = m[:, None] * np.asarray(rates.dv)
    for i in (0, 7, 19, 33):
        for a in range(2):
            e = np.zeros_like(x0)
            e[i, a] = eps
            fd = -(energy_at(x0 + e) - energy_at(x0 - e)) / (2 * eps)
            assert fd == pytest.approx(force[i, a], rel=1e-6, abs=1e-9 * np.abs(force).max())
    v0 = np.asarray(state.v)
    drho_dt = (rho_at(x0 + eps * v0) - rho_at(x0 - eps * v0)) / (2 * eps)
    np.testing.assert_allclose(np.asarray(rates.du), p0 / rho0**2 * drho_dt, rtol=1e-6)
    # the same rate with Omega = 1, p_i/rho_i^2 sum_j m_j v_ij . grad_i W(r_ij, h_i), is
    # off by the grad-h factor: the check above can tell
    k, h = kernels.get(cfg.kernel), np.asarray(aux.h)
    xij, vij = x0[:, None] - x0[None], v0[:, None] - v0[None]
    r = np.linalg.norm(xij, axis=-1)
    rs = np.where(r > 0, r, 1.0)
    dw = np.where(r > 0, np.asarray(k.dw_dr(jnp.asarray(rs), jnp.asarray(h)[:, None], 2)), 0.0)
    du_plain = p0 / rho0**2 * np.sum(m[None] * np.sum(vij * xij, -1) * dw / rs, axis=1)
    off = np.abs(du_plain / (p0 / rho0**2 * drho_dt) - 1)
    assert np.median(off) > 0.05, off
    # both energy forms conserve momentum and total energy exactly (to round-off)
    for form in ("asymmetric", "symmetric"):
        rt, _ = make_rhs(cfg.replace(energy_form=form))(state, prm, idx)
        dv, du = np.asarray(rt.dv), np.asarray(rt.du)
        work = np.abs(m * np.sum(v0 * dv, -1)).sum()
        assert abs(np.sum(m * (np.sum(v0 * dv, -1) + du))) < 1e-12 * work
        np.testing.assert_allclose(np.sum(m[:, None] * dv, 0), 0.0,
                                   atol=1e-13 * np.abs(m[:, None] * dv).sum())


@pytest.mark.parametrize("viscosity", [("artificial_viscosity",), ("physical_viscosity",),
                                       ("artificial_viscosity", "physical_viscosity")])
@pytest.mark.parametrize("pgrad", ["over_rho_squared", "over_rho_product"])
@pytest.mark.parametrize("form", ["asymmetric", "symmetric"])
def test_the_energy_equation_conserves_energy_with_either_pressure_gradient(pgrad, form,
                                                                            viscosity):
    """sum_i m_i (v_i . dv_i/dt + du_i/dt) = 0 to round-off on a random gamma-law cloud
    with artificial and/or physical viscosity, for both pressure-gradient forms and both
    energy forms: the pressure work is the momentum form's own, and each viscosity's heat
    is the kinetic energy it takes out. With the p/rho^2 work beside the product form
    (before) dE/dt was 1.5% of the kinetic-to-internal exchange; without the Morris
    heating (before, 12-24) the physical viscosity's whole dissipation was lost."""
    state = random_cloud(n=30, spread=1.0, seed=7, energy=True)
    cfg = cfg_for(h=H, kernel="cubic_spline", effects=("pressure", *viscosity, "energy"),
                  density="summation", eos="gamma_law", pressure_gradient=pgrad,
                  energy_form=form)
    prm = Params.create(2, jnp.float64, h_factor=1.3, gamma=1.4, alpha=1.0, beta=2.0,
                        mu=0.05)
    rhs = make_rhs(cfg)
    idx = neighbour_idx(state, cfg)
    rt, _ = rhs(state, prm, idx)
    m, v = np.asarray(state.m), np.asarray(state.v)
    dke = np.sum(m * np.sum(v * np.asarray(rt.dv), -1))
    du = np.sum(m * np.asarray(rt.du))
    assert abs(dke) > 1e-3  # the cloud exchanges energy
    assert abs(dke + du) < 1e-12 * abs(dke), (dke, du)
    if viscosity == ("physical_viscosity",):
        # the viscous part alone: what the force takes out, the heating puts in
        rt0, _ = rhs(state, dataclasses.replace(prm, mu=jnp.zeros_like(prm.mu)), idx)
        d_visc = np.sum(m * np.sum(v * (np.asarray(rt.dv) - np.asarray(rt0.dv)), -1))
        heat = np.sum(m * (np.asarray(rt.du) - np.asarray(rt0.du)))
        assert d_visc < -1e-4, d_visc  # the viscosity dissipates
        np.testing.assert_allclose(heat, -d_visc, rtol=1e-12)


@pytest.mark.parametrize("spacing", [1.0, 1.25])
def test_normalised_summation_follows_the_particles(spacing):
    """On a uniform periodic lattice (a full support everywhere) the normalised density
    equals the plain sum m sum_j W_ij, i.e. it follows the particle spacing; the density
    the state carries from the previous step (here 2 rho0) plays no part.  A lagged
    denominator would return that previous density unchanged: 2 for every spacing."""
    from jaxsph.state import Config, State
    n, dx0 = 12, 0.1
    dx = dx0 * spacing  # the lattice expanded by `spacing` per axis, masses unchanged
    g = (np.arange(n) + 0.5) * dx
    x = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    st = State(x=jnp.asarray(x), v=jnp.zeros_like(jnp.asarray(x)),
               rho=jnp.full(n * n, 2.0), m=jnp.full(n * n, dx0 * dx0),
               kind=jnp.zeros(n * n, jnp.int32))
    rho = {}
    for dens in ("summation", "normalised_summation"):
        cfg = Config(dim=2, lo=(0.0, 0.0), hi=(n * dx,) * 2, periodic=(True, True), dx=dx0,
                     h_max=1.3 * dx0, kernel="quintic_spline", effects=("pressure",),
                     density=dens, eos="tait", dtype="float64", skin=0.0)
        prm = Params.create(2, jnp.float64, h_factor=1.3, c0=10.0, rho0=1.0)
        _, aux = make_rhs(cfg)(st, prm, neighbour_idx(st, cfg))
        rho[dens] = np.asarray(aux.rho)
    np.testing.assert_allclose(rho["normalised_summation"], rho["summation"], rtol=1e-12)
    # and the plain sum is the lattice density m/dx^2 to the kernel's lattice error
    np.testing.assert_allclose(rho["summation"], 1.0 / spacing**2, rtol=2e-2)


def test_normalised_summation_on_the_shock_tube():
    """Sod (490 particles, variable h) with the normalised summation density against the
    exact Riemann solution at t = 0.2: L1(rho) <= 5e-3 within 0.35 of the diaphragm
    (measured 3.9e-3; plain summation 2.6e-3 on the same particles; with a lagged
    denominator the rarefaction kept rho = 1 and L1 was 0.18)."""
    from jaxsph import exact, scene
    from jaxsph.simulate import Simulation
    sets = [f"block.{i}.dx={d}" for i, d in enumerate((0.00125, 0.01, 0.00125, 0.01))]
    sc = scene.load("cases/sod_shock_tube_1d.toml", sets + ["sph.density=normalised_summation"])
    sim = Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame, n_frames=sc.n_frames,
                     steps_per_frame=sc.steps_per_frame, log=lambda m: None)
    s = sim.run()
    fluid = np.asarray(s.kind) == 0
    x, r = np.asarray(s.x[:, 0])[fluid], np.asarray(s.rho)[fluid]
    ex = exact.sample((1.0, 0.0, 1.0), (0.125, 0.0, 0.1), x, 0.2, gamma=1.4)["rho"]
    near = np.abs(x) < 0.35
    assert np.mean(np.abs(r - ex)[near]) <= 5e-3


def test_derived_fields_at_j_use_the_senders_own_fields():
    """``ctx.j('p_rho2')`` divides the pressure j has in this pass (a ghost image's
    hydrostatic pressure, ``j_fields``) by rho_j^2, and ``ctx.i`` keeps i's own p: a
    derived field computed once from i's fields would give the ghost pass the wrong
    pressure at j."""
    from jaxsph.pairs import Pairs
    from jaxsph.terms import Context
    from jaxsph.state import State
    rng = np.random.default_rng(5)
    n = 6
    x = rng.uniform(0, 1, (n, 2))
    cfg = cfg_for(2, effects=("pressure",), neighbour_format="dense")
    st = State(x=jnp.asarray(x), v=jnp.zeros((n, 2)), rho=jnp.asarray(rng.uniform(0.9, 1.1, n)),
               m=jnp.ones(n), kind=jnp.zeros(n, jnp.int32))
    idx = jnp.asarray([[j for j in range(n) if j != i] for i in range(n)], jnp.int32)
    pairs = Pairs.build(st.x, idx, cfg)
    p = jnp.asarray(rng.uniform(1.0, 2.0, n))
    p_image = p + 10.0
    ctx = Context(pairs=pairs, cfg=cfg, params=None, state=st, rho=st.rho, p=p, c=None,
                  h=0.5, W=None, F=None, j_fields={"p": p_image})
    rho = np.asarray(st.rho)
    np.testing.assert_allclose(np.asarray(ctx.j("p_rho2")),
                               (np.asarray(p_image) / rho ** 2)[np.asarray(idx)], rtol=1e-14)
    np.testing.assert_allclose(np.broadcast_to(np.asarray(ctx.i("p_rho2")), (n, n - 1)),
                               (np.asarray(p) / rho ** 2)[:, None] * np.ones((1, n - 1)),
                               rtol=1e-14)
    np.testing.assert_allclose(np.asarray(ctx.j("vol")), (1.0 / rho)[np.asarray(idx)],
                               rtol=1e-14)


@pytest.mark.parametrize("fmt", ["sparse", "dense"])
def test_a_lone_particle_feels_nothing(fmt):
    """One particle, no neighbours: zero rates in either list format.  The sparse list's
    (2, M) index array was taken for 2 rows of particles and tiled ('tiles of rows need
    the dense neighbour format')."""
    from jaxsph.state import Config, State
    cfg = Config(dim=2, lo=(0.0, 0.0), hi=(1.0, 1.0), periodic=(False, False), dx=0.1,
                 h_max=0.13, effects=("continuity", "pressure", "artificial_viscosity"),
                 density="continuity", eos="tait", neighbour_format=fmt, dtype="float64",
                 skin=0.0)
    st = State(x=jnp.array([[0.5, 0.5]]), v=jnp.array([[0.3, -0.2]]), rho=jnp.ones(1),
               m=jnp.full(1, 0.01), kind=jnp.zeros(1, jnp.int32))
    prm = Params.create(2, jnp.float64, h_factor=1.3, c0=10.0, rho0=1.0)
    # padding only (index N = 1), as jax-md allocates a list with no pairs
    idx = jnp.ones((2, 4) if fmt == "sparse" else (1, 4), jnp.int32)
    rates, aux = make_rhs(cfg)(st, prm, idx)
    np.testing.assert_array_equal(np.asarray(rates.dv), 0.0)
    np.testing.assert_array_equal(np.asarray(rates.drho), 0.0)
    assert float(aux.rho[0]) == 1.0
