"""Neighbour lists against brute force; overflow is detected and handled."""
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph import neighbours
from jaxsph.kernels import get as get_kernel
from helpers import cfg_for


def _brute(x, cfg, rc=None):
    """Every ordered pair (i, j), i != j, closer than rc (minimum image on periodic
    axes): all N^2 distances, as NumPy arrays."""
    rc = get_kernel(cfg.kernel).kappa * cfg.h_max if rc is None else rc
    box = np.array(cfg.box)
    d = x[:, None, :] - x[None, :, :]
    per = np.array(cfg.periodic)
    d = np.where(per, d - box * np.round(d / box), d)
    close = np.linalg.norm(d, axis=-1) < rc
    np.fill_diagonal(close, False)
    return set(zip(*(a.tolist() for a in np.nonzero(close))))


def _listed(nbrs, n, fmt):
    idx = np.asarray(nbrs.idx)
    if fmt == "sparse":
        return {(int(i), int(j)) for i, j in idx.T if i < n and j < n}
    return {(i, int(j)) for i in range(n) for j in idx[i] if j < n}


@pytest.mark.parametrize("fmt", ["sparse", "dense"])
@pytest.mark.parametrize("dim,periodic", [(1, (False,)), (2, (True, False)), (2, (True, True)),
                                          (3, (False, True, False))])
def test_matches_brute_force(dim, periodic, fmt):
    rng = np.random.default_rng(dim)
    n = 300 if dim > 1 else 60
    cfg = cfg_for(dim=dim, lo=0.0, hi=1.0, h=0.06 if dim < 3 else 0.09, periodic=periodic,
                  neighbour_format=fmt, skin=0.02)
    x = rng.uniform(0.0, 1.0, (n, dim))
    search = neighbours.make(cfg, warn=False)
    nbrs = search.allocate(jnp.asarray(x))
    listed = _listed(nbrs, n, fmt)
    exact = _brute(x, cfg)
    assert exact <= listed  # every pair within kappa h is listed (skin pairs may be extra)
    # and nothing else: every listed pair is within the list's radius kappa h_max + skin
    # (the sparse format lists each pair once per direction, no pair twice)
    assert listed <= _brute(x, cfg, neighbours.cutoff(cfg))
    if fmt == "sparse":
        pairs = np.asarray(nbrs.idx).T
        assert len(pairs[(pairs < n).all(axis=1)]) == len(listed)
    else:
        assert int(np.sum(np.asarray(nbrs.idx) < n)) == len(listed)
    # after moving every particle by less than skin/4, the (possibly not rebuilt) list
    # still holds every pair within kappa h
    x2 = x + rng.uniform(-1, 1, x.shape) * 0.02 / 4 / np.sqrt(dim)
    x2 = np.where(np.array(periodic), np.mod(x2, 1.0), x2)
    nb2 = search.update(jnp.asarray(x2), nbrs)
    assert not bool(nb2.did_buffer_overflow)
    assert _brute(x2, cfg) <= _listed(nb2, n, fmt)


@pytest.mark.parametrize("fmt", ["sparse", "dense"])
def test_forced_rebuild_lists_the_same_pairs_as_an_update(fmt):
    """``rebuild`` (a sweep's rebuild of all members) and ``update`` (a run's) must list
    the same pairs, all within kappa h_max + skin: the skin/2 guard within a block relies
    on that margin."""
    rng = np.random.default_rng(7)
    cfg = cfg_for(dim=2, lo=0.0, hi=1.0, h=0.05, periodic=(True, True),
                  neighbour_format=fmt, skin=0.03)
    x = rng.uniform(0, 1, (300, 2))
    search = neighbours.make(cfg, warn=False)
    nbrs = search.allocate(jnp.asarray(x))
    x2 = np.mod(x + rng.uniform(-1, 1, x.shape) * 0.02, 1.0)  # > skin/4: update rebuilds
    assert bool(search.needs_update(jnp.asarray(x2), nbrs))
    upd = _listed(search.update(jnp.asarray(x2), nbrs), 300, fmt)
    reb = _listed(search.rebuild(jnp.asarray(x2), nbrs), 300, fmt)
    assert upd == reb
    rc = neighbours.cutoff(cfg)  # every pair closer than kappa h_max + skin is listed
    assert _brute(x2, cfg, rc) == reb



