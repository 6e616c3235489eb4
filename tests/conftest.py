"""Tests run with float64 enabled (jax_enable_x64) so that finite-difference and
round-off checks are meaningful; float32 paths are exercised by passing dtype
'float32' explicitly."""
import os
import shutil
import signal
import subprocess
import sys
import tempfile

# LLVM's -O1 for XLA's CPU code (the default is -O3).  About half of this suite's time is
# XLA compiling programs it then runs for a few steps: the whole default run went from
# 652 to 598 s (user CPU 1,222 -> 1,118 s; one run each, back to back, 2-core machine;
# the initial-state gradient test 26.3 -> 21.5 s; a float64 Sod-tube gradient program
# compiled in 5.4 and 6.3 s -> 4.9 and 4.9 s, and ran no slower).  IEEE semantics are the same at both
# levels (no fast-math either way), so every tolerance holds as it is; users' runs keep
# XLA's default.  An XLA_FLAGS already set is used as it is.
#
# --xla_cpu_use_fusion_emitters=false: XLA's older elemental emitters for the fused loops,
# which compile faster than the MLIR fusion emitters; they run slower at size (a
# 10,000-particle Taylor-Green run 1.5x), which the tests' small runs barely feel.  Measured
# 12-24 (2-core machine, two workers, back to back): the guard, quick-validation, dam-break
# and tile tests 150 against 179 s; the 2D dam break's chunk compiled in 1.29 and 1.41 s
# against 1.81 and 1.95 s and ran its 2,800 steps in 7.3 and 7.9 s against 7.0 and 8.1 s.
# XLA aborts on a flag it does not know, and a later jaxlib may drop this one with the old
# emitters: a child process tries it first (once per run, about a second), and the run
# goes on without it where the child fails.  The xdist workers inherit the result.
_BASE_FLAGS = "--xla_cpu_multi_thread_eigen=true --xla_backend_optimization_level=1"
_FAST_COMPILE = "--xla_cpu_use_fusion_emitters=false"


def _xla_flags() -> str:
    try:
        child = subprocess.run(
            [sys.executable, "-c", "import jax.numpy as jnp; jnp.zeros(2).block_until_ready()"],
            env={**os.environ, "XLA_FLAGS": f"{_BASE_FLAGS} {_FAST_COMPILE}"},
            capture_output=True, timeout=300)
        ok = child.returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        ok = False
    return f"{_BASE_FLAGS} {_FAST_COMPILE}" if ok else _BASE_FLAGS


if "XLA_FLAGS" not in os.environ:
    os.environ["XLA_FLAGS"] = _xla_flags()

# One XLA compilation cache for this test run, shared by the xdist workers and every
# subprocess they start (CLI runs, notebook kernels): many tests compile the same
# programs (a case's chunk, jax-md's rebuild), and about half the suite's time is
# compilation.  The folder is new for each run and removed at its end, so nothing
# carries over between runs; a JAX_COMPILATION_CACHE_DIR already set is used as it is.
# Measured on the 2-core machine: 436 tests 14:00 without, 11:40 with.
_OWN_CACHE = None
if "PYTEST_XDIST_WORKER" not in os.environ and "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _OWN_CACHE = tempfile.mkdtemp(prefix="jaxsph-tests-xla-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _OWN_CACHE
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
# Start the CPU backend now, with its one device: ``jaxsph sweep`` called in process
# (tests/helpers.jaxsph_main) splits the CPU into one device per core when JAX has not
# started yet (inverse.sweep.split_cpu), and a worker whose first JAX work was such a call
# ran every later test on two devices, so a test's device set hung on the schedule.
jax.devices()

# Ctrl-C as in a terminal, however the run was started: a non-interactive shell starts a
# background job (``python -m pytest &``, nohup in a script) with SIGINT ignored, which
# every worker and subprocess then inherits, and jaxsph leaves an ignored SIGINT ignored
# (jaxsph.cli.stop_requests): the tests that stop a run with SIGINT failed in such runs.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


def pytest_xdist_auto_num_workers(config):
    """Workers for ``-n auto`` (pyproject's addopts): one per core this process may use,
    at most 4.  Much of the suite is XLA compilation, which is single-threaded, so two
    workers on the 2-core CI machine run it about 1.5x faster (14:43 -> 9:57 measured);
    beyond a few workers the longest notebook test (about a minute) bounds the run."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, min(cores or 1, 4))


def pytest_collection_modifyitems(session, config, items):
    """The notebooks first: each runs 10 to 80 s in a kernel of its own, the longest
    tests of the suite, and a long test left to the end of a worker's share keeps the
    run waiting on one core (longest first is the classic remedy).  The rest keep their
    order."""
    first = "tests/test_notebooks.py::test_notebook_runs"
    items.sort(key=lambda it: not it.nodeid.startswith(first))  # stable: others in order


def pytest_unconfigure(config):
    if _OWN_CACHE is not None:
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)
