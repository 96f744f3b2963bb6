<!-- pendulum: one hinge, a 10 kg point-like bob on a 0.6 m massless-like rod, one torque motor.
     The PD law that tracks the phase-indexed target lives in l2cds_jax/systems/pendulum.py,
     so that collection noise can be added in torque units, as the original did. -->
<mujoco model="pendulum">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast"/>
  <worldbody>
    <light pos="0 -1 2" dir="0 1 -1" directional="true"/>
    <body name="pole" pos="0 0 1.2">
      <camera name="track" pos="0 -2.5 -0.3" xyaxes="1 0 0 0 0 1"/>
      <joint name="theta" type="hinge" axis="0 -1 0" damping="0.05"/>
      <geom name="rod" type="capsule" fromto="0 0 0 0 0 -0.6" size="0.01" mass="0.001" rgba="0.3 0.3 0.3 1"/>
      <geom name="bob" type="sphere" pos="0 0 -0.6" size="0.06" mass="10" rgba="0.8 0.3 0.3 1"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="theta" joint="theta" ctrlrange="-300 300"/>
  </actuator>
</mujoco>
