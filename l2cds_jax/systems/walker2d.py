"""walker2d: 9 DoF, 6 PD servos, state 17 = qpos[1:] (8) + qvel (9)."""

from l2cds_jax.systems.biped import Biped


class Walker2d(Biped):
  name = "walker2d"
  action_dim = 6
  joint_names = ("root_x", "root_z", "root_rot",
                 "thigh_r", "shin_r", "foot_r", "thigh_l", "shin_l", "foot_l")
