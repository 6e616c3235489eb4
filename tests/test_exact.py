"""Tests for the analytic reference solutions in jaxsph.exact (pure NumPy)."""

import numpy as np
import pytest

from jaxsph.exact import (
    couette_velocity,
    hydrostatic_density_tait,
    hydrostatic_pressure,
    hydrostatic_pressure_tait,
    poiseuille_velocity,
    sample,
    star_state,
    taylor_green_kinetic_energy_ratio,
    taylor_green_pressure,
    taylor_green_umax,
    taylor_green_velocity,
)

GAMMA = 1.4
SOD_L = (1.0, 0.0, 1.0)
SOD_R = (0.125, 0.0, 0.1)


def _trapz(f, x):
    return float(np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(x)))


# --------------------------------------------------------------------------- #
# Riemann solver
# --------------------------------------------------------------------------- #
def test_sod_star_state():
    p, u = star_state(SOD_L, SOD_R, GAMMA)
    assert p == pytest.approx(0.30313, rel=1e-5)
    assert u == pytest.approx(0.92745, rel=1e-5)


def test_sod_sampled_plateaus_and_shock_position():
    t, x0 = 0.2, 0.0
    x = np.linspace(-0.5, 0.5, 200_001)  # dx = 5e-6
    sol = sample(SOD_L, SOD_R, x, t, GAMMA, x0=x0)
    u_star = 0.92745
    x_contact = x0 + u_star * t
    x_shock = x0 + 0.2 * 1.75216  # Toro: S_R = 1.75216

    def at(xq):
        return {k: v[np.argmin(np.abs(x - xq))] for k, v in sol.items()}

    # plateaus (Toro Table 4.3), sampled well inside each region
    left_star = at(0.5 * (x_contact + (x0 + (u_star - 0.997) * t)))  # between fan tail and contact
    right_star = at(0.5 * (x_contact + x_shock))
    # the table rounds to 5 digits (exact rho*R = 0.2655737...): half a unit in the last place
    assert left_star["rho"] == pytest.approx(0.42632, abs=5e-6)
    assert right_star["rho"] == pytest.approx(0.26557, abs=5e-6)
    for st in (left_star, right_star):
        assert st["p"] == pytest.approx(0.30313, rel=1e-5)
        assert st["u"] == pytest.approx(0.92745, rel=1e-5)
    # shock: last point with rho above the midpoint of the jump
    i = np.nonzero(sol["rho"] > 0.5 * (0.26557 + 0.125))[0][-1]
    assert abs(x[i] - x_shock) < 2e-5  # grid 5e-6 + table rounding 1e-6
    # undisturbed states outside the waves
    assert at(-0.45)["rho"] == 1.0 and at(0.45)["rho"] == 0.125
    # e = p / ((gamma-1) rho)
    np.testing.assert_allclose(sol["e"], sol["p"] / (0.4 * sol["rho"]), rtol=1e-14)


# Toro (2009) Table 4.3 (tests 2-5): left, right, p*, u*, rho*L, rho*R
TORO_TESTS = [
    ((1.0, -2.0, 0.4), (1.0, 2.0, 0.4), 0.00189, 0.0, 0.02185, 0.02185),
    ((1.0, 0.0, 1000.0), (1.0, 0.0, 0.01), 460.894, 19.5975, 0.57506, 5.99924),
    ((1.0, 0.0, 0.01), (1.0, 0.0, 100.0), 46.0950, -6.19633, 5.99242, 0.57511),
    ((5.99924, 19.5975, 460.894), (5.99242, -6.19633, 46.0950), 1691.64, 8.68975, 14.2823, 31.0426),
]


