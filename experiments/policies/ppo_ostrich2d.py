"""PPO hyperparameters for the ostrich2d walking policy: the walker's (ppo_walker2d.py), except
for the system and its reward weights."""

import pathlib

from l2cds_jax import config


def get_config():
  c = config.load(str(pathlib.Path(__file__).with_name("ppo_walker2d.py")))
  c.system = "ostrich2d"
  # Reward weights (velocity, orientation, pose). The original's (0.05, 0.15, 0.8) stepped in
  # place; the walker's 0.25 on velocity still gave v_x ~ 0 after 3M steps, so 0.35 here, taken
  # from the pose term, which stays the largest.
  c.reward_velocity = 0.35
  c.reward_orientation = 0.15
  c.reward_pose = 0.5
  # Its keyframes carry no forward travel, so tracking them pays as well in place: at the
  # walker's 0.5 m/s width the speed term is flat at v = 0 (0.35 exp(-4) = 0.006) and a
  # first walking stage here stood still (v_x -0.04 m/s at 3.4M steps). The original's
  # width of 1 m/s gives a slope at v = 0.
  c.reward_velocity_width = 1.0
  # Its 11 DoF step at about 0.76x the walker's rate: fewer steps for the same budget.
  c.walk_timesteps = 12_000_000
  c.num_timesteps = 8_000_000
  return c
