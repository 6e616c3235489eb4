"""Neighbour lists from jax-md, with a static cut-off, overflow handling and checks.

The cut-off is static: pairs closer than kappa * h_max + skin are listed, with h_max
the largest smoothing length the run allows (so h can be differentiated: it only acts
through the kernel, the pair set is piecewise constant in h).  No pair within
kappa * h_max can be missing while every particle has moved less than skin/2 since the
build.  jaxsph calls jax-md's update once per block of ``rebuild_every`` steps; jax-md
rebuilds when some particle has moved more than skin/4 (its r_cutoff is kappa h_max +
skin/2 and its dr_threshold skin/2), which leaves skin/4 for the steps of the block,
and every step checks the skin/2 limit, so a missed pair never goes unnoticed.

Positions are shifted by the domain's lower corner so that jax-md's cell list sees
[0, L).  On non-periodic axes the cell list wraps (jax-md takes cell indices modulo the
cell count), which only adds candidates: the distance test uses the minimum image on
periodic axes alone, so pairs stay exact.
"""
from __future__ import annotations

import contextlib
import functools
import math
import warnings
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ._jaxmd import partition
from .kernels import get as get_kernel
from .pairs import displacement_fn

__all__ = ["NeighbourSearch", "cutoff", "make", "search_config", "with_capacity",
           "allocate_with_room", "uses_cell_list", "fit_capacity", "row_counts",
           "overflow_kind", "overflow_masks", "CAPACITY_STEP"]

#: capacities are rounded up to a multiple of this (per particle) so recompiles stay rare
CAPACITY_STEP = 0.25


def cutoff(cfg) -> float:
    return get_kernel(cfg.kernel).kappa * cfg.h_max + cfg.skin


def cell_box(cfg) -> np.ndarray:
    """The box jax-md's cell list sees: the domain, with a margin of one cut-off on
    free axes so particles that leave the domain a little keep their own cells, and
    further where the scene's fixed wall particles reach (``cfg.cells_lo``/``cells_hi``:
    jax-md folds a position outside the box onto the cells across it, which then fill
    up)."""
    rc = cutoff(cfg)
    box = np.array([(h - l) + (0.0 if p else 2.0 * rc)
                    for l, h, p in zip(cfg.lo, cfg.hi, cfg.periodic)], dtype=np.float64)
    if cfg.cells_lo:
        end = np.maximum(np.array(cfg.hi) + rc, cfg.cells_hi)
        box = np.where(np.asarray(cfg.periodic), box, end - cell_origin(cfg))
    return box


def cell_origin(cfg) -> np.ndarray:
    rc = cutoff(cfg)
    o = np.array([l - (0.0 if p else rc) for l, p in zip(cfg.lo, cfg.periodic)])
    if cfg.cells_lo:
        o = np.where(np.asarray(cfg.periodic), o, np.minimum(o, cfg.cells_lo))
    return o


def uses_cell_list(cfg) -> bool:
    """jax-md uses a cell list only when the box is at least 3 cells wide on every axis
    (cell size >= cut-off); otherwise it goes all-pairs (N^2 memory) without a word."""
    return bool(np.all(cutoff(cfg) < cell_box(cfg) / 3.0))


