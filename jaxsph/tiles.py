"""The pair pass a tile of rows at a time, so that its per-pair arrays stay in cache.

A dense list of N rows and K slots has N K pairs; every per-pair quantity (x_ij, r_ij,
W_ij, F_ij, each term's factor) is an array of that size.  Past a few times 10^5 slots
they no longer fit in the CPU's caches, and the right-hand side and its reverse-mode
derivative become memory-bound.  :func:`map_rows` runs a function of a tile (its first
receiver and its rows of the list) over tiles of ``rows`` receivers with ``lax.map``,
each tile under ``jax.checkpoint``: reverse mode then keeps only the per-particle inputs
and recomputes a tile's pairs, in cache, while it differentiates it.  The last tile
starts at N - rows (it overlaps the one before it), so no array needs padding.

Measured on this project's 2-core CPU (1 MiB L2 per core, 32 MiB L3), float32, tiles of
2^17 slots (:data:`AUTO_SLOTS`) against one pass; the timings are noisy, so read ranges:

* 2D Taylor-Green, K = 75, a run of 120 steps with its rebuilds
  (``benchmarks/throughput.py``, two runs each): N = 10,000 about the same (0.98x to
  1.07x), 25,600 1.13x to 1.31x, 40,000 1.08x to 1.20x faster.
* 3D dam break (the case file: N = 23,868, K = 115), 60 steps: 2.94 s -> 2.1 s (1.4x).
* Reverse mode, Taylor-Green with per-step remat (``benchmarks/gradients.py
  --breakdown``): at N = 25,600 the gradient of 30 steps took 76 against 114 ms a step
  (1.5x); at N = 10,000 the same (29.3 against 29.4 ms).  The compiled gradient's memory
  at N = 10,000 falls by about 0.09 GiB (`nested`, T = 999: 0.151 against 0.239 GiB).
* One right-hand side alone at N = 25,600: 17 against 51 to 54 ms.

Rows per tile are a multiple of :data:`ROW_MULTIPLE`.  Off the CPU the list is taken
whole by default (one large pass is what a GPU wants; not measured here).
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["map_rows", "tile_rows", "AUTO_SLOTS"]

#: pair slots per tile on the CPU (``Config.tile_slots = None``); a list with fewer
#: than twice as many is taken whole.  2^17: tiles of 1,744 rows at K = 75.  One
#: right-hand side's gradient at N = 10,000 was fastest with tiles of 2,000 to 2,500 rows
#: (15 ms) and took 24 to 29 ms with 3,000 to 3,500 rows; 1,000 rows 16 ms.
AUTO_SLOTS = 1 << 17


#: tile rows are rounded down to a multiple of this: tiles of 1,747 rows (a prime) took
#: 8.1 ms a Taylor-Green step at N = 10,000, against 4.6 to 4.8 ms for 1,728 and 1,750
ROW_MULTIPLE = 16


def tile_rows(n: int, k: int, slots) -> int:
    """Rows per tile for a dense list of n rows and k slots: n (one tile) when ``slots``
    is 0, when the list has fewer than 2 * slots slots, or off the CPU for None (the
    automatic choice: GPUs want one large pass); else slots // k rows, rounded down to
    a multiple of :data:`ROW_MULTIPLE`."""
    if slots is None:
        if jax.default_backend() != "cpu":
            return n
        slots = AUTO_SLOTS
    if slots <= 0 or n * k < 2 * slots:
        return n
    rows = slots // max(k, 1)
    if rows >= 2 * ROW_MULTIPLE:
        rows -= rows % ROW_MULTIPLE
    return max(1, min(n, rows))


def map_rows(fn, per_row, rows: int, remat: bool = False):
    """Per-receiver outputs of ``fn(start, tile)`` for every row of ``per_row``.

    ``per_row``: an array (a dense list, (N, K)) or pytree of arrays with a leading axis
    of N rows; ``tile`` holds the same rows start .. start + rows - 1 of each.
    ``fn(start, tile) -> (out, per_tile)``: ``out`` a pytree of arrays with a leading axis
    of the tile's rows, ``per_tile`` a pytree of scalars reduced by max over the tiles.
    ``start`` is None when ``rows`` covers all N (one call on all of ``per_row``,
    exactly the untiled pass), else a traced int32.  Tiles are always remat'ed in
    reverse mode; ``remat=True`` remats the one-tile pass too."""
    n = jax.tree_util.tree_leaves(per_row)[0].shape[0]
    if rows >= n:
        if remat:
            return jax.checkpoint(lambda a: fn(None, a), prevent_cse=False)(per_row)
        return fn(None, per_row)
    n_tiles = math.ceil(n / rows)
    starts = jnp.minimum(jnp.arange(n_tiles, dtype=jnp.int32) * rows, n - rows)

    @functools.partial(jax.checkpoint, prevent_cse=False)  # safe inside lax.map
    def tile(start):
        return fn(start, jax.tree_util.tree_map(
            lambda a: lax.dynamic_slice_in_dim(a, start, rows), per_row))

    out, per_tile = lax.map(tile, starts)
    if n % rows:  # the last tile, from n - rows, adds its rows past the tile before it
        cut = n_tiles * rows - n
        take_rows = lambda a: jnp.concatenate(  # noqa: E731
            [a[:-1].reshape((-1,) + a.shape[2:]), a[-1, cut:]])
    else:
        take_rows = lambda a: a.reshape((-1,) + a.shape[2:])  # noqa: E731
    return (jax.tree_util.tree_map(take_rows, out),
            jax.tree_util.tree_map(lambda a: jnp.max(a, axis=0), per_tile))
