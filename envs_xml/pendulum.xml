<!-- pendulum: one hinge, a 10 kg point-like bob on a 0.6 m massless-like rod, one torque motor.
     The PD law that tracks the phase-indexed target lives in l2cds_jax/systems/pendulum.py,
     so that collection noise can be added in torque units, as the original did. -->
<mujoco model="pendulum">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast"/>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.7 0.9" rgb2="0.95 0.97 1" width="32" height="32"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.85 0.85 0.85" rgb2="0.72 0.72 0.72" width="64" height="64"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true"/>
  </asset>
  <worldbody>
    <light pos="0 -1 2" dir="0 1 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" contype="0" conaffinity="0" material="grid" rgba="1 1 1 1"/>
    <geom name="pivot" type="box" pos="0 0.02 1.2" size="0.08 0.01 0.02" contype="0" conaffinity="0" rgba="0.3 0.3 0.3 1"/>
    <camera name="track" pos="0 -2.6 0.9" xyaxes="1 0 0 0 0 1"/>
    <body name="pole" pos="0 0 1.2">
      <joint name="theta" type="hinge" axis="0 -1 0" damping="0.05"/>
      <geom name="rod" type="capsule" fromto="0 0 0 0 0 -0.6" size="0.01" mass="0.001" rgba="0.3 0.3 0.3 1"/>
      <geom name="bob" type="sphere" pos="0 0 -0.6" size="0.06" mass="10" rgba="0.8 0.3 0.3 1"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="theta" joint="theta" ctrlrange="-300 300"/>
  </actuator>
</mujoco>
