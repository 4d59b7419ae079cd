"""Execute an end-effector path on the simulated arm: mink differential IK, then PD servos in MuJoCo C.

:func:`track_ee_path` turns one end-effector path (T, 3) — setpoints ``dt_sample`` apart —
into joint targets by differential IK with mink (a position-only ``FrameTask`` on the robot's
``ee_site``, orientation free, a ``ConfigurationLimit``, solved per setpoint and warm-started
from the previous solution), then plays them on the robot's own PD position servos with
``mujoco.mj_step``, simulated as the demonstrations are (``guided_jax/data/episodes.py``: zero
gravity, contacts and constraint solver off, ``implicitfast``), and measures the end effector.

Choices that are ours (the paper does not execute its trajectories), measured on 256 Panda
demonstration paths tracked from their own first joint configuration:

- Redundancy. Besides the position task (cost 1) the QP holds a weak ``PostureTask`` towards the
  home configuration (1e-4) and, along a path, one towards the extrapolated previous motion
  ``2 q_t-1 - q_t-2`` (3e-4). Without the first, minimum-norm steps drift along the null space
  into joint limits and stall there (8 of 256 paths lost by more than 1 mm; 1 with it); the
  second makes the IK joint path as smooth as the demonstrations' own (median peak joint step
  change 0.077 rad against 0.076; 0.174 without it). A setpoint the warm start misses by more
  than ``ik_tolerance`` is solved again from home and the solution kept where it reaches the
  point (``TrackingResult.ik_restarts``): the arm then swings over to another IK branch.
- Servo lag. The servos are critically damped at 4 rad/s, so a bare position target lags a
  demonstration-speed path by about ``kv / kp`` = 0.5 s (median worst sample 0.71 m).
  With ``feedforward=True`` (default) the joint targets are interpolated (cubic Hermite) at the
  physics rate and each step's servo target carries the torque that step needs, ``u = q_d +
  (tau + kv v_d) / kp``, with ``tau`` from ``mj_inverse`` in MuJoCo's discrete-time mode
  (``mjENBL_INVDISCRETE``, consistent with ``implicitfast``), bounded as
  :func:`_servo_commands` says. The simulated arm is the model, so the PD loop follows the
  targets to rounding error and the tracking error is the IK error (255 of 256 paths within
  0.1 mm, median 0.01 mm; the one with an IK restart 1.3 m while the arm swings over). The
  actuators' ``ctrlrange`` is lifted for this (the target carries a torque term; the joint
  targets stay in range). ``feedforward=False`` holds each joint target for one sample
  interval, as a plain position-controlled arm would.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import NamedTuple

import mink
import mujoco
import numpy as np

from guided_jax.data.episodes import EpisodeConfig, simulation_model
from guided_jax.robots import Robot

POSTURE_COST = 1e-4  # weight of the home posture against the ee position (1), rad⁻² vs m⁻²
SMOOTHING_COST = 3e-4  # weight of the extrapolated previous motion, 2 q_t-1 - q_t-2, along a path
FEEDFORWARD_LIMIT = 5.0  # feedforward torque bound, in units of kp * (joint range width)


class TrackingResult(NamedTuple):
    """One executed path; every array is per sample (T,), distances in metres."""

    joint_targets: np.ndarray  # (T, dof) IK solution of each setpoint (rad)
    joints: np.ndarray  # (T, dof) measured joint positions
    ee: np.ndarray  # (T, 3) measured end-effector positions
    error: np.ndarray  # (T,) |measured ee - setpoint|
    ik_error: np.ndarray  # (T,) |fk(joint target) - setpoint|
    ik_restarts: int  # setpoints solved again from home because the warm start failed
    stable: bool  # False if MuJoCo found the simulation unstable; the samples after that are NaN

    @property
    def max_error(self) -> float:
        return float(self.error.max())

    @property
    def rms_error(self) -> float:
        return float(np.sqrt(np.mean(np.square(self.error))))


def home_configuration(robot: Robot) -> np.ndarray:
    """The MJCF keyframe ``home`` if it has one, else the middle of every joint's range (dof,)."""
    key = mujoco.mj_name2id(robot.mj_model, mujoco.mjtObj.mjOBJ_KEY, "home")
    if key >= 0:
        return np.array(robot.mj_model.key_qpos[key], dtype=np.float64)
    return robot.joint_range.mean(axis=1)


