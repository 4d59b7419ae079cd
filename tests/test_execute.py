"""Executing end-effector paths: mink IK, PD servos with inverse-dynamics feedforward, tracking error."""

import numpy as np
import pytest

import guided_jax as gj
from guided_jax.execute import execute_joint_targets, home_configuration, solve_ik, track_ee_path


@pytest.fixture(scope="module")
def robot():
    return gj.load_robot("panda")


@pytest.fixture(scope="module")
def demos(robot):
    data = gj.generate_dataset(robot, 3, seed=7, backend="mujoco")
    return np.asarray(data.joints[:, :, : robot.dof], np.float64), np.asarray(data.ee, np.float64)


def test_ik_reaches_reachable_points_within_tolerance(robot):
    # reachable by construction: fk of random configurations inside the joint range (10 % margin)
    rng = np.random.default_rng(0)
    low, high = robot.joint_range.T
    span = 0.1 * (high - low)
    for q_true in rng.uniform(low + span, high - span, size=(12, robot.dof)).astype(np.float32):
        point = np.asarray(robot.fk(q_true))
        q, error = solve_ik(robot, point)  # from the home configuration
        assert error <= 1e-5
        reached = np.asarray(robot.fk(q.astype(np.float32)))  # the pure-JAX fk agrees (float32)
        assert np.linalg.norm(reached - point) <= 2e-5
        assert ((q >= low - 1e-6) & (q <= high + 1e-6)).all()


def test_home_is_inside_the_joint_range(robot):
    low, high = robot.joint_range.T
    assert ((home_configuration(robot) > low) & (home_configuration(robot) < high)).all()


def test_feedforward_servo_targets_reproduce_the_joint_targets(robot, demos):
    # the inverse dynamics is that of the simulated integrator, so the PD arm lands on every target
    joints, _ = demos
    measured, _, stable = execute_joint_targets(robot, joints[0])
    assert stable
    np.testing.assert_allclose(measured, joints[0], atol=1e-9)


def test_tracking_a_demonstration_from_its_own_start_is_accurate(robot, demos):
    # Bound 1 mm: with the feedforward the tracking error is the IK error (converged to 1e-5 m per
    # setpoint; 255 of 256 demonstration paths within 0.1 mm, measured, the other needed an IK
    # restart); a lagging servo (bare PD targets: tens of cm), a continuous-time feedforward (2-6 cm)
    # or an IK joint path too violent for the feedforward bound (cm) fails it.
    joints, ee = demos
    for q, path in zip(joints, ee):
        result = track_ee_path(robot, path, q[0])
        assert result.max_error <= 1e-3, result.max_error
        assert result.rms_error <= result.max_error
        assert result.ik_error.max() <= 1e-3 and result.ik_restarts == 0
        assert result.ee.shape == path.shape and result.joints.shape == q.shape
        np.testing.assert_allclose(result.error, np.linalg.norm(result.ee - path, axis=1))


def test_bare_pd_targets_lag_behind(robot, demos):
    joints, ee = demos
    with_ff = track_ee_path(robot, ee[1], joints[1, 0])
    bare = track_ee_path(robot, ee[1], joints[1, 0], feedforward=False)
    assert bare.max_error > 10 * max(with_ff.max_error, 1e-3)  # the 4 rad/s servos trail the path
    np.testing.assert_allclose(bare.joint_targets, with_ff.joint_targets)  # same IK, only execution differs


def test_bad_input_is_rejected(robot):
    with pytest.raises(ValueError, match="ee_path must have shape"):
        track_ee_path(robot, np.zeros((5, 2)))
    with pytest.raises(ValueError, match="dt_sample must be a positive multiple"):
        track_ee_path(robot, np.full((5, 3), 0.4), dt_sample=0.033)
    with pytest.raises(ValueError, match="q_start must have shape"):
        track_ee_path(robot, np.full((5, 3), 0.4), np.zeros(3))
