"""Tests run with float64 enabled (jax_enable_x64) so that finite-difference and
round-off checks are meaningful; float32 paths are exercised by passing dtype
'float32' explicitly."""
import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=true")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
