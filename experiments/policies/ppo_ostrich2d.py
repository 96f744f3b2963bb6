"""PPO hyperparameters for the ostrich2d walking policy (brax ppo.train on MJX, 2-core CPU):
the walker's (ppo_walker2d.py), except for the system, its reward weights and the budget."""

import importlib.util
import pathlib


def get_config():
  spec = importlib.util.spec_from_file_location(
      "_ppo_walker2d_base", pathlib.Path(__file__).with_name("ppo_walker2d.py"))
  base = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(base)
  c = base.get_config()
  c.system = "ostrich2d"
  # Reward weights (velocity, orientation, pose). The original's (0.05, 0.15, 0.8)
  # gave a policy that stepped in place (v_x ~ 0 after 4M steps): the speed term was too weak
  # to pay for progress, so velocity gets 0.35 here (the walker's 0.25 still gave v_x ~ 0 after
  # 3M steps), taken from the pose term, which stays the largest.
  c.reward_velocity = 0.35
  c.reward_orientation = 0.15
  c.reward_pose = 0.5
  c.num_timesteps = 7_000_000
  c.num_evals = 8
  return c
