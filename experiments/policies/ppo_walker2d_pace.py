"""A third-stage try for walker2d, NOT shipped: warm-started from the shipped policy
(experiments/policies/walker2d: stays up, but shuffles at ~0.15 m/s), same reward, plus the env's
lag termination (l2cds_jax/policies/env.py): an episode ends once the root falls lag_limit metres
(leaky) behind a point moving at 1 m/s, so only walking faster than 1 - 0.4 lag_limit m/s keeps
earning the per-step reward.

What it measured (train-time eval, 64 episodes with noise and pushes; runs/policies/, not kept):
- lag_limit 0.5: in 7.2M steps the speed rose from 0.45 to 0.86 m/s, but episodes stayed ~34
  steps: the policy lunged forward and fell, even without noise or pushes (16 of 16 episodes
  within 100 steps), since an episode that ends by lag anyway gives a fall little to lose.
- lag_limit 1.0 (this file): in 5.1M steps 0.33 -> 0.52 m/s, episodes 39 -> 52 steps; without
  noise or pushes, 13 of 16 episodes of its 4.1M-step checkpoint fell within 100 steps (the
  shipped policy: 72% never fall in 1000 steps without perturbations, 25% with them).
Faster but falling is worse data for L2CDS than slow and standing, so the shipped policy stays.

Measured with the earlier CG solver settings, under which the feet slid (see
envs_xml/walker2d.xml), and warm-started from the policy shipped then; not rerun since.
"""

import pathlib

from l2cds_jax import config


def get_config():
  c = config.load(str(pathlib.Path(__file__).with_name("ppo_walker2d.py")))
  c.restore_from = "experiments/policies/walker2d"
  c.lag_limit = 1.0
  c.num_timesteps = 10_000_000
  c.num_evals = 11
  c.seed = 2
  return c
