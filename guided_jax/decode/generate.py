"""``generate``: one guided trajectory from start to goal (sampling, beam search or constrained beam search).

The latent comes from the prior ``p(z | x_1, x_T)`` or from the posterior of a demonstration;
the decoder then runs KV-cached in one ``lax.scan``. At each step the predictive Gaussian is
multiplied by the next via point's Gaussian (paper §II-E: Brownian bridge or Gaussian
likelihood) and truncated to the intersection of the position, velocity and acceleration
bounds (narrowed to keep the goal reachable under the latter two), then sampled exactly.
Everything is in normalised units inside, physical outside.
"""

from __future__ import annotations

import dataclasses
import functools
import weakref
from collections.abc import Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, PRNGKeyArray

from guided_jax.decode import threefry
from guided_jax.decode.cache import decode_step, init_cache
from guided_jax.decode.constraints import (
    Box,
    Constraints,
    _is_concrete,
    as_constraints,
    kinds_present,
    known_kind,
    nearest_on_segment,
)
from guided_jax.decode.kept import KeptWhileAlive
from guided_jax.decode.truncated import Truncation, truncated_quantile, truncation, uniform
from guided_jax.model.attention import input_major
from guided_jax.model.trained import TrajectoryModel
from guided_jax.train.losses import gaussian_nll


class Satisfaction(NamedTuple):
    """Per-constraint flags and the worst violation (physical units; 0 when satisfied)."""

    position: Bool[Array, ""]
    velocity: Bool[Array, ""]
    acceleration: Bool[Array, ""]
    via: Bool[Array, ""]
    obstacles: Bool[Array, ""]  # the end effector's path (samples and the segments between) stays outside every sphere
    feasible: Bool[Array, ""]  # False if some step's bounds had an empty intersection
    worst_position: Float[Array, ""]
    worst_velocity: Float[Array, ""]
    worst_acceleration: Float[Array, ""]
    worst_via: Float[Array, ""]
    worst_obstacle: Float[Array, ""]  # deepest penetration of a sphere by a segment of the path (m)


class GenerateResult(NamedTuple):
    trajectory: Float[Array, "T d"]  # physical units, start and goal included
    log_prob: Float[Array, ""]  # log p of the generated samples under the model's predictive
    satisfied: Satisfaction


def _normalised(cons: Constraints, mean, scale) -> Constraints:
    via = cons.via
    return Constraints(
        position=Box((cons.position.lower - mean) / scale, (cons.position.upper - mean) / scale),
        velocity=Box(cons.velocity.lower / scale, cons.velocity.upper / scale),
        acceleration=Box(cons.acceleration.lower / scale, cons.acceleration.upper / scale),
        via=eqx.tree_at(lambda v: v.position, via, (via.position - mean) / scale),
        obstacles=cons.obstacles,
        known=cons.known,
    )


def _via_factor(cons: Constraints, scale, j, x_t):
    """Mean and variance (d,) of the next via point's Gaussian on sample j; var inf if none."""
    via = cons.via
    upcoming = via.active & (via.time >= j)
    index = jnp.argmin(jnp.where(upcoming, via.time, jnp.iinfo(jnp.int32).max))
    s, target = via.time[index], via.position[index]
    sigma2 = jnp.square(via.sigma[index] / scale)
    remaining = (s - j).astype(jnp.float32)  # steps after j until the via time
    if via.method == "bridge":  # N(x_j | x_t + (x_s - x_t) / (s - t), sigma² (s - t - 1) / (s - t)), t = j - 1
        mean = x_t + (target - x_t) / (remaining + 1.0)
        var = sigma2 * remaining / (remaining + 1.0)
    else:  # N(x_s | x_j, (s - j) sigma²)
        mean, var = target, sigma2 * remaining
    return mean, jnp.where(upcoming.any(), var, jnp.inf)


