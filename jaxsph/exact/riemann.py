r"""Exact solution of the 1D Riemann problem for an ideal gas.

Pure NumPy. It follows E. F. Toro, *Riemann Solvers and Numerical Methods for
Fluid Dynamics*, 3rd ed., Springer (2009), chapter 4. It is used as the reference
solution for shock-tube validation runs.

Problem
-------
The 1D Euler equations :math:`U_t + F(U)_x = 0`, with
:math:`U = (\rho, \rho u, E)`, :math:`E = \rho (e + u^2/2)` and
:math:`p = (\gamma - 1)\rho e`, start from the data

.. math::  W(x, 0) = W_L \;(x < x_0), \qquad W(x, 0) = W_R \;(x > x_0),

where :math:`W = (\rho, u, p)`. The solution depends on :math:`s = (x - x_0)/t` only.

Star region (Toro sec. 4.2)
---------------------------
The pressure :math:`p_*` between the two nonlinear waves is the root of

.. math::  f(p) = f_L(p; W_L) + f_R(p; W_R) + \Delta u = 0, \qquad \Delta u = u_R - u_L,

.. math::
   f_K(p) = \begin{cases}
     (p - p_K)\sqrt{\dfrac{A_K}{p + B_K}} & p > p_K \text{ (shock)},\\[1ex]
     \dfrac{2 c_K}{\gamma - 1}\left[\left(\dfrac{p}{p_K}\right)^{(\gamma-1)/(2\gamma)} - 1\right]
       & p \le p_K \text{ (rarefaction)},
   \end{cases}

with :math:`A_K = 2/((\gamma+1)\rho_K)`, :math:`B_K = p_K(\gamma-1)/(\gamma+1)` and
:math:`c_K = \sqrt{\gamma p_K/\rho_K}`. Then
:math:`u_* = \tfrac12(u_L + u_R) + \tfrac12[f_R(p_*) - f_L(p_*)]`.
:func:`star_state` solves :math:`f(p) = 0` by Newton's method (Toro eq. 4.44). The
first guess is Toro's adaptive one (sec. 4.3.2 and 9.5.1): the PVRS guess
:math:`p_{PV} = \tfrac12(p_L+p_R) - \tfrac18 \Delta u (\rho_L+\rho_R)(c_L+c_R)` when
it lies between :math:`p_L` and :math:`p_R` and :math:`p_{max}/p_{min} < 2`. Otherwise
it is the two-rarefaction guess (if :math:`p_{PV} < p_{min}`) or the two-shock guess.
:math:`f` increases and is concave, so the Newton iterates never go past the root
from below. A step that would make the pressure negative halves the pressure instead.

Vacuum (Toro sec. 4.6)
----------------------
The two rarefactions make a vacuum when the pressure positivity condition
:math:`(\Delta u)_{crit} = 2(c_L + c_R)/(\gamma - 1) > \Delta u` fails, i.e. when
:math:`f(0) \ge 0`. Then :math:`p_* = 0`, and the region
:math:`S_{*L} \le s \le S_{*R}` is vacuum. Its edges move at
:math:`S_{*L} = u_L + 2c_L/(\gamma-1)` and :math:`S_{*R} = u_R - 2c_R/(\gamma-1)`.
:func:`star_state` then returns :math:`p_* = 0` and
:math:`u_* = \tfrac12(S_{*L} + S_{*R})`, which is the formula above at :math:`p = 0`.
The solver also accepts a vacuum initial state (:math:`\rho = 0`, :math:`p = 0`) on one
side. In that case :math:`u_*` is the speed of the single vacuum front.

The velocity inside a vacuum has no physical meaning. :func:`sample` sets
:math:`u = s = (x - x_0)/t`, the continuous extension of the rarefaction fans, which
meet the vacuum with :math:`u = S_{*K}`. This keeps :math:`u` finite everywhere. In the
vacuum :math:`\rho = p = e = 0`.

Sampling (Toro sec. 4.5)
------------------------
Shock speeds:
:math:`S_L = u_L - c_L\sqrt{\frac{\gamma+1}{2\gamma}\frac{p_*}{p_L} + \frac{\gamma-1}{2\gamma}}`
and :math:`S_R = u_R + c_R\sqrt{\cdots p_*/p_R \cdots}`. Post-shock density:
:math:`\rho_{*K} = \rho_K \dfrac{p_*/p_K + \frac{\gamma-1}{\gamma+1}}
{\frac{\gamma-1}{\gamma+1}\, p_*/p_K + 1}`.
Rarefaction head speeds are :math:`u_L - c_L` and :math:`u_R + c_R`. Tail speeds are
:math:`u_* \mp c_{*K}`, with :math:`c_{*K} = c_K (p_*/p_K)^{(\gamma-1)/(2\gamma)}` and
:math:`\rho_{*K} = \rho_K (p_*/p_K)^{1/\gamma}`. Inside the left fan:

.. math::
   \rho = \rho_L\Big[\tfrac{2}{\gamma+1} + \tfrac{\gamma-1}{(\gamma+1)c_L}(u_L - s)\Big]^{2/(\gamma-1)},\quad
   u = \tfrac{2}{\gamma+1}\Big[c_L + \tfrac{\gamma-1}{2}u_L + s\Big],\quad
   p = p_L\Big[\cdots\Big]^{2\gamma/(\gamma-1)},

Inside the right fan, :math:`c_L \to -c_R` in the velocity and the bracket is
:math:`\tfrac{2}{\gamma+1} - \tfrac{\gamma-1}{(\gamma+1)c_R}(u_R - s)`.

Symbol mapping
--------------
============  ==================================================
code          Toro
============  ==================================================
``left``      :math:`W_L = (\rho_L, u_L, p_L)`
``right``     :math:`W_R = (\rho_R, u_R, p_R)`
``gamma``     :math:`\gamma`
``p_star``    :math:`p_*`
``u_star``    :math:`u_*`
``x0``        initial discontinuity position :math:`x_0`
``s``         :math:`x/t` (here :math:`(x - x_0)/t`)
``e``         specific internal energy :math:`e = p/((\gamma-1)\rho)`
============  ==================================================
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["star_state", "sample"]


def _state(w, name):
    try:
        rho, u, p = (float(v) for v in w)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a (rho, u, p) triple, got {w!r}") from exc
    if not (np.isfinite(rho) and np.isfinite(u) and np.isfinite(p)):
        raise ValueError(f"{name} state must be finite, got {w!r}")
    if rho < 0.0 or p < 0.0:
        raise ValueError(f"{name} state needs rho >= 0 and p >= 0, got {w!r}")
    if rho == 0.0:
        if p != 0.0:
            raise ValueError(f"{name} vacuum state (rho = 0) needs p = 0, got {w!r}")
    elif p == 0.0:
        raise ValueError(f"{name} state with rho > 0 needs p > 0, got {w!r}")
    return rho, u, p


def _check_gamma(gamma):
    gamma = float(gamma)
    if not gamma > 1.0:
        raise ValueError(f"gamma must be > 1, got {gamma}")
    return gamma


def _sound(rho, p, g):
    return math.sqrt(g * p / rho) if rho > 0.0 else 0.0


def _fK(p, rhoK, pK, cK, g):
    """Toro's f_K(p) and its derivative (eqs. 4.6-4.7, 4.37)."""
    if p > pK:  # shock
        A = 2.0 / ((g + 1.0) * rhoK)
        B = (g - 1.0) / (g + 1.0) * pK
        q = math.sqrt(A / (p + B))
        return (p - pK) * q, q * (1.0 - 0.5 * (p - pK) / (B + p))
    pr = p / pK  # rarefaction
    f = 2.0 * cK / (g - 1.0) * (pr ** ((g - 1.0) / (2.0 * g)) - 1.0)
    df = pr ** (-(g + 1.0) / (2.0 * g)) / (rhoK * cK)
    return f, df


