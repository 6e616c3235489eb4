"""Batched parameter sweeps: every member in one vmapped, jit-compiled run.

Members differ only in :class:`jaxsph.state.Params` values (traced), so one compiled
chunk serves all of them; they share one neighbour-list capacity (allocated from the
common initial state with room ``capacity_factor``) and each carries its own list.
The members of a batch rebuild their lists together, as one build shared by all of them
while they stay within skin/8 of one another
(:meth:`jaxsph.neighbours.NeighbourSearch.rebuild_members`), which a loop of single runs
cannot do: at Taylor-Green N = 400 one build costs about four right-hand sides.
A frame in which some member's neighbour list overflows is run again for all members
with a larger shared capacity (and cell lists with more room), and one in which a
particle moved more than half the skin within a block is run again with blocks half
as long, as :class:`jaxsph.simulate.Simulation` does for one run.  Other per-member
flags (bits of :data:`jaxsph.simulate.FLAGS`: non-finite values, ...) plus
``wall_crossing`` (a fluid particle inside a wall's no-go box, the run's own CROSSING
test, :func:`jaxsph.walls.crossing_mask`) are
reported, not retried: a flagged member's frames after the flag are untrustworthy.
The members share one dt; an automatic one is lowered to the strictest member's
time-step limit at the start (:func:`start_dt`), and each member's dt / limit over its
frames is reported.

With several devices the member axis is split over a 1D mesh ('member') with
``NamedSharding`` (members padded to a multiple of the device count), and each device
runs its own members' vmapped chunk (``jax.shard_map``), no code change per device.
Across hosts, call ``jax.distributed.initialize()`` first: ``jax.devices()`` then
lists every host's devices and the same mesh spans them.

On a CPU, :func:`split_cpu` (before JAX runs anything; ``jaxsph sweep`` does it) makes
one JAX device per core, so that members run side by side on the cores instead of each
member's operations being split over them.
"""
from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import os
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from jaxsph import dependence, eos, initial, neighbours, simulate, timestep, walls
from jaxsph.cli import format_duration
from jaxsph.simulate import CROSSING, OVERFLOW, NONFINITE, SKIN
from jaxsph.state import beyond_dtype, domain_error

from . import observables
from .problem import PARAM_NAMES, suggest

__all__ = ["parse_param", "grid", "SUMMARIES", "SweepResult", "run_sweep", "check_values",
           "write_hdf5", "summary_table", "dt_advice", "split_cpu", "clear_caches"]


class SweepError(ValueError):
    pass


def parse_param(text: str):
    """'alpha=0.1:2.0:32' (linspace) or 'alpha=0.1,0.5,1.0' -> (name, values)."""
    name, sep, spec = text.partition("=")
    name = name.strip()
    if not sep:
        raise SweepError(f"--param {text!r}: write NAME=LO:HI:N or NAME=V1,V2,...")
    why = {"gravity": "a vector; a sweep varies scalar constants",
           "dt": "the members share the scene's dt (set time.dt or time.cfl)"}.get(name)
    if why:
        raise SweepError(f"--param {name}: {why} ({', '.join(PARAM_NAMES)})")
    if name not in PARAM_NAMES:
        raise SweepError(f"--param: unknown parameter {name!r}{suggest(name, PARAM_NAMES)}")
    form = f"--param {text!r}: write {name}=LO:HI:N (N evenly spaced values) or {name}=V1,V2,..."
    parts = spec.split(":") if ":" in spec else spec.split(",")
    try:
        nums = [float(v) for v in (parts[:2] if ":" in spec else parts)]
    except ValueError:
        raise SweepError(f"{form}; {spec!r} has a value that is not a number") from None
    if ":" not in spec:
        if len(set(nums)) < len(nums):  # two members would be the same run
            twice = next(v for v in nums if nums.count(v) > 1)
            raise SweepError(f"{form}; {twice:g} is given twice")
        return name, np.array(nums)
    if len(parts) != 3:
        raise SweepError(f"{form}; {spec!r} has {len(parts)} fields, not 3")
    bad = [v for v in nums if not math.isfinite(v)]
    if bad:  # linspace from inf is NaN, with numpy's warnings
        raise SweepError(f"{form}; {name} must be finite, got {bad[0]:g}")
    try:
        n = int(parts[2])
    except ValueError:
        raise SweepError(f"{form}; N = {parts[2]!r} is not a whole number") from None
    if n < 1:
        raise SweepError(f"{form}; N must be >= 1, got {n}")
    if n == 1 and nums[0] != nums[1]:  # linspace(lo, hi, 1) is lo alone
        raise SweepError(f"{form}; N = 1 would run LO = {nums[0]:g} alone and drop HI = "
                         f"{nums[1]:g}: give N >= 2, or {name}={nums[0]:g}")
    if n > 1 and nums[0] == nums[1]:
        raise SweepError(f"{form}; LO = HI = {nums[0]:g}: the {n} members would be the "
                         f"same run")
    return name, np.linspace(nums[0], nums[1], n)


def grid(specs) -> dict:
    """The Cartesian product of several (name, values): name -> (M,) arrays."""
    names = [n for n, _ in specs]
    if len(set(names)) != len(names):
        raise SweepError(f"--param: a parameter is given twice ({names})")
    rows = list(itertools.product(*[v for _, v in specs]))
    return {n: np.array([r[k] for r in rows]) for k, n in enumerate(names)}