class Guided(NamedTuple):
    """The guided predictive of one step, per dimension (d,) (normalised units): the
    via-point product ``mean``/``std`` (std 0: the via point itself), the bounds' interval,
    and whether it was non-empty (scalar)."""

    mean: Float[Array, " d"]
    std: Float[Array, " d"]
    lower: Float[Array, " d"]
    upper: Float[Array, " d"]
    feasible: Bool[Array, ""]


def _goal_reach(x_t, goal, remaining, velocity: Box, acceleration: Box, horizon: int,
                bounded: bool | None = None) -> tuple[Array, Array]:  # fmt: skip
    """The interval of x_j (d,) from which ``goal`` stays reachable ``remaining`` (r) steps later
    under the velocity and acceleration bounds (any final velocity): :func:`_goal_reach_lines`,
    skipped (one ``lax.cond``) when every bound is infinite and the interval is (-inf, inf)
    (beam-25 ``generate`` with obstacles and no bounds ~9 % faster on CPU: benchmarks/RESULTS.md);
    ``bounded``: whether a velocity or acceleration bound is finite, where known (no ``cond``)."""
    ends = jnp.stack([velocity.lower, velocity.upper, acceleration.lower, acceleration.upper])
    lines = lambda: _goal_reach_lines(x_t, goal, remaining, velocity, acceleration, horizon)  # noqa: E731
    unbounded = lambda: (jnp.full_like(x_t, -jnp.inf), jnp.full_like(x_t, jnp.inf))  # noqa: E731
    return _when(bounded, jnp.isfinite(ends).any(), lines, unbounded)


def _when(known: bool | None, condition, then, otherwise):
    """``then()`` if ``condition``, else ``otherwise()``: decided now where ``known`` (the
    program knows the constraints' kinds: ``known_kind``), else by one ``lax.cond``."""
    if known is not None:
        return then() if known else otherwise()
    return jax.lax.cond(condition, then, otherwise)


def _goal_reach_lines(x_t, goal, remaining, velocity: Box, acceleration: Box, horizon: int) -> tuple[Array, Array]:
    """:func:`_goal_reach` from the lines of every k = 0 .. horizon - 1 (those k <= r count).

    From velocity u = x_j - x_t, the farthest end point in +direction takes every later step at
    min(u + l a, v) (a, v: the upper bounds): a concave, increasing function of u, equal to the
    minimum over k = 0..r of x_t + (1 + k) u + a k (k + 1) / 2 + (r - k) v (k uncapped steps). It
    reaches the goal iff u >= the largest of the k lines' roots; the lower side is the mirror
    image. Exact for lower <= 0 <= upper bounds; unbounded without velocity and acceleration bounds.
    """
    r = jnp.maximum(remaining, 1).astype(x_t.dtype)
    k = jnp.arange(horizon, dtype=x_t.dtype)[:, None]  # (H, 1); only k <= r count
    gap = goal - x_t

    def root(a, v):  # (H, d): u at which line k meets the goal
        ramp = jnp.where(k == 0, 0.0, a * (0.5 * k * (k + 1)))  # 0 * inf is 0 here, not NaN
        cruise = jnp.where(k == r, 0.0, v * (r - k))
        return (gap - ramp - cruise) / (1 + k)

    valid = k <= r
    low = jnp.where(valid, root(acceleration.upper, velocity.upper), -jnp.inf).max(0)
    high = jnp.where(valid, root(acceleration.lower, velocity.lower), jnp.inf).min(0)
    return x_t + low, x_t + high


