"""A scene as one differentiable function: ``run(state, params) -> (Trajectory, flags)``.

The rollout is jaxsph's own loop (:func:`jaxsph.simulate.make_chunk`) in an outer
``lax.scan`` over output frames, so the states at the frame times come out stacked
(leading frame axis) for the observables.  The neighbour list's capacity is fixed when
the model is built (the list is piecewise constant in every parameter: the cut-off is
static, h acts only through the kernel), and ``checkpoint`` picks the reverse-mode
memory scheme ('none', 'step', 'block', 'nested'; see :data:`jaxsph.simulate.CHECKPOINTS`).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
from jax import lax

from jaxsph import neighbours, simulate, timestep
from jaxsph.simulate import DT_LIMIT, plan_steps

#: dt / limit above 1 + this sets DT_LIMIT (float32 round-off of an automatic dt at cfl 1)
DT_TOLERANCE = 1e-6

__all__ = ["Trajectory", "Model", "make_model", "frames_for", "final_state", "count_rebuilds"]


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Trajectory:
    """States at the output times: every leaf of ``states`` has a leading frame axis;
    ``times`` (F,) in seconds (frame i ends at (i + 1) * steps_per_frame * dt)."""

    states: object
    times: jax.Array


@dataclass(frozen=True)
class Model:
    scene: object
    cfg: object
    search: object
    nbrs: object
    n_frames: int
    steps_per_frame: int
    run: Callable  # (state, params) -> (Trajectory, flags)
    checkpoint: str = "block"  # the reverse-mode scheme the run was built with

    @property
    def n_steps(self) -> int:
        return self.n_frames * self.steps_per_frame


def frames_for(sc, t_end: float, n_frames: int):
    """(n_frames, steps_per_frame, rebuild_every, dt) so that n_frames frames end at
    t_end, dt <= the scene's dt and steps per frame are a multiple of the block."""
    spf, k, dt = plan_steps(t_end / n_frames, sc.dt * (1 + 1e-12), sc.cfg.rebuild_every)
    return n_frames, spf, k, dt


def make_model(sc, *, t_end: float | None = None, n_frames: int | None = None,
               checkpoint: str = "block", capacity_factor: float = 1.5) -> Model:
    """The scene ``sc`` (a :class:`jaxsph.scene.Scene`) from t = 0 to ``t_end`` (default
    the scene's) in ``n_frames`` frames (default the scene's), as a pure function.

    The returned ``run`` uses ``params.dt`` as given; :func:`frames_for` picks a dt
    that lands on t_end and ``run`` is built around it (``model.scene.params`` is the
    scene's Params with that dt).

    Its flags (uint16) are the guard flags of the run plus :data:`DT_LIMIT` where dt is
    above a time-step limit (:func:`jaxsph.timestep.member_limits`) of the flow at the
    start or at a frame's end, the times ``jaxsph run`` re-checks it and stops there,
    unless the scene sets ``time.allow_dt_above_limit``: a fit's iterate with more
    viscosity or sound speed than the scene's dt was set for is flagged, not run on
    as if it were within its limits."""
    t_end = sc.t_end if t_end is None else float(t_end)
    n_frames = sc.n_frames if n_frames is None else int(n_frames)
    n_frames, spf, k, dt = frames_for(sc, t_end, n_frames)
    cfg = sc.cfg.replace(rebuild_every=k)
    search = neighbours.make(cfg, warn=False)
    nbrs = neighbours.allocate_with_room(search, sc.state.x, capacity_factor)
    init, _, _ = simulate.make_step(cfg)
    chunk = simulate.make_chunk(cfg, search, spf // k, checkpoint=checkpoint)

    check_dt = not sc.allow_dt_above_limit

    def over_limit(carry, params):
        """DT_LIMIT where dt / (the flow's smallest limit) > 1 + DT_TOLERANCE, else 0."""
        if not check_dt:
            return jnp.zeros((), jnp.uint16)
        one = lambda a: a[None]  # noqa: E731  (one member)
        lim = timestep.member_limits(*jax.tree_util.tree_map(
            one, (carry.state,)), params, *jax.tree_util.tree_map(
            one, (carry.rates, carry.aux)), cfg, jnp)[0]
        ratio = lax.stop_gradient(params.dt / lim)
        return jnp.where(ratio > 1 + DT_TOLERANCE, DT_LIMIT, 0).astype(jnp.uint16)

    def run(state, params):
        nb0 = search.update(state.x, nbrs)
        carry = init(state, params, nb0.idx)

        def frame(c, i):
            carry, nb, flags = c
            carry, nb, f, _ = chunk(carry, nb, params, i * spf)
            return (carry, nb, flags | f.astype(jnp.uint16) | over_limit(carry, params)), \
                carry.state

        (carry, _, flags), states = lax.scan(
            frame, (carry, nb0, over_limit(carry, params)), jnp.arange(n_frames))
        times = (jnp.arange(1, n_frames + 1) * spf) * params.dt
        return Trajectory(states, times), flags

    params = dataclasses.replace(sc.params, dt=jnp.asarray(dt, sc.params.dt.dtype))
    sc2 = dataclasses.replace(sc, cfg=cfg, params=params, t_end=t_end, n_frames=n_frames,
                              steps_per_frame=spf, dt=dt, t_frame=t_end / n_frames)
    return Model(scene=sc2, cfg=cfg, search=search, nbrs=nbrs, n_frames=n_frames,
                 checkpoint=checkpoint,
                 steps_per_frame=spf, run=run)


def final_state(traj: Trajectory):
    """The last frame's state."""
    return jax.tree_util.tree_map(lambda a: a[-1], traj.states)


def count_rebuilds(model: Model, state, params) -> int:
    """How many times jax-md rebuilt the list over the model's run (a forward
    diagnostic, block by block: a rebuild moves the list's reference positions)."""
    chunk = jax.jit(simulate.make_chunk(model.cfg, model.search, 1))
    with neighbours.quiet():
        nb = model.search.update(state.x, model.nbrs)
        carry = simulate.initial_carry(model.cfg, state, params, nb.idx)
        count = 0
        for b in range(model.n_steps // model.cfg.rebuild_every):
            ref = nb.reference_position
            carry, nb, _, _ = chunk(carry, nb, params, b)
            count += int(b > 0 and not jnp.array_equal(ref, nb.reference_position))
    return count