def _members(search, nbrs, xs):
    """rebuild_members for positions xs (M, N, d), from nbrs broadcast to M members."""
    import jax
    b = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (len(xs),) + a.shape), nbrs)
    return jax.jit(search.rebuild_members)(jnp.asarray(xs), b)


def _periodic_box(rng, fmt):
    """(skin, n, cfg, x, search, list): 300 random particles in a periodic unit square."""
    skin, n = 0.03, 300
    cfg = cfg_for(dim=2, lo=0.0, hi=1.0, h=0.05, periodic=(True, True),
                  neighbour_format=fmt, skin=skin)
    x = rng.uniform(0, 1, (n, 2))
    search = neighbours.make(cfg, warn=False)
    return skin, n, cfg, x, search, search.allocate(jnp.asarray(x))


def _member(nbrs, i):
    import jax
    return jax.tree_util.tree_map(lambda a: a[i], nbrs)


@pytest.mark.parametrize("fmt", ["sparse", "dense"])
def test_members_close_together_share_one_list_that_holds_each_members_pairs(fmt):
    """A sweep's members within skin/8 of one another get one list, built from the
    member nearest their mean (here the unperturbed one, in the middle), as every
    member's list and reference position; it holds every pair within kappa h_max at
    each member's own positions, and still does after each member moves on by up to
    skin/2 from the reference (the list's validity, checked by every step)."""
    rng = np.random.default_rng(11)
    skin, n, cfg, x, search, nbrs = _periodic_box(rng, fmt)
    step = lambda k: k * rng.uniform(-1, 1, x.shape) / np.sqrt(2)  # noqa: E731  |.| < k
    xs = np.stack([np.mod(x + step(0.9 * skin / 8) * s, 1.0) for s in (1, 1, 0, -1, -1)])
    xs[2] = x
    out = _members(search, nbrs, xs)
    idx = np.asarray(out.idx)
    assert all(np.array_equal(idx[0], idx[m]) for m in range(5))
    ref = np.asarray(out.reference_position)
    np.testing.assert_array_equal(ref, np.broadcast_to(np.asarray(search.shift(x)), ref.shape))
    for m in range(5):
        assert _brute(xs[m], cfg) <= _listed(_member(out, m), n, fmt), m
        on = np.mod(x + step(0.95 * skin / 2), 1.0)  # within skin/2 of the reference
        assert _brute(on, cfg) <= _listed(_member(out, m), n, fmt), m
    assert not np.any(np.asarray(out.did_buffer_overflow))


@pytest.mark.parametrize("fmt", ["sparse", "dense"])
def test_members_apart_get_lists_of_their_own(fmt):
    """One member more than skin/8 from the others: every member gets its own build,
    the same pairs as a rebuild for its positions alone, its own reference position."""
    rng = np.random.default_rng(12)
    skin, n, cfg, x, search, nbrs = _periodic_box(rng, fmt)
    xs = np.stack([x, x, x])
    xs[1, 7] = np.mod(x[7] + [0.3 * skin, 0.0], 1.0)  # one particle, past skin/8
    out = _members(search, nbrs, xs)
    for m in range(3):
        own = search.rebuild(jnp.asarray(xs[m]), nbrs)
        assert _listed(_member(out, m), n, fmt) == _listed(own, n, fmt), m
        np.testing.assert_array_equal(np.asarray(out.reference_position[m]),
                                      np.asarray(search.shift(jnp.asarray(xs[m]))))


def test_overflow_is_flagged_and_capacity_grows():
    rng = np.random.default_rng(3)
    cfg = cfg_for(dim=2, lo=0.0, hi=1.0, h=0.05, periodic=(True, True), skin=0.01)
    x = rng.uniform(0, 1, (400, 2))
    search = neighbours.make(cfg, warn=False)
    nbrs = search.allocate(jnp.asarray(x))
    # squeeze the particles into a quarter of the box: many more pairs
    nb2 = search.update(jnp.asarray(x * 0.5), nbrs)
    assert bool(nb2.did_buffer_overflow)
    occ = neighbours.occupancy(search.allocate(jnp.asarray(x * 0.5)), 400)
    cap = neighbours.rounded_capacity(occ, 400, False)
    assert cap >= 1.25 * occ and (cap / 400 / neighbours.CAPACITY_STEP) == int(cap / 400 / neighbours.CAPACITY_STEP)
    padded = neighbours.with_capacity(search.allocate(jnp.asarray(x * 0.5)), cap, 400)
    assert padded.idx.shape[1] == cap
    assert not bool(search.update(jnp.asarray(x * 0.5 + 1e-4), padded).did_buffer_overflow)