def _guided(mean, std, x_t, x_prev, j, cons: Constraints, scale, temperature, goal, horizon) -> Guided:
    """The guided predictive of sample x_j from the model's ``mean``/``std`` (d,); ``goal`` is
    x_{horizon-1}, which must stay reachable under the velocity and acceleration bounds
    (``_goal_reach``); ``horizon`` is a Python int."""
    std = std * temperature
    if known_kind(cons, "via") is False:  # the program knows there is no via point: no product
        post_mean, post_std = mean, std
    else:
        via_mean, via_var = _via_factor(cons, scale, j, x_t)
        exact, none = via_var == 0.0, jnp.isinf(via_var)  # none: no via point ahead
        precision = 1.0 / jnp.square(std) + jnp.where(none, 0.0, 1.0 / jnp.where(exact, 1.0, via_var))
        post_mean = (mean / jnp.square(std) + jnp.where(none | exact, 0.0, via_mean / via_var)) / precision
        # without a via point ahead, the predictive itself rather than its product's rounding
        post_mean = jnp.where(exact, via_mean, jnp.where(none, mean, post_mean))
        post_std = jnp.where(exact, 0.0, jnp.where(none, std, jax.lax.rsqrt(precision)))
    if known_kind(cons, "bounds") is False:  # every interval open, and no reach lines without motion bounds
        infinite = jnp.full_like(mean, jnp.inf)
        return Guided(post_mean, post_std, -infinite, infinite, jnp.asarray(True))
    lower = jnp.maximum(
        cons.position.lower, jnp.maximum(x_t + cons.velocity.lower, 2 * x_t - x_prev + cons.acceleration.lower)
    )
    upper = jnp.minimum(
        cons.position.upper, jnp.minimum(x_t + cons.velocity.upper, 2 * x_t - x_prev + cons.acceleration.upper)
    )
    # An interval narrowed to a point (braking at full deceleration, say) may cross by float32
    # rounding: within the tolerance of the satisfaction check it still counts as one point.
    slack = VIA_TOLERANCE / scale
    feasible = (lower <= upper + slack).all()
    compromise = 0.5 * (lower + upper)  # empty interval: the middle of the two violated bounds
    lower, upper = jnp.where(lower <= upper, lower, compromise), jnp.where(lower <= upper, upper, compromise)
    # Keep the goal reachable inside this step's bounds; if it no longer is (bounds tightened
    # mid-motion, say), the bounds win and the step goes as far towards the goal as they allow.
    reach_lower, reach_upper = _goal_reach(x_t, goal, horizon - 1 - j, cons.velocity, cons.acceleration, horizon,
                                           known_kind(cons, "motion bounds"))  # fmt: skip
    feasible &= ((reach_lower <= upper + slack) & (reach_upper >= lower - slack)).all()
    lower, upper = jnp.clip(reach_lower, lower, upper), jnp.clip(reach_upper, lower, upper)
    return Guided(post_mean, post_std, lower, upper, feasible)


def _guided_draw(u: Float[Array, "... d"], g: Guided, unbounded: bool = False) -> Float[Array, "... d"]:
    """Samples of the guided predictive ``g`` ((d,) fields, or any shape broadcasting with
    ``u``) from uniform draws ``u`` (``truncated.uniform``): one array, no vmap needed;
    ``unbounded``: known to have no bound (its intervals all open)."""
    return _guided_quantile(u, g, _guided_truncation(g), unbounded)


def _guided_truncation(g: Guided) -> Truncation:
    """The standardised interval of ``g`` (per element of its fields' shape)."""
    safe_std = jnp.where(g.std > 0, g.std, 1.0)
    return truncation((g.lower - g.mean) / safe_std, (g.upper - g.mean) / safe_std)


def _guided_quantile(
    u: Float[Array, "... d"], g: Guided, t: Truncation, unbounded: bool = False
) -> Float[Array, "... d"]:
    """:func:`_guided_draw` at ``u`` given ``t = _guided_truncation(g)`` (broadcasting: draws
    from few predictives share their intervals' work); ``unbounded``: every interval known to be
    (-inf, inf), where the clips and the point-interval test change nothing and are left out."""
    safe_std = jnp.where(g.std > 0, g.std, 1.0)
    q = truncated_quantile(u, t, open_=unbounded)
    if unbounded:
        return jnp.where(g.std > 0, g.mean + safe_std * q, g.mean)
    x = jnp.where(g.std > 0, g.mean + safe_std * q, jnp.clip(g.mean, g.lower, g.upper))
    return jnp.where(g.lower == g.upper, g.lower, x)