@pytest.mark.parametrize("case", TORO_TESTS, ids=["test2", "test3", "test4", "test5"])
def test_toro_star_states(case):
    left, right, p_ref, u_ref, rL_ref, rR_ref = case
    p, u = star_state(left, right, GAMMA)
    if p_ref < 0.01:  # Table 4.3 prints 0.00189 (3 significant digits)
        assert p == pytest.approx(p_ref, rel=1e-2)
        rtol_rho = 1e-3  # 0.02185 is printed to 4 digits
    else:
        assert p == pytest.approx(p_ref, rel=1e-4)
        rtol_rho = 1e-4
    if u_ref == 0.0:
        assert abs(u) < 1e-12
    else:
        assert u == pytest.approx(u_ref, rel=1e-4)
    # star densities, sampled just either side of the contact
    eps = 1e-9
    sol = sample(left, right, np.array([u - eps, u + eps]), 1.0, GAMMA)
    assert sol["rho"][0] == pytest.approx(rL_ref, rel=rtol_rho)
    assert sol["rho"][1] == pytest.approx(rR_ref, rel=rtol_rho)


def test_star_state_solves_pressure_function():
    # Toro's f(p*) = 0, evaluated independently of the solver's internals
    g = GAMMA

    def fK(p, rho, pk):
        c = np.sqrt(g * pk / rho)
        if p > pk:
            A, B = 2 / ((g + 1) * rho), (g - 1) / (g + 1) * pk
            return (p - pk) * np.sqrt(A / (p + B))
        return 2 * c / (g - 1) * ((p / pk) ** ((g - 1) / (2 * g)) - 1)

    for left, right, *_ in TORO_TESTS + [(SOD_L, SOD_R)]:
        p, u = star_state(left, right, g)
        fl, fr = fK(p, left[0], left[2]), fK(p, right[0], right[2])
        du = right[1] - left[1]
        scale = abs(du) + np.sqrt(g * left[2] / left[0]) + np.sqrt(g * right[2] / right[0])
        assert abs(fl + fr + du) < 1e-10 * scale
        assert u == pytest.approx(0.5 * (left[1] + right[1]) + 0.5 * (fr - fl), abs=1e-10 * scale)


def test_vacuum_generation():
    left, right = (1.0, -4.0, 0.4), (1.0, 4.0, 0.4)
    c = np.sqrt(GAMMA * 0.4)
    assert 2 * (2 * c) / (GAMMA - 1) < 8.0  # the pressure positivity condition fails
    p, u = star_state(left, right, GAMMA)
    assert p == 0.0 and u == 0.0
    x0, t = 0.3, 0.1
    x = np.linspace(-1.0, 1.6, 5001)  # includes x0 exactly (index 2500)
    sol = sample(left, right, x, t, GAMMA, x0=x0)
    i0 = np.argmin(np.abs(x - x0))
    assert abs(x[i0] - x0) < 1e-12
    assert sol["rho"][i0] == 0.0 and sol["p"][i0] == 0.0 and sol["e"][i0] == 0.0
    for k in ("rho", "u", "p", "e"):
        assert np.all(np.isfinite(sol[k])), k
    for k in ("rho", "p", "e"):
        assert np.all(sol[k] >= 0.0), k
    # vacuum exactly between the fronts u_L + 2c/(g-1) and u_R - 2c/(g-1)
    s_front = 4.0 - 2 * c / (GAMMA - 1)
    s = (x - x0) / t
    vac = sol["rho"] == 0.0
    assert np.all(vac[np.abs(s) < s_front - 1e-9])
    assert not np.any(vac[np.abs(s) > s_front + 1e-9])
    # the fans reach the undisturbed states at the heads u -/+ ... -(4 + c), 4 + c
    assert np.all(sol["rho"][s < -(4 + c)] == 1.0) and np.all(sol["rho"][s > 4 + c] == 1.0)
    # velocity is continuous (no jump larger than a fan increment)
    assert np.max(np.abs(np.diff(sol["u"]))) < 0.5


def test_vacuum_initial_state_right():
    left, right = (1.0, 0.0, 1.0), (0.0, 0.0, 0.0)
    c = np.sqrt(GAMMA)
    p, u = star_state(left, right, GAMMA)
    assert p == 0.0 and u == pytest.approx(2 * c / (GAMMA - 1), rel=1e-14)
    x = np.linspace(-2.0, 8.0, 2001)
    sol = sample(left, right, x, 1.0, GAMMA)
    assert np.all(sol["rho"][x > u + 1e-9] == 0.0)
    assert np.all(sol["rho"][x < u - 1e-9] > 0.0)
    assert np.all(np.isfinite(sol["u"]))


