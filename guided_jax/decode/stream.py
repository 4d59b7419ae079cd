"""Streaming generation for control loops: one setpoint per call.

``state = stream_init(model, start, goal, constraints, key=...)`` then, every control tick,
``state, setpoint = stream_step(model, state, constraints, observed=None)``. The newest
setpoint is written into the decoder's cache only at the next call, so a measured position
passed as ``observed`` replaces it (feedback from the real robot); ``constraints`` may differ
from call to call (a via point added, an obstacle moved) with the same shapes, so nothing is
recompiled. A setpoint, once sent, is committed: the beams cannot revise it later as offline
beam search does (``beam.py``). So each tick every beam continues from the committed history,
and ``beam_size`` S means S candidates drawn from it, scored as in beam search (log-density
minus obstacle penalty), the best one sent. The state holds that one history (no copies per beam).
"""

from __future__ import annotations

import functools
import weakref
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from guided_jax.decode.beam import score_draws, step_draws
from guided_jax.decode.cache import DecoderCache, decode_step, init_cache
from guided_jax.decode.constraints import Constraints, as_constraints
from guided_jax.decode.generate import (
    _check_key,
    _check_temperature,
    _joint_range,
    _normalised,
    _point,
    _robot_kinematics,
    _within_jit,
    latent,
)
from guided_jax.model.trained import TrajectoryModel


class StreamState(eqx.Module):
    """Decoding state of the committed history (normalised units); ``pending`` is the last
    setpoint, not yet in the cache. ``beams`` candidates are scored per tick."""

    cache: DecoderCache
    pending: Float[Array, " d"]
    previous: Float[Array, " d"]  # the sample before it (for acceleration bounds)
    score: Float[Array, ""]
    step: Int[Array, ""]  # 0-based index of the next sample to generate (1 after init)
    draws: Float[Array, "n R d"]  # n = horizon - 2: each sample's uniform draws, from the keys generate() uses
    goal: Float[Array, " d"]
    temperature: Float[Array, ""]
    feasible: Bool[Array, ""]
    beams: int = eqx.field(static=True)


def stream_init(
    model: TrajectoryModel,
    start,
    goal,
    constraints: Constraints | Sequence | None = None,
    *,
    key: PRNGKeyArray,
    demo=None,
    beam_size: int = 1,
    temperature: float = 1.0,
    horizon: int = 64,
) -> StreamState:
    """Start streaming a trajectory of ``horizon`` samples from ``start`` to ``goal`` (physical).
    ``constraints`` (a ``Constraints`` value or a list of items) are only checked here; they
    are given to every :func:`stream_step`."""
    if isinstance(beam_size, bool) or not isinstance(beam_size, int) or beam_size < 1:
        raise ValueError(f"beam_size must be a positive integer, got {beam_size!r}")
    d = model.config.data_dim
    if isinstance(horizon, bool) or not isinstance(horizon, int) or not 3 <= horizon <= model.config.max_horizon:
        raise ValueError(f"horizon must be an integer in 3 .. {model.config.max_horizon}, got {horizon!r}")
    start, goal = _point(start, d, "start", model.space), _point(goal, d, "goal", model.space)
    _check_temperature(temperature)
    _check_key(key)
    as_constraints(constraints, d, horizon)
    use_demo = demo is not None
    if use_demo and jnp.shape(demo) != (horizon, d):
        raise ValueError(f"demo must have shape ({horizon}, {d}) (horizon, data_dim), got {jnp.shape(demo)}")
    demo = jnp.zeros((horizon, d)) if demo is None else jnp.asarray(demo, jnp.float32)
    k_z, k_rest = jax.random.split(key)
    z = latent(model, start, goal, k_z, demo, horizon, use_demo)
    return _init(model, start, goal, z, k_rest, jnp.float32(temperature), horizon, beam_size)


@functools.partial(jax.jit, static_argnames=("horizon", "beams"))
def _init(model, start, goal, z, key, temperature, horizon: int, beams: int) -> StreamState:
    norm, decoder = model.normalizer, model.cvae.decoder
    s, g = norm.encode(start), norm.encode(goal)
    cache, _, _ = init_cache(decoder, z, s, g, horizon, horizon)
    # init_cache wrote goal and start; roll the start back to "pending" by resetting length
    cache = cache._replace(length=jnp.asarray(1), previous=g)
    draws = jax.vmap(lambda k: step_draws(k, 1, beams, s.shape[0])[0])(jax.random.split(key, horizon - 2))
    return StreamState(
        cache=cache, pending=s, previous=s, score=jnp.float32(0), step=jnp.asarray(1), draws=draws, goal=g,
        temperature=temperature, feasible=jnp.asarray(True), beams=beams,
    )  # fmt: skip