def _end_effector(traj, kinematics):
    """(T, 3) end-effector path: the trajectory itself (ee models) or fk of its joints."""
    if kinematics is None:
        return traj
    return jax.vmap(kinematics)(traj)


VIA_TOLERANCE = 1e-5  # physical units; plus 1e-6 relative, for the float32 round trip of the normalisation


def _via_reached(position, target, tolerance: float = VIA_TOLERANCE):
    """Whether ``position`` (..., d) meets the via point ``target`` (..., d) (max-norm, physical)."""
    error = jnp.abs(position - target).max(-1)
    return error <= tolerance + 1e-6 * jnp.abs(target).max(-1)


def _satisfaction(traj, cons: Constraints, kinematics=None, tolerance: float = VIA_TOLERANCE) -> Satisfaction:
    def excess(values, box):
        return jnp.maximum(jnp.maximum(box.lower - values, values - box.upper), 0.0).max()

    velocity = jnp.diff(traj, axis=0)
    accel = jnp.diff(traj, n=2, axis=0)
    via = cons.via
    via_error = jnp.where(via.active, jnp.abs(traj[via.time] - via.position).max(-1), 0.0).max(initial=0.0)
    via_ok = (~via.active | _via_reached(traj[via.time], via.position, tolerance)).all()
    worst = [excess(traj, cons.position), excess(velocity, cons.velocity), excess(accel, cons.acceleration), via_error]
    ok = [w <= tolerance for w in worst[:3]] + [via_ok]
    obs = cons.obstacles
    ee = _end_effector(traj, kinematics)  # (T, 3); every step's segment ee[t] -> ee[t + 1] is checked
    nearest = nearest_on_segment(ee[:-1, None], ee[1:, None], obs.center[None])  # (T - 1, O, 3)
    distance = jnp.linalg.norm(nearest - obs.center[None], axis=-1)  # (T - 1, O)
    depth = jnp.where(obs.active[None], obs.radius[None] - distance, 0.0).max(initial=0.0)
    depth = jnp.maximum(depth, 0.0)
    return Satisfaction(*ok, depth <= 0.0, jnp.asarray(True), *worst, depth)


@functools.partial(jax.jit, static_argnames=("horizon", "use_demo"))
def latent(model: TrajectoryModel, start, goal, key, demo, horizon: int, use_demo: bool):
    """z (K, m): a prior sample for (start, goal, horizon), or the posterior mean of ``demo``."""
    norm, cvae = model.normalizer, model.cvae
    if use_demo:
        return cvae.posterior(norm.encode(demo))[0]
    mean, std = cvae.prior(norm.encode(start), norm.encode(goal), horizon)
    return mean + std * threefry.normal(key, mean.shape)