@pytest.mark.parametrize(
    "left,right,t",
    [
        (SOD_L, SOD_R, 0.2),
        ((1.0, -2.0, 0.4), (1.0, 2.0, 0.4), 0.15),  # Toro test 2 (near vacuum)
        ((1.0, 0.0, 1000.0), (1.0, 0.0, 0.01), 0.012),  # Toro test 3 (strong shock)
        ((1.0, -4.0, 0.4), (1.0, 4.0, 0.4), 0.1),  # vacuum generation
    ],
    ids=["sod", "test2", "test3", "vacuum"],
)
def test_mass_conservation(left, right, t):
    a, b, x0 = -1.0, 1.0, 0.1
    x = np.linspace(a, b, 2_000_001)  # dx = 1e-6 -> trapezoid error per jump <= |jump| dx / 2
    rho = sample(left, right, x, t, GAMMA, x0=x0)["rho"]
    # the waves must stay inside the domain, so the boundary states are the initial ones
    assert rho[0] == left[0] and rho[-1] == right[0]
    m0 = left[0] * (x0 - a) + right[0] * (b - x0)
    # mass balance: dM/dt = (rho u)(a) - (rho u)(b); the fluid leaves the box if u_L < 0 < u_R
    m_t = m0 + t * (left[0] * left[1] - right[0] * right[1])
    assert _trapz(rho, x) == pytest.approx(m_t, rel=1e-6)


def test_sod_momentum_and_energy_balance():
    # d/dt int rho u = p_L - p_R (fluid at rest at the boundaries); int E is constant
    t, a, b = 0.2, -1.0, 1.0
    x = np.linspace(a, b, 2_000_001)
    sol = sample(SOD_L, SOD_R, x, t, GAMMA)
    mom = _trapz(sol["rho"] * sol["u"], x)
    assert mom == pytest.approx(t * (SOD_L[2] - SOD_R[2]), rel=1e-5)
    E = sol["rho"] * (sol["e"] + 0.5 * sol["u"] ** 2)
    E0 = (SOD_L[2] * (0 - a) + SOD_R[2] * (b - 0)) / (GAMMA - 1)
    assert _trapz(E, x) == pytest.approx(E0, rel=1e-6)


def test_sample_t0_returns_initial_data():
    x = np.array([-1.0, -1e-12, 1e-12, 1.0])
    sol = sample(SOD_L, SOD_R, x, 0.0, GAMMA)
    np.testing.assert_array_equal(sol["rho"], [1.0, 1.0, 0.125, 0.125])
    np.testing.assert_array_equal(sol["p"], [1.0, 1.0, 0.1, 0.1])


def test_invalid_inputs():
    with pytest.raises(ValueError):
        star_state((1.0, 0.0, -1.0), SOD_R)
    with pytest.raises(ValueError):
        star_state(SOD_L, SOD_R, gamma=1.0)
    with pytest.raises(ValueError):
        sample(SOD_L, SOD_R, [0.0], -1.0)


# --------------------------------------------------------------------------- #
# Start-up Poiseuille / Couette (Morris, Fox & Zhu 1997)
# --------------------------------------------------------------------------- #
# Morris et al. parameters: L = 1 mm, nu = 1e-6 m^2/s, F = 1e-4 m/s^2 -> v_max = 1.25e-5 m/s
PL, PNU, PF = 1e-3, 1e-6, 1e-4
T_VISC = PL**2 / PNU  # viscous time, 1 s


def test_poiseuille_initial_and_steady():
    y = np.linspace(0.0, PL, 401)
    peak = PF * PL**2 / (8 * PNU)
    v0 = poiseuille_velocity(y, 0.0, PL, PNU, PF)
    assert np.max(np.abs(v0)) < 1e-3 * peak
    v_inf = poiseuille_velocity(y, 100 * T_VISC, PL, PNU, PF)
    parab = PF / (2 * PNU) * y * (PL - y)
    assert np.all(parab >= 0.0) and parab.max() == pytest.approx(peak, rel=1e-12)
    np.testing.assert_allclose(v_inf, parab, rtol=0, atol=1e-10 * peak)
    # monotone start-up at the centreline and positive for F > 0
    tc = np.array([0.01, 0.05, 0.1, 0.3, 1.0]) * T_VISC
    vc = poiseuille_velocity(PL / 2, tc, PL, PNU, PF)
    assert np.all(vc > 0) and np.all(np.diff(vc) > 0)