#: per-member scalar summaries of a frame's state: (state, params, ref) -> scalar, where
#: ref is summary_reference(observable, cfg, initial state)
SUMMARIES = {
    "kinetic_energy": lambda s, p, ref: 0.5 * jnp.sum((s.kind == 0) * s.m * jnp.sum(s.v ** 2, -1)),
    "max_speed": lambda s, p, ref: jnp.max((s.kind == 0) * jnp.sqrt(jnp.sum(s.v ** 2, -1))),
    "max_density": lambda s, p, ref: jnp.max(jnp.where(s.kind == 0, s.rho, -jnp.inf)),
    "front": lambda s, p, ref: observables.front_position(s, **dict(ref)),
}


def summary_reference(observable: str, cfg, state) -> tuple:
    """What a summary takes from the scene beside the frame (hashable, a static part of
    the compiled frame): the front's floor, origin and widths, placed by the initial
    state (:func:`inverse.observables.front_defaults`); nothing for the others."""
    if observable != "front":
        return ()
    return tuple(sorted(observables.front_defaults(cfg, state).items()))


def _wall_crossing(s, cfg):
    """A fluid particle inside a wall's no-go box: the same test as the run's CROSSING
    guard (:func:`jaxsph.walls.crossing_mask`)."""
    return jnp.any(walls.crossing_mask(s.x, s.kind, cfg))


@dataclass
class SweepResult:
    values: dict          # name -> (M,)
    times: np.ndarray     # (F + 1,)
    frames: dict          # position/velocity/density/pressure(/energy) -> (M, F + 1, N, ...)
    flags: np.ndarray     # (M,) uint8, simulate.FLAGS bits
    wall_crossing: np.ndarray  # (M,) bool
    summary: np.ndarray   # (M,)
    observable: str
    capacity: int
    devices: int
    run_s: float
    member_batch: int  # members per vmapped batch on each device
    compile_s: float  # the first frame's programs; a retry's recompilation is in run_s
    reallocations: int = 0  # frames run again with a larger neighbour capacity
    rebuild_every: int = 0  # steps per neighbour-list block at the end
    #: (M,) the largest dt / (the member's own time-step limit) over its frames: members
    #: share the scene's dt, which a member with more viscosity or sound speed can exceed
    dt_ratio: np.ndarray = None
    mass: np.ndarray = None  # (N,) shared, or (M, N) where the members' constants set it
    kind: np.ndarray = None  # (N,) int8, 0 = fluid
    #: (M,) the step at which each member was first flagged (-1: never), as the step
    #: count of a run (time = step x dt)
    first_bad: np.ndarray = None
    dt: float = 0.0  # the members' dt (the scene's, or lowered by fit_dt)
    cfg: object = None  # the configuration at the end (flags are described against it)
    steps_per_frame: int = 0
    #: the limit an automatic dt is cfl times in a run of this sweep: the scene's own
    #: smallest limit, or the strictest member's at the start where smaller (fit_dt)
    dt_basis: float = math.inf


def _dt_ratios(carry, prm_b, dt: float, m: int, cfg) -> np.ndarray:
    """dt over each member's smallest time-step limit (:func:`jaxsph.timestep.limits`)
    at the end of a frame, for the first ``m`` members."""
    st, rates, aux, p = jax.tree_util.tree_map(lambda a: np.asarray(a)[:m],
                                               (carry.state, carry.rates, carry.aux, prm_b))
    return dt / timestep.member_limits(st, p, rates, aux, cfg).astype(float)


def _given_dt(sc) -> str:
    given = sc.raw.get("time", {}).get("dt")
    return ("time.dt" if not isinstance(given, (int, float)) or given == sc.dt else
            f"time.dt = {given:g} in whole steps a frame")


def _member_words(values: dict, i: int) -> str:
    return ", ".join(f"{k} = {float(v[i]):.6g}" for k, v in values.items())


def start_dt(sc, values: dict, ratio: np.ndarray, fit: bool = True):
    """The members' shared dt against their time-step limits at the start (``ratio``:
    (M,) dt / each member's smallest limit): None to keep the scene's dt, or
    (steps per frame, steps per block, dt, what was done) for an automatic dt lowered to
    cfl x the smallest limit (``fit``), in whole steps per frame (``plan_steps``).

    A dt the scene file gives that is above a member's limit raises :class:`SweepError`,
    as ``jaxsph run`` refuses it for one run, unless ``time.allow_dt_above_limit``."""
    cfl = sc.auto_cfl
    dt = float(sc.dt)
    worst = int(np.nanargmax(ratio)) if np.any(np.isfinite(ratio)) else None
    if worst is None:
        return None
    limit = dt / float(ratio[worst])
    if cfl is None:
        over = np.flatnonzero(ratio > 1 + DT_TOLERANCE)
        if len(over) and not sc.allow_dt_above_limit:
            raise SweepError(
                f"dt = {dt:.6g} ({_given_dt(sc)}) is above the time-step limit of {len(over)} "
                f"member(s) at the start: member {worst} ({_member_words(values, worst)}) "
                f"has {limit:.6g} ({float(ratio[worst]):.3g}x); give --set time.dt="
                f"{_down4(limit):.4g} or lower, drop time.dt for an automatic dt, or set "
                f"time.allow_dt_above_limit = true")
        return None
    if not fit or not cfl * limit < dt * (1 - 1e-12):
        return None
    spf, k, dt_new = simulate.plan_steps(sc.t_frame, cfl * limit, sc.cfg.rebuild_every)
    why = (f"dt lowered from {dt:.6g} to {dt_new:.6g} ({spf} steps a frame, "
           f"{sc.steps_per_frame} before): cfl {cfl:g} x the smallest member's own "
           f"time-step limit at the start, member {worst} ({_member_words(values, worst)}, "
           f"{limit:.6g}), so that each member starts within its own "
           f"(--scene-dt keeps the scene's)")
    return spf, k, dt_new, why


