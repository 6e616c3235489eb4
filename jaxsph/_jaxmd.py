"""Import jax-md's ``space`` and ``partition`` without running its package ``__init__``.

``import jax_md`` imports every submodule, ``rigid_body`` among them, which compiles about
120 XLA programs at import time (about 6 to 8 s on a 2-core CPU).  jaxsph needs only the
neighbour lists, so when ``jax_md`` has not been imported yet we register a *lazy*
package object: its ``__path__`` is jax-md's own folder, so ``jax_md.partition`` and
``jax_md.space`` load from the installed files unchanged, and any other submodule
(``jax_md.energy``, ...) is imported on first attribute access (PEP 562), so user code
that does ``import jax_md; jax_md.energy`` keeps working.
"""
from __future__ import annotations

import importlib
import importlib.util
import sys
import types


def _install_lazy_package() -> None:
    if "jax_md" in sys.modules:
        return
    spec = importlib.util.find_spec("jax_md")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("jaxsph needs jax-md: pip install jax-md")
    pkg = types.ModuleType("jax_md")
    pkg.__path__ = list(spec.submodule_search_locations)
    pkg.__spec__ = spec
    pkg.__file__ = spec.origin
    pkg.__package__ = "jax_md"

    def __getattr__(name):  # PEP 562: import other submodules on first use
        if name.startswith("__"):
            raise AttributeError(name)
        try:
            return importlib.import_module(f"jax_md.{name}")
        except ModuleNotFoundError as e:
            raise AttributeError(f"module 'jax_md' has no attribute {name!r}") from e

    pkg.__getattr__ = __getattr__
    sys.modules["jax_md"] = pkg


_install_lazy_package()

from jax_md import partition, space  # noqa: E402

__all__ = ["partition", "space"]
