"""The paper's Table 1 for walker2d <-> ostrich2d: full model, without FD+PV, without NN, each
with the paper's decoder/dynamics noise (σ 5e-3, not the main job's 0.02) and without it, 5 seeds
each: 30 members trained together in one vmapped program (`make ablation`).

WITH_MATCH_ROW adds a row, the full model with the match term (5 members more), as the main job
trains it (not in the paper). With ott-jax's solver it was off: every member then ran its
Sinkhorn iterations to the slowest member's count, and a try of the 35 members ran at 1.3 s or
more a step. The project's own solver (l2cds_jax/core/sinkhorn.py) skips the members that weigh the
term 0 and converges in a few dozen cheap iterations (docs/benchmarks.md)."""

from l2cds_jax.config import loader as config_lib

WITH_MATCH_ROW = True
CPU = {"train.steps": 4500, "train.batch_size": 256, "train.checkpoint_every": 500,
       "train.eval_every": 500, "loss.dynamics_start": 2250}


def get_config(scale="full"):
  walker_ostrich = config_lib.load_module("walker_ostrich")
  c = walker_ostrich.get_config()  # the full-scale model and objective of the main job
  c.members = walker_ostrich.ablation_members(seeds=(0, 1, 2, 3, 4), with_match=WITH_MATCH_ROW)
  c.outputs.figures = False
  c.outputs.ablation_table = True
  return config_lib.at_scale(c, scale, CPU)