@dataclasses.dataclass
class PositionIK:
    """Position-only differential IK of one robot's ``ee_site`` with mink (mutable solver state).

    ``solve(point, q_init)`` iterates mink's QP (solver ``daqp``) from ``q_init`` until the site
    is within ``tolerance`` (m) of ``point``, the error stalls, or ``max_iterations`` steps have
    been taken. Along a path, ``solve(..., q_guess=2 q_t-1 - q_t-2)`` also pulls the null space
    towards the extrapolated previous motion (``smoothing_cost``).
    """

    robot: Robot
    tolerance: float = 1e-5
    max_iterations: int = 20
    damping: float = 1e-6
    posture_cost: float = POSTURE_COST
    smoothing_cost: float = SMOOTHING_COST
    solver: str = "daqp"
    min_progress: float = 1e-7  # m per iteration; less ends the iterations

    def __post_init__(self) -> None:
        model = self.robot.mj_model
        self.configuration = mink.Configuration(model)
        self.task = mink.FrameTask(self.robot.ee_site, "site", position_cost=1.0, orientation_cost=0.0)
        self.tasks = [self.task]
        if self.posture_cost > 0:
            posture = mink.PostureTask(model, cost=self.posture_cost)
            posture.set_target(home_configuration(self.robot))
            self.tasks.append(posture)
        self.smoothing = mink.PostureTask(model, cost=self.smoothing_cost) if self.smoothing_cost > 0 else None
        self.limits = [mink.ConfigurationLimit(model)]

    def error(self, point: np.ndarray) -> float:
        site = self.configuration.get_transform_frame_to_world(self.robot.ee_site, "site").translation()
        return float(np.linalg.norm(site - point))

    def solve(self, point: np.ndarray, q_init: np.ndarray, q_guess=None, max_iterations: int | None = None):
        """Joint positions (dof,) reaching ``point`` (3,) from ``q_init``, and the remaining error (m)."""
        point = np.asarray(point, dtype=np.float64)
        self.configuration.update(np.clip(q_init, *self.robot.joint_range.T))
        self.task.set_target(mink.SE3.from_translation(point))
        tasks = self.tasks
        if q_guess is not None and self.smoothing is not None:
            self.smoothing.set_target(np.asarray(q_guess, np.float64))
            tasks = [*tasks, self.smoothing]
        error = self.error(point)
        for _ in range(self.max_iterations if max_iterations is None else max_iterations):
            if error <= self.tolerance:
                break
            velocity = mink.solve_ik(
                self.configuration, tasks, 1.0, self.solver, damping=self.damping, limits=self.limits
            )
            self.configuration.integrate_inplace(velocity, 1.0)
            error, previous = self.error(point), error
            if abs(previous - error) < self.min_progress:  # stalled: unreachable, or held by a joint limit
                break
        return self.configuration.q.copy(), error


def solve_ik(robot: Robot, point, q_init=None, *, tolerance: float = 1e-5, max_iterations: int = 200):
    """Joint positions (dof,) that put ``robot``'s end effector at ``point`` (3,) m, and the error (m).

    Starts from ``q_init`` (default: :func:`home_configuration`); position only, joint limits kept.
    """
    ik = PositionIK(robot, tolerance=tolerance, max_iterations=max_iterations)
    return ik.solve(point, home_configuration(robot) if q_init is None else np.asarray(q_init, np.float64))


