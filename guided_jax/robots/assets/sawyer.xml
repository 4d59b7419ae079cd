<!--
  Rethink Robotics Sawyer, 7 DoF. guided_jax's own model: primitive (capsule) geometry only.
  Kinematics (body frames, joint axes, joint ranges) and inertials are robosuite 1.5.2's
  published values for its Sawyer (which follow Rethink's sawyer_description URDF); bodies
  link1..link7 / joints joint1..joint7 are robosuite's right_l0..right_l6 / right_j0..right_j6.
  The head (display) stays as a fixed, massive child of link1, as in robosuite; grippers,
  cameras, the pedestal and robosuite's near-massless helper bodies are dropped.
  Joint damping: robosuite's where it sets one (joints 6, 7), else our default. Armature of the
  big joints 1-4 is 0.2 (not a published figure) so that PD settling meets our 1 % criterion.
  Joint velocity limits (rad/s) and torque limits (N m) are Rethink's published values
  (sawyer_description URDF / Intera; the torques are also robosuite's motor ctrlrange).
  Actuators: position servos (PD) with per-joint gains, see guided_jax/robots/pd.py.
-->
<mujoco model="sawyer">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01" integrator="implicitfast"/>
  <default>
    <joint damping="0.1" armature="0.1"/>
    <geom type="capsule" contype="0" conaffinity="0" rgba="0.9 0.9 0.9 1" size="0.06"/>
  </default>
  <custom>
    <numeric name="velocity_limits" data="1.74 1.328 1.957 1.957 3.485 3.485 4.545"/>
    <numeric name="torque_limits" data="80 80 40 40 9 9 9"/>
  </custom>
  <worldbody>
    <body name="base" pos="0 0 0">
      <body name="link0" pos="0 0 0">
        <inertial pos="-0.0006241 -2.8025e-05 0.065404" quat="-0.209285 0.674441 0.227335 0.670558" mass="2.0687" diaginertia="0.00740351 0.00681776 0.00672942"/>
        <geom fromto="0 0 0 0 0 0.08" size="0.07"/>
        <body name="link1" pos="0 0 0.08">
          <inertial pos="0.024366 0.010969 0.14363" quat="0.894823 0.00899958 -0.170275 0.412573" mass="5.3213" diaginertia="0.0651588 0.0510944 0.0186218"/>
          <joint name="joint1" axis="0 0 1" range="-3.0503 3.0503" armature="0.2"/>
          <geom fromto="0 0 0 0 0 0.237" size="0.07"/>
          <geom fromto="0 0 0.237 0.081 0.05 0.237"/>
          <body name="head" pos="0 0 0.2965">
            <inertial pos="0.0053207 -2.6549e-05 0.1021" quat="0.999993 7.08405e-05 -0.00359857 -0.000626247" mass="1.5795" diaginertia="0.0118334 0.00827089 0.00496574"/>
          </body>
          <body name="link2" pos="0.081 0.05 0.237" quat="0.5 -0.5 0.5 0.5">
            <inertial pos="-0.0030849 -0.026811 0.092521" quat="0.424888 0.891987 0.132364 -0.0794296" mass="4.505" diaginertia="0.0224339 0.0221624 0.0097097"/>
            <joint name="joint2" axis="0 0 1" range="-3.8095 2.2736" armature="0.2"/>
            <geom fromto="0 0 0 0 0 0.1425"/>
            <geom fromto="0 0 0.1425 0 -0.14 0.1425" size="0.055"/>
            <body name="link3" pos="0 -0.14 0.1425" quat="0.707107 0.707107 0 0">
              <inertial pos="-0.00016044 -0.014967 0.13582" quat="0.707831 -0.0524761 0.0516007 0.702537" mass="1.745" diaginertia="0.0257928 0.025506 0.00292515"/>
              <joint name="joint3" axis="0 0 1" range="-3.0426 3.0426" armature="0.2"/>
              <geom fromto="0 0 0 0 -0.042 0.26" size="0.05"/>
              <body name="link4" pos="0 -0.042 0.26" quat="0.707107 -0.707107 0 0">
                <inertial pos="-0.0048135 -0.0281 -0.084154" quat="0.902999 0.385391 -0.0880901 0.168247" mass="2.5097" diaginertia="0.0102404 0.0096997 0.00369622"/>
                <joint name="joint4" axis="0 0 1" range="-3.0439 3.0439" armature="0.2"/>
                <geom fromto="0 0 0 0 0 -0.1265" size="0.05"/>
                <geom fromto="0 0 -0.1265 0 -0.125 -0.1265" size="0.05"/>
                <body name="link5" pos="0 -0.125 -0.1265" quat="0.707107 0.707107 0 0">
                  <inertial pos="-0.0018844 0.0069001 0.1341" quat="0.803612 0.031257 -0.0298334 0.593582" mass="1.1136" diaginertia="0.0136549 0.0135493 0.00127353"/>
                  <joint name="joint5" axis="0 0 1" range="-2.9761 2.9761"/>
                  <geom fromto="0 0 0 0 0.031 0.275" size="0.045"/>
                  <body name="link6" pos="0 0.031 0.275" quat="0.707107 -0.707107 0 0">
                    <inertial pos="0.0061133 -0.023697 0.076416" quat="0.404076 0.9135 0.0473125 0.00158335" mass="1.5625" diaginertia="0.00474131 0.00422857 0.00190672"/>
                    <joint name="joint6" axis="0 0 1" range="-2.9761 2.9761" damping="0.2"/>
                    <geom fromto="0 0 0 0 0 0.1053" size="0.04"/>
                    <geom fromto="0 0 0.1053 0 -0.11 0.1053" size="0.04"/>
                    <body name="link7" pos="0 -0.11 0.1053" quat="0.0616248 0.06163 -0.704416 0.704416">
                      <inertial pos="-8.0726e-06 0.0085838 -0.0049566" quat="0.479044 0.515636 -0.513069 0.491322" mass="0.3292" diaginertia="0.000360258 0.000311068 0.000214974"/>
                      <joint name="joint7" axis="0 0 1" range="-4.7124 4.7124" damping="0.1"/>
                      <geom fromto="0 0 -0.02 0 0 0.024" size="0.035"/>
                      <site name="ee_site" pos="0 0 0.024" quat="0.707105 0 0 0.707108" size="0.01" rgba="1 0.3 0.3 1"/>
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
    <position name="joint1_servo" joint="joint1" kp="25.24" kv="12.62" ctrlrange="-3.0503 3.0503"/>
    <position name="joint2_servo" joint="joint2" kp="24.37" kv="12.18" ctrlrange="-3.8095 2.2736"/>
    <position name="joint3_servo" joint="joint3" kp="8.797" kv="4.398" ctrlrange="-3.0426 3.0426"/>
    <position name="joint4_servo" joint="joint4" kp="10.01" kv="5.004" ctrlrange="-3.0439 3.0439"/>
    <position name="joint5_servo" joint="joint5" kp="2.114" kv="1.057" ctrlrange="-2.9761 2.9761"/>
    <position name="joint6_servo" joint="joint6" kp="1.728" kv="0.8642" ctrlrange="-2.9761 2.9761"/>
    <position name="joint7_servo" joint="joint7" kp="1.606" kv="0.8031" ctrlrange="-4.7124 4.7124"/>
  </actuator>
</mujoco>
