"""The ``jaxsph`` console script, light to import: a Ctrl-C while JAX and the solver
load (a second or two) ends the command with one line and status 130, as one during
the run does, where it printed a KeyboardInterrupt traceback (or, inside one of JAX's
callbacks, was ignored and the command ran on)."""
import signal
import sys


def entry():
    """Load :mod:`jaxsph.cli` with SIGINT recorded, not raised; then run it, or stop."""
    hits = []
    try:
        previous = signal.signal(signal.SIGINT, lambda signum, frame: hits.append(signum))
    except ValueError:  # not the main thread: no handler to install
        previous = None
    try:
        # JAX, jax-md and the solver: the second or two a Ctrl-C used to land in
        from . import scene, simulate  # noqa: F401
        if sys.argv[1:2] in (["calibrate"], ["sweep"]):
            import inverse.cli  # noqa: F401  (optax, too)
        from .cli import entry as run
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    if hits:
        print("jaxsph: interrupted (SIGINT)", file=sys.stderr)
        sys.exit(130)
    run()
