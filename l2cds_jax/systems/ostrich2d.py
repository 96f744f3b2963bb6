"""ostrich2d: 11 DoF, 8 PD servos, state 21 = qpos[1:] (10) + qvel (11)."""

from l2cds_jax.systems.biped import Biped


class Ostrich2d(Biped):
  name = "ostrich2d"
  action_dim = 8
  joint_names = ("root_x", "root_z", "root_rot", "thigh_r", "shin_r", "foot_r", "toe_r",
                 "thigh_l", "shin_l", "foot_l", "toe_l")
