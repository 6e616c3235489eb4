"""The time loop, on three levels.

1. Python, per output frame (:class:`Simulation`): runs one compiled chunk, reads the
   guard flags once, writes the frame, shows progress; after a neighbour-list overflow
   it rolls back to the chunk's start, re-allocates a larger list and re-runs the chunk.
2. ``lax.scan`` over blocks: the neighbour list is updated once per block (jax-md
   rebuilds it when some particle has moved more than skin/4 since the last build; a
   move past skin/2 within a block flags the block, which is then run again shorter).
3. ``lax.scan`` over the ``rebuild_every`` steps of a block with a fixed list.

:func:`make_rollout` is the same loop as one pure function of (state, params) for
``jax.grad`` / ``jax.vmap``, with the block wrapped in ``jax.checkpoint`` on request.

Guard flags (a uint8 bit set carried through the scan; :data:`FLAGS`; DT_LIMIT, 256,
only in a differentiable model's uint16 flags):
neighbour overflow, non-finite values, skin exceeded within a block (a pair may have
been missed), smoothing length beyond the cut-off's h_max, a fluid particle inside a
wall (a crossing: the run stops; it is never clipped), a fluid density outside
``cfg.density_range`` (a weakly compressible run whose density leaves [0.5, 2] rho0 is
no longer weakly compressible), a negative internal energy, a fluid particle beyond
the domain on a non-periodic axis by more than one cut-off (outside the cell list's
box: its pairs would be missed).
"""
from __future__ import annotations

import dataclasses
import decimal
import functools
import math
import sys
import time as _time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import eos as eos_mod, integrators, kernels, neighbours, walls
from .integrators import Carry
from .pairs import displacement_fn
from .rhs import make_rhs
from .state import Config, Params, State, check_state

__all__ = ["CHECKPOINTS", "FLAGS", "SimulationError", "make_step", "make_chunk", "make_rollout",
           "rhs_program", "initial_carry",
           "Simulation", "describe_flags", "clear_caches"]

OVERFLOW, NONFINITE, SKIN, H_RANGE, CROSSING, RHO_RANGE, NEGATIVE_U, LEFT_DOMAIN = (
    1, 2, 4, 8, 16, 32, 64, 128)
FLAGS = {OVERFLOW: "neighbour-list overflow",
         NONFINITE: "non-finite value or non-positive density",
         SKIN: "particle moved more than half the skin within a block",
         H_RANGE: "smoothing length above h_max (kappa h beyond the neighbour cut-off) or "
                  "h_factor at most 1/kappa (kappa h within dx: no neighbour), or a "
                  "repulsive wall's r0 beyond kappa h_max",  # (_param_flags)
         CROSSING: "fluid particle crossed a wall",
         RHO_RANGE: "fluid density outside the scene's guards.density_range",
         NEGATIVE_U: "negative internal energy",
         LEFT_DOMAIN: "fluid particle left the domain (by more than one neighbour cut-off, "
                      "where the cell list no longer sees its neighbours)"}
#: dt above a time-step limit of the flow (Monaghan / Morris criteria, at the start or a
#: frame's end): a run stops on it (``check_dt``); a differentiable model
#: (:func:`inverse.model.make_model`) sets this bit of its wider flags instead
DT_LIMIT = 256
FLAGS[DT_LIMIT] = "dt above a time-step limit of the flow"


#: reverse-mode memory schemes of :func:`make_chunk` / :func:`make_rollout`
CHECKPOINTS = ("none", "step", "block", "nested")

#: An automatic dt is lowered at most this many times for one frame (the limit fell again
#: in each rerun: a flow running away, not developing); the run then stops as it would
#: without lowering.
MAX_DT_LOWERINGS = 4
#: ... and never below this fraction of the run's first dt.
DT_FLOOR = 1e-3

#: A run's neighbour list never grows beyond this many times its initial need (the
#: fullest row, dense; all pairs, sparse), by EOS family; one at that ceiling that
#: overflows stops the run (particles clumping; the rule and its measurements:
#: :meth:`Simulation._grow`) ...
MAX_NEIGHBOUR_GROWTH = {"liquid": 4.0, "gas": 32.0}
#: ... as does an overflow after this many re-allocations in the run ...
MAX_REALLOCATIONS = 8
#: ... or after this many within one frame
MAX_FRAME_REALLOCATIONS = 3


def default_neighbour_growth(cfg) -> float:
    """The clumping bound for ``cfg``'s EOS (:data:`MAX_NEIGHBOUR_GROWTH`), used where
    the scene gives no ``guards.max_neighbour_growth``."""
    return MAX_NEIGHBOUR_GROWTH["liquid" if cfg.eos in eos_mod.WEAKLY_COMPRESSIBLE else "gas"]


#: the H_RANGE clause a configuration without repulsive walls cannot trip
_R0_CLAUSE = ", or a repulsive wall's r0 beyond kappa h_max"


def describe_flags(flags: int, cfg: Config | None = None) -> str:
    """The guard flags in words (:data:`FLAGS`).  With ``cfg``, H_RANGE names only what can
    set it there: the repulsive walls' r0 only where the scene has repulsive walls."""
    text = dict(FLAGS)
    if cfg is not None and not walls.repulsive_codes(cfg):
        text[H_RANGE] = text[H_RANGE].replace(_R0_CLAUSE, "")
    return ", ".join(msg for bit, msg in text.items() if flags & bit) or "none"


class SimulationError(RuntimeError):
    """A run stopped by a guard: carries step, time, quantity and particles."""

    def __init__(self, message, *, step=None, time=None, quantity=None, particles=()):
        super().__init__(message)
        self.step, self.time, self.quantity, self.particles = step, time, quantity, particles


def _state_flags(state: State, cfg: Config):
    bad = ~jnp.all(jnp.isfinite(state.x)) | ~jnp.all(jnp.isfinite(state.v))
    bad = bad | ~jnp.all(jnp.isfinite(state.rho)) | jnp.any(state.rho <= 0)
    if state.u is not None:
        bad = bad | ~jnp.all(jnp.isfinite(state.u))
    flags = jnp.where(bad, NONFINITE, 0).astype(jnp.uint8)
    if cfg.no_go:
        crossed = jnp.any(walls.crossing_mask(state.x, state.kind, cfg))
        flags = flags | jnp.where(crossed, CROSSING, 0).astype(jnp.uint8)
    if state.u is not None:
        flags = flags | jnp.where(jnp.any(state.u < 0), NEGATIVE_U, 0).astype(jnp.uint8)
    if state.h is not None:
        over = jnp.any((state.kind == 0) & (state.h >= cfg.h_max * (1.0 - 1e-6)))
        flags = flags | jnp.where(over, H_RANGE, 0).astype(jnp.uint8)
    if cfg.density_range:
        out = jnp.any(_out_of_density_range(state.rho, state.kind, cfg))
        flags = flags | jnp.where(out, RHO_RANGE, 0).astype(jnp.uint8)
    if not all(cfg.periodic):
        out = jnp.any(_outside_domain(state.x, state.kind, cfg))
        flags = flags | jnp.where(out, LEFT_DOMAIN, 0).astype(jnp.uint8)
    return flags


def h_factor_limit(cfg: Config):
    """The largest h_factor the neighbour cut-off allows with constant h (h = h_factor dx
    <= h_max); None for variable h, where h is capped at h_max per particle and flagged."""
    return cfg.h_max / cfg.dx if cfg.smoothing == "constant" else None