def _guess(rhoL, uL, pL, cL, rhoR, uR, pR, cR, g):
    """Toro's adaptive first guess (PVRS / TRRS / TSRS)."""
    du = uR - uL
    p_pv = max(0.0, 0.5 * (pL + pR) - 0.125 * du * (rhoL + rhoR) * (cL + cR))
    pmin, pmax = min(pL, pR), max(pL, pR)
    z = (g - 1.0) / (2.0 * g)
    # two-rarefaction guess; positive whenever no vacuum is generated
    p_tr = ((cL + cR - 0.5 * (g - 1.0) * du) / (cL / pL**z + cR / pR**z)) ** (1.0 / z)
    if pmax / pmin < 2.0 and pmin <= p_pv <= pmax:
        guess = p_pv
    elif p_pv < pmin:
        guess = p_tr
    else:  # two-shock guess
        gL = math.sqrt(2.0 / ((g + 1.0) * rhoL) / (p_pv + (g - 1.0) / (g + 1.0) * pL))
        gR = math.sqrt(2.0 / ((g + 1.0) * rhoR) / (p_pv + (g - 1.0) / (g + 1.0) * pR))
        guess = (gL * pL + gR * pR - du) / (gL + gR)
    if not (guess > 0.0 and math.isfinite(guess)):
        guess = p_tr
    return guess