def test_poiseuille_satisfies_pde_and_bcs():
    # v_t = nu v_yy + F; central differences, dt = 1e-5 T, dy = 1e-3 L
    y = np.linspace(0.05, 0.95, 19) * PL
    dt, dy = 1e-5 * T_VISC, 1e-3 * PL

    def v(yy, tt):
        return poiseuille_velocity(yy, tt, PL, PNU, PF)

    for t in np.array([0.01, 0.05, 0.2]) * T_VISC:
        vt = (v(y, t + dt) - v(y, t - dt)) / (2 * dt)
        vyy = (v(y + dy, t) - 2 * v(y, t) + v(y - dy, t)) / dy**2
        resid = vt - (PNU * vyy + PF)
        assert np.max(np.abs(resid)) < 1e-4 * PF, t
        assert np.max(np.abs(v(np.array([0.0, PL]), t))) < 1e-12 * PF * T_VISC


def test_couette_satisfies_pde_and_bcs():
    L, nu, v0 = 1e-3, 1e-6, 2.5e-5
    T = L**2 / nu
    y = np.linspace(0.05, 0.95, 19) * L
    dt, dy = 1e-5 * T, 1e-3 * L

    def v(yy, tt):
        return couette_velocity(yy, tt, L, nu, v0)

    for t in np.array([0.01, 0.05, 0.2]) * T:
        vt = (v(y, t + dt) - v(y, t - dt)) / (2 * dt)
        vyy = (v(y + dy, t) - 2 * v(y, t) + v(y - dy, t)) / dy**2
        # relative to the largest v_t (which is ~ v0 / (T sqrt(t/T)) near the moving wall)
        assert np.max(np.abs(vt - nu * vyy)) < 1e-4 * np.max(np.abs(vt)), t
        # boundary values: plate at rest and moving plate
        vb = v(np.array([0.0, L]), t)
        assert abs(vb[0]) < 1e-12 * v0 and vb[1] == pytest.approx(v0, rel=1e-12)
    # starts from rest (up to Gibbs ~ v0/N away from the moving wall) and tends to linear
    yi = np.linspace(0.0, 0.8, 81) * L
    assert np.max(np.abs(v(yi, 0.0))) < 1e-2 * v0
    np.testing.assert_allclose(v(y, 100 * T), v0 * y / L, rtol=0, atol=1e-12 * v0)


def test_hydrostatic_pressure():
    H, rho0, g = 0.6, 1000.0, 9.81
    y = np.linspace(0.0, H, 7)
    p = hydrostatic_pressure(y, H, rho0, g)
    assert p[-1] == 0.0 and p[0] == pytest.approx(rho0 * g * H, rel=1e-14)
    np.testing.assert_allclose(np.diff(p) / np.diff(y), -rho0 * g, rtol=1e-10)