def ik_path(
    robot: Robot, ee_path: np.ndarray, q_start: np.ndarray, *, ik_tolerance: float = 1e-3, **ik_options
) -> tuple[np.ndarray, np.ndarray, int]:
    """Joint targets (T, dof) of one ee path (T, 3), each warm-started from the previous one.

    Returns the targets, the IK error of each (T,) in m and how many setpoints the warm start
    missed by more than ``ik_tolerance`` and were solved again from the home configuration (kept only
    where that reaches the point; an unreachable setpoint keeps the warm start's closest point).
    """
    ik = PositionIK(robot, **ik_options)
    home = home_configuration(robot)
    targets, errors, restarts, q = [], [], 0, np.asarray(q_start, np.float64)
    q_prev = q
    for point in ee_path:
        q_new, error = ik.solve(point, q, q_guess=2 * q - q_prev)
        if error > ik_tolerance:
            q_home, error_home = ik.solve(point, home, max_iterations=200)
            if error_home <= ik_tolerance:  # a jump to another branch only where it reaches the point
                q_new, error, restarts = q_home, error_home, restarts + 1
        targets.append(q_new)
        errors.append(error)
        q_prev, q = q, q_new
    return np.stack(targets), np.asarray(errors), restarts


def _reference(targets: np.ndarray, substeps: int, h: float) -> np.ndarray:
    """Cubic Hermite interpolation of joint targets (T, dof) at every physics step, ((T-1)*substeps + 1, dof).

    Knot velocities are central differences, zero at both ends (the path starts and ends at rest).
    """
    interval = h * substeps
    velocity = np.gradient(targets, interval, axis=0) * interval
    velocity[0] = velocity[-1] = 0.0
    s = (np.arange(substeps) / substeps)[None, :, None]
    q0, q1, v0, v1 = targets[:-1, None], targets[1:, None], velocity[:-1, None], velocity[1:, None]
    q = (2 * s**3 - 3 * s**2 + 1) * q0 + (s**3 - 2 * s**2 + s) * v0 + (3 * s**2 - 2 * s**3) * q1 + (s**3 - s**2) * v1
    return np.concatenate([q.reshape(-1, targets.shape[1]), targets[-1:]])


def _servo_commands(
    model: mujoco.MjModel, targets: np.ndarray, substeps: int, feedforward: bool, span: np.ndarray
) -> np.ndarray:
    """Servo targets of every physics step ((T - 1) * substeps, nu) for joint targets (T, dof).

    The feedforward torque is clipped to ``FEEDFORWARD_LIMIT * kp * span`` (span: width of each
    joint's range; ``kp * span`` is what the servo exerts at most with a target inside the range).
    The demonstrations' own joint paths need at most 0.94 ``kp * span``; IK joint paths of 256
    demonstration ee paths a little more (2.1 on 128 of them, and between 3 and 5 on 2 of 256); the
    clip acts on wild targets — a jump between IK branches (1 of 256: 1.2 m tracking error while the
    arm swings over), an unreachable path — whose torques would otherwise make MuJoCo unstable.
    """
    if not feedforward:  # hold the next sample's target through each interval
        return np.repeat(targets[1:], substeps, axis=0)
    h = model.opt.timestep
    q = _reference(targets, substeps, h)
    velocity = np.concatenate([np.zeros_like(q[:1]), np.diff(q, axis=0) / h])  # v_k = (q_k - q_k-1) / h
    acceleration = np.diff(velocity, axis=0) / h  # a_k = (v_k+1 - v_k) / h: what one mj_step must do
    inverse = copy.deepcopy(model)  # inverse dynamics of the discrete-time integrator (implicitfast)
    inverse.opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_INVDISCRETE)
    kp, kv = model.actuator_gainprm[:, 0], -model.actuator_biasprm[:, 2]
    authority = FEEDFORWARD_LIMIT * kp * span
    data = mujoco.MjData(inverse)
    commands = np.empty((len(acceleration), q.shape[1]))
    for k, a in enumerate(acceleration):
        data.qpos[:], data.qvel[:], data.qacc[:] = q[k], velocity[k], a
        mujoco.mj_inverse(inverse, data)
        tau = np.clip(data.qfrc_inverse, -authority, authority)
        commands[k] = q[k] + (tau + kv * velocity[k]) / kp  # kp (u - q) - kv v = tau
    return commands


