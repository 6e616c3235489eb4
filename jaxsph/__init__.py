"""jaxsph: differentiable Smoothed Particle Hydrodynamics in JAX, built for inverse problems.

Three kinds of data (see :mod:`jaxsph.state`): a particle :class:`State` pytree, a
:class:`Params` pytree of traced constants, a hashable static :class:`Config`.
"""
__version__ = "0.1.0"

from .state import Config, Params, State, FLUID, WALL  # noqa: E402,F401