def _param_flags(params: Params, cfg: Config):
    """H_RANGE when a constant h = h_factor dx is above the h_max the list was built for
    (pairs between kappa h_max and kappa h would be missing), when kappa h_factor <= 1
    (no neighbour within the support), or when repulsive wall
    particles' r0 is beyond kappa h_max (the force would stop at the list's reach): a
    sweep or a fit can set either."""
    limit = h_factor_limit(cfg)
    # kappa h_factor <= 1: the support stops within the coarsest block's spacing, so each
    # SPH sum holds the particle alone (a scene file refuses it; a fit may reach it)
    out = kernels.get(cfg.kernel).kappa * params.h_factor <= 1.0 + 1e-9
    if limit is not None:
        out = out | (params.h_factor > limit * (1.0 + 1e-6))
    if walls.repulsive_codes(cfg):
        reach = kernels.get(cfg.kernel).kappa * cfg.h_max
        out = out | (params.wall_r0 > reach * (1.0 + 1e-6))
    return jnp.where(out, H_RANGE, 0).astype(jnp.uint8)


def check_h_factor(h_factor, cfg: Config) -> str | None:
    """Why ``h_factor`` (a number) cannot run with ``cfg``'s neighbour cut-off, or None."""
    kappa = kernels.get(cfg.kernel).kappa
    if kappa * h_factor <= 1.0 + 1e-9:
        return (f"h_factor {h_factor:.6g} puts the kernel support kappa h within the "
                f"particle spacing (kappa = {kappa:g}): no particle would reach a "
                f"neighbour; take h_factor well above 1/kappa = {1 / kappa:.3g}")
    limit = h_factor_limit(cfg)
    if limit is None or not h_factor > limit * (1.0 + 1e-6):
        return None
    return (f"h_factor {h_factor:.6g} gives h = {h_factor * cfg.dx:.6g}, above the "
            f"h_max {cfg.h_max:.6g} the neighbour cut-off was built for (h_factor <= "
            f"{limit:.6g}); multiply the scene's sph.h_max_factor by at least "
            f"{h_factor / limit:.4g}")


def check_wall_r0(r0, cfg: Config) -> str | None:
    """Why repulsive wall particles cannot act over ``r0`` (a number) with ``cfg``'s
    neighbour list, or None: beyond kappa h_max the list holds no pairs, so the force
    would stop at its reach, not at r0.  (Repulsive ghost planes need no list.)"""
    if not walls.repulsive_codes(cfg):
        return None
    reach = kernels.get(cfg.kernel).kappa * cfg.h_max
    if not r0 > reach * (1.0 + 1e-6):
        return None
    return (f"wall_r0 {r0:.6g} is beyond the kernel support kappa h_max = {reach:.4g}: the "
            f"neighbour list holds no pair that far, so the repulsive force would stop "
            f"there, not at r0")


