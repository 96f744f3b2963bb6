"""PPO hyperparameters for the ostrich2d walking policy: the walker's (ppo_walker2d.py), except
for the system and its reward weights."""

import pathlib

from l2cds_jax.config import loader


def get_config():
  c = loader.from_file(str(pathlib.Path(__file__).with_name("ppo_walker2d.py")))
  c.system = "ostrich2d"
  # Reward weights (velocity, orientation, pose). The original's (0.05, 0.15, 0.8) stepped in
  # place; the walker's 0.25 on velocity still gave v_x ~ 0 after 3M steps, so 0.35 here, taken
  # from the pose term, which stays the largest.
  c.reward_velocity = 0.35
  c.reward_orientation = 0.15
  c.reward_pose = 0.5
  # The original's width of 1 m/s: on the old keyframes, which did not advance, the walker's
  # 0.5 m/s made the speed term flat at v = 0 and a walking stage stood still.
  c.reward_velocity_width = 1.0
  return c