@dataclass(frozen=True, eq=False)
class NeighbourSearch:
    """allocate(x) -> list, update(x, list) -> list; ``shift`` maps x into the cell box.

    Compared and hashed by identity: :func:`make` returns the same object for the same
    (:func:`search_config` of cfg, capacity multiplier), so programs built on it can be
    memoised."""

    fns: object
    origin: np.ndarray
    cfg: object
    rebuild_fns: object = None  # the same cut-off with dr_threshold = 0 (always rebuilds)
    cell_list_fns: object = None  # the one cell list every allocation carries (see allocate)
    build: object = None  # build(x_shifted, nbrs) -> nbrs: the dense rebuild
    threshold_sq: float = 0.0  # (skin/4)^2: update rebuilds past this squared move
    allocator: object = None  # allocate(x_shifted) -> nbrs: jax-md's allocate, compiled

    def shift(self, x):
        return x - jnp.asarray(self.origin, x.dtype)

    def allocate(self, x, capacity: int | None = None):
        if self.allocator is not None:
            nbrs = self.allocator(self.shift(jnp.asarray(x)))
        else:
            with quiet():
                nbrs = self.fns.allocate(self.shift(x))
        if nbrs.cell_list_fn is not None and self.cell_list_fns is not None:
            # jax-md makes new cell-list functions at every allocation, equal to these
            # (same box, cell size, multiplier); they are the list's static pytree data,
            # so a new object would make every program taking the list trace again
            nbrs = nbrs.set(cell_list_fn=self.cell_list_fns)
        if capacity is not None:
            nbrs = with_capacity(nbrs, capacity, x.shape[0])
        return nbrs

    def update(self, x, nbrs):
        """The list for x: rebuilt when a particle has moved more than skin/4 since the
        last build (jax-md's rule, one ``lax.cond``), else ``nbrs`` unchanged."""
        if self.build is None:
            return self.fns.update(self.shift(x), nbrs)
        return lax.cond(self.needs_update(x, nbrs),
                        lambda nb: self.build(self.shift(x), nb), lambda nb: nb, nbrs)

    def needs_update(self, x, nbrs):
        """Has a particle moved more than skin/4 since the last build (jax-md's rule,
        with its float32 threshold)?"""
        d = displacement_fn(self.cfg)(self.shift(x), nbrs.reference_position)
        return jnp.any(jnp.sum(d * d, axis=-1) > self.threshold_sq)

    def rebuild(self, x, nbrs):
        """A fresh build into ``nbrs``'s capacity.  For batched runs: decide with
        :meth:`needs_update` over all members, then rebuild them all under one
        ``lax.cond`` (inside ``vmap`` jax-md's own cond becomes a select that builds
        the list in every block)."""
        if self.build is not None:
            return self.build(self.shift(x), nbrs)
        return self.rebuild_fns.update(self.shift(x), nbrs)

    def rebuild_members(self, x, nbrs):
        """Every member's list rebuilt for positions ``x`` (M, N, d) (a sweep's members,
        ``nbrs`` with a leading member axis): one build from one member's positions y,
        shared, while all members are within skin/8 of y; else one build per member
        (``lax.map``).

        A list built from y holds every pair closer than kappa h_max + skin there, so it
        holds every pair within the support for any positions x with |x_i - y_i| <
        skin/2 for all i (the Verlet argument), whichever member x belongs to.  Each
        member's list keeps y as its reference position, so its update rule (rebuild
        past skin/4 from y) and every step's skin/2 check hold as for a list of its own.
        Within skin/8 of y (half the rebuild allowance) the members rebuild at worst
        twice as often, each time one build instead of M.  y is the member nearest the
        members' mean displacement from member 0 (the middle of a one-parameter sweep,
        a grid's centre).  Members started from one state stay this close for many
        steps; a member gone non-finite never is.  Measured (Taylor-Green N = 400, 8
        members vmapped, one core): a rebuild took 1.1 ms per member, a member's 33
        steps 17.6 ms with a build per member, 11.8 ms with shared builds."""
        disp = displacement_fn(self.cfg)
        m = x.shape[0]
        d0 = jax.vmap(lambda xm: disp(xm, x[0]))(x)  # (M, N, d), from member 0
        r = jnp.argmin(jnp.max(jnp.sum((d0 - jnp.mean(d0, 0)) ** 2, -1), -1))
        y = x[r]
        dev2 = jnp.max(jnp.sum(jax.vmap(lambda xm: disp(xm, y))(x) ** 2, -1))

        def shared(nb):
            one = self.rebuild(y, jax.tree_util.tree_map(lambda a: a[r], nb))
            return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (m,) + a.shape),
                                          one)

        def own(nb):
            return lax.map(lambda a: self.rebuild(*a), (x, nb))

        # (skin/8)^2: a quarter of jax-md's float32 (skin/4)^2 threshold
        return lax.cond(dev2 <= 0.25 * self.threshold_sq, shared, own, nbrs)


