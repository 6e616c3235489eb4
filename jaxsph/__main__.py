"""``python -m jaxsph ...`` is the ``jaxsph`` command (:func:`jaxsph._entry.entry`), with its
guard for a Ctrl-C while JAX loads.  (``python -m jaxsph.cli`` imports JAX before any of
its code runs, so an early Ctrl-C there can land in one of JAX's callbacks.)"""
from jaxsph._entry import entry

entry()