#: pair slots (particles x neighbour capacity) one vmapped batch of members may hold on
#: a CPU before it is split: measured, the fastest batch sizes (32 members, 10 steps):
#: Taylor-Green N = 100: 8 to 32 members (1.26x a loop of runs), N = 400: 2 to 8
#: (1.23x; 32 at once 1.04x), Sod N = 980 (float64, 165 neighbours): 1 (1.04x; 32 at
#: once 0.57x).  Beyond the caches a batch of members is slower per particle.
CPU_BATCH_PAIR_SLOTS = 2 ** 18


def split_cpu(n: int = 0) -> int:
    """Make the CPU ``n`` JAX devices (0: one per core available to this process).

    A sweep shards its members over the devices, so each core runs its own members
    instead of both cores sharing every operation of one member.  Measured on a 2-core
    CPU (``benchmarks/sweep.py --sod``, 32 members against 32 sequential runs compiled
    once, one run): one device -> two, Taylor-Green N = 100 0.96x -> 1.55x, N = 400
    0.99x -> 1.27x, Sod 0.88x -> 1.10x.  Only possible before JAX has run anything.
    Returns the count set, or 0 where it was left alone: ``n`` = 1, JAX has started
    already, or the user chose it (``XLA_FLAGS=--xla_force_host_platform_device_count``,
    ``JAX_NUM_CPU_DEVICES``).  GPU and TPU devices are not affected.
    """
    if n < 0:
        raise SweepError(f"the CPU device count must be >= 0 (0: one per core), not {n}")
    if ("xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", "")
            or "JAX_NUM_CPU_DEVICES" in os.environ):
        return 0
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    n = n or cores or 1
    if n == 1:
        return 0
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:  # backends already initialised
        return 0
    return n