def execute_joint_targets(
    robot: Robot, joint_targets: np.ndarray, *, substeps: int = 5, feedforward: bool = True
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Play joint targets (T, dof) on the PD servos from rest at ``joint_targets[0]``.

    Returns measured joint positions (T, dof) and end-effector positions (T, 3), one per sample,
    and whether the simulation stayed stable; samples after an instability are NaN.
    """
    config = EpisodeConfig(horizon=len(joint_targets), substeps=substeps, timestep=robot.mj_model.opt.timestep)
    model = simulation_model(robot, config)
    if feedforward:  # the servo target carries a torque term: it may leave the joint range (the joints do not)
        model.actuator_ctrllimited[:] = 0
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, robot.ee_site)
    span = np.diff(robot.joint_range, axis=1)[:, 0]
    commands = _servo_commands(model, joint_targets, substeps, feedforward, span)
    data = mujoco.MjData(model)
    data.qpos[:] = joint_targets[0]
    mujoco.mj_kinematics(model, data)
    joints, ee = [data.qpos.copy()], [data.site_xpos[site].copy()]
    unstable = int(mujoco.mjtWarning.mjWARN_BADQACC)
    for step, command in enumerate(commands, start=1):
        data.ctrl[:] = command
        mujoco.mj_step(model, data)
        if data.warning[unstable].number:  # MuJoCo has reset the state: nothing after this is a measurement
            missing = len(joint_targets) - len(joints)
            joints += [np.full(model.nq, np.nan)] * missing
            ee += [np.full(3, np.nan)] * missing
            return np.stack(joints), np.stack(ee), False
        if step % substeps == 0:
            mujoco.mj_kinematics(model, data)
            joints.append(data.qpos.copy())
            ee.append(data.site_xpos[site].copy())
    return np.stack(joints), np.stack(ee), True


def track_ee_path(
    robot: Robot,
    ee_path,
    q_start=None,
    *,
    dt_sample: float = 0.05,
    feedforward: bool = True,
    ik_tolerance: float = 1e-3,
) -> TrackingResult:
    """Execute one end-effector path (T, 3) in m, setpoints ``dt_sample`` s apart, on ``robot``.

    ``q_start`` (dof,) seeds the IK of the first setpoint (pass the demonstration's joints when
    there are any; default: the home configuration). The arm starts at rest at that first IK
    solution, so it starts on the path. Returns measured joints and ee, the per-sample
    tracking error (``max_error``, ``rms_error``) and the IK error, all in metres.
    """
    path = np.asarray(ee_path, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 3 or len(path) < 2:
        raise ValueError(f"ee_path must have shape (T, 3) with T >= 2, got {path.shape}")
    if not np.isfinite(path).all():
        raise ValueError("ee_path must be finite")
    timestep = robot.mj_model.opt.timestep
    substeps = int(round(dt_sample / timestep))
    if substeps < 1 or not np.isclose(substeps * timestep, dt_sample):
        raise ValueError(f"dt_sample must be a positive multiple of the model's timestep {timestep} s, got {dt_sample}")
    q0 = home_configuration(robot) if q_start is None else np.asarray(q_start, dtype=np.float64)
    if q0.shape != (robot.dof,):
        raise ValueError(f"q_start must have shape ({robot.dof},), got {q0.shape}")
    targets, ik_error, restarts = ik_path(robot, path, q0, ik_tolerance=ik_tolerance)
    joints, ee, stable = execute_joint_targets(robot, targets, substeps=substeps, feedforward=feedforward)
    error = np.linalg.norm(ee - path, axis=1)
    return TrackingResult(targets, joints, ee, error, ik_error, restarts, stable)
