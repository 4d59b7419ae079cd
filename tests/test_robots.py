"""Robot models: compile, forward kinematics against MuJoCo, PD settling, loader errors."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import guided_jax as gj
from guided_jax.data.episodes import EpisodeConfig, simulation_model


@pytest.fixture(scope="module", params=gj.ROBOT_NAMES)
def robot(request):
    return gj.load_robot(request.param)


def _mujoco_site(robot, q):
    data = mujoco.MjData(robot.mj_model)
    out = []
    for row in q:
        data.qpos[:] = row
        mujoco.mj_kinematics(robot.mj_model, data)
        out.append(data.site_xpos[robot.mj_model.site(robot.ee_site).id].copy())
    return np.array(out)


def test_model_compiles_with_servos_and_limits(robot):
    model = robot.mj_model
    assert robot.dof == model.nq == model.nu in (6, 7)
    assert robot.padded_dim == 7
    assert robot.joint_range.shape == (robot.dof, 2)
    assert (robot.joint_range[:, 0] < robot.joint_range[:, 1]).all()
    assert (robot.kp > 0).all() and (robot.kv > 0).all()
    if robot.velocity_limits is not None:
        assert robot.velocity_limits.shape == (robot.dof,) and (robot.velocity_limits > 0).all()


def test_fk_matches_mujoco_kinematics(robot):
    rng = np.random.default_rng(1)
    q = rng.uniform(robot.joint_range[:, 0], robot.joint_range[:, 1], size=(64, robot.dof))
    ours = np.asarray(jax.jit(jax.vmap(robot.fk))(jnp.asarray(q, jnp.float32)))
    np.testing.assert_allclose(ours, _mujoco_site(robot, q), atol=1e-5)


def test_fk_is_differentiable(robot):
    q = jnp.asarray(robot.joint_range.mean(axis=1), jnp.float32)
    jac = jax.jacfwd(robot.fk)(q)
    eps = 1e-3
    numeric = np.stack(
        [(robot.fk(q.at[i].add(eps)) - robot.fk(q.at[i].add(-eps))) / (2 * eps) for i in range(robot.dof)], axis=1
    )
    np.testing.assert_allclose(jac, numeric, atol=2e-3)


def test_panda_flange_at_zero_matches_franka_kinematics():
    panda = gj.load_robot("panda")
    np.testing.assert_allclose(panda.fk(jnp.zeros(7)), [0.088, 0.0, 0.926], atol=1e-6)


def test_pd_control_stays_finite_and_settles(robot):
    """From random starts to random goals the servos settle (C engine, the datagen setup)."""
    config = EpisodeConfig()
    model = simulation_model(robot, config)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(2)
    low, high = robot.joint_range.T
    margin = config.margin * (high - low)
    for _ in range(10):
        start, goal = rng.uniform(low + margin, high - margin, size=(2, robot.dof))
        mujoco.mj_resetData(model, data)
        data.qpos[:], data.ctrl[:] = start, goal
        for _ in range(config.physics_steps):
            mujoco.mj_step(model, data)
        move = np.abs(goal - start).max()
        assert np.isfinite(data.qpos).all()
        assert np.abs(data.qpos - goal).max() < 0.01 * move + 1e-3  # within 1 % of the move
        assert np.abs(data.qvel).max() < 0.02 * move + 1e-3  # nearly at rest (rad/s per rad moved)


def test_unknown_robot_lists_valid_names():
    with pytest.raises(gj.UnknownRobotError) as err:
        gj.load_robot("pandas")
    for name in gj.ROBOT_NAMES:
        assert name in str(err.value)


USER_ARM = """
<mujoco model="two_link">
  <worldbody>
    <body name="l1">
      <joint name="j1" type="hinge" axis="0 0 1" range="-2 2"/>
      <geom type="capsule" fromto="0 0 0 0.5 0 0" size="0.04" mass="1"/>
      <body name="l2" pos="0.5 0 0">
        <joint name="j2" type="hinge" axis="0 1 0" range="-2 2"/>
        <geom type="capsule" fromto="0 0 0 0.4 0 0" size="0.03" mass="0.5"/>
        <body name="l3" pos="0.4 0 0">
          <joint name="j3" type="slide" axis="1 0 0" range="0 0.2"/>
          <geom type="box" size="0.02 0.02 0.02" mass="0.2"/>
          <site name="tool" pos="0.05 0 0"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def test_user_mjcf_gets_pd_servos_and_fk(tmp_path):
    path = tmp_path / "arm.xml"
    path.write_text(USER_ARM)
    arm = gj.load_robot(path, ee_site="tool")
    assert arm.name == "arm" and arm.dof == 3 and arm.mj_model.nu == 3
    assert (arm.kp > 0).all()
    q = np.array([[0.3, -0.5, 0.1], [1.0, 0.2, 0.05]])
    np.testing.assert_allclose(
        np.asarray(jax.vmap(arm.fk)(jnp.asarray(q, jnp.float32))), _mujoco_site(arm, q), atol=1e-6
    )


def test_broken_mjcf_reports_mujoco_message_and_path(tmp_path):
    path = tmp_path / "broken.xml"
    path.write_text(USER_ARM.replace('type="hinge"', 'type="hinge" stiffnes="1"', 1))
    with pytest.raises(gj.InvalidModelError) as err:
        gj.load_robot(path)
    assert str(path) in str(err.value) and "stiffnes" in str(err.value)  # MuJoCo's own message


def test_missing_site_and_free_joint_are_rejected(tmp_path):
    path = tmp_path / "arm.xml"
    path.write_text(USER_ARM)
    with pytest.raises(gj.InvalidModelError, match="no site 'flange'"):
        gj.load_robot(path, ee_site="flange")
    floating = tmp_path / "floating.xml"
    floating.write_text(
        USER_ARM.replace("<worldbody>", '<worldbody><body name="base"><freejoint/><geom size="0.1" mass="1"/>').replace(
            "</worldbody>", "</body></worldbody>"
        )
    )
    with pytest.raises(gj.InvalidModelError, match="hinge and slide"):
        gj.load_robot(floating, ee_site="tool")
    with pytest.raises(gj.UnknownRobotError, match="no such MJCF file"):
        gj.load_robot(tmp_path / "missing.xml")