def test_narrow_box_warns_all_pairs():
    cfg = cfg_for(dim=2, lo=0.0, hi=1.0, h=0.2, periodic=(True, True), skin=0.05)
    assert not neighbours.uses_cell_list(cfg)
    with pytest.warns(RuntimeWarning, match="all pairs"):
        neighbours.make(cfg)


def test_compact_rows_packs_kept_entries_in_order():
    """compact_rows against a plain loop: rows of random density (none, all, widths
    below and above the count, a row width that is not a multiple of 32)."""
    rng = np.random.default_rng(11)
    n = 1000
    for w, width in [(75, 20), (75, 80), (279, 75), (32, 32), (5, 9)]:
        dens = rng.uniform(0, 1, (40, 1))
        dens[0], dens[1] = 0.0, 1.0
        cand = np.where(rng.uniform(0, 1, (40, w)) < dens,
                        rng.integers(0, n, (40, w)), n).astype(np.int32)
        got, count = neighbours.compact_rows(jnp.asarray(cand), n, width)
        for row, g, c in zip(cand, np.asarray(got), np.asarray(count)):
            kept = row[row < n]
            assert c == len(kept)
            want = np.full(width, n)
            want[:min(width, len(kept))] = kept[:width]
            np.testing.assert_array_equal(g, want)


@pytest.mark.parametrize("dim,periodic,x64,h", [
    (2, (True, True), False, 0.05), (2, (False, True), True, 0.05),
    (3, (False, True, False), False, 0.08),
    (1, (False,), True, 0.01), (2, (True, False), False, 0.2)])  # the last two: all pairs
def test_dense_build_is_jax_mds_update(dim, periodic, x64, h):
    """The dense rebuild (neighbours.dense_build) gives jax-md's own dense update bit for
    bit: the same rows in the same order, the same error bits, also when the neighbour
    list or the cell list overflows; with a cell list and with all pairs."""
    import jax
    rng = np.random.default_rng(5 + dim)
    n = 500
    cfg = cfg_for(dim=dim, lo=0.0, hi=1.0, h=h, periodic=periodic,
                  neighbour_format="dense", skin=0.02,
                  dtype="float64" if x64 else "float32")
    cells = neighbours.uses_cell_list(cfg) and dim > 1
    assert cells == (dim > 1 and h < 0.1)
    dt = jnp.float64 if x64 else jnp.float32
    x = jnp.asarray(rng.uniform(0, 1, (n, dim)), dt)
    search = neighbours.make(cfg, warn=False)
    assert search.build is not None
    nbrs = search.allocate(x)
    jaxmd = jax.jit(lambda x, nb: search.rebuild_fns.update(search.shift(x), nb))
    ours = jax.jit(search.rebuild)
    moved = x + jnp.asarray(rng.uniform(-1, 1, x.shape) * 0.01, dt)
    tight = nbrs.set(idx=nbrs.idx[:, :6], max_occupancy=6)
    squeezed = 0.5 * x  # 4x the particles per cell: the cell list overflows
    codes = set()
    for pos, nb in [(moved, nbrs), (moved, tight), (squeezed, nbrs)]:
        with neighbours.quiet():  # jax-md's int64 -> int32 scatter warning under x64
            a, b = jaxmd(pos, nb), ours(pos, nb)
        np.testing.assert_array_equal(np.asarray(b.idx), np.asarray(a.idx))
        np.testing.assert_array_equal(np.asarray(b.reference_position),
                                      np.asarray(a.reference_position))
        assert int(b.error.code) == int(a.error.code)
        codes.add(int(a.error.code))
    assert codes >= {0, 1}  # a clean list and a list overflow
    assert any(c & 2 for c in codes) == cells  # the cell list's overflow


@pytest.mark.parametrize("dim,periodic,x64,h,mult", [
    (2, (True, True), False, 0.05, 1.25), (2, (False, True), True, 0.05, 2.0),
    (3, (False, True, False), False, 0.08, 1.25),
    (1, (False,), True, 0.01, 1.25), (2, (True, False), False, 0.2, 1.5)])  # all pairs
