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

import dataclasses
import functools
import os
import warnings
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from guided_jax.decode import cpu_kernel, threefry
from guided_jax.decode.beam import EXPLORE_NEAR_OBSTACLES, NEAR_MARGIN, OBSTACLE_LOOKAHEAD, score_draws, step_draws
from guided_jax.decode.cache import DecoderCache, capacity, decode_beams, init_cache, single_history
from guided_jax.decode.constraints import SEARCH_MARGIN, Constraints, _is_concrete, as_constraints
from guided_jax.decode.cpu_kernel import pack_decoder
from guided_jax.decode.generate import (
    VIA_TOLERANCE,
    _check_key,
    _check_temperature,
    _normalised,
    _point,
    _prepared,
    _prepared_kept,
    _robot_kinematics,
    latent,
)
from guided_jax.decode.kept import KeptWhileAlive
from guided_jax.decode.regions import one_kernel, regions_available, with_region_fallback
from guided_jax.model.attention import input_major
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
    # the cache is in the compiled CPU step's layout (one beam), its packed weights left out: each
    # step is given them (constants under StreamStepper; stream_step packs them once per decoder,
    # or under a trace per step), since every array of the state is written anew per step (the
    # weights' copy was 50-68 of a tick's ~850 µs, measured)
    kernel: bool = eqx.field(static=True, default=False)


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
    k_z, k_rest = threefry.split(key, 2)
    z = latent(model, start, goal, k_z, demo, horizon, use_demo)
    return _init(model, start, goal, z, k_rest, jnp.float32(temperature), horizon, beam_size)


