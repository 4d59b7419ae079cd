<!--
  KUKA LBR iiwa 7 R800, 7 DoF. guided_jax's own model: primitive (capsule) geometry only.
  Kinematics (body frames, joint axes, joint ranges) and inertials are robosuite 1.5.2's
  published values for its iiwa (KUKA's R800 kinematics: joint 2 at 0.34 m, joint 4 at 0.74 m,
  joint 6 at 1.14 m; robosuite puts the flange 0.125 m beyond joint 6, KUKA quotes 0.126 m);
  bodies link1..link7 / joints joint1..joint7 are robosuite's link_1..link_7 / joint_1..joint_7.
  Joint damping is robosuite's (0.1, our default).
  Joint velocity limits (rad/s) are KUKA's datasheet values for the LBR iiwa 7 R800
  (98, 98, 100, 130, 140, 180, 180 deg/s); torque limits (N m) are KUKA's brochure values
  (176, 176, 110, 110, 110, 40, 40), as robosuite's motor ctrlrange.
  Actuators: position servos (PD) with per-joint gains, see guided_jax/robots/pd.py.
-->
<mujoco model="iiwa">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01" integrator="implicitfast"/>
  <default>
    <joint damping="0.1" armature="0.1"/>
    <geom type="capsule" contype="0" conaffinity="0" rgba="0.9 0.9 0.9 1" size="0.06"/>
  </default>
  <custom>
    <numeric name="velocity_limits" data="1.7104 1.7104 1.7453 2.2689 2.4435 3.1416 3.1416"/>
    <numeric name="torque_limits" data="176 176 110 110 110 40 40"/>
  </custom>
  <worldbody>
    <body name="base" pos="0 0 0">
      <body name="link0" pos="0 0 0">
        <geom fromto="0 0 0 0 0 0.15" size="0.07"/>
        <body name="link1" pos="0 0 0.15">
          <inertial pos="0 -0.03 0.12" quat="0.428904 0.562175 -0.562175 0.428904" mass="3.4525" diaginertia="0.0218946 0.02183 0.00663837"/>
          <joint name="joint1" axis="0 0 1" range="-2.96706 2.96706" damping="0.1"/>
          <geom fromto="0 0 0 0 0 0.19" size="0.07"/>
          <body name="link2" pos="0 0 0.19" quat="0 0 0.707107 0.707107">
            <inertial pos="0.0003 0.059 0.042" quat="0.701371 0.0898824 0.0898824 0.701371" mass="3.4821" diaginertia="0.02179 0.0217049 0.00684512"/>
            <joint name="joint2" axis="0 0 1" range="-2.0944 2.0944" damping="0.1"/>
            <geom fromto="0 0 0 0 0.21 0" size="0.07"/>
            <body name="link3" pos="0 0.21 0" quat="0 0 0.707107 0.707107">
              <inertial pos="0 0.03 0.13" quat="0.56292 0.427927 -0.427927 0.56292" mass="4.05623" diaginertia="0.0321488 0.03204 0.00799117"/>
              <joint name="joint3" axis="0 0 1" range="-2.96706 2.96706" damping="0.1"/>
              <geom fromto="0 0 0 0 0 0.19" size="0.065"/>
              <body name="link4" pos="0 0 0.19" quat="0.707107 0.707107 0 0">
                <inertial pos="0 0.067 0.034" quat="0.991887 -0.127124 0 0" mass="3.4822" diaginertia="0.02178 0.0216947 0.00684029"/>
                <joint name="joint4" axis="0 0 1" range="-2.0944 2.0944" damping="0.1"/>
                <geom fromto="0 0 0 0 0.21 0" size="0.065"/>
                <body name="link5" pos="0 0.21 0" quat="0 0 0.707107 0.707107">
                  <inertial pos="0.0001 0.021 0.076" quat="0.365352 0.605407 -0.605407 0.365352" mass="2.1633" diaginertia="0.0131987 0.01287 0.0036293"/>
                  <joint name="joint5" axis="0 0 1" range="-2.96706 2.96706" damping="0.1"/>
                  <geom fromto="0 0 0 0 0 0.19" size="0.06"/>
                  <body name="link6" pos="0 0.0607 0.19" quat="0.707107 0.707107 0 0">
                    <inertial pos="0 0.0006 0.0004" quat="0.996112 0.088097 0 0" mass="2.3466" diaginertia="0.006509 0.00631585 0.00447015"/>
                    <joint name="joint6" axis="0 0 1" range="-2.0944 2.0944" damping="0.1"/>
                    <geom fromto="0 0 0 0 0 0.0607" size="0.055"/>
                    <geom fromto="0 0 0.0607 0 0.081 0.0607" size="0.055"/>
                    <body name="link7" pos="0 0.081 0.0607" quat="0 0 0.707107 0.707107">
                      <inertial pos="0 0 0.02" quat="0.923068 0 0 0.384636" mass="3.129" diaginertia="0.0152362 0.0140538 0.002872"/>
                      <joint name="joint7" axis="0 0 1" range="-3.05433 3.05433" damping="0.1"/>
                      <geom fromto="0 0 0 0 0 0.044" size="0.045"/>
                      <site name="ee_site" pos="0 0 0.044" quat="0 0 0 1" size="0.01" rgba="1 0.3 0.3 1"/>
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
    <position name="joint1_servo" joint="joint1" kp="49.51" kv="24.75" ctrlrange="-2.9671 2.9671"/>
    <position name="joint2_servo" joint="joint2" kp="63.42" kv="31.71" ctrlrange="-2.0944 2.0944"/>
    <position name="joint3_servo" joint="joint3" kp="16.11" kv="8.055" ctrlrange="-2.9671 2.9671"/>
    <position name="joint4_servo" joint="joint4" kp="21.47" kv="10.73" ctrlrange="-2.0944 2.0944"/>
    <position name="joint5_servo" joint="joint5" kp="2.479" kv="1.24" ctrlrange="-2.9671 2.9671"/>
    <position name="joint6_servo" joint="joint6" kp="2.417" kv="1.208" ctrlrange="-2.0944 2.0944"/>
    <position name="joint7_servo" joint="joint7" kp="1.646" kv="0.823" ctrlrange="-3.0543 3.0543"/>
  </actuator>
</mujoco>