def shorter_blocks(k: int, steps_per_frame: int) -> int:
    """The block length after a skin event: about half of ``k``, dividing a frame."""
    new_k = max(1, k // 2)
    while steps_per_frame % new_k:
        new_k -= 1
    return new_k


def _outside_domain(x, kind, cfg: Config):
    """Fluid particles outside the cell list's box (the domain plus one cut-off on
    each free axis), shape (N,)."""
    lo = neighbours.cell_origin(cfg)
    hi = lo + neighbours.cell_box(cfg)
    free = ~np.asarray(cfg.periodic)
    xp = x[:, free]
    out = jnp.any((xp < lo[free]) | (xp > hi[free]), axis=-1)
    return out & (kind == 0)


def _out_of_density_range(rho, kind, cfg: Config):
    lo, hi = cfg.density_range
    return (kind == 0) & ((rho < lo) | (rho > hi))


def _wrap_periodic(cfg: Config):
    """Carry -> Carry with positions on periodic axes folded back into [lo, hi)."""
    if not any(cfg.periodic):
        return lambda carry: carry
    lo = np.array(cfg.lo)
    box = np.array(cfg.box)
    per = np.array(cfg.periodic)

    def wrap(carry):
        x = carry.state.x
        folded = lo + jnp.mod(x - lo, box)
        x = jnp.where(per, folded, x).astype(x.dtype)
        return dataclasses.replace(carry, state=dataclasses.replace(carry.state, x=x))

    return wrap


#: Config fields that only the chunk reads (block length, guards): the step ignores them
CHUNK_ONLY_FIELDS = ("rebuild_every", "density_range")
_CHUNK_ONLY_DEFAULTS = {f.name: f.default for f in dataclasses.fields(Config)
                        if f.name in CHUNK_ONLY_FIELDS}


def make_step(cfg: Config, remat: bool = False):
    """(init, step, rhs): ``step(carry, idx, params) -> carry`` is one time step with a
    fixed neighbour list, ``init(state, params, idx) -> carry`` the carry it starts from.
    ``remat``: the right-hand side's pair passes are remat'ed (``make_rhs``).

    This and :func:`make_chunk` are memoised on their (static) arguments, as
    :func:`jaxsph.rhs.make_rhs` and :func:`jaxsph.neighbours.make` are: a loop of runs
    of one configuration (a parameter study, a test suite) builds each program once, and
    JAX's caches then compile it once, since its Python function is the same object.
    The step does not depend on :data:`CHUNK_ONLY_FIELDS`, so configurations that differ
    only there share it (the scene loader's initial rates and the run's first carry are
    then one program)."""
    return _make_step(cfg.replace(**_CHUNK_ONLY_DEFAULTS), remat)


@functools.lru_cache(maxsize=64)
def _make_step(cfg: Config, remat: bool = False):
    rhs = make_rhs(cfg, remat)
    integ = integrators.get(cfg)

    def init(state, params, idx):
        return integ.init(state, lambda s: rhs(s, params, idx))

    def step(carry, idx, params):
        return integ.step(carry, lambda s: rhs(s, params, idx), params.dt)

    return init, step, rhs


@functools.lru_cache(maxsize=64)
def make_chunk(cfg: Config, search, n_blocks: int, *, checkpoint: str = "none",
               members: bool = False, stoppable: bool = False):
    """chunk(carry, nbrs, params, step0) -> (carry, nbrs, flags, first_bad_step).

    ``n_blocks`` blocks of ``cfg.rebuild_every`` steps.  ``checkpoint``: 'none',
    'step' (remat every step), 'block' (remat every block) or 'nested' (an outer scan
    over groups of ~sqrt(n_blocks) blocks, each group remat'ed: reverse mode stores
    ~sqrt(n_blocks) group carries plus one group's per-step arrays instead of every
    step's residuals, for one extra forward pass; Griewank & Walther 2008, ch. 12) for
    reverse mode.  'block' and 'nested' build the step on ``make_rhs(cfg, remat=True)``:
    its pair passes are remat'ed, so the steps of a block or group keep per-particle
    arrays, not per-pair ones, and need no remat of their own (which evaluated the
    physics once more).  Measured (Taylor-Green, N = 2,500, T = 300, paired rounds,
    ``benchmarks/gradients.py --quick``): 'step' 3.2x the forward run (0.124 GiB),
    'block' 4.1x (0.109 GiB; 8.8x to 10.8x with every step's residuals stored), 'nested'
    3.9x (0.049 GiB; 4.4x to 4.9x with every step remat'ed).

    ``members=True``: carry, nbrs and params have a leading member axis (a sweep); the
    steps are vmapped, and the neighbour lists of all members are rebuilt together
    when any member needs it (one ``lax.cond`` outside the vmap), as one shared list
    while the members are close
    (:meth:`jaxsph.neighbours.NeighbourSearch.rebuild_members`).  Flags and
    first_bad_step are then per member.

    ``stoppable=True``: ``chunk(carry, nbrs, params, step0, stop)`` leaves the carry as
    it is after step ``stop`` (a traced step count; the later steps and block starts are
    skipped by ``lax.cond``), so one program replays a frame up to any step.
    """
    if checkpoint not in CHECKPOINTS:
        raise ValueError(f"checkpoint={checkpoint!r}; choose one of {CHECKPOINTS}")
    if stoppable and members:
        raise ValueError("a stoppable chunk runs one member")
    # 'block' and 'nested' remat the right-hand side's pair passes inside the step (a
    # step's derivative then keeps per-particle arrays only); 'step' remats whole steps
    _, step, _ = make_step(cfg, remat=checkpoint in ("block", "nested"))
    k = cfg.rebuild_every
    disp = displacement_fn(cfg)
    half_skin2 = (0.5 * cfg.skin) ** 2
    if checkpoint == "step":
        step = jax.checkpoint(step, prevent_cse=False)
    wrap = _wrap_periodic(cfg)

    def steps(carry, nbrs, params, flags, first_bad, n, stop=None):
        """k steps with a fixed list: the guards, and the skin check against the build."""
        ov = jnp.where(nbrs.did_buffer_overflow, OVERFLOW, 0).astype(jnp.uint8)
        ref = nbrs.reference_position

        def one(cc, _):
            carry, flags, first_bad, n = cc
            if stop is None:
                carry = step(carry, nbrs.idx, params)
            else:
                carry = lax.cond(n < stop, lambda c: step(c, nbrs.idx, params),
                                 lambda c: c, carry)
            moved = jnp.sum(disp(search.shift(carry.state.x), ref) ** 2, axis=-1)
            f = _state_flags(carry.state, cfg) | _param_flags(params, cfg)
            f = f | jnp.where(jnp.any(moved > half_skin2), SKIN, 0).astype(jnp.uint8)
            n = n + 1
            first_bad = jnp.where((f != 0) & (first_bad < 0), n, first_bad)
            return (carry, flags | f, first_bad, n), None

        before = first_bad
        (carry, flags, first_bad, n), _ = lax.scan(
            one, (carry, flags | ov, first_bad, n), None, length=k)
        # an overflow fails at the block's start, where the list was built, even when
        # the steps on the short list then trip another guard
        first_bad = jnp.where((ov != 0) & (before < 0), n - k, first_bad)
        return carry, flags, first_bad, n

    def chunk(carry, nbrs, params, step0, stop=None):
        if stoppable == (stop is None):
            raise TypeError("pass stop to a stoppable chunk, and only to one")

        def block(c, _):
            carry, nbrs, flags, first_bad, n = c
            carry = wrap(carry) if stop is None else lax.cond(n < stop, wrap, lambda c: c,
                                                              carry)
            nbrs = search.update(carry.state.x, nbrs)
            carry, flags, first_bad, n = steps(carry, nbrs, params, flags, first_bad, n,
                                               stop)
            return (carry, nbrs, flags, first_bad, n), None

        def block_members(c, _):
            carry, nbrs, flags, first_bad, n = c
            carry = jax.vmap(wrap)(carry)
            x = carry.state.x
            need = jnp.any(jax.vmap(search.needs_update)(x, nbrs))
            nbrs = lax.cond(need, lambda nb: search.rebuild_members(x, nb), lambda nb: nb,
                            nbrs)
            carry, flags, first_bad, _ = jax.vmap(steps, in_axes=(0, 0, 0, 0, 0, None))(
                carry, nbrs, params, flags, first_bad, n)
            return (carry, nbrs, flags, first_bad, n + k), None

        body = block_members if members else block
        blk = jax.checkpoint(body) if checkpoint == "block" else body
        shape = (jax.tree_util.tree_leaves(params)[0].shape[0],) if members else ()
        init = (carry, nbrs, jnp.zeros(shape, jnp.uint8), jnp.full(shape, -1, jnp.int32),
                jnp.asarray(step0, jnp.int32))
        if checkpoint == "nested":
            c = _nested_scan(blk, init, n_blocks)
        else:
            c, _ = lax.scan(blk, init, None, length=n_blocks)
        carry, nbrs, flags, first_bad, _ = c
        return carry, nbrs, flags, first_bad

    return chunk


def _apart(value, *bounds) -> str:
    """``value`` with 5 significant digits, or as many more (up to 12) as it takes not to
    print as one of ``bounds``: a density of 1010.0003 outside [990, 1010] read
    'rho = 1010'."""
    value = float(value)
    for digits in range(5, 13):
        text = f"{value:.{digits}g}"
        if all(float(text) != float(b) for b in bounds):
            return text
    return repr(value)


def round_down(x: float, digits: int) -> float:
    """x > 0 to ``digits`` significant digits, rounded down (advice on a time step that
    stays on the safe side; a time step rounded up could miss its limit).  Decimal, not
    x / 10^e: that turned 0.7 into 0.699 and divided by zero below 1e-319."""
    if not (x > 0 and math.isfinite(x)):
        return x
    d = decimal.Decimal(repr(float(x)))
    unit = decimal.Decimal(1).scaleb(d.adjusted() - digits + 1)
    return float(d.quantize(unit, rounding=decimal.ROUND_FLOOR))


def _nested_scan(body, init, n: int):
    """``lax.scan(body, init, length=n)`` (n blocks) as an outer scan over remat'ed groups
    of g = round(sqrt(n)) blocks, the last group and the n % g remaining blocks not
    remat'ed: their forward pass is the one their backward pass uses (as in Griewank's
    revolve, the last segment is never recomputed).  That saves g of the n recomputed
    blocks, for up to g more blocks' residuals held at once.  Measured (Taylor-Green,
    N = 10,000, float32, 3 paired rounds, one process): T = 99 4.83x -> 4.64x the forward
    run (0.080 -> 0.091 GiB), T = 999 4.59x -> 4.40x (0.178 -> 0.217 GiB), the same
    gradient to 2e-7."""
    g = max(1, int(round(math.sqrt(n))))
    group = jax.checkpoint(lambda c, _: (lax.scan(body, c, None, length=g)[0], None),
                           prevent_cse=False)
    remat = max(0, n // g - 1)  # groups remat'ed
    c = init
    if remat:
        c, _ = lax.scan(group, c, None, length=remat)
    c, _ = lax.scan(body, c, None, length=n - remat * g)
    return c


def make_rollout(cfg: Config, search, n_steps: int, *, checkpoint: str = "block"):
    """rollout(state, params, nbrs) -> (final Carry, flags): a pure, differentiable run.

    ``n_steps`` must be a multiple of ``cfg.rebuild_every``.  The neighbour list's
    capacity is fixed by ``nbrs`` (allocate it with :meth:`NeighbourSearch.allocate`);
    check ``flags`` (0 = clean) before trusting the result.  ``state`` must fit ``cfg``
    (:func:`jaxsph.state.check_state`, checked when the rollout is traced).
    """
    if n_steps % cfg.rebuild_every:
        raise ValueError(f"n_steps={n_steps} is not a multiple of rebuild_every="
                         f"{cfg.rebuild_every}")
    init, _, _ = make_step(cfg)
    chunk = make_chunk(cfg, search, n_steps // cfg.rebuild_every, checkpoint=checkpoint)

    def rollout(state, params, nbrs):
        check_state(state, cfg)  # shapes and dtypes: static, so once per trace
        nbrs = search.update(state.x, nbrs)
        carry = init(state, params, nbrs.idx)
        carry, nbrs, flags, _ = chunk(carry, nbrs, params, 0)
        return carry, flags

    return rollout


def _leaf_name(path) -> str:
    return ".".join(str(getattr(k, "name", getattr(k, "key", getattr(k, "idx", k))))
                    for k in path)


def carry_arrays(carry: Carry) -> dict:
    """{'state.x': array, 'rates.dv': array, ...}: every leaf of the carry, as NumPy."""
    leaves, _ = jax.tree_util.tree_flatten_with_path(carry)
    return {_leaf_name(p): np.asarray(v) for p, v in leaves}


def carry_from_arrays(template: Carry, arrays: dict) -> Carry:
    """The carry with ``template``'s structure and the leaves stored in ``arrays``
    (names as :func:`carry_arrays` gives them; shapes and dtypes must match)."""
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    out = []
    for path, leaf in leaves:
        name = _leaf_name(path)
        if name not in arrays:
            raise ValueError(f"the checkpoint has no {name!r}")
        a = np.asarray(arrays[name])
        if a.shape != leaf.shape or a.dtype != leaf.dtype:
            raise ValueError(f"checkpoint {name!r} is {a.dtype}{list(a.shape)}, the scene "
                             f"needs {leaf.dtype}{list(leaf.shape)}")
        out.append(jnp.asarray(a))
    extra = set(arrays) - {_leaf_name(p) for p, _ in leaves}
    if extra:
        raise ValueError(f"the checkpoint holds fields this scene does not have: "
                         f"{sorted(extra)}")
    return jax.tree_util.tree_unflatten(treedef, out)


def clear_caches():
    """Forget the memoised programs (:func:`make_chunk`, :func:`make_step`,
    :func:`jaxsph.rhs.make_rhs`, :func:`jaxsph.neighbours.make`), so that JAX can free
    their compiled code; the next run of each configuration compiles again.  Results do
    not depend on it: every memoised builder is a pure function of its arguments."""
    for f in (make_chunk, _make_step, rhs_program, make_rhs, neighbours._make):
        f.cache_clear()


@functools.lru_cache(maxsize=64)
def rhs_program(cfg: Config):
    """rhs(state, params, idx) -> (Rates, Aux) of :func:`make_step`, as one jitted
    function, memoised like :func:`make_chunk`.

    It serves a run's first carry (:func:`initial_carry`: the scene loader's time-step
    limits and the Simulation's start) and the output fields of every frame
    (:meth:`Simulation.aux`), so a configuration compiles one right-hand side outside its
    chunk, not two (the dam break: the first carry's program 0.44 s and the output
    fields' 0.25 s, now one program).  For the output fields the list is the one the
    state was reached with (the chunk's, or the allocation for the initial state): every
    step checks that no particle has moved skin/2 since its build, so it holds every pair
    within kappa h_max of the state, and no update is needed."""
    return jax.jit(make_step(cfg)[2])


def initial_carry(cfg: Config, state: State, params: Params, idx):
    """The carry a run starts from, ``make_step(cfg)[0](state, params, idx)``, from the
    compiled :func:`rhs_program` (an integrator's ``init`` evaluates the right-hand side
    once, at ``state``, and arranges its output without arithmetic)."""
    out = rhs_program(cfg)(state, params, idx)

    def f(s):
        if s is not state:
            raise RuntimeError("an integrator's init evaluated the right-hand side at "
                               "another state; use make_step(cfg)[0] under jit")
        return out

    return integrators.get(cfg).init(state, f)


def _wait(x, longest: float = 0.002):
    """``x`` once computed, waiting in short sleeps rather than inside XLA: Python runs
    signal handlers only between bytecodes, so a blocking read of a long frame's result
    held off SIGINT / SIGTERM (and the CLI's second signal, which stops at once) until
    the frame was done.  Pauses grow to ``longest`` (2 ms: a frame ends at most that
    much late; waking 500 times a second costs nothing measurable)."""
    pause = 1e-4
    while hasattr(x, "is_ready") and not x.is_ready():
        _time.sleep(pause)
        pause = min(2 * pause, longest)
    return x


def plan_steps(t_frame: float, dt_max: float, k: int) -> tuple[int, int, float]:
    """Steps per frame (a multiple of k), the block length and dt <= dt_max."""
    n = max(1, math.ceil(t_frame / dt_max * (1 - 1e-12)))
    if n < k:
        k = n
    n = math.ceil(n / k) * k
    return n, k, t_frame / n


@dataclasses.dataclass
class RunStats:
    compile_s: float = 0.0
    run_s: float = 0.0
    steps: int = 0
    reallocations: int = 0
    capacity: int = 0
    crossings: int = 0  # fluid particles found inside a wall (the run stops at the first)
    max_dt_ratio: float = 0.0  # largest dt / (current time-step limit) seen (check_dt)


class Simulation:
    """Drive a run frame by frame: compile once, guard, write, report.

    ``writer(state, aux, time, step)`` is called for the initial state and after each
    frame; ``progress(step, time, steps_per_s, eta_s)`` after each frame.
    """

    def __init__(self, cfg: Config, state: State, params: Params, *, t_frame: float,
                 n_frames: int, steps_per_frame: int, log: Callable = None,
                 step0: int = 0, t0: float = 0.0, resume: Optional[dict] = None,
                 check_dt: bool = False, dt_tolerance: float = 0.0, debug: bool = False,
                 max_neighbour_growth: Optional[float] = None,
                 dt_basis: Optional[float] = None, adapt_cfl: Optional[float] = None):
        """``check_dt``: after every frame (every step with ``debug``) re-evaluate the
        time-step criteria (:func:`jaxsph.timestep.limiting_particles`) for the current
        flow and stop with a :class:`SimulationError` when dt exceeds the smallest
        limit by more than the relative ``dt_tolerance``.  ``debug``: run one step per
        compiled call (neighbour list checked every step) and read the guard flags
        after each, so a failure is reported at the state right after the bad step.
        ``max_neighbour_growth``: the run stops when its list needs more than this many
        times its initial capacity need (particles clumping or collapsing; see
        :meth:`_grow`); None: :data:`MAX_NEIGHBOUR_GROWTH` for the EOS (4 for the weakly
        compressible ``tait`` and ``linear``, 32 for gases).  Raise it for a physical
        compression beyond that (an implosion).  ``dt_basis``: where dt is automatic,
        the smallest time-step limit of the initial state it was set from (dt = time.cfl
        x dt_basis): the time-step stop then says which time.cfl meets the limit.
        ``adapt_cfl`` (with ``check_dt``; ``jaxsph run`` passes time.cfl where dt is
        automatic): where a frame ends with dt above the limit (with ``debug``: where a
        step does), the frame is run again from its start with dt lowered to
        ``adapt_cfl`` x that limit (:meth:`_lower_dt`) instead of stopping; dt is never
        raised again.  A guard that fires in the same frame stops the run first."""
        if debug:
            cfg = cfg.replace(rebuild_every=1)
        from .rhs import check_config
        check_config(cfg)
        check_state(state, cfg)
        if steps_per_frame % cfg.rebuild_every:  # a frame is whole blocks
            raise ValueError(f"steps_per_frame = {steps_per_frame} is not a multiple of "
                             f"cfg.rebuild_every = {cfg.rebuild_every} (a frame ran "
                             f"{steps_per_frame // cfg.rebuild_every * cfg.rebuild_every} "
                             f"steps and said {steps_per_frame})")
        self.check_dt, self.dt_tolerance, self.debug = check_dt, dt_tolerance, debug
        self.dt_basis, self.adapt_cfl = dt_basis, adapt_cfl
        self.cfg, self.params = cfg, params
        why = check_h_factor(float(params.h_factor), cfg)
        if why:
            raise SimulationError(why, quantity="h")
        why = check_wall_r0(float(params.wall_r0), cfg)
        if why:
            raise SimulationError(why, quantity="wall_r0")
        self.t_frame, self.n_frames, self.spf = t_frame, n_frames, steps_per_frame
        # the steps use params.dt; times, the dt re-check and messages use t_frame / spf
        # (an output time off by params.dt's ratio to it, a violation missed or invented);
        # checked here, before the list and the compilation (seconds), not in run()
        dt = t_frame / steps_per_frame
        tol = 1e-6 if jnp.asarray(params.dt).dtype == jnp.float32 else 1e-12
        if not abs(float(params.dt) - dt) <= tol * dt:
            raise ValueError(f"params.dt = {float(params.dt):.9g} differs from t_frame / "
                             f"steps_per_frame = {dt:.9g}: the steps use params.dt; give "
                             f"steps_per_frame = t_frame / dt (jaxsph.simulate.plan_steps)")
        self.log = log or (lambda msg: print(msg, file=sys.stderr))
        self._cap_mult = 1.25
        self.first_step = step0
        if resume is not None:  # see checkpoint()
            self._cap_mult = float(resume["capacity_multiplier"])
            self.cfg = cfg = cfg.replace(rebuild_every=int(resume["rebuild_every"]))
            self.first_step = int(resume["step"])
        self.search = neighbours.make(cfg, capacity_multiplier=self._cap_mult)
        self.stats = RunStats()
        self.step0, self.t0 = step0, t0
        self.dt = t_frame / steps_per_frame  # exact in float64 (params.dt may be float32)
        self._anchor = (step0, t0)  # (step, time) from which self.dt holds
        self.dt_floor, self._spf0, self._lowered = DT_FLOOR * self.dt, steps_per_frame, 0
        self.dt_changes = []  # (step, time, old dt, new dt, criterion) of each lowering
        if resume is not None and "steps_per_frame" in resume:  # a lowered dt goes on,
            # as stored: a new t_end can move t_end / n_frames (and so t_frame / spf) by
            # an ulp, and the resumed steps would not be the ones the run would have taken
            self.t_frame = float(resume.get("t_frame", t_frame))
            self._set_spf(int(resume["steps_per_frame"]), float(resume["dt"]))
            self._anchor = (int(resume["dt_since_step"]), float(resume["dt_since_time"]))
        n = state.n
        if resume is None:
            nb = self.search.allocate(state.x)
            cap = neighbours.rounded_capacity(neighbours.occupancy(nb, n), n,
                                              cfg.neighbour_format == "dense")
            self.nbrs = neighbours.with_capacity(nb, cap, n)
        else:
            self.nbrs = self._restore_nbrs(resume)
        self.stats.capacity = int(self.nbrs.idx.shape[-1])
        # the reference of the clumping bound: the list's need at the start (dense: the
        # fullest row; sparse: all pairs), carried over by a resume (files written before
        # it was kept: the resumed list's need, so such a resume allows the growth anew)
        self.max_neighbour_growth = float(default_neighbour_growth(cfg)
                                          if max_neighbour_growth is None
                                          else max_neighbour_growth)
        kept = -1 if resume is None else int(resume.get("initial_occupancy", -1))
        self.initial_occupancy = (kept if kept > 0 else
                                  max(1, neighbours.occupancy(self.nbrs, n)))
        self._frame_reallocs = 0  # re-allocations of the frame in progress
        with neighbours.quiet():
            self.carry = initial_carry(cfg, state, params, self.nbrs.idx)
        if resume is not None:
            self.carry = carry_from_arrays(self.carry, resume["carry"])
        self._compile()

    def _time(self, step) -> float:
        """The time of ``step``: steps of self.dt since the last change of dt."""
        s0, t0 = self._anchor
        return t0 + (step - s0) * self.dt

    def _set_spf(self, spf: int, dt: Optional[float] = None):
        """``spf`` steps a frame: dt = t_frame / spf (or ``dt``), in params.dt too."""
        self.spf, self.dt = spf, self.t_frame / spf if dt is None else dt
        self.params = self.params.replace(dt=self.dt)

    def _can_lower(self, limit) -> bool:
        """May dt be lowered to adapt_cfl x ``limit`` (where dt is automatic, at most
        MAX_DT_LOWERINGS times a frame, not below DT_FLOOR x the first dt)?"""
        return (self.adapt_cfl is not None and self._lowered < MAX_DT_LOWERINGS
                and self.adapt_cfl * limit >= self.dt_floor)

    def _lower_dt(self, step, limit, crit):
        """dt for the frame from ``step`` at adapt_cfl x ``limit`` (the limit of the
        frame's end, which dt went past), whole blocks a frame; the chunk recompiled."""
        k = self.cfg.rebuild_every
        spf, _, _ = plan_steps(self.t_frame, self.adapt_cfl * limit, k)
        spf = max(spf, self.spf + k)  # (rounding cannot leave dt where it was)
        old, t = self.dt, self._time(step)
        self._anchor = (step, t)
        self._set_spf(spf)
        self.dt_changes.append((step, t, old, self.dt, crit))
        self.log(f"jaxsph: t = {t:.6g}: dt {old:.4g} went past the {crit} time-step limit "
                 f"{limit:.4g} in the frame from step {step}; running it again with dt "
                 f"{self.dt:.4g} (time.cfl {self.adapt_cfl:g} x the limit, {spf} steps a "
                 f"frame)")
        if not self.debug:  # (debug runs one-step calls, dt a traced argument)
            self._compile()

    def _compile(self):
        t = _time.perf_counter()
        n_blocks = 1 if self.debug else self.spf // self.cfg.rebuild_every
        chunk = make_chunk(self.cfg, self.search, n_blocks)
        with neighbours.quiet():
            self._chunk = jax.jit(chunk).lower(self.carry, self.nbrs, self.params,
                                               0).compile()
        self.stats.compile_s += _time.perf_counter() - t

    def checkpoint(self) -> dict:
        """What a bitwise resume needs besides the scene: every leaf of the carry (the
        leapfrog rates, the lagged density behind variable h, ...), the neighbour list
        as built (indices, reference positions, capacities: a fresh build would sum the
        same pairs in another order) and the run-time choices (rebuild interval,
        capacity multiplier, the initial need the clumping bound is measured from), plus
        the step reached.  Plain NumPy / Python values."""
        cl = self.nbrs.cell_list_capacity
        return {"carry": carry_arrays(self.carry),
                "nbrs": {"idx": np.asarray(self.nbrs.idx),
                         "reference_position": np.asarray(self.nbrs.reference_position)},
                "rebuild_every": int(self.cfg.rebuild_every),
                "capacity_multiplier": float(self._cap_mult),
                "cell_list_capacity": -1 if cl is None else int(cl),
                "initial_occupancy": int(self.initial_occupancy),
                "step": int(getattr(self, "step", self.first_step)),
                # a lowered dt (automatic dt, adapt_cfl): the frame's steps and the step
                # and time it holds from, so that a resume takes the same steps
                **({} if self.spf == self._spf0 else {
                    "steps_per_frame": int(self.spf), "dt": float(self.dt),
                    "t_frame": float(self.t_frame),
                    "dt_since_step": int(self._anchor[0]),
                    "dt_since_time": float(self._anchor[1])})}

    def _restore_nbrs(self, resume):
        ref = np.asarray(resume["nbrs"]["reference_position"])
        idx = np.asarray(resume["nbrs"]["idx"])
        nb = self.search.allocate(jnp.asarray(ref) + jnp.asarray(self.search.origin, ref.dtype))
        cl = int(resume["cell_list_capacity"])
        return nb.set(idx=jnp.asarray(idx), reference_position=jnp.asarray(ref),
                      max_occupancy=int(idx.shape[-1]),
                      cell_list_capacity=None if cl < 0 else cl)

    def aux(self, state):
        """Density (re-summed at the current positions for summation densities, carried
        otherwise; Adami wall particles' extrapolated), pressure, h for output."""
        with neighbours.quiet():
            return rhs_program(self.cfg)(state, self.params, self.nbrs.idx)[1]

    def run(self, writer: Optional[Callable] = None, progress: Optional[Callable] = None,
            write_initial: bool = True):
        dt = self.dt
        step = self.first_step
        self._lowered = 0  # lowerings of dt in the frame in progress
        if writer and write_initial:
            writer(self._folded(self.carry.state), self.aux(self.carry.state), self.t0, step)
        t_start = _time.perf_counter()
        frame = 0
        while frame < self.n_frames:
            carry, nbrs, flags, first_bad = self._advance(step, dt)
            flags = int(_wait(flags))
            if flags & OVERFLOW and (flags == OVERFLOW or
                                     self._overflowed_first(step, int(first_bad))):
                self._grow(self.carry.state, end_state=carry.state,
                           at_step=max(int(first_bad), step), dt=dt,
                           kind=neighbours.overflow_kind(nbrs), frame_start=step)
                continue
            # (an overflow that followed another guard's failure is that failure's doing)
            flags &= ~OVERFLOW
            if flags & SKIN and flags & ~(SKIN | OVERFLOW):
                # another guard fired in the chunk too: if it fired first, it is the
                # failure (an h beyond h_max, say, whose particle then flies off), and
                # shorter blocks would not help
                bad_state = self._replay(step, int(first_bad))
                if int(_state_flags(bad_state, self.cfg) | _param_flags(self.params, self.cfg)):
                    self._fail(bad_state, flags & ~SKIN, int(first_bad), dt,
                               fallback=carry.state)
            if flags & SKIN:
                k = self.cfg.rebuild_every
                if k == 1:
                    self._fail_skin(step, int(first_bad), dt)
                new_k = shorter_blocks(k, self.spf)
                self.log(f"jaxsph: a particle moved more than skin/2 within a block of {k} "
                         f"steps; rebuilding the neighbour list every {new_k} steps")
                self.cfg = self.cfg.replace(rebuild_every=new_k)
                self.search = neighbours.make(self.cfg, warn=False,
                                              capacity_multiplier=self._cap_mult)
                self._compile()
                continue
            if flags:
                bad_state = carry.state if self.debug else self._replay(step, int(first_bad))
                self._fail(bad_state, flags, int(first_bad), dt, fallback=carry.state)
            limit = None
            if self.check_dt:
                limit = self._dt_limit(carry)
                crit, (lim, _, _) = limit
                if dt > lim * (1.0 + self.dt_tolerance) and self._can_lower(lim):
                    self._lower_dt(step, lim, crit)
                    dt, self._lowered = self.dt, self._lowered + 1
                    continue  # the frame again, from its start
            self.carry, self.nbrs = carry, nbrs
            step += self.spf
            self.step = step  # the step reached (checkpoint())
            frame += 1
            self._frame_reallocs = 0
            self.stats.steps += self.spf
            t = self._time(step)
            if writer:
                writer(self._folded(self.carry.state), self.aux(self.carry.state), t, step)
            if self.check_dt:
                self._check_dt(self.carry, dt, step, limit)
            self._lowered = 0
            if progress:
                el = _time.perf_counter() - t_start
                rate = self.stats.steps / el if el > 0 else float("nan")
                eta = (self.n_frames - frame) * self.spf / rate if rate > 0 else float("nan")
                progress(step, t, rate, eta)
        self.stats.run_s = _time.perf_counter() - t_start
        return self.carry.state

    def _advance(self, step, dt):
        """One frame: one compiled chunk, or (debug) spf one-step calls checked each."""
        if not self.debug:
            return self._chunk(self.carry, self.nbrs, self.params, step)
        carry, nbrs = self.carry, self.nbrs
        for i in range(self.spf):
            carry, nbrs, flags, first_bad = self._chunk(carry, nbrs, self.params, step + i)
            if int(flags):
                break
            if self.check_dt:
                limit = self._dt_limit(carry)
                if dt > limit[1][0] * (1.0 + self.dt_tolerance) and self._can_lower(
                        limit[1][0]):
                    break  # run() lowers dt and runs the frame again
                self._check_dt(carry, dt, step + i + 1, limit)
        return carry, nbrs, flags, first_bad

    def _dt_limit(self, carry):
        """(criterion, (limit, particle, its quantities)) of the smallest time-step limit
        of ``carry``'s flow (:func:`jaxsph.timestep.limiting_particles`)."""
        from . import timestep
        lim = timestep.limiting_particles(carry.state, self.params, carry.rates, carry.aux,
                                          self.cfg)
        crit = min(lim, key=lambda k: lim[k][0])
        return crit, lim[crit]

    def _check_dt(self, carry, dt, step, limit=None):
        """Raise SimulationError if dt is above a time-step limit of ``carry``'s flow
        (``limit``: :meth:`_dt_limit` of it, when already computed)."""
        crit, (limit, i, qty) = limit or self._dt_limit(carry)
        self.stats.max_dt_ratio = max(self.stats.max_dt_ratio, dt / limit)
        if not dt > limit * (1.0 + self.dt_tolerance):
            return
        t = self._time(step)
        pos = np.array2string(np.asarray(carry.state.x)[i], precision=4)
        vmax = float(np.max(np.linalg.norm(np.asarray(carry.state.v), axis=1)))
        nums = ", ".join(f"{q} = {v:.4g}" for q, v in qty.items())
        raise SimulationError(
            f"run stopped at step {step} (t = {t:.6g}): dt = {dt:.6g} is above the {crit} "
            f"time-step limit {limit:.6g} of the current flow, set by particle #{i} at "
            f"{pos} ({nums}; v_max = {vmax:.4g}); {self._dt_advice(limit)}, or set "
            f"time.allow_dt_above_limit = true. The last good frame is in the output.",
            step=step, time=t, quantity=f"dt ({crit})", particles=(i,))

    def _dt_advice(self, limit: float) -> str:
        """What to set so that dt meets ``limit``: a time.cfl where dt is automatic (dt =
        cfl x ``dt_basis``, then lowered to whole steps a frame; a factor on the old cfl,
        measured against that lowered dt, could give the same dt again), else a time.dt."""
        room = "leave room, as the limit can fall further while the flow develops"
        if self.adapt_cfl is not None and self.adapt_cfl * limit < self.dt_floor:
            room += (f"; an automatic dt is not lowered below {DT_FLOOR:g} x the run's "
                     f"first dt ({self.dt_floor:.4g}): the flow is running away, not just "
                     f"speeding up")
        elif self._lowered:
            room += (f"; dt was lowered {self._lowered} time(s) for this frame and the "
                     f"limit fell below it again each time: the flow is running away, "
                     f"not just speeding up")
        if self.dt_basis is not None:
            return (f"set time.cfl = {round_down(limit / self.dt_basis, 3):.3g} or lower "
                    f"(dt = cfl x {self.dt_basis:.4g}, the smallest limit at the start; "
                    f"{room})")
        return f"lower time.dt to {round_down(limit, 4):.4g} or less ({room})"

    def _overflowed_first(self, step, first_bad):
        """Did the list overflow at ``first_bad`` (the first failing step of the frame
        from ``step``), rather than after another guard had fired?  An overflow is dated
        to its block's start, where no state guard can fire (a bad state fails the step
        that made it), so: no state guard at that step, and the list rebuilt there into
        its capacity overflows."""
        state = self.carry.state if first_bad <= step else self._replay(step, first_bad)
        if int(_state_flags(state, self.cfg) | _param_flags(self.params, self.cfg)):
            return False
        with neighbours.quiet():
            return bool(self.search.rebuild(state.x, self.nbrs).did_buffer_overflow)

    def _grow(self, state, *, end_state=None, at_step=None, dt=None, kind="",
              frame_start=None):
        """A larger list for the chunk that starts at ``state``, whose list overflowed at
        step ``at_step`` and which ended (on the short list) at ``end_state``; or a
        :class:`SimulationError` when the growth runs away.

        Sizing: 1.5x what a fresh build needs at the chunk's start or its end, whichever
        is more (the end state ran on a short list, so it is an estimate; it sizes a
        list outgrown early in a frame, by a shock, in one step rather than in 1.5x
        steps from the frame's start), and at least 1.5x the old capacity; the cell list
        gets 1.5x more room per cell.  The list is cut to that capacity (jax-md builds it
        at its multiplier, 1.25 x 1.5^k, times the occupancy).

        The rule that stops it.  A list may grow while a denser region forms, but when
        particles clump or collapse the count a particle needs grows without bound, and
        each re-allocation re-runs the frame (the old rule, 1.5x more per overflow and a
        stop after 8, took 8 re-runs of a collapsing frame, 90 s, to say only "particles
        are clumping").  Measured peak need over the initial (the fullest row; every
        shipped case at its test resolution): liquids at most 1.33x (dam breaks 1.29x /
        1.33x, the tensile instability's pairing 1.25x at 50 x 50 and 1.29x at 25 x 25,
        the tank 1.21x, shear flows 1.03x; the default density guard allows 2x); gases
        4.6x by t_end in the strong shock (Toro 3; 6.2x later, the gamma = 1.4 shock's
        density ratio being 6, and its colliding periodic images would reach about 21x,
        6 x 3.5, had the energy guard not stopped that run), 1.5x colliding streams,
        1.0x Sod and the isothermal tube.  A homologous collapse
        (tests/stability/test_guards.py) needs 1.8x by t = 0.18, 2.8x by 0.34, 4.2x by
        0.48, 11x by 0.72, 16x (387 of its 400 particles) by 1.  So the capacity never grows
        beyond ``max_neighbour_growth`` x the initial need (dense: the fullest row;
        sparse: all pairs): 4x for ``tait`` and ``linear`` (3x the liquids' measured
        peak, 2x the density guard's), 32x for gases (above a reflected gamma = 1.4 shock;
        a 3D implosion needs more: raise it).  A list at that ceiling that overflows
        stops the run, at the block where a particle first needs more (the state there
        recomputed for the report).  Two backstops catch growth the ceiling does not
        bound (a cell list overflowing on its own): a fourth re-allocation within one
        frame (after three, each with 1.5x room, the need grew 3.4x within the frame) and
        a ninth in the run.  Each stop names the step, time, the most crowded particles
        with their counts against the capacity, and what to change."""
        n = state.n
        dense = self.cfg.neighbour_format == "dense"
        if dt is None:
            dt = self.t_frame / self.spf
        self.stats.reallocations += 1
        self._frame_reallocs += 1
        old = self.stats.capacity
        old_cells = self.nbrs.cell_list_capacity
        ceiling = max(int(self.max_neighbour_growth * self.initial_occupancy), old)
        why = None
        if self._frame_reallocs > MAX_FRAME_REALLOCATIONS:
            why = (f"the list overflowed again after {MAX_FRAME_REALLOCATIONS} "
                   f"re-allocations within this frame, each with 1.5x room")
        elif self.stats.reallocations > MAX_REALLOCATIONS:
            why = f"the list overflowed again after {MAX_REALLOCATIONS} re-allocations"
        elif old >= ceiling and kind != "cell list":
            why = (f"the capacity is at its ceiling, {self.max_neighbour_growth:g}x the "
                   f"initial need")
        mult = self._cap_mult * 1.5  # also gives the cell list more room per cell
        search = neighbours.make(self.cfg, warn=False, capacity_multiplier=mult)
        if why is not None:
            self._fail_neighbours(frame_start, at_step, dt, kind, why, search)
        nb = search.allocate(state.x)
        need = neighbours.occupancy(nb, n)
        cell_cap = nb.cell_list_capacity
        if end_state is not None and bool(np.all(np.isfinite(np.asarray(end_state.x)))):
            probe = search.allocate(end_state.x)
            need = max(need, neighbours.occupancy(probe, n))
            if cell_cap is not None and probe.cell_list_capacity is not None:
                cell_cap = max(cell_cap, probe.cell_list_capacity)
        cap = neighbours.rounded_capacity(need, n, dense, 1.5)
        cap = max(cap, old if kind == "cell list" else int(math.ceil(1.5 * old)))
        cap = max(min(cap, ceiling), neighbours.occupancy(nb, n))
        nb = neighbours.fit_capacity(nb, cap, n)
        if cell_cap is not None:
            nb = nb.set(cell_list_capacity=cell_cap)
        self._cap_mult, self.search, self.nbrs = mult, search, nb
        self.stats.capacity = int(nb.idx.shape[-1])
        where = "" if at_step is None else (
            f" at step {at_step} (t = {self._time(at_step):.6g})")
        held = (f"{old_cells} particles per cell" if kind == "cell list" else
                f"capacity {old}")
        unit = "neighbours per particle" if dense else "pairs"
        self.log(f"jaxsph: {kind or 'neighbour list'} overflowed{where}, {held}: about "
                 f"{need} {unit} needed by the frame's end, "
                 f"{need / self.initial_occupancy:.3g}x the initial {self.initial_occupancy}; "
                 f"re-running the frame with capacity {self.stats.capacity}"
                 + (" (the ceiling)" if cap >= ceiling else ""))
        self._compile()

    def _fail_neighbours(self, frame_start, at_step, dt, kind, why, search):
        """Stop a run whose neighbour list keeps overflowing: the state at the failing
        step recomputed, then the step, time, the most crowded particles (neighbour
        count, position, density, pressure) against the capacity, and what to change."""
        n = self.carry.state.n
        dense = self.cfg.neighbour_format == "dense"
        if frame_start is None or at_step is None or at_step <= frame_start:
            at_step = self.first_step if at_step is None else at_step
            state = self.carry.state
        else:
            state = self._replay(frame_start, at_step)
        rows = neighbours.row_counts(search.allocate(state.x), n)
        t = self._time(at_step)
        ref = self.initial_occupancy
        order = np.argsort(-rows, kind="stable")[:5]
        x, rho = np.asarray(state.x), np.asarray(state.rho)
        p = np.asarray(eos_mod.get(self.cfg.eos).pressure(state.rho, state.u, self.params))
        plist = "; ".join(f"#{i} at {np.array2string(x[i], precision=4)} ({int(rows[i])} "
                          f"neighbours, rho = {rho[i]:.5g}, p = {p[i]:.5g})" for i in order)
        top = int(rows[order[0]])
        if dense:
            need = (f"particle #{order[0]} needs {top} neighbours against a capacity of "
                    f"{self.stats.capacity} per particle, {top / ref:.3g}x the largest "
                    f"initial count ({ref})")
        else:
            pairs = int(rows.sum())
            need = (f"the list needs {pairs} pairs against a capacity of "
                    f"{self.stats.capacity}, {pairs / ref:.3g}x the initial {ref}; "
                    f"particle #{order[0]} has {top} neighbours")
        frame = ("" if frame_start is None else
                 f" (in the frame from step {frame_start} to {frame_start + self.spf}; "
                 f"{self.stats.reallocations - 1} re-allocation(s) in the run, "
                 f"{self._frame_reallocs - 1} in this frame)")
        hints = []
        fluid = np.asarray(state.kind)[order] == 0
        if np.any(p[order][fluid] < 0):
            hints.append("their pressure is negative, and a negative pressure pulls SPH "
                         "particles together (the tensile instability): make p > 0 with "
                         "eos.p_background (tait) or add effects.shifting")
        if not self.cfg.density_range and self.cfg.eos in eos_mod.WEAKLY_COMPRESSIBLE:
            hints.append("guards.density_range is off, so nothing stopped the fluid "
                         f"compressing (rho up to {rho.max():.5g})")
        hints.append("check what drives the particles together (initial velocities, body "
                     "forces, a time step too large for the pressure to push back)")
        hints.append("if the compression is physical (a strong shock, an implosion), allow "
                     f"more with guards.max_neighbour_growth in the scene (or "
                     f"Simulation(max_neighbour_growth=...)), now "
                     f"{self.max_neighbour_growth:g}")
        raise SimulationError(
            f"run stopped at step {at_step} (t = {t:.6g}): {kind or 'neighbour list'} "
            f"overflow, particles are clumping: {need}; {why}{frame}. The most crowded: "
            f"{plist}. To change: {'; '.join(hints)}. The last good frame is in the output.",
            step=at_step, time=t, quantity="neighbours",
            particles=tuple(int(i) for i in order))

    def _replay(self, step, first_bad):
        """The state right after step ``first_bad``, recomputed from the frame's start
        (at ``step``) with the same blocks and lists, so the report shows the particles
        at the failing step (a crossing particle may be back out by the chunk's end).
        One program (a stoppable chunk of the frame's blocks) serves every replay of a
        run: a report that needs the steps before and after the bad one compiles once."""
        k = self.cfg.rebuild_every
        need = -(-max(first_bad - step, 1) // k)
        n_blocks = max(need, 1 if self.debug else self.spf // k)
        chunk = jax.jit(make_chunk(self.cfg, self.search, n_blocks, stoppable=True))
        with neighbours.quiet():
            carry, _, _, _ = chunk(self.carry, self.nbrs, self.params, step,
                                   max(first_bad, step + 1))
        return carry.state

    def _fail_skin(self, step, first_bad, dt):
        """Blocks of one step and still a particle past skin/2: say which one, where, how
        far it moved in the failing step and how fast it goes."""
        first_bad = max(first_bad, step + 1)
        after = self._replay(step, first_bad)
        before = self.carry.state if first_bad - 1 <= step else self._replay(step, first_bad - 1)
        d = displacement_fn(self.cfg)(after.x, before.x)
        moved = np.linalg.norm(np.asarray(d), axis=-1)
        moved[np.asarray(after.kind) != 0] = 0.0
        i = int(np.argmax(moved))
        speed = float(np.linalg.norm(np.asarray(after.v)[i]))
        t = self._time(first_bad)
        pos = np.array2string(np.asarray(after.x)[i], precision=4)
        shift = ""
        if "shifting" in self.cfg.effects and moved[i] > 2.0 * speed * dt:
            how = (", by D = A (2h)^2 grad C whatever dt is" if self.cfg.shifting == "sun"
                   else "")
            shift = (f" It moved {moved[i] / max(speed * dt, 1e-300):.3g} x |v| dt: the "
                     f"particle shifting (effects.shifting, form {self.cfg.shifting!r}) moved "
                     f"it{how}; near a free surface, where the concentration C falls off, "
                     f"shifting throws particles out (it is not meant for free surfaces).")
        raise SimulationError(
            f"run stopped at step {first_bad} (t = {t:.6g}): particle #{i} at {pos} moved "
            f"{moved[i]:.4g} in one step (|v| = {speed:.4g}, dt = {dt:.4g}), past half the "
            f"skin from where its neighbour list was built. With the list checked every "
            f"step (rebuilt past skin/4), a particle may move skin/4 = "
            f"{0.25 * self.cfg.skin:.4g} per step: raise sph.skin (x h_max; here above "
            f"{4 * moved[i] / self.cfg.h_max:.3g}) or lower dt.{shift} The last good frame "
            "is in the output.",
            step=first_bad, time=t, quantity="skin", particles=(i,))

    def _masks(self, state, flags):
        """{what: (N,) bool} for each per-particle guard (the flag-gated ones only when
        their flag is set): the one source of :meth:`_bad_particles` and :meth:`_reasons`."""
        x, v, rho = (np.asarray(a) for a in (state.x, state.v, state.rho))
        kind = np.asarray(state.kind)
        m = {"x not finite": ~np.all(np.isfinite(x), axis=1),
             "v not finite": ~np.all(np.isfinite(v), axis=1),
             "rho not finite": ~np.isfinite(rho),
             "rho <= 0": np.isfinite(rho) & (rho <= 0)}
        if state.u is not None:
            u = np.asarray(state.u)
            m["u not finite"], m["u < 0"] = ~np.isfinite(u), np.isfinite(u) & (u < 0)
        if state.h is not None:
            m["h >= h_max"] = (kind == 0) & (np.asarray(state.h) >= self.cfg.h_max * (1 - 1e-6))
        if flags & RHO_RANGE:
            m["density range"] = np.asarray(_out_of_density_range(rho, kind, self.cfg)) & (
                rho > 0)  # (not also listed for a density already <= 0)
        if flags & LEFT_DOMAIN:
            m["outside the domain"] = np.asarray(_outside_domain(x, kind, self.cfg))
        if flags & CROSSING:
            m["inside a wall"] = np.asarray(walls.crossing_mask(state.x, state.kind, self.cfg))
            self.stats.crossings = int(m["inside a wall"].sum())
        return m

    def _bad_particles(self, state, flags):
        return np.logical_or.reduce(list(self._masks(state, flags).values()))

    def _folded(self, state):
        """The state as written: positions on periodic axes folded into [lo, hi).  The
        run folds them at each block's start, so a frame could hold a particle just
        past the box; the carry itself (and so the run) is left as it is."""
        if not any(self.cfg.periodic):
            return state
        lo, box = np.array(self.cfg.lo), np.array(self.cfg.box)
        x = state.x
        folded = (lo + jnp.mod(x - lo, box)).astype(x.dtype)
        folded = jnp.where(folded >= lo + box, lo, folded)  # -tiny + box rounds onto hi
        return dataclasses.replace(state, x=jnp.where(np.array(self.cfg.periodic), folded, x))

    def _reasons(self, state, idx, flags):
        """What is wrong with each particle of ``idx``, with its value, e.g.
        'rho = -1.02 <= 0' or 'h = 0.21 >= h_max 0.2: raise sph.h_max_factor'."""
        masks = self._masks(state, flags)
        rho = np.asarray(state.rho)
        u = None if state.u is None else np.asarray(state.u)
        h = None if state.h is None else np.asarray(state.h)
        lo, hi = self.cfg.density_range or (None, None)
        value = {"rho <= 0": lambda i: f"rho = {rho[i]:.5g} <= 0",
                 "u < 0": lambda i: f"u = {u[i]:.5g} < 0",
                 "h >= h_max": lambda i: (f"h = {h[i]:.5g} >= h_max {self.cfg.h_max:.5g}: "
                                          f"raise sph.h_max_factor"),
                 "density range": lambda i: (f"rho = {_apart(rho[i], lo, hi)}, "
                                             f"range [{lo:.5g}, {hi:.5g}]")}
        return [", ".join(value[k](i) if k in value else k for k, m in masks.items() if m[i])
                for i in idx]

    def _fail(self, state, flags, first_bad, dt, fallback=None):
        here = int(_state_flags(state, self.cfg))  # what is wrong at the failing step
        flags = here or flags
        bad = self._bad_particles(state, flags)
        if not bad.any() and fallback is not None:
            state, bad = fallback, self._bad_particles(fallback, flags)
        idx = np.flatnonzero(bad)[:10]
        pos = np.asarray(state.x)[idx]
        t = self._time(first_bad)
        extra = [f" ({why})" if why else "" for why in self._reasons(state, idx, flags)]
        plist = "; ".join(f"#{i} at {np.array2string(p, precision=4)}{e}"
                          for i, p, e in zip(idx, pos, extra))
        what = describe_flags(flags, self.cfg)
        raise SimulationError(
            f"run stopped at step {first_bad} (t = {t:.6g}): {what}; "
            f"{int(bad.sum())} particle(s): {plist}. The last good frame is in the output.",
            step=first_bad, time=t, quantity=what, particles=tuple(int(i) for i in idx))
