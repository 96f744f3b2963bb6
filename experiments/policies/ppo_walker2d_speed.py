"""A second stage tried for walker2d, NOT the shipped policy: warm-started from the shipped
stage-1 policy (ppo_walker2d.py: stays up, but walks at ~0.15 m/s) with more weight on the speed
term. In the 1M steps it ran (stopped to give the CPU to the ostrich) the eval speed went only
from 0.17 to 0.19 m/s, so it was not continued.

Measured with the earlier CG solver settings, under which the feet slid (see
envs_xml/walker2d.xml), and warm-started from the policy shipped then; not rerun since.
"""

import pathlib

from l2cds_jax import config


def get_config():
  c = config.load(str(pathlib.Path(__file__).with_name("ppo_walker2d.py")))
  c.restore_from = "experiments/policies/walker2d"
  c.reward_velocity = 0.4
  c.reward_orientation = 0.05
  c.reward_pose = 0.55
  c.num_timesteps = 4_000_000
  c.num_evals = 5
  c.seed = 1
  return c
