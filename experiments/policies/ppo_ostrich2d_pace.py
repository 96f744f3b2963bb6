"""A fourth-stage try for ostrich2d, NOT shipped: warm-started from the shipped policy
(experiments/policies/ostrich2d: steps in place), same reward, plus the env's lag termination
(see ppo_walker2d_pace.py, which tells what the same change did to the walker).

What it measured (train-time eval, 64 episodes with noise and pushes; runs/policies/, not kept):
- lag_limit 0.5: in 7.2M steps the speed rose from 0.47 to 0.82 m/s, episodes ~38 steps.
- lag_limit 1.0 (this file): in 4.1M steps 0.29 -> 0.61 m/s, episodes 36 -> 47 steps (the
  shipped policy's train-time eval episodes: 227 steps).
Stopped with the walker's runs, for the same reason.

Measured with the earlier CG solver settings, under which the feet slid (see
envs_xml/walker2d.xml), and warm-started from the policy shipped then; not rerun since.
"""

import pathlib

from l2cds_jax import config


def get_config():
  c = config.load(str(pathlib.Path(__file__).with_name("ppo_ostrich2d.py")))
  c.restore_from = "experiments/policies/ostrich2d"
  c.lag_limit = 1.0
  c.num_timesteps = 10_000_000
  c.num_evals = 11
  c.seed = 2
  return c