@functools.partial(jax.jit, static_argnames=("horizon",))
def plain_generate(model: TrajectoryModel, start, goal, cons: Constraints, key, z, temperature, horizon: int):
    """Guided sampling without search (the reference beam search of width 1 must equal)."""
    norm, cvae = model.normalizer, model.cvae
    s, g = norm.encode(start), norm.encode(goal)
    ncons = _normalised(cons, norm.mean, norm.scale)
    decoder = input_major(cvae.decoder)
    cache, mean, std = init_cache(decoder, z, s, g, horizon, horizon)

    def step(carry, inputs):
        cache, mean, std, x_t, x_prev = carry
        j, u = inputs
        guided = _guided(mean, std, x_t, x_prev, j, ncons, norm.scale, temperature, g, horizon)
        x, feasible = _guided_draw(u, guided), guided.feasible
        logp = -gaussian_nll(x, mean, std).sum()
        cache, next_mean, next_std = decode_step(decoder, cache, x)
        return (cache, next_mean, next_std, x, x_t), (x, logp, feasible)

    steps = jnp.arange(1, horizon - 1)
    draws = jax.vmap(lambda k: uniform(k, s.shape))(threefry.split(key, horizon - 2))  # (T-2, d)
    _, (body, logps, feasible) = jax.lax.scan(step, (cache, mean, std, s, s), (steps, draws))
    traj = norm.decode(jnp.concatenate([s[None], body, g[None]]))
    sat = _satisfaction(traj, cons)._replace(feasible=feasible.all())  # (ee-space check only)
    # the log-density of physical samples includes the Jacobian of the normalisation
    logp = logps.sum() - (horizon - 2) * jnp.log(norm.scale).sum()
    return GenerateResult(traj, logp, sat)


SEARCHES = ("beam", "cbs")


STATIC = ("horizon", "beams", "search", "use_demo", "kinds")


def _generate_program(model, start, goal, cons, key, demo, temperature, joint_range, kinematics, weights=None, *,
                      horizon: int, beams: int, search: str, use_demo: bool,
                      kinds: frozenset | None = None) -> GenerateResult:  # fmt: skip
    """What :func:`generate` compiles (:class:`Generator` too, with the model as constants);
    ``weights``: the decoder packed for the compiled CPU step, or None (packed in the program);
    ``kinds``: which kinds of constraint the calls have (``constraints.kinds_present``), so that
    the steps decide without a run-time ``cond`` (one program per set of kinds), or None."""
    from guided_jax.decode.beam import beam_generate
    from guided_jax.decode.cbs import cbs_generate

    if kinds is not None:
        cons = dataclasses.replace(cons, known=kinds)
    if joint_range is not None:
        cons = _within(cons, *joint_range)
    k_z, k_steps = threefry.split(key, 2)
    z = latent(model, start, goal, k_z, demo, horizon, use_demo)
    run = beam_generate if search == "beam" else cbs_generate
    return run(model, start, goal, cons, k_steps, z, temperature, kinematics, horizon, beams, weights)


def _generate_of_leaves(treedef, leaves, *args, **static) -> GenerateResult:
    """:func:`_generate_program` of the model ``jax.tree.unflatten(treedef, leaves)``."""
    return _generate_program(jax.tree.unflatten(treedef, leaves), *args, **static)


# The one compiled program behind generate() (one per model structure and static arguments; new
# start, goal, constraint values and keys reuse it). It takes the model as (structure, arrays):
# see _flat_model. Traces counted: eqx.debug.get_num_traces(_generate.__wrapped__)
_generate = jax.jit(eqx.debug.assert_max_traces(_generate_of_leaves, max_traces=None), static_argnums=(0,),
                    static_argnames=STATIC)  # fmt: skip

# A concrete model's structure and arrays as generate() passes them, kept for the last few models
# (an immutable pytree: the same object, the same arrays) while they live: flattening the model's
# ~100 Equinox modules cost ~150 us per call on this CPU, and the weights' transposes in every
# call's program ~100 us more (benchmarks/RESULTS.md, session 28).
_flat_models = KeptWhileAlive(4)


def _flat_model(model: TrajectoryModel, use_demo: bool) -> tuple:
    """(treedef, leaves) of ``model`` for :func:`_generate`: its dense layers input-major (their
    weights transposed once, here), without the posterior encoder unless ``use_demo`` (fewer
    arrays to pass); kept while the model lives where its leaves are concrete."""

    def prepare(model):
        used = model if use_demo else eqx.tree_at(lambda m: m.cvae.posterior_net, model, None)
        return input_major(used)

    return _flat_models.flattened(model, prepare, use_demo)