@functools.partial(jax.jit, static_argnames=("horizon", "beams"))
def _init(model, start, goal, z, key, temperature, horizon: int, beams: int) -> StreamState:
    norm, decoder = model.normalizer, model.cvae.decoder
    s, g = norm.encode(start), norm.encode(goal)
    cache, _, _ = init_cache(decoder, z, s, g, horizon, horizon)
    # init_cache wrote goal and start; roll the start back to "pending" by resetting length
    cache = single_history(cache._replace(length=jnp.asarray(1), previous=g), input_major(decoder))
    kernel = cache.weights is not None
    draws = jax.vmap(lambda k: step_draws(k, 1, beams, s.shape[0])[0])(threefry.split(key, horizon - 2))
    return StreamState(
        cache=cache._replace(weights=None), pending=s, previous=s, score=jnp.float32(0), step=jnp.asarray(1),
        draws=draws, goal=g, temperature=temperature, feasible=jnp.asarray(True), beams=beams, kernel=kernel,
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
    d, joint = model.config.data_dim, model.space == "joint" and joint_limits
    constraints = _prepared_kept(constraints, d, state.draws.shape[0] + 2, model.robot if joint else None)
    observed, use_observed = _observation(observed, d)
    kinematics = _robot_kinematics(model.robot) if model.space == "joint" else None
    weights = cpu_kernel.packed_weights(model.cvae.decoder) if state.kernel else None
    treedef, leaves = _flat_model(model)
    args = (treedef, leaves, state, constraints, observed, use_observed, kinematics, weights)

    def give_up(error):
        global _regions_failed
        _regions_failed = True
        _warn_no_regions(error)

    wanted = _regions_wanted(model) and _is_concrete(state.step)  # under a trace, no fallback: no regions
    return with_region_fallback(wanted, lambda regions: _step_jit(*args, regions=regions), give_up)


class StreamStepper:
    """:func:`stream_step` for one model, for control loops: ``step = StreamStepper(model)``,
    then ``state, setpoint = step(state, constraints, observed)`` every tick.

    Equal to ``stream_step(model, ...)``, faster per call: the model's weights are compiled into
    the step as constants (no flattening of its ~170 arrays per call, weight transposes folded:
    measured 1.6x per call on CPU), and a ``Constraints`` value is checked once, on its first
    call, and reused while the same object is passed (it is immutable). One compilation per
    stepper and constraint shape; the model must be concrete (not traced).

    ``donate_state=True``: each call consumes the state it is given (its buffers are reused for
    the new state, so the cache is updated in place rather than copied; ~12 % per tick on this
    CPU, benchmarks/RESULTS.md, session 18). The old state is then deleted: keep a copy
    (``jax.tree.map(jnp.copy, state)``) to replan from it. Off by default.
    """

    def __init__(self, model: TrajectoryModel, *, joint_limits: bool = True, donate_state: bool = False):
        if not _is_concrete(*jax.tree.leaves(model)):
            raise ValueError("StreamStepper needs a concrete model; under a trace call stream_step instead")
        if not isinstance(donate_state, bool):
            raise ValueError(f"donate_state must be True or False, got {donate_state!r}")
        self.model, self.joint_limits, self.donate_state = model, joint_limits, donate_state
        self.regions = _regions_wanted(model)  # False after a program failed to compile with them
        self._step = self._program(self.regions)
        self._kinematics = _robot_kinematics(model.robot) if model.space == "joint" else None
        self._checked: tuple[Constraints, int, Constraints] | None = None  # (given, horizon, prepared)

    def _program(self, regions: bool):
        step = functools.partial(_step, self.model, donated=self.donate_state, regions=regions)
        return jax.jit(step, donate_argnums=(0,) if self.donate_state else ())

    def __call__(self, state: StreamState, constraints: Constraints | Sequence | None = None, observed=None):
        m = self.model
        d, horizon = m.config.data_dim, state.draws.shape[0] + 2
        last = self._checked
        if last is not None and last[0] is constraints and last[1] == horizon:
            prepared = last[2]
        else:
            robot = m.robot if m.space == "joint" and self.joint_limits else None
            prepared = _prepared(constraints, d, horizon, robot)
            if isinstance(constraints, Constraints):
                self._checked = (constraints, horizon, prepared)
        observed, use_observed = _observation(observed, d)
        args = (state, prepared, observed, use_observed, self._kinematics)
        return with_region_fallback(self.regions, lambda _: self._step(*args), self._give_up_regions)

    def _give_up_regions(self, error: Exception) -> None:
        _warn_no_regions(error)
        self.regions, self._step = False, self._program(False)


# The candidates' scoring of a tick as one CPU kernel (``decode.regions``), not ~40 XLA thunks:
# beam 25 with 3 spheres, donated, width 64: 0.096-0.098 against 0.189-0.200 ms per tick on this
# CPU with synchronous dispatch (benchmarks/decode.py; benchmarks/RESULTS.md, session 22). None
# (the default): on CPUs, for end-effector models (the one-kernel emitter cannot compile a
# joint-space model's kinematics of 25 candidates); True: for every model; False: off. Read when a
# stepper is made and by every stream_step call; where a tick does not compile with it, the
# stepper (stream_step: the process) goes on without, warned. GUIDED_JAX_REGIONS=0 in the environment
# sets it False.
REGIONS: bool | None = False if os.environ.get("GUIDED_JAX_REGIONS", "1").strip() == "0" else None
_regions_failed = False  # stream_step's tick failed to compile with regions once


# The tick's candidates, scores and choice as one compiled CPU call (``cpu_kernel.guided_select``:
# the guided predictive from the raw constraints, the truncated draws, the penalty and the best),
# for end-effector models. With it the tick's XLA program holds under 1,000 flops, which XLA's CPU
# client runs on the calling thread instead of dispatching it to a worker: beam 25 with 3 spheres,
# donated, ~0.1 against ~0.16-0.19 ms per tick on this CPU with JAX's default asynchronous dispatch
# (benchmarks/RESULTS.md, session 25). False: off (the scoring as XLA ops, in a one-kernel region
# where ``REGIONS`` allows); True: on (an error where it cannot be built); None (the default): on
# CPUs where it builds. Read when a tick is traced.
CPU_GUIDED_SELECT: bool | None = None


def _guided_select_on(model: TrajectoryModel) -> bool:
    return model.space == "ee" and cpu_kernel.switched_on(CPU_GUIDED_SELECT, "CPU_GUIDED_SELECT")


def _regions_wanted(model: TrajectoryModel) -> bool:
    if REGIONS is False or _regions_failed or not regions_available() or _guided_select_on(model):
        return False  # with the compiled selection, the tick's scoring is one call already
    return bool(REGIONS) or model.space == "ee"


def _warn_no_regions(error: Exception) -> None:
    first_line = str(error).strip().splitlines()[0][:200]
    message = f"the streaming tick does not compile with its one-kernel region ({first_line}); it runs without"
    warnings.warn(message + " (slower per tick)", stacklevel=5)  # at the caller of stream_step or the stepper


def _observation(observed, d: int):
    """``observed`` (d,) checked, and whether it was given (as arrays for the compiled step)."""
    if observed is None:
        return _zeros(d), _flag(False)
    observed = jnp.asarray(observed, jnp.float32)
    if observed.shape != (d,):
        raise ValueError(f"observed must have shape ({d},), got {observed.shape}")
    if not isinstance(observed, jax.core.Tracer) and not np.isfinite(np.asarray(observed)).all():
        raise ValueError(f"observed must be finite, got {np.asarray(observed).tolist()}")
    return observed, _flag(True)


@functools.cache
def _zeros(d: int) -> Array:
    with jax.ensure_compile_time_eval():  # a concrete array even if first called under a trace
        return jnp.zeros(d, jnp.float32)


@functools.cache
def _flag(value: bool) -> Array:
    with jax.ensure_compile_time_eval():
        return jnp.asarray(value)


def _step(model, state: StreamState, cons: Constraints, observed, use_observed, kinematics, weights=None, *,
          donated: bool = False, regions: bool = False):  # fmt: skip
    """One tick; ``weights``: the decoder packed for the compiled CPU step, or None (packed here);
    ``regions``: the candidates' scoring as one kernel (``decode.regions``, CPU only).

    Past the last sample the state is kept. Where the compiled step runs on a donated state,
    by the step's own "no step" position and a select of each small array: under a conditional
    XLA copied the cache twice per tick (beam 25 with obstacles 4-5 % faster without it,
    measured). On a state that is not donated that form was no faster (up to 23 % slower:
    benchmarks/RESULTS.md, session 21), so there the conditional stays."""
    norm = model.normalizer
    horizon = capacity(state.cache)  # capacity = horizon
    done = state.step >= horizon - 1  # past the last sample: keep the state, return the goal
    if state.kernel and donated:
        new, setpoint = _advance_stream(
            model, state, cons, observed, use_observed, kinematics, horizon, weights, done, regions
        )
        keep = lambda old, new: jnp.where(done, old, new)  # noqa: E731
        # the cache is the step's own (kept by it when done): selecting it from itself folds away
        kept = jax.tree.map(keep, eqx.tree_at(lambda s: s.cache, state, new.cache), new)
        return kept, keep(norm.decode(state.goal), setpoint)
    # one conditional rather than a select of every state array (fewer ops per control tick)
    return jax.lax.cond(
        done,
        lambda: (state, norm.decode(state.goal)),
        lambda: _advance_stream(
            model, state, cons, observed, use_observed, kinematics, horizon, weights, regions=regions
        ),
    )


def _advance_stream(model, state: StreamState, cons: Constraints, observed, use_observed, kinematics, horizon: int,
                    weights=None, skip=None, regions: bool = False):  # fmt: skip
    norm, decoder = model.normalizer, model.cvae.decoder
    token = jnp.where(use_observed, norm.encode(observed), state.pending)
    cache = state.cache
    if state.kernel:  # the compiled CPU step, which reads its dims off the input-major form
        decoder = input_major(decoder)
        cache = cache._replace(weights=pack_decoder(decoder) if weights is None else weights)
    cache, mean, std = decode_beams(decoder, cache, token[None], skip=skip)  # one history: one "beam"
    choose = functools.partial(_best_candidate, model, kinematics, horizon)
    small = (state.previous, state.score, state.step, state.draws, state.goal, state.temperature, state.feasible)
    if regions:
        x, score, feasible, setpoint = one_kernel(choose, mean[0], std[0], token, small, cons)
    else:
        x, score, feasible, setpoint = choose(mean[0], std[0], token, small, cons)
    new = dataclasses.replace(state, cache=cache._replace(weights=None), pending=x, previous=token, score=score,
                              step=state.step + 1, feasible=feasible)  # fmt: skip
    return new, setpoint


def _best_candidate(model, kinematics, horizon: int, mean, std, token, small, cons: Constraints):
    """The tick's ``beams`` candidates of sample ``step`` from the predictive ``mean``/``std`` (d,)
    after ``token``, scored as beam search scores them; the best one (normalised), its total
    score, whether the history is still feasible, and the setpoint (physical)."""
    previous, score, j, draws, goal, temperature, feasible = small  # j: 0-based index of the sample
    norm = model.normalizer
    if _guided_select_on(model):  # kinematics is None: an end-effector model
        top, _, best, _, beam_ok = cpu_kernel.guided_select(
            draws[:, None], mean[None], std[None], token[None], previous[None], score[None], temperature, j, goal,
            norm, cons, horizon=horizon, lookahead=OBSTACLE_LOOKAHEAD, widen=EXPLORE_NEAR_OBSTACLES,
            near=1 + NEAR_MARGIN, grow=1 + SEARCH_MARGIN, tolerance=VIA_TOLERANCE, k=1,
        )  # fmt: skip
        return best[0], top[0], feasible & beam_ok[0], norm.decode(best[0])
    ncons = _normalised(cons, norm.mean, norm.scale)
    u = draws[jnp.minimum(j - 1, draws.shape[0] - 1)][None]  # (1 beam, R candidates, d)
    cand, ok, _, total = score_draws(
        u, mean[None], std[None], token[None], previous[None], score[None], j, ncons, cons, norm, temperature,
        kinematics, goal=goal, horizon=horizon,
    )  # fmt: skip
    best = jnp.argmax(total[0])
    x = cand[0, best]
    return x, total[0, best], feasible & ok[0, best], norm.decode(x)


def _step_of_leaves(treedef, leaves, *args, regions: bool = False):
    """:func:`_step` of the model ``jax.tree.unflatten(treedef, leaves)``."""
    return _step(jax.tree.unflatten(treedef, leaves), *args, regions=regions)


_step_jit = jax.jit(_step_of_leaves, static_argnums=(0,), static_argnames=("regions",))
# A concrete model's leaves and structure, kept for the last few models stepped (an immutable
# pytree: the same object, the same leaves), so that stream_step does not flatten its ~100
# Equinox modules on every tick; keyed by id, dropped with the model (a weak reference). Beam 25
# with 3 spheres at width 64: 218-406 against 450-878 us per tick on this CPU, in alternating
# processes (benchmarks/RESULTS.md, session 25).
_flat_models = KeptWhileAlive(4)


def _flat_model(model: TrajectoryModel) -> tuple:
    """(treedef, leaves) of ``model`` without its encoders (which a tick does not read), kept
    while the model lives where its leaves are concrete."""

    # the tick reads the decoder and the normaliser alone: the encoders' ~70 arrays stay out of
    # the program's arguments (each costs its dispatch)
    def ticking(model):
        return eqx.tree_at(lambda m: (m.cvae.posterior_net, m.cvae.prior_net), model, (None, None))

    return _flat_models.flattened(model, ticking)