def test_tait_column_is_in_balance():
    """dp/dy = -rho(y) g (central differences of the closed form, to 1e-9), p and rho
    are related by the Tait EOS, p = 0 and rho = rho0 at the surface, and the profile
    tends to rho0 g (H - y) as c0 grows: 0.49% above it at the floor at c0 = 10 sqrt(g H),
    0.0049% at 1000 sqrt(g H)."""
    H, rho0, g, gam = 0.1, 1000.0, 9.81, 7.0
    c0 = 10.0 * np.sqrt(g * H)
    y = np.linspace(0.0, H, 41)
    p = hydrostatic_pressure_tait(y, H, rho0, g, c0, gam)
    rho = hydrostatic_density_tait(y, H, rho0, g, c0, gam)
    e = 1e-4 * H  # truncation (e / H)^2 ~ 1e-8 of the curvature term; round-off 1e-12
    dp = (hydrostatic_pressure_tait(y[1:-1] + e, H, rho0, g, c0, gam)
          - hydrostatic_pressure_tait(y[1:-1] - e, H, rho0, g, c0, gam)) / (2 * e)
    np.testing.assert_allclose(dp, -rho[1:-1] * g, rtol=1e-9)
    B = c0**2 * rho0 / gam
    np.testing.assert_allclose(p, B * ((rho / rho0) ** gam - 1.0), rtol=1e-12, atol=1e-9)
    assert p[-1] == 0.0 and rho[-1] == rho0
    lin = hydrostatic_pressure(0.0, H, rho0, g)
    assert hydrostatic_pressure_tait(0.0, H, rho0, g, c0, gam) / lin - 1 == pytest.approx(
        g * H / (2 * c0**2), rel=0.02)  # 0.0049: the second-order term
    assert hydrostatic_pressure_tait(0.0, H, rho0, g, 100 * c0, gam) / lin - 1 == \
        pytest.approx(g * H / (2 * (100 * c0) ** 2), rel=1e-3)


# --------------------------------------------------------------------------- #
# Taylor-Green vortex
# --------------------------------------------------------------------------- #
TG = dict(U=0.7, Re=50.0, L=2.0)


def test_taylor_green_divergence_free():
    h = 1e-5
    rng = np.random.default_rng(0)
    x, y = rng.uniform(0, TG["L"], (2, 50))
    t = 0.3
    ux = (taylor_green_velocity(x + h, y, t, **TG)[0] - taylor_green_velocity(x - h, y, t, **TG)[0]) / (2 * h)
    vy = (taylor_green_velocity(x, y + h, t, **TG)[1] - taylor_green_velocity(x, y - h, t, **TG)[1]) / (2 * h)
    k = 2 * np.pi / TG["L"]
    # each term is O(U k); FD truncation ~ U k^3 h^2 / 6
    assert np.max(np.abs(ux + vy)) < 1e-8 * TG["U"] * k


def test_taylor_green_momentum_residual():
    U, Re, L = TG["U"], TG["Re"], TG["L"]
    nu, rho = U * L / Re, 1.3
    h1, h2 = 1e-5, 1e-3  # first / second derivatives

    def vel(x, y, t):
        return np.array(taylor_green_velocity(x, y, t, U, Re, L))

    def pres(x, y, t):
        return taylor_green_pressure(x, y, t, U, Re, L, rho=rho)

    for x, y, t in [(0.31, 1.17, 0.4), (1.7, 0.23, 1.1)]:
        uv = vel(x, y, t)
        dudt = (vel(x, y, t + h1) - vel(x, y, t - h1)) / (2 * h1)
        dudx = (vel(x + h1, y, t) - vel(x - h1, y, t)) / (2 * h1)
        dudy = (vel(x, y + h1, t) - vel(x, y - h1, t)) / (2 * h1)
        lap = (vel(x + h2, y, t) + vel(x - h2, y, t) + vel(x, y + h2, t) + vel(x, y - h2, t) - 4 * uv) / h2**2
        gradp = np.array(
            [
                (pres(x + h1, y, t) - pres(x - h1, y, t)) / (2 * h1),
                (pres(x, y + h1, t) - pres(x, y - h1, t)) / (2 * h1),
            ]
        )
        resid = dudt + uv[0] * dudx + uv[1] * dudy + gradp / rho - nu * lap
        # term scale: U^2 k ~ 1.5; tolerance well above FD error (~1e-8), far below any term
        assert np.max(np.abs(resid)) < 1e-6, (x, y, t, resid)


