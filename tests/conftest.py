"""Tests run with float64 enabled (jax_enable_x64) so that finite-difference and
round-off checks are meaningful; float32 paths are exercised by passing dtype
'float32' explicitly."""
import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=true")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)


def pytest_xdist_auto_num_workers(config):
    """Workers for ``-n auto`` (pyproject's addopts): one per core this process may use,
    at most 4.  Much of the suite is XLA compilation, which is single-threaded, so two
    workers on the 2-core CI machine run it about 1.5x faster (14:43 -> 9:57 measured);
    beyond a few workers the longest notebook test (about a minute) bounds the run."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, min(cores or 1, 4))
