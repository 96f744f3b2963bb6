"""A second stage tried for walker2d, NOT the shipped policy: warm-started from the shipped
stage-1 policy (ppo_walker2d.py: stays up, but walks at ~0.15 m/s) with more weight on the speed
term. In the 1M steps it ran (stopped to give the CPU to the ostrich) the eval speed went only
from 0.17 to 0.19 m/s, so it was not continued."""

import importlib.util
import pathlib


def get_config():
  spec = importlib.util.spec_from_file_location(
      "_ppo_walker2d_base", pathlib.Path(__file__).with_name("ppo_walker2d.py"))
  base = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(base)
  c = base.get_config()
  c.restore_from = "experiments/policies/walker2d"
  c.reward_velocity = 0.4
  c.reward_orientation = 0.05
  c.reward_pose = 0.55
  c.num_timesteps = 4_000_000
  c.num_evals = 5
  c.seed = 1
  return c
