<!--
  Kinova Jaco (Jaco² 7 DoF, spherical wrist, j2s7s300), 7 DoF. guided_jax's own model:
  primitive (capsule) geometry only.
  Kinematics (body frames, joint axes, joint ranges) and inertials are robosuite 1.5.2's
  published values for its Jaco (which follow Kinova's kinova_description j2s7s300 frames);
  bodies link1..link7 / joints joint1..joint7 are robosuite's j2s7s300_link_1..7 /
  j2s7s300_joint_1..7. As in robosuite, link7 (the wrist that carries the hand) is near-massless
  and the hand / 3-finger gripper is dropped; ee_site is where robosuite attaches the gripper.
  Joint ranges are robosuite's: joints 1, 3, 5, 7 (continuous on the arm) get +-2 pi; joints
  2, 4, 6 have ranges that exclude q = 0 (the folded-through pose at q = 0 is not reachable).
  Joint damping is robosuite's; its frictionloss (0.01) is left out.
  Joint velocity limits (rad/s): Kinova's maximum joint speeds, 36 deg/s for the big KA-75+
  actuators (joints 1-4) and 48 deg/s for the small KA-58 actuators (joints 5-7).
  Torque limits (N m): robosuite's motor ctrlrange, from Kinova's KA-75+ / KA-58 actuator spec
  sheet (30.5 / 6.8 N m peak); robosuite gives joint 5 the big actuator's 30.5 N m.
  Actuators: position servos (PD) with per-joint gains, see guided_jax/robots/pd.py.
-->
<mujoco model="jaco">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01" integrator="implicitfast"/>
  <default>
    <joint damping="0.1" armature="0.1"/>
    <geom type="capsule" contype="0" conaffinity="0" rgba="0.9 0.9 0.9 1" size="0.06"/>
  </default>
  <custom>
    <numeric name="velocity_limits" data="0.6283 0.6283 0.6283 0.6283 0.8378 0.8378 0.8378"/>
    <numeric name="torque_limits" data="30.5 30.5 30.5 30.5 30.5 6.8 6.8"/>
  </custom>
  <worldbody>
    <body name="base" pos="0 0 0">
      <body name="link0" pos="0 0 0">
        <inertial pos="0 0 0.05" mass="4" diaginertia="0.4 0.4 0.4"/>
        <geom fromto="0 0 0 0 0 0.15675" size="0.045"/>
        <body name="link1" pos="0 0 0.15675" quat="0 0 1 0">
          <inertial pos="0 -0.002 -0.0605" mass="0.7477" diaginertia="0.00152032 0.00152032 0.00059816"/>
          <joint name="joint1" axis="0 0 1" range="-6.28319 6.28319" damping="0.1"/>
          <geom fromto="0 0 0 0 0.0016 -0.11875" size="0.045"/>
          <body name="link2" pos="0 0.0016 -0.11875" quat="0 0 -0.707107 0.707107">
            <inertial pos="0 -0.103563 0" quat="0.707107 0.707107 0 0" mass="0.8447" diaginertia="0.00247074 0.00247074 0.000380115"/>
            <joint name="joint2" axis="0 0 1" range="0.820305 5.46288" damping="0.1"/>
            <geom fromto="0 0 0 0 -0.205 0" size="0.04"/>
            <body name="link3" pos="0 -0.205 0" quat="0.707107 -0.707107 0 0">
              <inertial pos="0 0 -0.102245" mass="0.8447" diaginertia="0.00247074 0.00247074 0.000380115"/>
              <joint name="joint3" axis="0 0 1" range="-6.28319 6.28319" damping="0.1"/>
              <geom fromto="0 0 0 0 0 -0.205" size="0.04"/>
              <body name="link4" pos="0 0 -0.205" quat="0 0 0.707107 0.707107">
                <inertial pos="0 0.081 -0.0086" quat="0.707107 0.707107 0 0" mass="0.6763" diaginertia="0.00142022 0.00142022 0.000304335"/>
                <joint name="joint4" axis="0 0 1" range="0.523599 5.75959" damping="0.1"/>
                <geom fromto="0 0 0 0 0.2073 -0.0114" size="0.035"/>
                <body name="link5" pos="0 0.2073 -0.0114" quat="0 0 -0.707107 0.707107">
                  <inertial pos="0 0.00288489 -0.0541933" mass="0.463" diaginertia="0.000432132 0.000432132 9.26e-05"/>
                  <joint name="joint5" axis="0 0 1" range="-6.28319 6.28319" damping="0.1"/>
                  <geom fromto="0 0 0 0 0 -0.10375" size="0.03"/>
                  <body name="link6" pos="0 0 -0.10375" quat="0 0 0.707107 0.707107">
                    <inertial pos="0 0.0497209 -0.00285628" quat="0.707107 0.707107 0 0" mass="0.463" diaginertia="0.000432132 0.000432132 9.26e-05"/>
                    <joint name="joint6" axis="0 0 1" range="1.13446 5.14872" damping="0.01"/>
                    <geom fromto="0 0 0 0 0.10375 0" size="0.03"/>
                    <body name="link7" pos="0 0.10375 0" quat="0 0 -0.707107 0.707107">
                      <inertial pos="0 0 -0.06" quat="0.5 0.5 -0.5 0.5" mass="1e-6" diaginertia="1e-6 1e-6 1e-6"/>
                      <joint name="joint7" axis="0 0 1" range="-6.28319 6.28319" damping="0.01"/>
                      <geom fromto="0 0 0.03 0 0 0" size="0.03"/>
                      <site name="ee_site" pos="0 0 0" quat="0 1 0 0" size="0.01" rgba="1 0.3 0.3 1"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <!-- PD position servos: gains from guided_jax.robots.pd (omega = 4 rad/s, critically damped).
       No forcerange: MJX's implicitfast integrates a force-clamped servo differently from
       MuJoCo C (0.036 rad apart after 50 steps, measured), so the published torque limits are
       kept as the numeric `torque_limits` (N m) for reference, not enforced. -->
  <actuator>
    <position name="joint1_servo" joint="joint1" kp="6.359" kv="3.18" ctrlrange="-6.2832 6.2832"/>
    <position name="joint2_servo" joint="joint2" kp="8.681" kv="4.341" ctrlrange="0.8203 5.4629"/>
    <position name="joint3_servo" joint="joint3" kp="2.469" kv="1.235" ctrlrange="-6.2832 6.2832"/>
    <position name="joint4_servo" joint="joint4" kp="3.051" kv="1.526" ctrlrange="0.5236 5.7596"/>
    <position name="joint5_servo" joint="joint5" kp="1.617" kv="0.8083" ctrlrange="-6.2832 6.2832"/>
    <position name="joint6_servo" joint="joint6" kp="1.625" kv="0.8126" ctrlrange="1.1345 5.1487"/>
    <position name="joint7_servo" joint="joint7" kp="1.6" kv="0.8" ctrlrange="-6.2832 6.2832"/>
  </actuator>
</mujoco>
