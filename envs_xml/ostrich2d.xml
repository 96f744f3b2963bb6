<!-- ostrich2d: a planar bird-like biped, 11 DoF (root x, z, rotation; thigh, shin,
     tarsometatarsus ("foot"), toe per leg), 8 PD servos. Geometry follows the original DART
     model, standing 0.155 m higher than the walker; z up. All hinges about -y, as for the
     walker. Only the toes collide with the floor. -->
<mujoco model="ostrich2d">
  <compiler angle="radian" autolimits="true"/>
  <!-- Newton, not CG: at 4 iterations CG left the friction cone unconverged and feet on the
       floor slid at ~0.2 m/s (tests/test_systems.py::test_feet_grip_the_floor); Newton at 4
       grips like 50 do, for 12-20% fewer env steps/s in the MJX PPO env (README). -->
  <option timestep="0.01" integrator="implicitfast" solver="Newton" iterations="4" ls_iterations="8"/>
  <default>
    <joint damping="0.1" armature="0.01" limited="true"/>
    <geom contype="0" conaffinity="0" friction="0.9 0.1 0.1" rgba="0.4 0.5 0.8 1"/>
    <!-- kp 300 / kv 30, not the original's 75 / 7.5: at 75 the leg's natural frequency (about
         4 rad/s) lies below the gait's 6.3 rad/s and the swing needs offsets past the policy's
         bound. timeconst: each command passes a first-order filter of one control step
         (0.05 s), so step-to-step chatter reaches the joint at under half its size. The
         reference's commands are a feedforward table (l2cds_jax/systems/servo.py). -->
    <position kp="300" kv="30" forcerange="-300 300" timeconst="0.05"/>
  </default>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.7 0.9" rgb2="0.95 0.97 1" width="32" height="32"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.85 0.85 0.85" rgb2="0.72 0.72 0.72" width="64" height="64"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true"/>
  </asset>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" contype="1" conaffinity="1" material="grid" rgba="1 1 1 1"/>
    <body name="pelvis" pos="0 0 1.405">
      <camera name="track" mode="trackcom" pos="0 -3.2 -0.3" xyaxes="1 0 0 0 0 1"/>
      <joint name="root_x" type="slide" axis="1 0 0" limited="false" damping="0" armature="0"/>
      <joint name="root_z" type="slide" axis="0 0 1" limited="false" damping="0" armature="0"/>
      <joint name="root_rot" type="hinge" axis="0 -1 0" limited="false" damping="0" armature="0"/>
      <geom name="pelvis" type="capsule" fromto="0 0 -0.2 0 0 0.2" size="0.05" mass="3.52"/>
      <body name="thigh_r" pos="0 0 -0.25">
        <joint name="thigh_r" type="hinge" axis="0 -1 0" range="-0.785 1.57"/>
        <geom name="thigh_r" type="capsule" fromto="0 0 0 0 0 -0.25" size="0.05" mass="3.93"/>
        <body name="shin_r" pos="0 0 -0.25">
          <joint name="shin_r" type="hinge" axis="0 -1 0" range="-2.618 0"/>
          <geom name="shin_r" type="capsule" fromto="0 0 0 0 0 -0.45" size="0.04" mass="2.71"/>
          <body name="foot_r" pos="0 0 -0.45">
            <joint name="foot_r" type="hinge" axis="0 -1 0" range="0 2.618"/>
            <geom name="foot_r" type="capsule" fromto="0 0 0 0 0 -0.39" size="0.04" mass="2.71"/>
            <body name="toe_r" pos="0 0 -0.39">
              <joint name="toe_r" type="hinge" axis="0 -1 0" range="-1.571 1.571"/>
              <geom name="toe_r" type="capsule" fromto="-0.05 0 0 0.15 0 0" size="0.06" mass="2.94"
                    contype="1" conaffinity="1"/>
            </body>
          </body>
        </body>
      </body>
      <body name="thigh_l" pos="0 0 -0.25">
        <joint name="thigh_l" type="hinge" axis="0 -1 0" range="-0.785 1.57"/>
        <geom name="thigh_l" type="capsule" fromto="0 0 0 0 0 -0.25" size="0.05" mass="3.93" rgba="0.25 0.3 0.6 1"/>
        <body name="shin_l" pos="0 0 -0.25">
          <joint name="shin_l" type="hinge" axis="0 -1 0" range="-2.618 0"/>
          <geom name="shin_l" type="capsule" fromto="0 0 0 0 0 -0.45" size="0.04" mass="2.71" rgba="0.25 0.3 0.6 1"/>
          <body name="foot_l" pos="0 0 -0.45">
            <joint name="foot_l" type="hinge" axis="0 -1 0" range="0 2.618"/>
            <geom name="foot_l" type="capsule" fromto="0 0 0 0 0 -0.39" size="0.04" mass="2.71" rgba="0.25 0.3 0.6 1"/>
            <body name="toe_l" pos="0 0 -0.39">
              <joint name="toe_l" type="hinge" axis="0 -1 0" range="-1.571 1.571"/>
              <geom name="toe_l" type="capsule" fromto="-0.05 0 0 0.15 0 0" size="0.06" mass="2.94"
                    contype="1" conaffinity="1" rgba="0.25 0.3 0.6 1"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="thigh_r" joint="thigh_r"/>
    <position name="shin_r" joint="shin_r"/>
    <position name="foot_r" joint="foot_r"/>
    <position name="toe_r" joint="toe_r"/>
    <position name="thigh_l" joint="thigh_l"/>
    <position name="shin_l" joint="shin_l"/>
    <position name="foot_l" joint="foot_l"/>
    <position name="toe_l" joint="toe_l"/>
  </actuator>
</mujoco>