def _vacuum_kind(rhoL, uL, cL, rhoR, uR, cR, g):
    """'none', 'generated', 'left' (left state is vacuum), 'right' or 'both'."""
    if rhoL == 0.0 and rhoR == 0.0:
        return "both"
    if rhoL == 0.0:
        return "left"
    if rhoR == 0.0:
        return "right"
    if 2.0 * (cL + cR) / (g - 1.0) <= uR - uL:
        return "generated"
    return "none"


def _solve(left, right, gamma, tol, max_iter):
    g = _check_gamma(gamma)
    rhoL, uL, pL = _state(left, "left")
    rhoR, uR, pR = _state(right, "right")
    cL, cR = _sound(rhoL, pL, g), _sound(rhoR, pR, g)
    kind = _vacuum_kind(rhoL, uL, cL, rhoR, uR, cR, g)
    SsL = uL + 2.0 * cL / (g - 1.0)  # left vacuum front (if any)
    SsR = uR - 2.0 * cR / (g - 1.0)  # right vacuum front (if any)
    if kind == "both":
        return 0.0, 0.5 * (uL + uR), kind
    if kind == "left":
        return 0.0, SsR, kind
    if kind == "right":
        return 0.0, SsL, kind
    if kind == "generated":
        return 0.0, 0.5 * (SsL + SsR), kind

    du = uR - uL
    p_old = _guess(rhoL, uL, pL, cL, rhoR, uR, pR, cR, g)
    for _ in range(max_iter):
        fL, dfL = _fK(p_old, rhoL, pL, cL, g)
        fR, dfR = _fK(p_old, rhoR, pR, cR, g)
        p = p_old - (fL + fR + du) / (dfL + dfR)
        if p <= 0.0:
            p = 0.5 * p_old  # overshoot past p = 0; f(p_old) > 0 so root < p_old
        if 2.0 * abs(p - p_old) / (p + p_old) < tol:
            break
        p_old = p
    else:
        raise RuntimeError(f"star_state: Newton did not converge in {max_iter} iterations")
    fL, _ = _fK(p, rhoL, pL, cL, g)
    fR, _ = _fK(p, rhoR, pR, cR, g)
    u = 0.5 * (uL + uR) + 0.5 * (fR - fL)
    return p, u, kind


def star_state(left, right, gamma=1.4, tol=1e-12, max_iter=100):
    """Star-region pressure and velocity ``(p_star, u_star)`` of the Riemann problem.

    Parameters
    ----------
    left, right : (rho, u, p)
        Left and right primitive states. A vacuum state is ``(0, u, 0)``. Otherwise
        ``rho > 0`` and ``p > 0`` are required.
    gamma : float
        Ratio of specific heats (> 1).
    tol : float
        Relative change in pressure at which Newton stops (Toro eq. 4.46).
    max_iter : int
        Maximum number of Newton iterations. ``RuntimeError`` is raised if they run out.

    Returns
    -------
    p_star, u_star : float
        If a vacuum forms, ``p_star = 0``. ``u_star`` is then the mean of the two vacuum
        front speeds, or the single front speed when one input state is vacuum. See the
        module docstring.
    """
    p, u, _ = _solve(left, right, gamma, tol, max_iter)
    return p, u


