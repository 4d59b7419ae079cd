<!--
  Universal Robots UR5e, 6 DoF. guided_jax's own model: primitive (capsule) geometry only.
  Kinematics (body frames, joint axes, joint ranges) and inertials are robosuite 1.5.2's
  published values for its UR5e (d1 = 0.163, a2 = 0.425, a3 = 0.392, d4 = 0.138 - 0.131 + 0.127
  = 0.134, d5 = 0.1, d6 = 0.098 m: UR's published 0.1625, 0.425, 0.3922, 0.1333, 0.0997, 0.0996 m
  rounded); base convention as robosuite's (at q = 0 the arm stretches along +x). Bodies link1..link6 /
  joints joint1..joint6 are robosuite's shoulder_link .. wrist_3_link / shoulder_pan_joint ..
  wrist_3_joint. Joint damping is robosuite's (0.001); its frictionloss (0.01) is left out.
  Armature (not a published figure) is 0.4 for the size-3 joints 1-3 and 0.15 for the size-1
  wrist joints 4-6, so that PD settling over the +-2 pi joint ranges meets our 1 % criterion.
  Joint velocity limits (rad/s): UR's datasheet, 180 deg/s on every joint.
  Torque limits (N m): UR's published maximum joint torques (150 N m for the size-3 joints 1-3,
  28 N m for the size-1 wrist joints 4-6), as robosuite's motor ctrlrange.
  Actuators: position servos (PD) with per-joint gains, see guided_jax/robots/pd.py.
-->
<mujoco model="ur5e">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01" integrator="implicitfast"/>
  <default>
    <joint damping="0.1" armature="0.1"/>
    <geom type="capsule" contype="0" conaffinity="0" rgba="0.9 0.9 0.9 1" size="0.06"/>
  </default>
  <custom>
    <numeric name="velocity_limits" data="3.1416 3.1416 3.1416 3.1416 3.1416 3.1416"/>
    <numeric name="torque_limits" data="150 150 150 28 28 28"/>
  </custom>
  <worldbody>
    <body name="base" pos="0 0 0">
      <body name="link0" pos="0 0 0">
        <geom fromto="0 0 0 0 0 0.163" size="0.06"/>
        <body name="link1" pos="0 0 0.163">
          <inertial pos="0 0 0" mass="3.7" diaginertia="0.0102675 0.0102675 0.00666"/>
          <joint name="joint1" axis="0 0 1" range="-6.28319 6.28319" damping="0.001" armature="0.4"/>
          <geom fromto="0 0 0 0 0.138 0" size="0.06"/>
          <body name="link2" pos="0 0.138 0" quat="0.707107 0 0.707107 0">
            <inertial pos="0 0 0.2125" mass="8.393" diaginertia="0.133886 0.133886 0.0151074"/>
            <joint name="joint2" axis="0 1 0" range="-6.28319 6.28319" damping="0.001" armature="0.4"/>
            <geom fromto="0 0 0 0 0 0.425" size="0.06"/>
            <geom fromto="0 0 0.425 0 -0.131 0.425" size="0.05"/>
            <body name="link3" pos="0 -0.131 0.425">
              <inertial pos="0 0 0.196" mass="2.275" diaginertia="0.0311796 0.0311796 0.004095"/>
              <joint name="joint3" axis="0 1 0" range="-3.14159 3.14159" damping="0.001" armature="0.4"/>
              <geom fromto="0 0 0 0 0 0.392" size="0.045"/>
              <body name="link4" pos="0 0 0.392" quat="0.707107 0 0.707107 0">
                <inertial pos="0 0.127 0" mass="1.219" diaginertia="0.0025599 0.0025599 0.0021942"/>
                <joint name="joint4" axis="0 1 0" range="-6.28319 6.28319" damping="0.001" armature="0.15"/>
                <geom fromto="0 0 0 0 0.127 0" size="0.04"/>
                <body name="link5" pos="0 0.127 0">
                  <inertial pos="0 0 0.1" mass="1.219" diaginertia="0.0025599 0.0025599 0.0021942"/>
                  <joint name="joint5" axis="0 0 1" range="-6.28319 6.28319" damping="0.001" armature="0.15"/>
                  <geom fromto="0 0 0 0 0 0.1" size="0.04"/>
                  <body name="link6" pos="0 0 0.1">
                    <inertial pos="0 0.0771683 0" quat="0.707107 0 0 0.707107" mass="0.1889" diaginertia="0.000132134 9.90863e-05 9.90863e-05"/>
                    <joint name="joint6" axis="0 1 0" range="-6.28319 6.28319" damping="0.001" armature="0.15"/>
                    <geom fromto="0 0 0 0 0.098 0" size="0.035"/>
                    <site name="ee_site" pos="0 0.098 0" quat="0.707 -0.707 0 0" size="0.01" rgba="1 0.3 0.3 1"/>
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
    <position name="joint1_servo" joint="joint1" kp="23.69" kv="11.85" ctrlrange="-6.2832 6.2832"/>
    <position name="joint2_servo" joint="joint2" kp="33.93" kv="16.96" ctrlrange="-6.2832 6.2832"/>
    <position name="joint3_servo" joint="joint3" kp="14.88" kv="7.441" ctrlrange="-3.1416 3.1416"/>
    <position name="joint4_servo" joint="joint4" kp="2.718" kv="1.359" ctrlrange="-6.2832 6.2832"/>
    <position name="joint5_servo" joint="joint5" kp="2.455" kv="1.227" ctrlrange="-6.2832 6.2832"/>
    <position name="joint6_servo" joint="joint6" kp="2.402" kv="1.201" ctrlrange="-6.2832 6.2832"/>
  </actuator>
</mujoco>
