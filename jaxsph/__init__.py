"""jaxsph: differentiable Smoothed Particle Hydrodynamics in JAX, built for inverse problems.

Three kinds of data (see :mod:`jaxsph.state`): a particle :class:`State` pytree, a
:class:`Params` pytree of traced constants, a hashable static :class:`Config`.

The names below and the submodules load on first use (PEP 562), so that ``import
jaxsph`` does not import JAX: the console script (:mod:`jaxsph._entry`) can then catch a
Ctrl-C while JAX loads.
"""
import importlib

__version__ = "0.1.0"

#: the package's own names, from :mod:`jaxsph.state`
_STATE_NAMES = ("Config", "Params", "State", "FLUID", "WALL")

__all__ = list(_STATE_NAMES)


def __getattr__(name):
    if name in _STATE_NAMES:
        value = getattr(importlib.import_module(".state", __name__), name)
    elif not name.startswith("__"):
        try:  # jaxsph.scene, jaxsph.simulate, ... as attributes of the package
            value = importlib.import_module(f".{name}", __name__)
        except ModuleNotFoundError as e:
            if e.name != f"{__name__}.{name}":
                raise
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_STATE_NAMES))