def test_taylor_green_decay_diagnostics():
    U, Re, L = TG["U"], TG["Re"], TG["L"]
    nu = U * L / Re
    t = 0.8
    F = np.exp(-8 * np.pi**2 * nu * t / L**2)
    assert taylor_green_umax(t, U, Re, L) == pytest.approx(U * F, rel=1e-14)
    assert taylor_green_kinetic_energy_ratio(t, Re, L, U=U) == pytest.approx(F**2, rel=1e-14)
    # L = U = 1: F = exp(-8 pi^2 t / Re)
    assert taylor_green_kinetic_energy_ratio(0.5, 100.0, 1.0) == pytest.approx(
        np.exp(-16 * np.pi**2 * 0.5 / 100.0), rel=1e-14
    )
    # grid max speed and kinetic energy ratio agree with the fields
    n = 64
    g = (np.arange(n) + 0.5) * L / n
    X, Y = np.meshgrid(g, g, indexing="ij")
    u0, v0 = taylor_green_velocity(X, Y, 0.0, U, Re, L)
    u1, v1 = taylor_green_velocity(X, Y, t, U, Re, L)
    ek = np.sum(u1**2 + v1**2) / np.sum(u0**2 + v0**2)
    assert ek == pytest.approx(F**2, rel=1e-12)
    assert np.max(np.hypot(u1, v1)) <= U * F * (1 + 1e-12)
    # zero-mean pressure on the periodic box
    assert abs(np.mean(taylor_green_pressure(X, Y, t, U, Re, L))) < 1e-14


# ------------------------------------------------------------ isothermal Riemann problem
from jaxsph.exact import isothermal  # noqa: E402

ISO_CASES = [((1.0, 0.0), (0.125, 0.0)),   # shock tube: rarefaction + shock
             ((1.0, 1.0), (1.0, -1.0)),    # collision: two shocks
             ((1.0, -1.0), (1.0, 1.0)),    # receding: two rarefactions
             ((0.3, 0.5), (2.0, -0.2))]    # mixed


@pytest.mark.parametrize("left,right", ISO_CASES)
def test_isothermal_solution_conserves_mass_and_momentum(left, right):
    """d/dt int rho = rho_L u_L - rho_R u_R and d/dt int rho u = (rho u^2 + a^2 rho)_L -
    (...)_R while the waves stay inside: the sampled solution's integrals at t = 0.2
    match, to the quadrature error of the jumps (1e-6 on 400,001 points)."""
    a, t, L = 1.3, 0.2, 2.0
    x = np.linspace(-L, L, 400_001)
    ex = isothermal.sample(left, right, x, t, a)
    (rl, ul), (rr, ur) = left, right
    mass0 = L * (rl + rr)
    mom0 = L * (rl * ul + rr * ur)
    flux_m = rl * ul - rr * ur
    flux_p = (rl * ul**2 + a * a * rl) - (rr * ur**2 + a * a * rr)
    integral = lambda f: float(np.sum(f[1:] + f[:-1]) * 0.5 * (x[1] - x[0]))  # noqa: E731
    assert integral(ex["rho"]) == pytest.approx(mass0 + t * flux_m, abs=1e-5)
    assert integral(ex["rho"] * ex["u"]) == pytest.approx(mom0 + t * flux_p, abs=1e-5)


def test_isothermal_shock_and_fan_relations():
    """Shock tube rho 1 | 0.125, a = 1: across the right shock the Rankine-Hugoniot mass
    and momentum fluxes in the shock frame balance; through the left fan u + a ln rho is
    the left state's (the Riemann invariant) and u - s = a (the characteristic)."""
    a = 1.0
    rs, us = isothermal.star_state((1.0, 0.0), (0.125, 0.0), a)
    S = a * np.sqrt(rs / 0.125)  # right shock speed
    m_star, m_right = rs * (us - S), 0.125 * (0.0 - S)
    assert m_star == pytest.approx(m_right, rel=1e-12)
    assert m_star * (us - S) + a * a * rs == pytest.approx(m_right * (0 - S) + a * a * 0.125,
                                                           rel=1e-12)
    t = 0.1
    xs = np.linspace(-a * t, (us - a) * t, 50)[1:-1]  # inside the fan
    ex = isothermal.sample((1.0, 0.0), (0.125, 0.0), xs, t, a)
    np.testing.assert_allclose(ex["u"] + a * np.log(ex["rho"]), 0.0, atol=1e-12)
    np.testing.assert_allclose(ex["u"] - xs / t, a, rtol=1e-12)
    with pytest.raises(ValueError, match="densities must be > 0"):
        isothermal.star_state((0.0, 0.0), (1.0, 0.0), a)
