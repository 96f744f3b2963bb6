"""PPO hyperparameters for the ostrich2d walking policy (brax ppo.train on MJX, 2-core CPU):
the walker's (ppo_walker2d.py), except for the system, its reward weights and the budget."""

import pathlib

from l2cds_jax import config


def get_config():
  c = config.load(str(pathlib.Path(__file__).with_name("ppo_walker2d.py")))
  c.system = "ostrich2d"
  # Reward weights (velocity, orientation, pose). The original's (0.05, 0.15, 0.8)
  # gave a policy that stepped in place (v_x ~ 0 after 4M steps): the speed term was too weak
  # to pay for progress, so velocity gets 0.35 here (the walker's 0.25 still gave v_x ~ 0 after
  # 3M steps), taken from the pose term, which stays the largest.
  c.reward_velocity = 0.35
  c.reward_orientation = 0.15
  c.reward_pose = 0.5
  c.num_timesteps = 10_000_000
  c.num_evals = 11
  return c