def sample(left, right, x, t, gamma=1.4, x0=0.0, tol=1e-12):
    """Exact Riemann solution at positions ``x`` and time ``t``.

    Parameters
    ----------
    left, right : (rho, u, p)
        Initial states on either side of ``x0``.
    x : array_like
        Positions to sample at.
    t : float
        Time, ``t >= 0``. At ``t = 0`` the initial data are returned (the point
        ``x == x0`` gets the ``x/t = 0`` value of the self-similar solution).
    gamma : float
        Ratio of specific heats.
    x0 : float
        Initial position of the discontinuity.

    Returns
    -------
    dict
        ``rho``, ``u``, ``p`` and ``e = p / ((gamma - 1) rho)`` as float64 arrays shaped
        like ``x``. In a vacuum ``rho = p = e = 0`` and ``u = (x - x0)/t``, which is finite.
    """
    g = _check_gamma(gamma)
    t = float(t)
    if not (t >= 0.0 and math.isfinite(t)):
        raise ValueError(f"t must be finite and >= 0, got {t}")
    p_star, u_star, kind = _solve(left, right, g, tol, 100)
    rhoL, uL, pL = _state(left, "left")
    rhoR, uR, pR = _state(right, "right")
    cL, cR = _sound(rhoL, pL, g), _sound(rhoR, pR, g)

    x = np.asarray(x, dtype=np.float64)
    d = x - float(x0)
    if t > 0.0:
        s = d / t
    else:
        s = np.where(d < 0.0, -np.inf, np.where(d > 0.0, np.inf, 0.0))

    rho = np.empty_like(s)
    u = np.empty_like(s)
    p = np.empty_like(s)

    def put(mask, r, v, pr):
        rho[mask], u[mask], p[mask] = r, v, pr

    gm1, gp1 = g - 1.0, g + 1.0

    def left_fan(mask):
        ss = s[mask]
        base = np.maximum(2.0 / gp1 + gm1 / (gp1 * cL) * (uL - ss), 0.0)
        put(mask, rhoL * base ** (2.0 / gm1), 2.0 / gp1 * (cL + 0.5 * gm1 * uL + ss),
            pL * base ** (2.0 * g / gm1))

    def right_fan(mask):
        ss = s[mask]
        base = np.maximum(2.0 / gp1 - gm1 / (gp1 * cR) * (uR - ss), 0.0)
        put(mask, rhoR * base ** (2.0 / gm1), 2.0 / gp1 * (-cR + 0.5 * gm1 * uR + ss),
            pR * base ** (2.0 * g / gm1))

    def vacuum(mask):
        # u = s is the continuous extension of the fans; finite even at t = 0
        put(mask, 0.0, np.where(np.isfinite(s[mask]), s[mask], 0.0), 0.0)

    if kind == "none":
        lm = s <= u_star
        rm = ~lm
        # left wave
        if p_star > pL:
            SL = uL - cL * math.sqrt(gp1 / (2 * g) * p_star / pL + gm1 / (2 * g))
            r_star = rhoL * (p_star / pL + gm1 / gp1) / (gm1 / gp1 * p_star / pL + 1.0)
            put(lm & (s <= SL), rhoL, uL, pL)
            put(lm & (s > SL), r_star, u_star, p_star)
        else:
            SHL = uL - cL
            STL = u_star - cL * (p_star / pL) ** (gm1 / (2 * g))
            put(lm & (s <= SHL), rhoL, uL, pL)
            put(lm & (s > STL), rhoL * (p_star / pL) ** (1.0 / g), u_star, p_star)
            left_fan(lm & (s > SHL) & (s <= STL))
        # right wave
        if p_star > pR:
            SR = uR + cR * math.sqrt(gp1 / (2 * g) * p_star / pR + gm1 / (2 * g))
            r_star = rhoR * (p_star / pR + gm1 / gp1) / (gm1 / gp1 * p_star / pR + 1.0)
            put(rm & (s >= SR), rhoR, uR, pR)
            put(rm & (s < SR), r_star, u_star, p_star)
        else:
            SHR = uR + cR
            STR = u_star + cR * (p_star / pR) ** (gm1 / (2 * g))
            put(rm & (s >= SHR), rhoR, uR, pR)
            put(rm & (s < STR), rhoR * (p_star / pR) ** (1.0 / g), u_star, p_star)
            right_fan(rm & (s >= STR) & (s < SHR))
    elif kind == "both":
        vacuum(np.ones_like(s, dtype=bool))
    else:
        # vacuum region [SsL, SsR] bounded by (at most) one fan on each side
        if kind == "left":  # left state is vacuum: no left wave
            vac_lo = np.zeros_like(s, dtype=bool)
        else:
            SHL = uL - cL
            SsL = uL + 2.0 * cL / gm1
            put(s <= SHL, rhoL, uL, pL)
            left_fan((s > SHL) & (s < SsL))
            vac_lo = s < SsL
        if kind == "right":  # right state is vacuum: no right wave
            vac_hi = np.zeros_like(s, dtype=bool)
        else:
            SHR = uR + cR
            SsR = uR - 2.0 * cR / gm1
            put(s >= SHR, rhoR, uR, pR)
            right_fan((s > SsR) & (s < SHR))
            vac_hi = s > SsR
        vacuum(~vac_lo & ~vac_hi)

    with np.errstate(divide="ignore", invalid="ignore"):
        e = np.where(rho > 0.0, p / (gm1 * np.where(rho > 0.0, rho, 1.0)), 0.0)
    return {"rho": rho, "u": u, "p": p, "e": e}
