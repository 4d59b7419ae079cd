"""One definition of a demonstration episode, shared by the MJX and MuJoCo C backends.

An episode starts at rest at a random configuration ``start`` inside the joint limits (with a
margin). With probability ``via_probability`` a random via point is the PD target for the
first ``k`` sample intervals; then the target is the random ``goal``. The PD servos are the
robot's position actuators; gravity is compensated ideally (simulated as zero gravity, as a
torque-controlled arm's controller does), contacts are off (the arm geoms are capsules that
never collide), and the constraint solver is off: targets lie inside the joint range and the
servos are critically damped, so a limit is never needed — an episode that leaves the range
by more than ``range_tolerance`` is dropped as unstable, like one that is not finite.

The random parameters of episode ``i`` depend only on ``(seed, i)``, never on the backend, the
chunking or the other episodes; so both backends simulate the same episodes.
"""

from __future__ import annotations

import copy
import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from guided_jax.robots import Robot


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """Parameters of the episode definition (all times in sample intervals unless stated)."""

    horizon: int = 64  # recorded samples T, the first being the start
    substeps: int = 5  # physics steps between two samples
    timestep: float = 0.01  # physics step (s); one sample interval is timestep * substeps
    margin: float = 0.1  # fraction of each joint's range kept free at both ends
    via_probability: float = 0.3
    via_steps: tuple[int, int] = (4, 16)  # k is uniform in [low, high] sample intervals
    range_tolerance: float = 0.02  # rad (or m) outside the joint range that counts as unstable
    max_speed: float = 50.0  # rad/s (or m/s); faster counts as unstable

    def __post_init__(self) -> None:
        if self.horizon < 2:
            raise ValueError(f"horizon must be at least 2, got {self.horizon}")
        if self.substeps < 1:
            raise ValueError(f"substeps must be positive, got {self.substeps}")
        if not self.timestep > 0:
            raise ValueError(f"timestep must be positive, got {self.timestep}")
        if not 0 <= self.margin < 0.5:
            raise ValueError(f"margin must be in [0, 0.5), got {self.margin}")
        if not 0 <= self.via_probability <= 1:
            raise ValueError(f"via_probability must be in [0, 1], got {self.via_probability}")
        low, high = self.via_steps
        if not 1 <= low <= high < self.horizon:
            raise ValueError(f"via_steps must satisfy 1 <= low <= high < horizon, got {self.via_steps}")

    @property
    def sample_interval(self) -> float:
        """Time between two recorded samples (s)."""
        return self.timestep * self.substeps

    @property
    def physics_steps(self) -> int:
        """Physics steps simulated per episode."""
        return (self.horizon - 1) * self.substeps


@dataclasses.dataclass(frozen=True)
class EpisodeParams:
    """Random parameters of a batch of episodes; joint arrays have shape (n, dof)."""

    index: np.ndarray  # (n,) episode indices
    start: np.ndarray
    goal: np.ndarray
    via: np.ndarray  # equals goal where the episode has no via point
    via_steps: np.ndarray  # (n,) sample intervals during which `via` is the target; 0 if none

    def __len__(self) -> int:
        return len(self.index)


@functools.partial(jax.jit, static_argnames=("via_steps",))
def _draw(seed, indices, low, high, via_probability, via_steps):
    def one(i):
        keys = jax.random.split(jax.random.fold_in(jax.random.key(seed), i), 5)
        start, goal, via = (jax.random.uniform(k, low.shape, minval=low, maxval=high) for k in keys[:3])
        has_via = jax.random.uniform(keys[3]) < via_probability
        k = jax.random.randint(keys[4], (), via_steps[0], via_steps[1] + 1)
        return start, goal, jnp.where(has_via, via, goal), jnp.where(has_via, k, 0)

    return jax.vmap(one)(indices)


def sample_episodes(robot: Robot, config: EpisodeConfig, seed: int, indices: np.ndarray) -> EpisodeParams:
    """Draw the parameters of the episodes ``indices``; episode i uses the key ``fold_in(seed, i)``.

    Drawn with JAX's counter-based PRNG on the CPU, which gives the same bits on every machine.
    """
    low, high = robot.joint_range[:, 0], robot.joint_range[:, 1]
    span = config.margin * (high - low)
    with jax.default_device(jax.local_devices(backend="cpu")[0]):  # this process's CPU (multi-host runs)
        drawn = _draw(
            int(seed), jnp.asarray(indices, dtype=jnp.uint32), jnp.asarray(low + span, jnp.float32),
            jnp.asarray(high - span, jnp.float32), config.via_probability, tuple(config.via_steps),
        )  # fmt: skip
    start, goal, via, k = (np.asarray(a) for a in drawn)
    return EpisodeParams(
        np.asarray(indices, dtype=np.int64), start.astype(np.float64), goal.astype(np.float64),
        via.astype(np.float64), k.astype(np.int64),
    )  # fmt: skip


def targets_per_sample(params: EpisodeParams, config: EpisodeConfig) -> np.ndarray:
    """PD target during each sample interval, shape (n, horizon - 1, dof)."""
    interval = np.arange(config.horizon - 1)
    use_via = interval[None, :, None] < params.via_steps[:, None, None]
    return np.where(use_via, params.via[:, None, :], params.goal[:, None, :])


def simulation_model(robot: Robot, config: EpisodeConfig) -> mujoco.MjModel:
    """A copy of the robot's model set up as the episode definition says."""
    model = copy.deepcopy(robot.mj_model)
    model.opt.timestep = config.timestep
    model.opt.integrator = int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST)
    model.opt.gravity[:] = 0.0
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT) | int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    return model


def stable_mask(qpos: np.ndarray, qvel_max: np.ndarray, robot: Robot, config: EpisodeConfig) -> np.ndarray:
    """Which episodes are kept: finite, inside the joint range (± tolerance), not too fast.

    ``qpos`` (n, horizon, dof); ``qvel_max`` (n,) the largest |joint speed| seen.
    """
    low = robot.joint_range[:, 0] - config.range_tolerance
    high = robot.joint_range[:, 1] + config.range_tolerance
    finite = np.isfinite(qpos).all(axis=(1, 2)) & np.isfinite(qvel_max)
    with np.errstate(invalid="ignore"):
        inside = ((qpos >= low) & (qpos <= high)).all(axis=(1, 2))
        slow = qvel_max <= config.max_speed
    return finite & inside & slow