@contextlib.contextmanager
def quiet():
    """Silence jax-md's int64->int32 scatter FutureWarning under float64 (harmless:
    neighbour indices are below 2^31)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="scatter inputs have incompatible types",
                                category=FutureWarning)
        yield


def _fmt(cfg):
    return {"sparse": partition.NeighborListFormat.Sparse,
            "dense": partition.NeighborListFormat.Dense}[cfg.neighbour_format]


def make(cfg, *, warn: bool = True, capacity_multiplier: float = 1.25) -> NeighbourSearch:
    """The jax-md neighbour list for ``cfg`` (r_cutoff = kappa h_max + skin/2,
    dr_threshold = skin/2, as the module docstring explains).

    ``capacity_multiplier`` also sets the cell list's spare room per cell; the run
    raises it after an overflow.  jax-md has no 1D cell list, so 1D runs use all pairs.
    Memoised on (the configuration's geometry and list fields, capacity_multiplier):
    configurations that differ only in their physics (effects, EOS, guards, ...) get the
    same search, so the programs compiled on it (the allocation, jax-md's update, and
    jaxsph's chunks) are reused; its ``cfg`` holds those fields alone.
    """
    if warn and (cfg.dim == 1 or not uses_cell_list(cfg)):
        why = ("jax-md has no cell list in 1D" if cfg.dim == 1 else
               f"the domain is narrower than 3 neighbour cut-offs ({cutoff(cfg):.4g}) on "
               f"some axis")
        warnings.warn(f"{why}, so the neighbour list is built from all pairs "
                      f"(time and memory ~ N^2 per rebuild)", RuntimeWarning, stacklevel=2)
    return _make(search_config(cfg), float(capacity_multiplier))


def search_config(cfg):
    """The part of ``cfg`` a neighbour search depends on (geometry, kernel support, skin,
    list format), in a Config whose other fields are the defaults."""
    return type(cfg)(dim=cfg.dim, lo=cfg.lo, hi=cfg.hi, periodic=cfg.periodic, dx=cfg.dx,
                     h_max=cfg.h_max, kernel=cfg.kernel, skin=cfg.skin,
                     neighbour_format=cfg.neighbour_format, dtype=cfg.dtype,
                     cells_lo=cfg.cells_lo, cells_hi=cfg.cells_hi)


@functools.lru_cache(maxsize=64)
def _make(cfg, capacity_multiplier: float) -> NeighbourSearch:
    disp = displacement_fn(cfg)
    box = cell_box(cfg)
    all_pairs = cfg.dim == 1 or not uses_cell_list(cfg)
    # jax-md lists pairs within r_cutoff + dr_threshold: kappa h_max + skin for both
    r_list = get_kernel(cfg.kernel).kappa * cfg.h_max + cfg.skin
    make_fns = lambda thr: partition.neighbor_list(  # noqa: E731
        disp, jnp.asarray(box), r_list - thr, dr_threshold=thr,
        capacity_multiplier=capacity_multiplier, disable_cell_list=all_pairs,
        format=_fmt(cfg))
    # the cell list jax-md's allocate builds: cells of the list's cut-off in its box
    cells = None if all_pairs else partition.cell_list(jnp.asarray(box), r_list,
                                                       capacity_multiplier)
    thr = 0.5 * cfg.skin
    fns = make_fns(thr)
    build = None
    cut = (r_list - thr) + thr  # jax-md's own cut-off arithmetic: the builds list its pairs
    sparse = cfg.neighbour_format == "sparse"
    if not sparse:
        build = dense_build(disp, cut ** 2, cfg.dim, cells is not None)
    # the sparse pairs: jax-md's own update of a list as wide as the candidates
    allocator = compiled_allocator(fns.update if sparse else build, fns.update, cells,
                                   jnp.asarray(box), cut, capacity_multiplier, sparse)
    return NeighbourSearch(fns, cell_origin(cfg), cfg, make_fns(0.0), cells,
                           build, float((np.float32(thr) / np.float32(2)) ** 2), allocator)


def compiled_allocator(rows, update_fn, cells, box, cutoff: float,
                       capacity_multiplier: float, sparse: bool = False):
    """allocate(x) -> nbrs: jax-md's dense ``allocate`` (same rows, capacities and error
    bits), in two compiled programs; ``sparse=True``: its sparse (2, M) one, capped at
    N (N - 1) pairs.  ``rows(x, nbrs)`` fills a list as wide as the candidates.

    jax-md's allocate runs its cell list eagerly, op by op, because the cell capacity
    is data-dependent: some 30 primitives, each compiled on its first use at a new
    particle count (about 2 s for a scene on the 2-core CPU), and then three jitted
    functions made anew for every search.  Here the largest cell filling (jax-md's own
    ``count_cell_filling``) is one program; the capacities follow on the host as
    jax-md computes them (int(filling * multiplier); int(occupancy * multiplier),
    capped at the candidates and at N - 1), and the rows come from ``rows`` at the
    candidates' full width, cut to that capacity."""
    pec = partition.PartitionErrorCode
    fmt = partition.NeighborListFormat.Sparse if sparse else partition.NeighborListFormat.Dense
    if cells is not None:
        # jax-md's count_cell_filling(x, box, cell size), its constants evaluated here
        dim = box.shape[0]
        box_np = np.asarray(box).reshape(1, -1)  # as jax-md's cell_list keeps it
        _, cell_size, _, _ = partition._cell_dimensions(dim, box_np, cutoff)
        _, cell_size, per_side, count = partition._cell_dimensions(dim, box_np, cell_size)
        hash_mult = partition._compute_hash_constants(dim, per_side)

        @jax.jit
        def filling(x):
            ids = jnp.mod(jnp.array(x / cell_size, dtype=jnp.int32), per_side)
            cell = jnp.sum(ids * hash_mult, axis=1)
            return jnp.max(jax.ops.segment_sum(jnp.ones_like(cell), cell, count))

    allocate_rows = jax.jit(rows)

    def allocate(x):
        n, dim = x.shape
        cell_cap, width = None, n
        if cells is not None:
            cell_cap = int(int(filling(x)) * capacity_multiplier)
            width = cell_cap * 3 ** dim
        err = partition.PartitionError(jnp.zeros((), jnp.uint8))
        # jax-md's candidates: N per row without a cell list, 3^d cells' capacity with one
        shape = (2, n * (width if cells is not None else n)) if sparse else (n, min(width, n))
        # (sparse: a reference half a box away, so that jax-md's update rebuilds)
        ref = x + 0.5 * jnp.asarray(box, x.dtype) if sparse else x
        wide = partition.NeighborList(
            jnp.full(shape, n, jnp.int32), ref, err, cell_cap, shape[-1] if sparse else n, fmt,
            None if cells is None else cutoff, cells, update_fn)
        with quiet():
            wide = allocate_rows(x, wide)
        idx = np.asarray(wide.idx)
        if sparse:
            occ = int(np.sum(idx[0] < n))
            cap = min(int(occ * capacity_multiplier), shape[-1], n * (n - 1))
        else:
            occ = int(np.max(np.sum(idx < n, axis=1), initial=0))
            cap = min(int(occ * capacity_multiplier), width, n - 1)
        code = int(wide.error.code) | (int(pec.NEIGHBOR_LIST_OVERFLOW) if occ > cap else 0)
        return wide.set(idx=jnp.asarray(idx[:, :cap]), max_occupancy=cap,
                        error=partition.PartitionError(jnp.asarray(code, jnp.uint8)))

    return allocate


def dense_build(displacement, cutoff_sq: float, dim: int, cells: bool = True):
    """build(x, nbrs) -> nbrs: a dense list rebuilt as jax-md's dense update builds it.

    Candidates j are the particles in the 3^d cells around i's cell (jax-md's cell
    list, ``cells=True``) or all particles (``cells=False``, jax-md's all-pairs list);
    they are kept where |x_i - x_j|^2 < cutoff_sq and j != i, packed to the left of
    each row in candidate order and padded with N: jax-md's list, bit for bit.  Only
    the packing differs: jax-md scatters every candidate to its slot
    (``out.at[i, slot].set``), which took 45 of the 52 ms of a rebuild at
    N = 10,000 on this project's CPU; :func:`compact_rows` gathers instead (7 ms).  Its
    temporaries are smaller too: 119 against 426 MiB for the 3D dam break (23,868
    particles; ``memory_analysis`` of the compiled rebuild).
    The list keeps its capacity; an overflow sets jax-md's error bits
    (``did_buffer_overflow``) as jax-md's update does.
    """
    shifts = np.stack(np.meshgrid(*([np.arange(-1, 2)] * dim), indexing="ij"),
                      axis=-1).reshape(-1, dim).astype(np.int32)
    pec = partition.PartitionErrorCode

    def cell_candidates(x, nbrs):
        n = x.shape[0]
        cl = nbrs.cell_list_fn.update(x, nbrs.cell_list_capacity)
        ids, pos = cl.id_buffer, cl.position_buffer
        cap = ids.shape[dim]
        per_axis = ids.shape[:dim]
        # jax-md's hash: particle_cell_id is (x, y[, z]), the buffer is (.., y, x)
        per_side = jnp.asarray(per_axis[::-1], jnp.int32)
        mult = np.cumprod((1,) + tuple(per_axis[::-1][:-1])).astype(np.int32)
        c = jnp.mod(cl.particle_cell_id[:, None, :] + shifts[None], per_side)
        c = jnp.sum(c * mult, axis=-1).reshape(-1)
        cand = ids.reshape(-1, cap)[c].reshape(n, -1)
        xj = pos.reshape(-1, cap, dim)[c].reshape(n, -1, dim)
        err = nbrs.error.update(pec.CELL_LIST_OVERFLOW, cl.did_buffer_overflow)
        return cand, xj, err

    def all_candidates(x, nbrs):
        n = x.shape[0]
        return (jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32), (n, n)),
                jnp.broadcast_to(x, (n,) + x.shape), nbrs.error)

    candidates = cell_candidates if cells else all_candidates

    def build(x, nbrs):
        n = x.shape[0]
        cand, xj, err = candidates(x, nbrs)
        d = jax.vmap(jax.vmap(displacement, (None, 0)))(x, xj)
        keep = (jnp.sum(d * d, axis=-1) < cutoff_sq) & (cand < n)
        keep = keep & (cand != jnp.arange(n, dtype=cand.dtype)[:, None])
        idx, count = compact_rows(jnp.where(keep, cand, n), n, nbrs.idx.shape[-1])
        err = err.update(pec.NEIGHBOR_LIST_OVERFLOW, jnp.max(count) > nbrs.max_occupancy)
        return nbrs.set(idx=idx, reference_position=x, error=err)

    return build


