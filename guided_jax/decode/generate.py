"""``generate``: one guided trajectory from start to goal (beam width 1; beam search follows).

The latent comes from the prior ``p(z | x_1, x_T)`` or from the posterior of a demonstration;
the decoder then runs KV-cached in one ``lax.scan``. At each step the predictive Gaussian is
multiplied by the next via point's Gaussian (paper §II-E: Brownian bridge or Gaussian
likelihood) and truncated to the intersection of the position, velocity and acceleration
bounds, then sampled exactly. Everything is in normalised units inside, physical outside.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, PRNGKeyArray

from guided_jax.decode.cache import decode_step, init_cache
from guided_jax.decode.constraints import Box, Constraints
from guided_jax.decode.truncated import truncated_normal
from guided_jax.model.trained import TrajectoryModel
from guided_jax.train.losses import gaussian_nll


class Satisfaction(NamedTuple):
    """Per-constraint flags and the worst violation (physical units; 0 when satisfied)."""

    position: Bool[Array, ""]
    velocity: Bool[Array, ""]
    acceleration: Bool[Array, ""]
    via: Bool[Array, ""]
    obstacles: Bool[Array, ""]  # the end effector stays outside every sphere
    feasible: Bool[Array, ""]  # False if some step's bounds had an empty intersection
    worst_position: Float[Array, ""]
    worst_velocity: Float[Array, ""]
    worst_acceleration: Float[Array, ""]
    worst_via: Float[Array, ""]
    worst_obstacle: Float[Array, ""]  # deepest penetration of a sphere (m)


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


def _guided_sample(key, mean, std, x_t, x_prev, j, cons: Constraints, scale, temperature):
    """One guided sample x_j (normalised), whether its bounds were feasible."""
    std = std * temperature
    via_mean, via_var = _via_factor(cons, scale, j, x_t)
    exact = via_var == 0.0
    precision = 1.0 / jnp.square(std) + jnp.where(jnp.isinf(via_var), 0.0, 1.0 / jnp.where(exact, 1.0, via_var))
    post_mean = (mean / jnp.square(std) + jnp.where(jnp.isinf(via_var) | exact, 0.0, via_mean / via_var)) / precision
    post_mean = jnp.where(exact, via_mean, post_mean)
    post_std = jnp.where(exact, 0.0, jax.lax.rsqrt(precision))
    lower = jnp.maximum(
        cons.position.lower, jnp.maximum(x_t + cons.velocity.lower, 2 * x_t - x_prev + cons.acceleration.lower)
    )
    upper = jnp.minimum(
        cons.position.upper, jnp.minimum(x_t + cons.velocity.upper, 2 * x_t - x_prev + cons.acceleration.upper)
    )
    feasible = (lower <= upper).all()
    compromise = 0.5 * (lower + upper)  # empty interval: the middle of the two violated bounds
    lower, upper = jnp.where(lower <= upper, lower, compromise), jnp.where(lower <= upper, upper, compromise)
    safe_std = jnp.where(post_std > 0, post_std, 1.0)
    sampled = truncated_normal(key, post_mean, safe_std, lower, upper)
    x = jnp.where(post_std > 0, sampled, jnp.clip(post_mean, lower, upper))
    x = jnp.where(lower == upper, lower, x)
    return x, feasible


def _end_effector(traj, kinematics):
    """(T, 3) end-effector path: the trajectory itself (ee models) or fk of its joints."""
    if kinematics is None:
        return traj
    return jax.vmap(kinematics)(traj)


def _satisfaction(traj, cons: Constraints, kinematics=None, tolerance: float = 1e-5) -> Satisfaction:
    def excess(values, box):
        return jnp.maximum(jnp.maximum(box.lower - values, values - box.upper), 0.0).max()

    velocity = jnp.diff(traj, axis=0)
    accel = jnp.diff(traj, n=2, axis=0)
    via = cons.via
    via_error = jnp.where(via.active, jnp.abs(traj[via.time] - via.position).max(-1), 0.0).max(initial=0.0)
    worst = [excess(traj, cons.position), excess(velocity, cons.velocity), excess(accel, cons.acceleration), via_error]
    ok = [w <= tolerance for w in worst[:3]] + [via_error <= tolerance + 1e-6 * jnp.abs(via.position).max(initial=0.0)]
    obs = cons.obstacles
    ee = _end_effector(traj, kinematics)
    distance = jnp.linalg.norm(ee[:, None, :] - obs.center[None], axis=-1)  # (T, O)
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
    return mean + std * jax.random.normal(key, mean.shape)


@functools.partial(jax.jit, static_argnames=("horizon",))
def plain_generate(model: TrajectoryModel, start, goal, cons: Constraints, key, z, temperature, horizon: int):
    """Guided sampling without search (the reference beam search of width 1 must equal)."""
    norm, cvae = model.normalizer, model.cvae
    s, g = norm.encode(start), norm.encode(goal)
    ncons = _normalised(cons, norm.mean, norm.scale)
    cache, mean, std = init_cache(cvae.decoder, z, s, g, horizon, horizon)

    def step(carry, inputs):
        cache, mean, std, x_t, x_prev = carry
        j, k = inputs
        x, feasible = _guided_sample(k, mean, std, x_t, x_prev, j, ncons, norm.scale, temperature)
        logp = -gaussian_nll(x, mean, std).sum()
        cache, next_mean, next_std = decode_step(cvae.decoder, cache, x)
        return (cache, next_mean, next_std, x, x_t), (x, logp, feasible)

    steps = jnp.arange(1, horizon - 1)
    keys = jax.random.split(key, horizon - 2)
    _, (body, logps, feasible) = jax.lax.scan(step, (cache, mean, std, s, s), (steps, keys))
    traj = norm.decode(jnp.concatenate([s[None], body, g[None]]))
    sat = _satisfaction(traj, cons)._replace(feasible=feasible.all())  # (ee-space check only)
    # the log-density of physical samples includes the Jacobian of the normalisation
    logp = logps.sum() - (horizon - 2) * jnp.log(norm.scale).sum()
    return GenerateResult(traj, logp, sat)


def generate(
    model: TrajectoryModel,
    start: Float[Array, " d"],
    goal: Float[Array, " d"],
    constraints: Constraints | None = None,
    *,
    key: PRNGKeyArray,
    demo: Float[Array, "T d"] | None = None,
    beam_size: int = 1,
    temperature: float = 1.0,
    horizon: int = 64,
) -> GenerateResult:
    """One trajectory of ``horizon`` samples from ``start`` to ``goal`` (physical units).

    ``demo`` (T, d): imitate a demonstration (latent from its posterior, mean) instead of
    sampling the prior. Bounds, via points and obstacles come from ``constraints``; with
    ``beam_size`` > 1 beam search scores obstacles (on the end effector, through the robot's
    fk for joint-space models). ``jax.vmap`` over start, goal, constraints and key.
    """
    from guided_jax.decode.beam import beam_generate

    if not isinstance(beam_size, int) or beam_size < 1:
        raise ValueError(f"beam_size must be a positive integer, got {beam_size!r}")
    d = model.config.data_dim
    if not isinstance(horizon, int) or not 3 <= horizon <= model.config.max_horizon:
        raise ValueError(f"horizon must be an integer in 3 .. {model.config.max_horizon}, got {horizon!r}")
    for name, value in (("start", start), ("goal", goal)):
        if jnp.shape(value) != (d,):
            raise ValueError(f"{name} must have shape ({d},) for this {model.space} model, got {jnp.shape(value)}")
        if not isinstance(value, jax.core.Tracer) and not np.isfinite(np.asarray(value)).all():
            raise ValueError(f"{name} must be finite")
    if not temperature > 0:
        raise ValueError(f"temperature must be positive, got {temperature}")
    constraints = constraints if constraints is not None else Constraints.create(d)
    if constraints.position.lower.shape != (d,):
        raise ValueError(f"constraints are for {constraints.position.lower.shape[-1]} dimensions, the model has {d}")
    if not isinstance(constraints.via.time, jax.core.Tracer):
        constraints.check_horizon(horizon)
    use_demo = demo is not None
    if use_demo and jnp.shape(demo) != (horizon, d):
        raise ValueError(f"demo must have shape ({horizon}, {d}), got {jnp.shape(demo)}")
    demo = jnp.zeros((horizon, d)) if demo is None else jnp.asarray(demo, jnp.float32)
    start, goal = jnp.asarray(start, jnp.float32), jnp.asarray(goal, jnp.float32)
    k_z, k_steps = jax.random.split(key)
    z = latent(model, start, goal, k_z, demo, horizon, use_demo)
    kinematics = _robot_kinematics(model.robot) if model.space == "joint" else None
    return beam_generate(model, start, goal, constraints, k_steps, z, jnp.float32(temperature), kinematics,
                         horizon, beam_size)  # fmt: skip


@functools.cache
def _robot_kinematics(name: str):
    from guided_jax.robots import load_robot

    return load_robot(name).kinematics
