"""Kernels: normalisation, compact support, derivative, delta property, constants."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph import kernels

NAMES = list(kernels.KERNELS)


def _radial_integral(k, dim, h=0.7, n=200001):
    """int W dV by the trapezoid rule on r in [0, kappa h] (radial measure per dim)."""
    r = np.linspace(0.0, k.kappa * h, n)
    w = np.asarray(k.w(jnp.asarray(r), h, dim))
    measure = {1: 2.0, 2: 2.0 * math.pi * r, 3: 4.0 * math.pi * r**2}[dim]
    return np.trapezoid(w * measure, r)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_normalisation(name, dim):
    k = kernels.get(name)
    assert abs(_radial_integral(k, dim) - 1.0) < 1e-6


@pytest.mark.parametrize("dim", [1, 2])
@pytest.mark.parametrize("name", NAMES)
def test_normalisation_on_a_lattice(name, dim):
    """Cartesian sum over a fine lattice, independent of the radial formula."""
    k = kernels.get(name)
    h, dx = 1.0, 0.01
    g = np.arange(-k.kappa * h - dx, k.kappa * h + 2 * dx, dx)
    pts = np.stack(np.meshgrid(*([g] * dim), indexing="ij"), -1).reshape(-1, dim)
    r = np.linalg.norm(pts, axis=1)
    total = float(np.sum(np.asarray(k.w(jnp.asarray(r), h, dim)))) * dx**dim
    assert abs(total - 1.0) < 2e-4  # lattice-sum error of a kernel with a kink


def test_rounded_quintic_spline_constant_is_off():
    """The textbook 3/(359 pi h^3) integrates to 1.0028; the exact 1/(120 pi h^3) to 1."""
    k = kernels.get("quintic_spline")
    exact = _radial_integral(k, 3)
    rounded = exact * kernels.QUINTIC_SPLINE_3D_ROUNDED / k.sigma[2]
    assert abs(exact - 1.0) < 1e-6
    assert abs(rounded - 1.0028) < 1e-4
    assert k.sigma[2] == pytest.approx(1.0 / (120.0 * math.pi), rel=1e-15)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_compact_support(name, dim):
    k = kernels.get(name)
    h = 0.3
    r = jnp.linspace(k.kappa * h, 3 * k.kappa * h, 50)
    assert np.all(np.asarray(k.w(r, h, dim)) == 0.0)
    assert np.all(np.asarray(k.dw_dr(r, h, dim)) == 0.0)
    inside = jnp.linspace(0.0, 0.999 * k.kappa * h, 50)
    assert np.all(np.asarray(k.w(inside, h, dim)) > 0.0)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_derivative_matches_autodiff(name, dim):
    k = kernels.get(name)
    h = 0.45
    r = jnp.linspace(0.013, 0.995 * k.kappa * h, 97)
    auto = jax.vmap(jax.grad(lambda rr: k.w(rr, h, dim)))(r)
    np.testing.assert_allclose(np.asarray(k.dw_dr(r, h, dim)), np.asarray(auto),
                               rtol=1e-10, atol=1e-10 * float(k.norm(dim, h) / h))
    # and dW/dh
    auto_h = jax.vmap(lambda rr: jax.grad(lambda hh: k.w(rr, hh, dim))(h))(r)
    np.testing.assert_allclose(np.asarray(k.dw_dh(r, h, dim)), np.asarray(auto_h),
                               rtol=1e-10, atol=1e-10 * float(k.norm(dim, h) / h))


@pytest.mark.parametrize("name", NAMES)
def test_delta_property(name):
    """<f>(x0) = int f W dx -> f(x0) as h -> 0, at second order for these even kernels."""
    k = kernels.get(name)
    f = lambda x: np.sin(3 * x) + x**2
    x0 = 0.3
    errs = []
    for h in (0.1, 0.05, 0.025):
        x = np.linspace(x0 - k.kappa * h, x0 + k.kappa * h, 40001)
        w = np.asarray(k.w(jnp.asarray(np.abs(x - x0)), h, 1))
        errs.append(abs(np.trapezoid(f(x) * w, x) - f(x0)))
    assert errs[-1] < errs[0]
    order = math.log(errs[0] / errs[-1], 4.0)
    assert order > 1.9, (errs, order)


def test_unknown_kernel_lists_known():
    with pytest.raises(KeyError, match="cubic_spline"):
        kernels.get("cubic")
