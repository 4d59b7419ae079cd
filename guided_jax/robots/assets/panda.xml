<!--
  Franka Emika Panda, 7 DoF. guided_jax's own model: primitive (capsule) geometry only.
  Kinematics (body frames, joint axes, joint ranges) follow Franka's published DH parameters
  (d1 = 0.333, d3 = 0.316, a3 = 0.0825, d5 = 0.384, a6 = 0.088, flange d = 0.107 m);
  inertials are the simplified published values robosuite 1.5.2 uses for its Panda.
  Joint velocity limits (rad/s) are Franka's datasheet values.
  Actuators: position servos (PD) with per-joint gains, see guided_jax/robots/pd.py.
-->
<mujoco model="panda">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01" integrator="implicitfast"/>
  <default>
    <joint damping="0.1" armature="0.1"/>
    <geom type="capsule" contype="0" conaffinity="0" rgba="0.9 0.9 0.9 1" size="0.06"/>
  </default>
  <custom>
    <numeric name="velocity_limits" data="2.175 2.175 2.175 2.175 2.61 2.61 2.61"/>
    <numeric name="torque_limits" data="87 87 87 87 12 12 12"/>
  </custom>
  <worldbody>
    <body name="base" pos="0 0 0">
      <body name="link0" pos="0 0 0">
        <inertial pos="0 0 0.05" mass="4" diaginertia="0.4 0.4 0.4"/>
        <geom fromto="0 0 0 0 0 0.25" size="0.07"/>
        <body name="link1" pos="0 0 0.333">
          <inertial pos="0 0 -0.07" mass="3" diaginertia="0.3 0.3 0.3"/>
          <joint name="joint1" axis="0 0 1" range="-2.8973 2.8973"/>
          <geom fromto="0 0 -0.13 0 0 0"/>
          <body name="link2" pos="0 0 0" quat="0.707107 -0.707107 0 0">
            <inertial pos="0 -0.1 0" mass="3" diaginertia="0.3 0.3 0.3"/>
            <joint name="joint2" axis="0 0 1" range="-1.7628 1.7628"/>
            <geom fromto="0 0 0 0 -0.2 0"/>
            <body name="link3" pos="0 -0.316 0" quat="0.707107 0.707107 0 0">
              <inertial pos="0.04 0 -0.05" mass="2" diaginertia="0.2 0.2 0.2"/>
              <joint name="joint3" axis="0 0 1" range="-2.8973 2.8973"/>
              <geom fromto="0 0 -0.12 0.0825 0 0" size="0.055"/>
              <body name="link4" pos="0.0825 0 0" quat="0.707107 0.707107 0 0">
                <inertial pos="-0.04 0.05 0" mass="2" diaginertia="0.2 0.2 0.2"/>
                <joint name="joint4" axis="0 0 1" range="-3.0718 -0.0698"/>
                <geom fromto="0 0 0 -0.0825 0.1 0" size="0.055"/>
                <body name="link5" pos="-0.0825 0.384 0" quat="0.707107 -0.707107 0 0">
                  <inertial pos="0 0 -0.15" mass="2" diaginertia="0.2 0.2 0.2"/>
                  <joint name="joint5" axis="0 0 1" range="-2.8973 2.8973"/>
                  <geom fromto="0 0 -0.26 0 0 0" size="0.05"/>
                  <body name="link6" pos="0 0 0" quat="0.707107 0.707107 0 0">
                    <inertial pos="0.06 0 0" mass="1.5" diaginertia="0.1 0.1 0.1"/>
                    <joint name="joint6" axis="0 0 1" range="-0.0175 3.7525" damping="0.01"/>
                    <geom fromto="0 0 0 0.088 0 0" size="0.045"/>
                    <body name="link7" pos="0.088 0 0" quat="0.707107 0.707107 0 0">
                      <inertial pos="0 0 0.08" mass="0.5" diaginertia="0.05 0.05 0.05"/>
                      <joint name="joint7" axis="0 0 1" range="-2.8973 2.8973" damping="0.01"/>
                      <geom fromto="0 0 0 0 0 0.107" size="0.04"/>
                      <site name="ee_site" pos="0 0 0.107" size="0.01" rgba="1 0.3 0.3 1"/>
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
    <position name="joint1_servo" joint="joint1" kp="38.37" kv="19.19" ctrlrange="-2.8973 2.8973"/>
    <position name="joint2_servo" joint="joint2" kp="40.99" kv="20.5" ctrlrange="-1.7628 1.7628"/>
    <position name="joint3_servo" joint="joint3" kp="20.2" kv="10.1" ctrlrange="-2.8973 2.8973"/>
    <position name="joint4_servo" joint="joint4" kp="18.51" kv="9.253" ctrlrange="-3.0718 -0.0698"/>
    <position name="joint5_servo" joint="joint5" kp="7.308" kv="3.654" ctrlrange="-2.8973 2.8973"/>
    <position name="joint6_servo" joint="joint6" kp="4.2" kv="2.1" ctrlrange="-0.0175 3.7525"/>
    <position name="joint7_servo" joint="joint7" kp="2.4" kv="1.2" ctrlrange="-2.8973 2.8973"/>
  </actuator>
</mujoco>