def generate(
    model: TrajectoryModel,
    start: Float[Array, " d"],
    goal: Float[Array, " d"],
    constraints: Constraints | Sequence | None = None,
    *,
    key: PRNGKeyArray,
    demo: Float[Array, "T d"] | None = None,
    beam_size: int = 1,
    search: str = "beam",
    temperature: float = 1.0,
    horizon: int = 64,
    joint_limits: bool = True,
) -> GenerateResult:
    """One trajectory of ``horizon`` samples from ``start`` to ``goal`` (physical units).

    ``constraints``: a :class:`Constraints` value, or a list of items (``PositionBounds``,
    ``VelocityBounds``, ``AccelerationBounds``, ``ViaPoint``, ``SphereObstacles``) combined by
    :meth:`Constraints.combine`. ``demo`` (T, d): imitate a demonstration (latent from its
    posterior, mean) instead of sampling the prior. ``search="beam"`` with ``beam_size`` S > 1
    is beam search scoring obstacles (on the end effector, through the robot's fk for
    joint-space models); ``search="cbs"`` is constrained beam search with banks for via points
    (``decode/cbs.py``). For joint-space models the robot's joint range is an implicit position
    bound unless ``joint_limits=False``. ``jax.vmap`` over start, goal, constraints (a stack of
    ``Constraints`` values of one shape) and key; one compiled program serves every call of
    the same shapes and static arguments and, for concrete constraints, the same kinds of
    constraint present (finite bounds, velocity or acceleration ones, spheres: the steps then
    skip what is absent without run-time checks; a vmapped stack is one program). On a CPU
    with XLA on one thread, ``jax.lax.map`` over problems ran beam search 1.46x faster than
    ``jax.vmap`` (benchmarks/RESULTS.md).
    """
    args, static = _arguments(model, start, goal, constraints, key, demo, beam_size, search, temperature, horizon,
                              joint_limits)  # fmt: skip
    return _generate(*_flat_model(model, static["use_demo"]), *args, _packed_weights(model), **static)


class Generator:
    """:func:`generate` for one model, for many calls from Python: ``gen = Generator(model)``,
    then ``gen(start, goal, constraints, key=key, beam_size=25)`` with generate's arguments.

    The same trajectories (to float32 rounding), a little faster per call: the model is compiled
    into the program as constants, so a call passes none of its arrays. Since generate() keeps a
    model's flattened arrays (session 28) the gap is small: on this CPU at width 64, beam 1 took
    1.26 against 1.33-1.41 ms, beam 25 7.47-7.53 against 7.57-7.58 ms (session 18, before: 4.62
    against 6.57 ms at beam 1; benchmarks/RESULTS.md). Arguments
    are checked as by ``generate``; ``jax.vmap`` over a call works as over ``generate``. One
    compilation per generator, argument shapes and static arguments; the model must be concrete.
    """

    def __init__(self, model: TrajectoryModel):
        if any(isinstance(a, jax.core.Tracer) for a in jax.tree.leaves(model)):
            raise ValueError("Generator needs a concrete model; under a trace call generate instead")
        self.model = model
        self._program = jax.jit(functools.partial(_generate_program, model), static_argnames=STATIC)

    def __call__(self, start, goal, constraints=None, *, key, demo=None, beam_size: int = 1, search: str = "beam",
                 temperature: float = 1.0, horizon: int = 64, joint_limits: bool = True) -> GenerateResult:  # fmt: skip
        args, static = _arguments(self.model, start, goal, constraints, key, demo, beam_size, search, temperature,
                                  horizon, joint_limits)  # fmt: skip
        return self._program(*args, **static)


def _packed_weights(model: TrajectoryModel):
    """The decoder packed once for the compiled CPU step where it runs (not on every call:
    ~0.3-0.4 ms of a ~10 ms beam-25 call at width 64), or None."""
    from guided_jax.decode import cache, cpu_kernel

    return cpu_kernel.packed_weights(model.cvae.decoder) if cache._cpu_kernel() else None


