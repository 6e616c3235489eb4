"""Reverse-mode gradients through whole rollouts (with neighbour rebuilds) against
central finite differences in float64, and forward mode against reverse mode.

Loss: a fixed random linear functional of the final state (fluid particles),
L = sum w_x.x + w_v.v + w_rho rho (+ w_u u), so every particle and field counts.
FD step 1e-6 relative (parameters) or 1e-6 of the field's scale (initial state);
tolerance rel 1e-5 (the issue's target).

Non-smooth points (README, 'Non-smooth points'): Pi_ij has a kink at the
approaching-pairs switch v_ij.x_ij = 0.  The shock tube and the dam break start at
rest, where every pair sits exactly on the switch (rounding decides the side), so
the tests add a small random velocity to the fluid (1e-3 and 1e-2).  Even then, a
perturbation of the initial state moves some of the many near-zero pairs across the
switch within +-eps, and central differences straddle the kink: they converge to the
(one-sided, exact) AD value only as eps -> 0 (2e-2 at eps 1e-5, 7e-5 at 1e-7 on the
small shock tube), not to 1e-5 before round-off.  So the initial-state checks run with
alpha = beta = 0 (the term compiled in but inactive: same compiled function, the
parameters are traced); the alpha and beta derivatives are checked with Pi_ij on.
Kernel support edge: the cubic spline's F = W'/r is only C1 at q = 1 and q = 2, so
FD of positions picks up O(eps) errors where pairs cross those radii (small shock
tube, x direction: 5e-4 at eps 1e-5, 2.3e-5 at 1e-6, 1.7e-6 at 1e-7 dx); the shock
tube's position check therefore uses eps = 1e-7 dx (round-off there is ~1e-6).
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from inverse.model import count_rebuilds, final_state, make_model
from jaxsph.scene import load

SOD = ["block.0.dx=0.0025", "block.1.dx=0.02", "block.2.dx=0.0025", "block.3.dx=0.02"]
CASES = {
    # name: (file, overrides, t_end, parameters, state fields, initial velocity noise)
    "sod": ("cases/sod_shock_tube_1d.toml", SOD, 0.03,
            ("alpha", "beta", "h_factor"), ("x", "v", "u"), 1e-3),
    # cfl 0.8 (120 steps): at the scene's cfl 1 (96 steps) the squeezed lattice's sound
    # speed takes dt past its limit before t = 0.15, which the model flags (DT_LIMIT)
    "taylor_green": ("cases/taylor_green_2d.toml",
                     ["block.0.dx=0.05", 'scene.dtype="float64"', "sph.h_max_factor=1.05",
                      "sph.skin=0.1", "time.cfl=0.8"], 0.15, ("h_factor", "c0", "mu"),
                     ("x", "v", "rho"), 0.0),
    "dam_break": ("cases/dam_break_2d.toml",
                  ["block.0.dx=0.005715", "block.1.dx=0.005715", 'scene.dtype="float64"',
                   "sph.h_max_factor=1.05"], 0.015, ("alpha", "h_factor", "c0"),
                  ("x", "v", "rho"), 1e-2),
}
REL, EPS = 1e-5, 1e-6


@pytest.fixture(scope="module", params=[
    "sod", pytest.param("taylor_green", marks=pytest.mark.slow),
    pytest.param("dam_break", marks=pytest.mark.slow)])  # ~40 s each on 2 busy cores
def problem(request):
    path, ov, t_end, names, fields, noise = CASES[request.param]
    model = make_model(load(path, ov), t_end=t_end, n_frames=1, checkpoint="nested")
    st, prm = model.scene.state, model.scene.params
    rng = np.random.default_rng(0)
    fluid = np.asarray(st.kind) == 0
    if noise:
        st = dataclasses.replace(st, v=st.v + jnp.asarray(
            noise * rng.normal(size=st.v.shape) * fluid[:, None]))
    w = {f: jnp.asarray(rng.normal(size=getattr(st, f).shape) *
                        (fluid[:, None] if getattr(st, f).ndim == 2 else fluid))
         for f in ("x", "v", "rho", "u") if getattr(st, f) is not None}

    base = st

    def loss(p, fields):
        traj, flags = model.run(dataclasses.replace(base, **fields), p)
        fin = final_state(traj)
        return sum(jnp.sum(w[f] * getattr(fin, f)) for f in w), flags

    st = {f: getattr(base, f) for f in w}
    vg = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))
    (val, flags), (gp, gs) = vg(prm, st)
    assert int(flags) == 0
    prm0 = dataclasses.replace(prm, alpha=0 * prm.alpha, beta=0 * prm.beta)
    (_, flags0), (_, gs0) = vg(prm0, st)
    assert int(flags0) == 0
    f = jax.jit(lambda p, s: loss(p, s)[0])
    return dict(model=model, base=base, st=st, prm=prm, gp=gp, gs=gs, prm0=prm0, gs0=gs0, f=f, loss=loss, names=names,
                fields=fields, fluid=fluid, rng=rng, name=request.param)


def test_rollout_rebuilds_the_neighbour_list(problem):
    m = problem["model"]
    assert 50 <= m.n_steps <= 200
    assert count_rebuilds(m, problem["base"], problem["prm"]) >= 1


def test_parameter_gradients_match_central_differences(problem):
    f, prm, st, gp = problem["f"], problem["prm"], problem["st"], problem["gp"]
    for name in problem["names"]:
        v0 = getattr(prm, name)
        eps = EPS * abs(float(v0))
        fd = (f(dataclasses.replace(prm, **{name: v0 + eps}), st)
              - f(dataclasses.replace(prm, **{name: v0 - eps}), st)) / (2 * eps)
        g = float(getattr(gp, name))
        assert abs(g) > 0, name
        assert g == pytest.approx(float(fd), rel=REL), (problem["name"], name, g, float(fd))


def test_initial_state_gradients_match_central_differences(problem):
    f, prm, st, gs = problem["f"], problem["prm0"], problem["st"], problem["gs0"]
    scale = {"x": problem["model"].cfg.dx, "v": 1.0, "rho": float(prm.rho0), "u": 1.0}
    fluid = problem["fluid"]
    for fld in problem["fields"]:
        a = st[fld]
        d = problem["rng"].normal(size=a.shape) * (fluid[:, None] if a.ndim == 2 else fluid)
        d = jnp.asarray(d / np.sqrt(np.mean(d ** 2)))
        eps = (1e-7 if (problem["name"], fld) == ("sod", "x") else EPS) * scale[fld]
        fd = (f(prm, {**st, fld: a + eps * d}) - f(prm, {**st, fld: a - eps * d})) / (2 * eps)
        g = float(jnp.sum(gs[fld] * d))
        assert abs(g) > 0, fld
        assert g == pytest.approx(float(fd), rel=REL), (problem["name"], fld, g, float(fd))


@pytest.mark.parametrize("problem", ["sod"], indirect=True)  # shown on the shock tube
def test_state_derivative_across_the_pi_switch_converges_as_eps_shrinks(problem):
    """With Pi_ij on, FD of an initial-position direction approaches the AD value as
    eps -> 0 (pairs straddling the switch get fewer), which is what a user sees."""
    f, prm, st, gs = problem["f"], problem["prm"], problem["st"], problem["gs"]
    fluid = problem["fluid"]
    d = jnp.asarray(np.random.default_rng(5).normal(size=st["x"].shape) * fluid[:, None])
    g = float(jnp.sum(gs["x"] * d))
    dx = problem["model"].cfg.dx
    err = []
    for e in (1e-5 * dx, 1e-7 * dx):
        fd = (f(prm, {**st, "x": st["x"] + e * d}) - f(prm, {**st, "x": st["x"] - e * d})) / (2 * e)
        err.append(abs(float(fd) - g) / abs(g))
    assert err[1] < 0.1 * err[0], err


def test_forward_mode_matches_reverse_mode(problem):
    prm, st, gp, gs = problem["prm"], problem["st"], problem["gp"], problem["gs"]
    tp = jax.tree_util.tree_map(jnp.zeros_like, prm)
    tp = dataclasses.replace(tp, **{n: jnp.asarray(1.0 + i, prm.alpha.dtype)
                                    for i, n in enumerate(problem["names"])})
    ts = jax.tree_util.tree_map(jnp.zeros_like, st)
    ts["v"] = jnp.ones_like(st["v"]) * problem["fluid"][:, None]
    _, jv = jax.jit(lambda p, s, a, b: jax.jvp(lambda p, s: problem["loss"](p, s)[0],
                                               (p, s), (a, b)))(prm, st, tp, ts)
    dot = sum(float(jnp.vdot(a, b)) for a, b in zip(jax.tree_util.tree_leaves((gp, gs)),
                                                    jax.tree_util.tree_leaves((tp, ts)))
              if jnp.issubdtype(a.dtype, jnp.floating))
    assert float(jv) == pytest.approx(dot, rel=1e-9)


@pytest.mark.parametrize("scheme", [pytest.param("none", marks=pytest.mark.slow),
                                    pytest.param("step", marks=pytest.mark.slow), "block"])
def test_checkpoint_schemes_give_the_same_gradient(scheme):
    """'nested' (the fixture's) against the other schemes on the small shock tube."""
    path, ov, _, *_ = CASES["sod"]
    sc = load(path, ov)
    # 2 frames of 4 blocks: each one remat'ed group of 2, then a stored tail of 2
    t_end = 4 * 2 * sc.cfg.rebuild_every * sc.dt
    grads = []
    for cp in (scheme, "nested"):
        m = make_model(sc, t_end=t_end, n_frames=2, checkpoint=cp)
        assert m.n_steps // m.cfg.rebuild_every == 8

        def loss(p):
            traj, _ = m.run(m.scene.state, p)
            return jnp.sum(traj.states.v ** 2) + jnp.sum(traj.states.rho)

        grads.append(jax.jit(jax.grad(loss))(m.scene.params))
    for name in ("alpha", "beta", "h_factor"):
        a, b = float(getattr(grads[0], name)), float(getattr(grads[1], name))
        assert a == pytest.approx(b, rel=1e-10), name


def test_unknown_checkpoint_scheme_is_refused():
    from jaxsph import neighbours, simulate
    sc = load(CASES["sod"][0], SOD)
    with pytest.raises(ValueError, match="nested"):
        simulate.make_rollout(sc.cfg, neighbours.make(sc.cfg, warn=False),
                              sc.cfg.rebuild_every, checkpoint="sqrt")