def member_batch_size(n_members: int, n_pair_slots: int, platform: str) -> int:
    """Members per vmapped batch: all of them on an accelerator; on a CPU at most as many
    as fit :data:`CPU_BATCH_PAIR_SLOTS` pair slots (at least one), balanced over the
    batches so that little padding is needed (32 members, room for 29: 2 x 16)."""
    if platform != "cpu":
        return n_members
    most = max(1, min(n_members, CPU_BATCH_PAIR_SLOTS // max(n_pair_slots, 1)))
    n_batches = -(-n_members // most)
    return -(-n_members // n_batches)  # balanced: the least padding for that many batches


def _in_batches(fn, size: int, n_batched: int):
    """fn over the leading member axis of its first ``n_batched`` arguments, in batches
    of ``size`` members one after another (``lax.map``), each batch vmapped inside fn."""
    def batched(*args):
        b, rest = args[:n_batched], args[n_batched:]
        m = jax.tree_util.tree_leaves(b)[0].shape[0]
        if size >= m:
            return fn(*args)
        split = lambda t: jax.tree_util.tree_map(  # noqa: E731
            lambda a: a.reshape((m // size, size) + a.shape[1:]), t)
        out = jax.lax.map(lambda bb: fn(*bb, *rest), split(b))
        return jax.tree_util.tree_map(lambda a: a.reshape((m,) + a.shape[2:]), out)
    return batched


def clear_caches():
    """Forget the memoised sweep programs and jaxsph's (:func:`jaxsph.simulate.clear_caches`)."""
    _programs.cache_clear()
    simulate.clear_caches()


@functools.lru_cache(maxsize=16)
def _programs(cfg, search, n_blocks: int, observable: str, batch: int, devices: tuple,
              per_member: bool = False, ref: tuple = (), fields: bool = True):
    """(first, frame, sharding) of a sweep, jitted; memoised like jaxsph's own program
    builders, so a second sweep of the same case and member layout compiles nothing.

    first(params, state, nbrs) -> (carry, nbrs, output fields) per member (``per_member``: the second
    argument is the scene's :class:`jaxsph.initial.Recipe`, and each member starts from
    the state its own constants give); frame(carry, nbrs, params,
    step0) -> (carry, nbrs, flags, first flagged step (-1: none), wall crossings,
    summaries, dt over each member's time-step limit, output fields), the summaries
    ``SUMMARIES[observable]`` with ``ref`` (:func:`summary_reference`); sharding: the
    members' NamedSharding over ``devices`` (None on one device).

    The output fields (``fields``; else None) are (density, pressure) of the carry's
    state, as ``jaxsph run`` writes them (:meth:`jaxsph.simulate.Simulation.aux`: a
    summation density re-summed at the frame's positions, the pressure of that density),
    not the carry's own, which are the last right-hand side's: a step behind the
    positions, and for the first carry those of the scene's given density (which sets
    a variable h).  Where they are taken the summaries read that density too."""
    init, _, rhs = simulate.make_step(cfg)

    def output(st, p, idx):  # one member's
        aux = rhs(st, p, idx)[1]
        return aux.rho, aux.p
    # members=True: one neighbour rebuild decision for all members per block (under a
    # plain vmap jax-md's cond turns into a select that rebuilds every block)
    chunk = simulate.make_chunk(cfg, search, n_blocks, members=True)
    summ = SUMMARIES[observable]

    def first(p, st, nb):
        if per_member:  # st is the scene's jaxsph.initial.Recipe
            st = initial.initial_state(st, p, cfg)
        nb1 = search.update(st.x, nb)
        carry = init(st, p, nb1.idx)
        return carry, nb1, output(carry.state, p, nb1.idx) if fields else None

    def frame(carry, nb, p, step0):
        carry, nb, f, bad = chunk(carry, nb, p, step0)
        st, out = carry.state, None
        if fields:
            out = jax.vmap(output)(st, p, nb.idx)
            st = dataclasses.replace(st, rho=out[0])
        wall = jax.vmap(lambda s: _wall_crossing(s, cfg))(carry.state)
        # dt over each member's own time-step limit, here rather than on the host: the
        # fields' copies to the host took 3 to 5 ms of a 30 ms frame (32 members, N = 100)
        ratio = p.dt / timestep.member_limits(carry.state, p, carry.rates, carry.aux, cfg,
                                              jnp)
        return (carry, nb, f, bad, wall, jax.vmap(lambda s, q: summ(s, q, ref))(st, p),
                ratio, out)

    # the initial state and list are arguments, not constants: as constants XLA folded
    # the members' first right-hand side at compile time (3.6 s for 32 Sod members)
    vfirst = _in_batches(jax.vmap(first, in_axes=(0, None, None)), batch, 1)
    frame = _in_batches(frame, batch, 3)
    sh = None
    if len(devices) > 1:
        # each device runs its own members (shard_map): the members' pair gathers stay
        # local (under a plain jit of the sharded vmap, XLA all-gathered every member's
        # fields for the flat gathers of jaxsph.pairs), and each device decides its own
        # neighbour rebuilds
        mesh = Mesh(np.array(devices), ("member",))
        sh = NamedSharding(mesh, P("member"))
        m_spec = P("member")
        # check_vma=False: every value in the chunk is per device (the step counters
        # too), which the varying-axes check of scan carries cannot see
        vfirst = jax.shard_map(vfirst, mesh=mesh, in_specs=(m_spec, P(), P()),
                               out_specs=m_spec, check_vma=False)
        frame = jax.shard_map(frame, mesh=mesh, in_specs=(m_spec, m_spec, m_spec, P()),
                              out_specs=m_spec, check_vma=False)
    return jax.jit(vfirst), jax.jit(frame), sh


@functools.lru_cache(maxsize=16)
def _relist_fn(search):
    """(x (M, N, d), lists (M, ...)) -> every member's list rebuilt for its positions
    (one shared build while the members are close, as in a frame)."""
    return jax.jit(search.rebuild_members)


def _relist(search, x, cap: int, most: int | None = None):
    """Fresh lists for all members (positions ``x``, (M, N, d)) in one shared capacity:
    at least ``cap`` and 1.5x member 0's occupancy now (a Simulation's rule), at most
    ``most`` (the growth ceiling)."""
    n = x.shape[1]
    with neighbours.quiet():
        tmpl = search.allocate(np.asarray(x[0]))
        room = neighbours.rounded_capacity(neighbours.occupancy(tmpl, n), n,
                                           search.cfg.neighbour_format == "dense", 1.5)
        c = max(cap, room)  # jax-md's own allocation may hold more (its cells' room)
        c = c if most is None else max(cap, min(c, most))
        tmpl = neighbours.with_capacity(tmpl, c, n)
        c = min(c, tmpl.idx.shape[-1])
        tmpl = tmpl.set(idx=tmpl.idx[..., :c], max_occupancy=c)
        b = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (x.shape[0],) + a.shape),
                                   tmpl)
        return _relist_fn(search)(jnp.asarray(x), b)


#: how many times one sweep may grow its neighbour capacity before it reports overflows
MAX_REALLOCATIONS = 8


def check_values(values: dict, eos_name: str | None = None, dtype: str | None = None) -> None:
    """SweepError if a member's value is outside where its parameter is physical (the
    rules a scene file's keys follow, :data:`jaxsph.state.PARAM_DOMAINS`, narrowed by
    the EOS ``eos_name``: gamma > 1 for 'gamma_law'), or beyond the run's ``dtype``
    (1e39 is inf in float32)."""
    for name, v in values.items():
        why = eos.domain_error(eos_name, name, v) if eos_name else domain_error(name, v)
        if why:
            raise SweepError(f"--param {why}, which no scene file would accept")
        why = None if dtype is None else beyond_dtype(v, dtype, constant=True)
        if why:
            raise SweepError(f"--param {name}: {why}; " + (
                "set scene.dtype = 'float64'" if dtype == "float32" else "rescale"))


def check_observable(observable: str, cfg) -> None:
    """SweepError unless ``observable`` is a summary that means something in ``cfg``."""
    if observable not in SUMMARIES:
        raise SweepError(f"--observable: unknown {observable!r}{suggest(observable, SUMMARIES)}")
    why = observables.front_problem(cfg) if observable == "front" else None
    if why:
        raise SweepError(f"--observable front: {why}")


def _check_read(values, cfg, state, params, idx) -> None:
    unread = dependence.not_read(values, cfg, state, params, idx)
    if unread:  # every member would be the same run
        raise SweepError(f"--param {dependence.explain(unread, cfg)}")


def check_read(values: dict, sc) -> None:
    """SweepError if the scene ``sc``'s compiled step reads none of a swept parameter
    (every member would be the same run)."""
    search = neighbours.make(sc.cfg, warn=False)
    with neighbours.quiet():
        nbrs = search.allocate(sc.state.x)
    _check_read(values, sc.cfg, sc.state, sc.params, nbrs.idx)


def run_sweep(sc, values: dict, *, observable: str = "kinetic_energy",
              capacity_factor: float = 1.25, devices=None, keep_frames: bool = True,
              member_batch: int = 0, log=None, interrupted=None,
              started=None, fit_dt: bool = True) -> SweepResult:
    """Run the scene ``sc`` for every member of ``values`` (name -> (M,) arrays).

    ``capacity_factor``: neighbour capacity over the initial occupancy (grown by 1.5x
    and the frame run again when a member overflows).  ``member_batch``: members per
    vmapped batch on each device (batches run one after another in the same compiled
    program); 0 picks :func:`member_batch_size`.  ``interrupted()`` is asked after every
    frame; when true the sweep ends there, with the frames done (``jaxsph sweep`` on
    SIGINT / SIGTERM).  ``started(steps_per_frame)`` is called once the members and
    their dt are checked, before the frame's compilation (``jaxsph sweep`` prints its
    header there, not above a refusal).

    The members share one dt.  ``fit_dt``, where the scene's dt is automatic: lowered to
    cfl x the smallest of the members' own time-step limits at the start (the Monaghan
    and Morris criteria for each member's state and constants), in whole steps per
    frame: the dt a run of the strictest member alone starts with.  False keeps the
    scene's dt, set for its own constants.  A dt the scene file gives that is above a
    member's limit at the start is refused, as ``jaxsph run`` refuses it for one run,
    unless ``time.allow_dt_above_limit``.  Either way each member's largest dt / limit
    over its frames is reported (``dt_ratio``): the flow can tighten a limit later."""
    import time
    check_observable(observable, sc.cfg)
    if member_batch < 0:
        raise SweepError(f"--member-batch must be >= 0 (0: automatic), not {member_batch}")
    cfg, st0, prm0 = sc.cfg, sc.state, sc.params
    m = len(next(iter(values.values())))
    check_values(values, cfg.eos, cfg.dtype)
    devices = list(devices if devices is not None else jax.devices())
    nd = len(devices)
    mult = 1.25  # the cell lists' room per cell, as a Simulation starts with
    search = neighbours.make(cfg, warn=False, capacity_multiplier=mult)
    nbrs = neighbours.allocate_with_room(search, st0.x, capacity_factor)
    _check_read(values, cfg, st0, prm0, nbrs.idx)
    for name in ("h_factor", "wall_r0"):  # h_factor, constant h: pairs beyond the cut-off
        # would be missing; variable h: a dummy wall thinner than kappa h, which the
        # scene file refuses; wall_r0: a force past the list's reach
        # (the largest and the smallest: an h_factor whose support misses dx, too)
        for v in ((np.max(values[name]), np.min(values[name])) if name in values else ()):
            why = sc.value_problem(name, float(v))
            if why:
                raise SweepError(f"--param {why}")
    local = -(-m // nd)  # members per device
    batch = member_batch or member_batch_size(local, int(np.prod(nbrs.idx.shape)),
                                              devices[0].platform)
    batch = min(batch, local)
    local = -(-local // batch) * batch
    mp = local * nd  # padded to a multiple of the device count and the batch size
    pad = lambda a: np.concatenate([a, np.repeat(a[-1:], mp - m, 0)])  # noqa: E731
    dtype = prm0.alpha.dtype
    prm_b = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (mp,) + a.shape), prm0)
    prm_b = type(prm0)(**{**prm_b.__dict__,
                          **{n: jnp.asarray(pad(np.asarray(v)), dtype) for n, v in values.items()}})
    spf = sc.steps_per_frame
    # members whose constants set the initial state (a hydrostatic c0, a gamma-law gamma
    # with the blocks' pressures, a variable h's h_factor) start from their own
    per_member = sc.recipe is not None and bool(set(values) & initial.reads(sc.recipe, cfg))
    ref = summary_reference(observable, cfg, st0)
    fields = keep_frames or observable == "max_density"  # a frame's output fields taken
    vfirst, _, sh = _programs(cfg, search, spf // cfg.rebuild_every, observable, batch,
                              tuple(devices), per_member, ref, fields)
    put = (lambda tree: tree) if sh is None else (lambda tree: jax.device_put(tree, sh))
    t0 = time.perf_counter()
    with neighbours.quiet():
        prm_b = put(prm_b)
        carry, nbb, out = vfirst(prm_b, sc.current_recipe if per_member else st0, nbrs)
    dt = float(prm0.dt)
    dt_ratio = _dt_ratios(carry, prm_b, dt, m, cfg)
    plan = start_dt(sc, values, dt_ratio, fit_dt)  # raises for a given dt above a limit
    basis = min(sc.limits.values()) if sc.limits else math.inf
    if fit_dt and np.any(np.isfinite(dt_ratio)):
        basis = min(basis, dt / float(np.nanmax(dt_ratio)))
    if plan is not None:
        spf, k_new, dt, why = plan
        cfg = cfg.replace(rebuild_every=k_new)
        dt_ratio = dt_ratio * (dt / float(prm0.dt))
        prm_b = put(type(prm0)(**{**prm_b.__dict__,
                                  "dt": jnp.full((mp,), dt, prm0.dt.dtype)}))
    say = log or (lambda msg: None)
    if started is not None:
        started(spf)
    if plan is not None:
        say(f"sweep: {why}")
    t_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    _, frame, _ = _programs(cfg, search, spf // cfg.rebuild_every, observable, batch,
                            tuple(devices), per_member, ref, fields)
    with neighbours.quiet():
        # ahead of time, so compile and run times are separate (sharded too)
        vframe = frame.lower(carry, nbb, prm_b, 0).compile()
    compile_s = t_first + time.perf_counter() - t0
    reallocations = 0
    said_overflow = False  # the overflow that cannot be helped, said once
    # the clumping bound of a Simulation (guards.max_neighbour_growth, else the EOS's
    # default): the shared capacity grows to that many times the initial need and no
    # further; members that need more are flagged (the others run on)
    growth = (simulate.default_neighbour_growth(cfg) if sc.max_neighbour_growth is None
              else sc.max_neighbour_growth)
    need0 = max(1, neighbours.occupancy(nbrs, st0.n))
    ceiling = max(int(growth * need0), int(nbrs.idx.shape[-1]))  # every capacity below

    def rebuilt(cfg_new, mult_new, cap_new):
        """Search, member lists and compiled frame for a grown list or shorter blocks."""
        srch = neighbours.make(cfg_new, warn=False, capacity_multiplier=mult_new)
        nb = put(_relist(srch, carry.state.x, cap_new, ceiling))
        _, fr, _ = _programs(cfg_new, srch, spf // cfg_new.rebuild_every, observable,
                             batch, tuple(devices), per_member, ref, fields)
        with neighbours.quiet():
            return srch, nb, fr.lower(carry, nb, prm_b, 0).compile()
    def take(c, rho_p):  # a frame's fields, as jaxsph run writes them
        out = {"position": np.asarray(c.state.x), "velocity": np.asarray(c.state.v),
               "density": np.asarray(rho_p[0]), "pressure": np.asarray(rho_p[1])}
        if c.state.u is not None:
            out["energy"] = np.asarray(c.state.u)
        return out
    frames = [take(carry, out)] if keep_frames else []
    flags = np.zeros(mp, np.uint8)
    first_bad = np.full(mp, -1, np.int64)  # each member's first flagged step
    wall = np.zeros(mp, bool)
    summary = None
    t1 = time.perf_counter()
    k = 0
    while k < sc.n_frames:
        with neighbours.quiet():
            c1, nb1, f, fb, w, s, ratio, out = vframe(carry, nbb, prm_b, k * spf)
        # the per-member results in one read (each sharded array read alone cost about
        # 0.4 ms); the fields stay on the device unless a frame is kept
        f, fb, w, s, ratio = jax.device_get((f, fb, w, s, ratio))
        cap = nbb.idx.shape[-1]
        # only members clean until this frame decide a retry (one flagged before runs on
        # as it is), and a cell list that overflowed on a member gone non-finite does not:
        # NaN positions fall into one cell, however much room it has (such a member
        # re-ran a 30-step frame 8 times, 72 s, at an unchanged capacity)
        clean = flags == 0
        nl_over = cl_over = np.zeros(mp, bool)
        if np.any(f & OVERFLOW):
            nl_over, cl_over = (np.reshape(a, -1) for a in neighbours.overflow_masks(nb1))
        more_room = np.any(clean & nl_over) and cap < ceiling
        more_cells = np.any(clean & cl_over & ((f & NONFINITE) == 0))
        grow = more_room or more_cells
        if grow and reallocations < MAX_REALLOCATIONS:
            # every member's list from the frame's start, 1.5x the capacity (at most the
            # ceiling) and the cells' room (a cell-list overflow is an overflow too);
            # then the frame again
            reallocations += 1
            mult *= 1.5
            search, nbb, vframe = rebuilt(cfg, mult, min(int(np.ceil(1.5 * cap)), ceiling))
            new_cap = nbb.idx.shape[-1]
            say(f"sweep: a member's neighbour list overflowed in frame {k + 1} (capacity "
                f"{cap}); running it again with " + (
                    f"capacity {new_cap}" if new_cap != cap else
                    f"1.5x the cell lists' room (capacity {cap}, its ceiling)"))
            continue
        if np.any(f & OVERFLOW) and not said_overflow:
            said_overflow = True
            why = (f"{reallocations} re-allocations (particles clumping?)" if grow else
                   f"the capacity {cap} is at its ceiling, {growth:g}x the initial need "
                   f"({need0}; guards.max_neighbour_growth) (particles clumping?)"
                   if np.any(clean & nl_over) else
                   "a non-finite state or an earlier flag")
            say(f"sweep: neighbour lists overflow after {why}; the members concerned "
                f"are flagged")
        if np.any(clean & ((f & SKIN) != 0)) and cfg.rebuild_every > 1:
            new_k = simulate.shorter_blocks(cfg.rebuild_every, spf)
            say(f"sweep: a particle moved more than skin/2 within a block of "
                f"{cfg.rebuild_every} steps in frame {k + 1}; rebuilding the neighbour "
                f"lists every {new_k} steps")
            cfg = cfg.replace(rebuild_every=new_k)
            search, nbb, vframe = rebuilt(cfg, mult, cap)
            continue
        carry, nbb = c1, nb1
        if np.any(f):
            first_bad = np.where((first_bad < 0) & (fb >= 0), fb, first_bad)
        flags |= f
        # fmax: a member gone non-finite keeps the ratio it had (NaN would hide it)
        dt_ratio = np.fmax(dt_ratio, np.asarray(ratio, float)[:m])
        # the frame's end state, and the steps' own guard: a particle that crossed a
        # wall and came back out by the frame's end was flagged CROSSING but not here
        wall |= w | ((f & CROSSING) != 0)
        summary = s
        if keep_frames:
            frames.append(take(carry, out))
        k += 1
        el = time.perf_counter() - t1
        say(f"sweep: frame {k}/{sc.n_frames} (t {k * sc.t_frame:.5g}), "
            f"{int(np.sum(flags[:m] != 0))} member(s) flagged, "
            f"{k * spf * m / el:,.3g} member-steps/s, elapsed {format_duration(el)}, "
            f"ETA {format_duration(el / k * (sc.n_frames - k))}")
        if interrupted is not None and interrupted() and k < sc.n_frames:
            say(f"sweep: interrupted after frame {k}/{sc.n_frames}")
            break
    run_s = time.perf_counter() - t1
    stacked = {k: np.stack([fr[k] for fr in frames], 1)[:m] for k in frames[0]} if frames else {}
    times = np.arange(k + 1) * sc.t_frame  # k < n_frames when interrupted
    return SweepResult(values={k: np.asarray(v) for k, v in values.items()}, times=times,
                       frames=stacked, flags=flags[:m], wall_crossing=wall[:m],
                       first_bad=first_bad[:m], dt=dt, cfg=cfg, dt_basis=basis,
                       steps_per_frame=spf,
                       summary=summary[:m], observable=observable,
                       capacity=int(nbb.idx.shape[-1]), devices=nd, run_s=run_s,
                       compile_s=compile_s, member_batch=batch, reallocations=reallocations,
                       rebuild_every=cfg.rebuild_every, dt_ratio=dt_ratio,
                       mass=_masses(carry.state.m, m) if per_member else np.asarray(st0.m),
                       kind=np.asarray(st0.kind, np.int8))


def _masses(m_b, m: int) -> np.ndarray:
    """(N,) when every member has the same masses (a swept gamma-law gamma or h_factor
    leaves them alone), else (M, N) (a hydrostatic block under a swept c0)."""
    m_b = np.asarray(m_b)[:m]
    return m_b[0] if np.all(m_b == m_b[:1]) else m_b


#: a member whose dt / limit exceeds this is reported (as a Simulation with check_dt)
DT_TOLERANCE = 1e-6


def member_flags(r: SweepResult, i: int) -> str:
    parts = [simulate.describe_flags(int(r.flags[i]), r.cfg)] if r.flags[i] else []
    if parts and r.first_bad is not None and r.first_bad[i] >= 0:
        parts[0] = (f"from step {int(r.first_bad[i])} (t = {r.first_bad[i] * r.dt:.6g}): "
                    + parts[0])
    if r.wall_crossing[i]:
        parts.append("wall crossing")
    if r.dt_ratio is not None and r.dt_ratio[i] > 1 + DT_TOLERANCE:
        q = float(r.dt_ratio[i])  # 1.0003x, not 1.00x, just above the limit
        parts.append(f"dt {q:.2f}x its time-step limit" if q >= 1.005 else
                     f"dt {q:.4f}x its time-step limit")
    return ", ".join(parts) or "ok"


def _down4(v: float) -> float:
    """``v`` to 4 significant digits, rounded down (a time step rounded up could miss)."""
    return simulate.round_down(v, 4)


def dt_advice(r: SweepResult, sc) -> str | None:
    """What to do when members ran above their own time-step limit (they share one dt,
    which the flow can carry above a member's limit after the start): the setting that
    divides the sweep's dt by the worst ratio, which keeps them all within it over the
    states they went through (time.cfl where the scene's dt is automatic, else time.dt);
    or None.  A member gone non-finite counts with the ratio it had before.

    An automatic dt is cfl times a limit (``r.dt_basis``: the scene's smallest, or the
    strictest member's at the start where the sweep fitted dt to it), lowered to a
    whole number of steps per frame, so it can sit below cfl x limit (a frame shorter
    than one such step: dt is the frame).  The advised cfl puts cfl x limit at dt / ratio
    itself, which the rounding can only lower; cfl / ratio, the earlier advice, left
    such a dt as it was."""
    if r.dt_ratio is None:
        return None
    over = r.dt_ratio > 1 + DT_TOLERANCE  # False where NaN
    if not np.any(over):
        return None
    worst = float(np.max(r.dt_ratio[over]))
    dt = r.dt or sc.dt
    basis = min(min(sc.limits.values(), default=math.inf), r.dt_basis)
    if sc.auto_cfl is not None and math.isfinite(basis):  # dt <= cfl x that limit
        fix = f"--set time.cfl={_down4(dt / worst / basis):.4g}"
    else:
        fix = f"--set time.dt={_down4(dt / worst):.4g}"
    return (f"{int(np.sum(over))} member(s) ran above their own time-step limit (up to "
            f"{worst:.3g}x): their frames are not to be trusted; {fix} (dt / {worst:.3g}) "
            f"would keep every member within it")


def member_h_max_factor(sc, h_factor: float) -> float:
    """The ``sph.h_max_factor`` that gives a scene run at ``h_factor`` the sweep's cut-off:
    the members of an h_factor sweep share the scene's h_max (kappa h_max + skin is the
    neighbour lists' static reach; variable h is capped there), while a scene derives
    h_max = h_max_factor x h_factor x its largest initial spacing."""
    from jaxsph.scene import DEFAULT_H_FACTOR, default_h_max_factor
    sph = sc.raw.get("sph", {})  # as the file gives them: params.h_factor may be float32
    given = sph.get("h_max_factor", default_h_max_factor(sc.cfg.smoothing))
    return float(given) * float(sph.get("h_factor", DEFAULT_H_FACTOR)) / float(h_factor)


def scene_as_run(sc, r: SweepResult):
    """The scene ``sc`` with the dt, steps per frame and blocks the sweep ``r`` ran (its
    ``toml()`` is the HDF5 file's ``config``: a member's run from it is the sweep's)."""
    import dataclasses
    if not r.steps_per_frame:
        return sc
    return dataclasses.replace(sc, dt=r.dt, steps_per_frame=r.steps_per_frame,
                               cfg=sc.cfg.replace(rebuild_every=r.rebuild_every or
                                                  sc.cfg.rebuild_every))


def summary_table(r: SweepResult) -> str:
    names = list(r.values)
    head = "  ".join(f"{n:>10}" for n in ["member"] + names + [r.observable]) + "  flags"
    rows = [head]
    for i in range(len(r.summary)):
        vals = [f"{i:>10d}"] + [f"{r.values[n][i]:>10.4g}" for n in names] + [
            f"{r.summary[i]:>10.5g}"]
        rows.append("  ".join(vals) + "  " + member_flags(r, i))
    return "\n".join(rows)


def write_hdf5(path, r: SweepResult, *, config_toml: str = "", overwrite: bool = False):
    """Datasets with a leading member axis: params/<name> (M,), position (M, F+1, N, d),
    velocity, density, pressure and (with an energy equation) energy (M, F+1, N), flags
    (M,), first_flagged_step (M,; -1: never) and first_flagged_time (M,; NaN: never),
    overflow/nonfinite/wall_crossing (M,), summary/<observable> (M,), dt_ratio
    (M,): the largest dt / time-step limit; time (F+1,); kind (N,) and mass, (N,) shared
    by the members as in ``jaxsph run``'s file, or (M, N) where the swept constants set
    it (hydrostatic blocks and c0, rho0 or gamma).
    Attributes: the final neighbour capacity,
    how often it grew (reallocations), the final rebuild_every, the members' dt and
    steps_per_frame (``config``: :func:`scene_as_run`'s)."""
    import h5py
    with h5py.File(path, "w" if overwrite else "w-") as f:
        f.attrs["config"] = config_toml
        f.attrs["members"] = len(r.summary)
        f.attrs["capacity"] = r.capacity
        f.attrs["devices"] = r.devices
        f.attrs["member_batch"] = r.member_batch
        f.attrs["reallocations"] = r.reallocations
        f.attrs["rebuild_every"] = r.rebuild_every
        f.attrs["dt"] = r.dt
        f.attrs["steps_per_frame"] = r.steps_per_frame
        f["time"] = r.times
        for k, v in r.values.items():
            f[f"params/{k}"] = v
        for k, v in r.frames.items():
            f.create_dataset(k, data=v, compression="gzip")
        f["flags"] = r.flags
        if r.first_bad is not None:
            f["first_flagged_step"] = r.first_bad
            f["first_flagged_time"] = np.where(r.first_bad >= 0, r.first_bad * r.dt, np.nan)
        f["overflow"] = (r.flags & OVERFLOW) != 0
        f["nonfinite"] = (r.flags & NONFINITE) != 0
        f["wall_crossing"] = r.wall_crossing
        if r.dt_ratio is not None:
            f["dt_ratio"] = r.dt_ratio
        if r.mass is not None:
            f["mass"], f["kind"] = r.mass, r.kind
        f[f"summary/{r.observable}"] = r.summary
