"""Stage 2 of the walker2d policy: warm-started from stage 1 (ppo_walker2d.py, which learned to
stay up but walked at ~0.15 m/s), with more weight on the speed term so the gait moves at 1 m/s."""

import importlib.util
import pathlib


def get_config():
  spec = importlib.util.spec_from_file_location(
      "_ppo_walker2d_base", pathlib.Path(__file__).with_name("ppo_walker2d.py"))
  base = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(base)
  c = base.get_config()
  c.restore_from = "experiments/policies/walker2d_stage1"
  c.reward_velocity = 0.4
  c.reward_orientation = 0.05
  c.reward_pose = 0.55
  c.num_timesteps = 4_000_000
  c.num_evals = 5
  c.seed = 1
  return c
