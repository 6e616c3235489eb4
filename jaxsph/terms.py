"""What a right-hand-side term receives and returns.

A term is a pure function ``term(ctx) -> Contribution``.  ``ctx`` (:class:`Context`)
holds the pair geometry, the kernel values W_ij and F_ij (grad_i W_ij = F_ij x_ij),
per-particle fields (m, rho, p, c, u, h, Omega, v) and parameters.  A term returns its
share of the rates, per pair (summed onto i once for all terms) or per particle:

* ``x``:  coefficient of x_ij in dv_i/dt   (pressure, artificial viscosity, walls)
* ``v``:  coefficient of v_ij in dv_i/dt   (physical viscosity; v_ij uses the wall
  velocities the wall model extrapolates, :attr:`Context.dv_visc`)
* ``rho``: per-pair share of d rho_i/dt    (continuity)
* ``u``:  per-pair share of du_i/dt        (energy)
* ``accel``: per-particle acceleration, shape (N, d)  (body forces)
* ``shift``: coefficient of x_ij in the concentration gradient grad C_i (shifting)

Fields a term does not touch stay ``None``, so nothing is computed for them.

Besides the fields themselves, ``ctx.i(name)`` and ``ctx.j(name)`` gather the per-particle
combinations in :data:`PARTICLE_FIELDS` (``p_rho2`` = p/rho^2, ``vol`` = m/rho, ...):
computed once per particle and gathered, rather than once per pair from gathered
factors.  On the CPU a division per pair, and the two its derivative adds, cost more
than the gather they replace: the Taylor-Green gradient (fixed list, per-step remat)
ran 1.05x to 1.2x faster in four paired runs (N = 2,500 and 10,000), the forward
step the same.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Optional

import jax

__all__ = ["Context", "Contribution", "PARTICLE_FIELDS"]

#: Per-particle combinations a term may gather by name, each a function of a field
#: lookup ``f`` (i's fields, or j's where they differ, e.g. a ghost image's pressure).
PARTICLE_FIELDS = {
    "p_rho2": lambda f: f("p") / f("rho") ** 2,  # p / rho^2
    "p_omega_rho2": lambda f: f("p") / (f("omega") * f("rho") ** 2),  # p / (Omega rho^2)
    "inv_rho": lambda f: 1.0 / f("rho"),  # 1 / rho
    "vol": lambda f: f("m") / f("rho"),  # V = m / rho
}


@dataclass(frozen=True)
class Contribution:
    x: Optional[jax.Array] = None
    v: Optional[jax.Array] = None
    rho: Optional[jax.Array] = None
    u: Optional[jax.Array] = None
    accel: Optional[jax.Array] = None
    shift: Optional[jax.Array] = None


class Context:
    """Everything a term may read; pair gathers are made once and cached."""

    def __init__(self, *, pairs, cfg, params, state, rho, p, c, h, W, F,
                 F_i=None, F_j=None, omega=None, v_j=None, v_visc=None, image=False,
                 j_fields=None, m=None):
        self.pairs, self.cfg, self.params, self.state = pairs, cfg, params, state
        # m: the masses of the sums (default state.m; extrapolated walls: rho_w V_w)
        self.m = state.m if m is None else m
        self.rho, self.p, self.c, self.h = rho, p, c, h
        self.u = state.u
        self.W, self.F, self.F_i, self.F_j, self.omega = W, F, F_i, F_j, omega
        self.v = tuple(state.v[:, k] for k in range(cfg.dim))
        # senders' velocities: the mirrored ones in a ghost pass; the extrapolated wall
        # velocities (Adami et al. 2012) in the viscous term
        self.v_j = self.v if v_j is None else tuple(v_j[:, k] for k in range(cfg.dim))
        self._v_visc = v_visc
        self.image = image  # True in a ghost-image pass
        self._j_fields = j_fields or {}  # per-particle fields that differ at the sender j
        self._cache: dict[tuple, Any] = {}
        self.shared: dict[str, Any] = {}

    def field(self, name: str, side: str = "i"):
        """Per-particle array ``name`` (a field or a :data:`PARTICLE_FIELDS` entry) as
        seen from ``side``: 'j' takes the senders' own fields where they differ."""
        key = (side + "#", name)
        if key not in self._cache:
            if side == "j" and name in self._j_fields:
                a = self._j_fields[name]
            elif name in PARTICLE_FIELDS:
                a = PARTICLE_FIELDS[name](lambda n: self.field(n, side))
            else:
                a = getattr(self, name)
            self._cache[key] = a
        return self._cache[key]

    def i(self, name: str):
        """Per-particle field ``name`` gathered at i."""
        key = ("i", name)
        if key not in self._cache:
            self._cache[key] = self.pairs.at_i(self.field(name, "i"))
        return self._cache[key]

    def j(self, name: str):
        """Per-particle field ``name`` gathered at j."""
        key = ("j", name)
        if key not in self._cache:
            self._cache[key] = self.pairs.at_j(self.field(name, "j"))
        return self._cache[key]

    @cached_property
    def dv(self):
        """v_ij = v_i - v_j per component."""
        return tuple(self.pairs.at_i(a) - self.pairs.at_j(b) for a, b in zip(self.v, self.v_j))

    @cached_property
    def dv_visc(self):
        """v_ij for the viscous term (extrapolated wall velocities where modelled)."""
        if self._v_visc is None:
            return self.dv
        vv = tuple(self._v_visc[:, k] for k in range(self.cfg.dim))
        vj = vv if self.v_j is self.v else self.v_j
        return tuple(self.pairs.at_i(a) - self.pairs.at_j(b) for a, b in zip(self.v, vj))

    @cached_property
    def vr(self):
        """v_ij . x_ij."""
        return sum(a * b for a, b in zip(self.dv, self.pairs.dx))

    @cached_property
    def h_i(self):
        return self.pairs.at_i(self.h) if self.cfg.smoothing == "variable" else self.h

    @cached_property
    def h_j(self):
        return self.pairs.at_j(self.h) if self.cfg.smoothing == "variable" else self.h

    @cached_property
    def h_mean(self):
        """h_ij = (h_i + h_j)/2 (the mean h of Pi_ij)."""
        if self.cfg.smoothing == "constant":
            return self.h
        return 0.5 * (self.h_i + self.h_j)