def _arguments(model, start, goal, constraints, key, demo, beam_size, search, temperature, horizon, joint_limits):
    """:func:`generate`'s arguments checked and made ready for the compiled program: the
    positional arrays after the model, and the static arguments."""
    d = model.config.data_dim
    if isinstance(beam_size, bool) or not isinstance(beam_size, int) or beam_size < 1:
        raise ValueError(f"beam_size must be a positive integer, got {beam_size!r}")
    if search not in SEARCHES:
        raise ValueError(f"search must be one of {', '.join(SEARCHES)}; got {search!r}")
    if isinstance(horizon, bool) or not isinstance(horizon, int) or not 3 <= horizon <= model.config.max_horizon:
        raise ValueError(f"horizon must be an integer in 3 .. {model.config.max_horizon}, got {horizon!r}")
    start, goal = _point(start, d, "start", model.space), _point(goal, d, "goal", model.space)
    _check_temperature(temperature)
    _check_key(key)
    if not isinstance(joint_limits, bool):
        raise ValueError(f"joint_limits must be True or False, got {joint_limits!r}")
    constraints = _prepared_kept(constraints, d, horizon, None)  # the joint range: inside the program
    if search == "cbs" and _is_concrete(constraints.via.active) and not np.asarray(constraints.via.active).any():
        raise ValueError('search="cbs" needs at least one via point (constraints with a ViaPoint); use search="beam"')
    use_demo = demo is not None
    if use_demo:
        if jnp.shape(demo) != (horizon, d):
            raise ValueError(f"demo must have shape ({horizon}, {d}) (horizon, data_dim), got {jnp.shape(demo)}")
        if _is_concrete(demo) and not np.isfinite(np.asarray(demo)).all():
            raise ValueError("demo must be finite")
    demo = _no_demo(horizon, d) if demo is None else jnp.asarray(demo, jnp.float32)
    joint_range = _joint_range(model.robot, d) if model.space == "joint" and joint_limits else None
    kinematics = _robot_kinematics(model.robot) if model.space == "joint" else None
    kinds = _kinds(constraints)
    if kinds is not None and joint_range is not None:  # the joint range bounds every position
        kinds |= {"bounds"}
    static = dict(horizon=horizon, beams=beam_size, search=search, use_demo=use_demo, kinds=kinds)
    return (start, goal, constraints, key, demo, _scalar(temperature), joint_range, kinematics), static


def _prepared(constraints, d: int, horizon: int, robot: str | None) -> Constraints:
    """``constraints`` checked for the model (and within the joint range of ``robot``)."""
    cons = as_constraints(constraints, d, horizon)
    return cons if robot is None else _within_jit(cons, *_joint_range(robot, d))


# The last few ``Constraints`` values checked by generate and stream_step, while they live (immutable:
# the same object, the same checks), as StreamStepper keeps its last one: a control loop that passes
# the same value every tick checks it once (~35 us a tick on this CPU, session 25; generate's argument
# checks 189 -> 81 us, session 28).
_prepared_values = KeptWhileAlive(8)
_UNCHANGED = object()  # kept for a value that _prepared returned as it was


def _prepared_kept(constraints, d: int, horizon: int, robot: str | None) -> Constraints:
    """:func:`_prepared`, kept for a concrete ``Constraints`` value."""
    if not isinstance(constraints, Constraints):
        return _prepared(constraints, d, horizon, robot)
    kept = _prepared_values.get(constraints, d, horizon, robot)
    if kept is not None:
        return constraints if kept is _UNCHANGED else kept
    prepared = _prepared(constraints, d, horizon, robot)
    if _is_concrete(*jax.tree.leaves(constraints), *jax.tree.leaves(prepared)):  # never keep a tracer
        own = _UNCHANGED if prepared is constraints else prepared  # no strong reference to the value itself
        _prepared_values.put(constraints, own, d, horizon, robot)
    return prepared