def compact_rows(cand, n: int, width: int):
    """(rows packed, count per row): the entries < n of each row of ``cand``, in order,
    in the first columns of a (rows, width) array padded with n.

    Gathers only, no scatter: a row's keep-mask is packed into 32-bit words; for
    output column k the word holding the (k+1)-th kept entry is found from the
    words' running popcounts, and the bit inside it by a 5-step popcount bisection
    (16, 8, 4, 2, 1 bits).  Entries beyond ``width`` are dropped (compare ``count``
    with ``width`` for an overflow)."""
    rows, w = cand.shape
    nw = -(-w // 32)
    cand = jnp.pad(cand, ((0, 0), (0, nw * 32 - w)), constant_values=n)
    bits = (cand < n).reshape(rows, nw, 32).astype(jnp.uint32)
    words = jnp.sum(bits << jnp.arange(32, dtype=jnp.uint32), axis=-1, dtype=jnp.uint32)
    per_word = lax.population_count(words).astype(jnp.int32)
    upto = jnp.cumsum(per_word, axis=1)  # kept entries in words 0..w
    k = jnp.arange(width, dtype=jnp.int32)
    word_of = jnp.minimum(jnp.sum(upto[:, None, :] <= k[:, None], axis=-1,
                                  dtype=jnp.int32), nw - 1)
    rank = k - jnp.take_along_axis(upto - per_word, word_of, axis=1)
    word = jnp.take_along_axis(words, word_of, axis=1)
    bit = jnp.zeros_like(rank)
    for half in (16, 8, 4, 2, 1):
        low = lax.population_count(word & jnp.uint32((1 << half) - 1)).astype(jnp.int32)
        up = rank >= low
        rank = jnp.where(up, rank - low, rank)
        word = jnp.where(up, word >> half, word)
        bit = jnp.where(up, bit + half, bit)
    out = jnp.take_along_axis(cand, word_of * 32 + bit, axis=1)
    count = upto[:, -1]
    return jnp.where(k < count[:, None], out, n), count


def rounded_capacity(occupancy: int, n: int, dense: bool, factor: float = 1.25) -> int:
    """A capacity >= factor * occupancy rounded up (per particle) to CAPACITY_STEP steps."""
    if dense:
        return int(math.ceil(occupancy * factor))
    per = occupancy * factor / max(n, 1)
    per = math.ceil(per / CAPACITY_STEP) * CAPACITY_STEP
    return int(per * n)


def with_capacity(nbrs, capacity: int, n: int):
    """The same list padded (with index N) to ``capacity`` pairs (sparse) or neighbours
    per row (dense), so later updates keep that static size."""
    idx = nbrs.idx
    cur = idx.shape[-1]
    if nbrs.format == partition.NeighborListFormat.Dense:
        # a row holds at most n neighbours, and jax-md's all-pairs rebuild returns rows
        # of at most n (a wider list makes its rebuild/keep branches disagree in shape)
        capacity = min(capacity, n)
    if capacity <= cur:
        return nbrs
    pad = [(0, 0)] * (idx.ndim - 1) + [(0, capacity - cur)]
    idx = jnp.pad(idx, pad, constant_values=n)
    return nbrs.set(idx=idx, max_occupancy=capacity)


def fit_capacity(nbrs, capacity: int, n: int):
    """The list with exactly ``capacity`` slots (pairs or neighbours per row), padded or
    trimmed: jax-md's allocate sizes a list at its own capacity multiplier times the
    occupancy, which after a few overflows (the run raises the multiplier) is far wider
    than asked (each slot costs a pair evaluation in the dense format).  Trimming keeps
    every listed pair (jax-md packs them first), so ``capacity`` must be at least the
    occupancy."""
    nbrs = with_capacity(nbrs, capacity, n)
    idx = nbrs.idx
    if nbrs.format == partition.NeighborListFormat.Dense:
        capacity = min(capacity, n)
    if idx.shape[-1] <= capacity:
        return nbrs
    if occupancy(nbrs, n) > capacity:
        raise ValueError(f"capacity {capacity} is below the list's occupancy "
                         f"{occupancy(nbrs, n)}")
    return nbrs.set(idx=idx[..., :capacity], max_occupancy=capacity)


def allocate_with_room(search, x, factor: float = 1.25):
    """A list for positions ``x`` with ``factor`` x its occupancy as capacity (rounded up
    per particle), so a run can grow into it before it overflows."""
    n = x.shape[0]
    nb = search.allocate(x)
    cap = rounded_capacity(occupancy(nb, n), n, search.cfg.neighbour_format == "dense", factor)
    return with_capacity(nb, cap, n)


def occupancy(nbrs, n: int) -> int:
    """Pairs in use (sparse) or the largest row (dense)."""
    idx = np.asarray(nbrs.idx)
    if idx.shape[0] == 2 and nbrs.format != partition.NeighborListFormat.Dense:
        return int(np.sum(idx[0] < n))
    return int(np.max(np.sum(idx < n, axis=1)))


def row_counts(nbrs, n: int) -> np.ndarray:
    """Neighbours listed for each particle, shape (n,), in either format."""
    idx = np.asarray(nbrs.idx)
    if nbrs.format == partition.NeighborListFormat.Dense:
        return np.sum(idx < n, axis=1)
    return np.bincount(idx[0][idx[0] < n], minlength=n)[:n]


def overflow_masks(nbrs) -> tuple[np.ndarray, np.ndarray]:
    """(neighbour list overflowed, cell list overflowed), per list of a batch (shape of
    the batch; () for one list)."""
    code = np.asarray(nbrs.error.code)
    pec = partition.PartitionErrorCode
    return ((code & int(pec.NEIGHBOR_LIST_OVERFLOW)) != 0,
            (code & int(pec.CELL_LIST_OVERFLOW)) != 0)


def overflow_kind(nbrs) -> str:
    """Which buffer of an overflowed list ran out: 'neighbour list', 'cell list' or both
    ('neighbour list and cell list'); '' when none did."""
    kinds = [name for over, name in zip(overflow_masks(nbrs), ("neighbour list", "cell list"))
             if over]
    return " and ".join(kinds)