def stream_step(
    model: TrajectoryModel,
    state: StreamState,
    constraints: Constraints | Sequence | None = None,
    observed=None,
    *,
    joint_limits: bool = True,
) -> tuple[StreamState, Float[Array, " d"]]:
    """The next setpoint (physical units). ``observed`` (d,), physical: the measured position
    that replaces the previous setpoint. After the last sample the goal is returned.

    ``constraints``: a ``Constraints`` value or a list of items (combined each call: in a
    control loop, combine once with fixed ``max_via``/``max_obstacles`` so that changed
    constraints keep their shapes and nothing recompiles). Joint-space models stay inside the
    robot's joint range unless ``joint_limits=False``.
    """
    d, space = model.config.data_dim, model.space
    joint = space == "joint" and joint_limits
    constraints = _prepared(constraints, d, state.draws.shape[0] + 2, model.robot if joint else None)
    use_observed = observed is not None
    if use_observed:
        observed = jnp.asarray(observed, jnp.float32)
        if observed.shape != (d,):
            raise ValueError(f"observed must have shape ({d},), got {observed.shape}")
        if not isinstance(observed, jax.core.Tracer) and not np.isfinite(np.asarray(observed)).all():
            raise ValueError(f"observed must be finite, got {np.asarray(observed).tolist()}")
    else:
        observed = _zeros(d)
    kinematics = _robot_kinematics(model.robot) if space == "joint" else None
    bound = _once_per_object(_BOUND, model, lambda: _Bound.of(model))
    args = (None if bound else model, state, constraints, observed, _flag(use_observed), kinematics)
    return _step(bound, *args)


# A control loop calls stream_step at a high rate with the same model and, usually, the same
# Constraints value. Passing the model's ~170 arrays each call costs more than the step
# (flattening its pytree in Python, then parsing the arguments), so a concrete model is bound
# into the compiled step as constants (one program per model, which also folds the weights'
# transposes: measured 1.6x faster per call); re-checking the constraints (a device-to-host
# copy of the via times) is done once per Constraints value. Both are immutable and keyed by
# identity; entries go when the object does (weak references).
_BOUND: dict = {}
_CHECKED: dict = {}


class _Bound:
    """A concrete model, bound into the compiled step by identity (a static argument)."""

    def __init__(self, model: TrajectoryModel):
        self.model = weakref.ref(model)

    @classmethod
    def of(cls, model: TrajectoryModel) -> "_Bound | None":
        concrete = not any(isinstance(a, jax.core.Tracer) for a in jax.tree.leaves(model))
        return cls(model) if concrete else None  # under a trace the model is an argument


def _once_per_object(table: dict, obj, make):
    """``make()`` computed once per live ``obj`` (an immutable pytree), keyed by identity."""
    key = id(obj)
    entry = table.get(key)
    if entry is not None and entry[0]() is obj:
        return entry[1]
    value = make()
    table[key] = (weakref.ref(obj, lambda _: table.pop(key, None)), value)
    return value


def _prepared(constraints, d: int, horizon: int, robot: str | None) -> Constraints:
    """``constraints`` checked for the model (and within the joint range of ``robot``)."""

    def prepare():
        cons = as_constraints(constraints, d, horizon)
        return cons if robot is None else _within_jit(cons, *_joint_range(robot, d))

    if not isinstance(constraints, Constraints):  # None (cached), or items combined each call
        return prepare()
    done = _once_per_object(_CHECKED, constraints, dict)  # (d, horizon, robot) -> prepared value
    key = (d, horizon, robot)
    if key not in done:
        cons = prepare()
        done[key] = None if cons is constraints else cons  # no strong reference to the key object
    return constraints if done[key] is None else done[key]


@functools.cache
def _zeros(d: int) -> Array:
    with jax.ensure_compile_time_eval():  # a concrete array even if first called under a trace
        return jnp.zeros(d, jnp.float32)


@functools.cache
def _flag(value: bool) -> Array:
    with jax.ensure_compile_time_eval():
        return jnp.asarray(value)


@functools.partial(jax.jit, static_argnums=0)
def _step(bound: _Bound | None, model, state: StreamState, cons: Constraints, observed, use_observed, kinematics):
    model = model if bound is None else bound.model()
    norm, decoder, R = model.normalizer, model.cvae.decoder, state.beams
    horizon = state.cache.keys[0].shape[-1]  # (H, dh, capacity): capacity = horizon
    ncons = _normalised(cons, norm.mean, norm.scale)
    token = jnp.where(use_observed, norm.encode(observed), state.pending)
    cache, mean, std = decode_step(decoder, state.cache, token)
    j = state.step  # 0-based index of the sample to generate (x_t = token at index j - 1)
    u = state.draws[jnp.minimum(j - 1, state.draws.shape[0] - 1)][None]  # (1 beam, R candidates, d)
    cand, ok, _, total = score_draws(
        u, mean[None], std[None], token[None], state.previous[None], state.score[None], j, ncons, cons, norm,
        state.temperature, kinematics,
    )  # fmt: skip
    best = jnp.argmax(total[0])
    x = cand[0, best]
    done = j >= horizon - 1
    new = StreamState(
        cache=cache, pending=x, previous=token, score=total[0, best], step=j + 1, draws=state.draws,
        goal=state.goal, temperature=state.temperature, feasible=state.feasible & ok[0, best], beams=R,
    )  # fmt: skip
    new = jax.tree.map(lambda a, b: jnp.where(done, a, b), state, new)  # past the end: keep state
    setpoint = jnp.where(done, norm.decode(state.goal), norm.decode(x))
    return new, setpoint
