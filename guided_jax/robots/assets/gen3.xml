<!--
  Kinova Gen3 (Ultra lightweight, 7 DoF). guided_jax's own model: primitive (capsule) geometry only.
  Kinematics (body frames, joint axes, joint ranges) and inertials are robosuite 1.5.2's
  published values for its Kinova3 (which follow Kinova's published Gen3 frames: base to joint 2
  0.2848 m, joint 2 to 4 0.4208 m, 4 to 6 0.3144 m, 6 to 7 0.1059 m, joint 7 to flange 0.0615 m);
  bodies link1..link7 / joints joint1..joint7 are robosuite's shoulder_link .. Bracelet_Link /
  Actuator1..Actuator7. Joints 1, 3, 5, 7 are continuous (unlimited) on the arm and in
  robosuite; here they get the finite range -pi..pi. Joint damping is robosuite's. Armature of
  the large joints 1-4 is 0.2 (not a published figure) so that PD settling meets our criteria.
  Joint velocity limits (rad/s): Kinova's Gen3 hard limits, 80 deg/s for the large actuators
  (joints 1-4) and 70 deg/s for the small ones (joints 5-7).
  Torque limits (N m): robosuite's motor ctrlrange, from the Kinova Gen3 user guide
  (32 N m joints 1-5, 13 N m joints 6-7, as robosuite has them).
  Actuators: position servos (PD) with per-joint gains, see guided_jax/robots/pd.py.
-->
<mujoco model="gen3">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01" integrator="implicitfast"/>
  <default>
    <joint damping="0.1" armature="0.1"/>
    <geom type="capsule" contype="0" conaffinity="0" rgba="0.9 0.9 0.9 1" size="0.06"/>
  </default>
  <custom>
    <numeric name="velocity_limits" data="1.3963 1.3963 1.3963 1.3963 1.2217 1.2217 1.2217"/>
    <numeric name="torque_limits" data="32 32 32 32 32 13 13"/>
  </custom>
  <worldbody>
    <body name="base" pos="0 0 0">
      <body name="link0" pos="0 0 0">
        <geom fromto="0 0 0 0 0 0.15643" size="0.05"/>
        <body name="link1" pos="0 0 0.15643" quat="-3.67321e-06 1 0 0">
          <inertial pos="-2.3e-05 -0.010364 -0.07336" quat="0.707051 0.0451246 -0.0453544 0.704263" mass="1.3773" diaginertia="0.00488868 0.00457 0.00135132"/>
          <joint name="joint1" axis="0 0 1" range="-3.1416 3.1416" damping="0.1" armature="0.2"/>
          <geom fromto="0 0 0 0 0.005375 -0.12838" size="0.05"/>
          <body name="link2" pos="0 0.005375 -0.12838" quat="0.707105 0.707108 0 0">
            <inertial pos="-4.4e-05 -0.09958 -0.013278" quat="0.482348 0.516286 -0.516862 0.483366" mass="1.1636" diaginertia="0.0113017 0.011088 0.00102532"/>
            <joint name="joint2" axis="0 0 1" range="-2.41 2.41" damping="0.1" armature="0.2"/>
            <geom fromto="0 0 0 0 -0.21038 -0.006375" size="0.045"/>
            <body name="link3" pos="0 -0.21038 -0.006375" quat="0.707105 -0.707108 0 0">
              <inertial pos="-4.4e-05 -0.006641 -0.117892" quat="0.706144 0.0213722 -0.0209128 0.707437" mass="1.1636" diaginertia="0.0111633 0.010932 0.00100671"/>
              <joint name="joint3" axis="0 0 1" range="-3.1416 3.1416" damping="0.1" armature="0.2"/>
              <geom fromto="0 0 0 0 0.006375 -0.21038" size="0.045"/>
              <body name="link4" pos="0 0.006375 -0.21038" quat="0.707105 0.707108 0 0">
                <inertial pos="-1.8e-05 -0.075478 -0.015006" quat="0.483678 0.515961 -0.515859 0.483455" mass="0.9302" diaginertia="0.00834839 0.008147 0.000598606"/>
                <joint name="joint4" axis="0 0 1" range="-2.66 2.66" damping="0.1" armature="0.2"/>
                <geom fromto="0 0 0 0 -0.20843 -0.006375" size="0.04"/>
                <body name="link5" pos="0 -0.20843 -0.006375" quat="0.707105 -0.707108 0 0">
                  <inertial pos="1e-06 -0.009432 -0.063883" quat="0.703558 0.0707492 -0.0707492 0.703558" mass="0.6781" diaginertia="0.00165901 0.001596 0.000346988"/>
                  <joint name="joint5" axis="0 0 1" range="-3.1416 3.1416" damping="0.1"/>
                  <geom fromto="0 0 0 0 0.00017505 -0.10593" size="0.035"/>
                  <body name="link6" pos="0 0.00017505 -0.10593" quat="0.707105 0.707108 0 0">
                    <inertial pos="1e-06 -0.045483 -0.00965" quat="0.44426 0.550121 -0.550121 0.44426" mass="0.6781" diaginertia="0.00170087 0.001641 0.00035013"/>
                    <joint name="joint6" axis="0 0 1" range="-2.23 2.23" damping="0.01"/>
                    <geom fromto="0 0 0 0 -0.10593 -0.00017505" size="0.035"/>
                    <body name="link7" pos="0 -0.10593 -0.00017505" quat="0.707105 -0.707108 0 0">
                      <inertial pos="-0.000281 -0.011402 -0.029798" quat="0.601961 0.40663 -0.381169 0.571843" mass="0.5006" diaginertia="0.000657515 0.000586793 0.000320693"/>
                      <joint name="joint7" axis="0 0 1" range="-3.1416 3.1416" damping="0.01"/>
                      <geom fromto="0 0 0 0 0 -0.0615" size="0.035"/>
                      <site name="ee_site" pos="0 0 -0.0615" quat="0 0.707105 -0.707108 0" size="0.01" rgba="1 0.3 0.3 1"/>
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
    <position name="joint1_servo" joint="joint1" kp="11.92" kv="5.96" ctrlrange="-3.1416 3.1416"/>
    <position name="joint2_servo" joint="joint2" kp="16.45" kv="8.227" ctrlrange="-2.4100 2.4100"/>
    <position name="joint3_servo" joint="joint3" kp="5.293" kv="2.646" ctrlrange="-3.1416 3.1416"/>
    <position name="joint4_servo" joint="joint4" kp="6.649" kv="3.324" ctrlrange="-2.6600 2.6600"/>
    <position name="joint5_servo" joint="joint5" kp="1.734" kv="0.8669" ctrlrange="-3.1416 3.1416"/>
    <position name="joint6_servo" joint="joint6" kp="1.804" kv="0.9022" ctrlrange="-2.2300 2.2300"/>
    <position name="joint7_servo" joint="joint7" kp="1.611" kv="0.8054" ctrlrange="-3.1416 3.1416"/>
  </actuator>
</mujoco>