@pytest.mark.parametrize("fmt", ["dense", "sparse"])
def test_dense_allocate_is_jax_mds_allocate(dim, periodic, x64, h, mult, fmt):
    """The dense and sparse allocations (compiled, neighbours.compiled_allocator) give
    jax-md's own eager ``allocate`` bit for bit: rows (pairs), capacity, cell-list
    capacity, cell size and error bits, with clustered particles (uneven cells) and a
    raised multiplier."""
    rng = np.random.default_rng(2 + dim)
    n = 500
    cfg = cfg_for(dim=dim, lo=0.0, hi=1.0, h=h, periodic=periodic,
                  neighbour_format=fmt, skin=0.02,
                  dtype="float64" if x64 else "float32")
    dt = jnp.float64 if x64 else jnp.float32
    x = rng.uniform(0, 1, (n, dim))
    x[: n // 5] = 0.3 + 0.1 * rng.uniform(0, 1, (n // 5, dim))  # a cluster
    x = jnp.asarray(x, dt)
    search = neighbours.make(cfg, warn=False, capacity_multiplier=mult)
    assert search.allocator is not None
    ours = search.allocate(x)
    with neighbours.quiet():
        ref = search.fns.allocate(search.shift(x))
    np.testing.assert_array_equal(np.asarray(ours.idx), np.asarray(ref.idx))
    np.testing.assert_array_equal(np.asarray(ours.reference_position),
                                  np.asarray(ref.reference_position))
    assert ours.idx.dtype == ref.idx.dtype
    assert (ours.max_occupancy, ours.cell_list_capacity, ours.cell_size, ours.format) == (
        ref.max_occupancy, ref.cell_list_capacity, ref.cell_size, ref.format)
    assert int(ours.error.code) == int(ref.error.code) == 0
    # the list updates as jax-md's does (its update_fn is jax-md's update)
    moved = search.shift(x + jnp.asarray(rng.uniform(-1, 1, x.shape) * 0.01, dt))
    with neighbours.quiet():
        a, b = ours.update(moved), search.fns.update(moved, ref)
    np.testing.assert_array_equal(np.asarray(a.idx), np.asarray(b.idx))


def test_the_list_a_frame_ends_with_gives_the_output_fields_of_a_fresh_build():
    """Simulation.aux (the density and pressure written with each frame) sums over the
    list the frame ended with, not a new one: the per-step skin check keeps that list
    complete for the state.  On the dam break at t = 0.06 (6 frames, the collapse under
    way) it gives a fresh build's density and pressure to float32 round-off, while the
    initial list, stale by then, is off by far more (the comparison can fail)."""
    import os

    from helpers import jit_rhs
    from jaxsph import scene
    from jaxsph.simulate import Simulation

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    sc = scene.load(os.path.join(root, "cases", "dam_break_2d.toml"), [], t_end=0.06)
    sim = Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame, n_frames=sc.n_frames,
                     steps_per_frame=sc.steps_per_frame, log=lambda m: None)
    stale = sim.nbrs
    state = sim.run()
    assert sim.stats.steps >= 3 * sim.cfg.rebuild_every
    rhs = jit_rhs(sim.cfg)
    fresh = neighbours.with_capacity(sim.search.allocate(state.x), sim.nbrs.idx.shape[-1],
                                     state.n)
    assert not bool(fresh.did_buffer_overflow)
    got, want = sim.aux(state), rhs(state, sim.params, fresh.idx)[1]
    # float32 round-off: rho to 1e-5 of rho0, p to 1e-5 of rho0 c0^2 (the EOS's own
    # scale; Tait's dp/drho = c0^2 (rho/rho0)^6 amplifies the density's last bits)
    rho0, c0 = float(sim.params.rho0), float(sim.params.c0)
    for name, scale in (("rho", rho0), ("p", rho0 * c0 ** 2)):
        g, w = np.asarray(getattr(got, name)), np.asarray(getattr(want, name))
        assert np.max(np.abs(g - w)) <= 1e-5 * scale, name
    off = np.asarray(rhs(state, sim.params, stale.idx)[1].rho)
    assert np.max(np.abs(off - np.asarray(want.rho))) > 1e-3 * rho0