_last_kinds: tuple | None = None  # (weak reference to a Constraints value, its kinds)


def _kinds(cons: Constraints) -> frozenset | None:
    """``kinds_present(cons)``, kept for the last value seen (immutable: the same object, the
    same kinds), so that calls reusing one value read its arrays once."""
    global _last_kinds
    last = _last_kinds
    if last is not None and last[0]() is cons:
        return last[1]
    kinds = kinds_present(cons)
    if kinds is not None:
        _last_kinds = (weakref.ref(cons), kinds)
    return kinds


# Per call, a new device array cost 0.24-0.39 ms each on this CPU (a beam-1 generate ~3 ms):
# the placeholder demo is made once per shape, and a concrete temperature passed as NumPy's.
@functools.cache
def _no_demo(horizon: int, d: int) -> Array:
    with jax.ensure_compile_time_eval():  # a concrete array even if first called under a trace
        return jnp.zeros((horizon, d), jnp.float32)


def _scalar(value):
    return jnp.float32(value) if isinstance(value, jax.core.Tracer) else np.float32(value)


def _point(value, d: int, name: str, space: str) -> Array:
    if jnp.shape(value) != (d,):
        raise ValueError(f"{name} must have shape ({d},) for this {space} model, got {jnp.shape(value)}")
    if _is_concrete(value) and not np.isfinite(np.asarray(value)).all():
        raise ValueError(f"{name} must be finite")
    if isinstance(value, jax.Array) and value.dtype == jnp.float32 and not value.weak_type:
        return value  # as it is: jnp.asarray would cost ~20 us per call on this CPU
    return jnp.asarray(value, jnp.float32)


def _check_temperature(temperature) -> None:
    if _is_concrete(temperature) and (jnp.shape(temperature) != () or not 0 < float(temperature) < np.inf):
        raise ValueError(f"temperature must be a positive finite scalar, got {temperature!r}")


def _check_key(key) -> None:
    typed = hasattr(key, "dtype") and jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
    raw = hasattr(key, "dtype") and key.dtype == jnp.uint32 and jnp.shape(key) == (2,)
    if not (typed and jnp.shape(key) == ()) and not raw:
        raise ValueError(f"key must be one PRNG key (jax.random.key(seed)), got {type(key).__name__} "
                         f"of shape {jnp.shape(key)}")  # fmt: skip


def _within(cons: Constraints, lower, upper) -> Constraints:
    """``cons`` with its position bounds intersected with ``[lower, upper]`` (d,) (traceable)."""
    box = Box(jnp.maximum(cons.position.lower, lower), jnp.minimum(cons.position.upper, upper))
    return eqx.tree_at(lambda c: c.position, cons, box)


_within_jit = jax.jit(_within)  # for callers outside jit: one dispatch (~50 µs) instead of ~350 µs eager


@functools.cache
def _joint_range(name: str, d: int) -> tuple[np.ndarray, np.ndarray]:
    """The joint range of robot ``name`` as (d,) lower and upper bounds; ±inf on padded dims."""
    from guided_jax.robots import load_robot

    try:
        robot = load_robot(name)
    except ValueError as err:
        raise ValueError(f"joint_limits: the robot {name!r} of this joint-space model cannot be loaded ({err}); "
                         "pass joint_limits=False to decode without its joint range") from err  # fmt: skip
    limits = robot.joint_range
    if len(limits) > d:
        raise ValueError(f"joint_limits: robot {name!r} has {len(limits)} joints, the model {d} dimensions")
    lower, upper = np.full(d, -np.inf, np.float32), np.full(d, np.inf, np.float32)
    lower[: len(limits)], upper[: len(limits)] = limits[:, 0], limits[:, 1]
    return lower, upper


@functools.cache
def _robot_kinematics(name: str):
    from guided_jax.robots import load_robot

    return load_robot(name).kinematics
