"""walker2d <-> ostrich2d (paper Sec. 4.3): latent 8, AE/NN/FD/PV = 1/1/1e3/1e3, σ 0.02.

The recipe (experiments/results/recipe_search.md has the search): the original code's
reductions (AE/FD/PV means over coordinates, NN a sum) and its speed term (weight 1), and FD/PV
switched on halfway, so the codes first fuse under AE + NN and the dynamics then shape a fused
latent. With the paper's sums and FD/PV from step 0 the codes stay apart (cross projections
3-4x their sampling floor, gait phases unaligned). σ is 0.02, four times the paper's 5e-3:
chosen on validation seeds (round 8 of the search), where it brought both cross paths closer
to their floors.

`ablation_members()` gives the paper's Table 1 ablations over 5 seeds (experiments/ablation.py
trains them all at once). By default one full-model run.
"""

from l2cds_jax.config import loader as config_lib

FULL = dict(ae=1.0, nn=1.0, fd=1e3, pv=1e3, speed=1.0, match=0.0)  # the paper's terms
# The full model with the match term beside NN (Sinkhorn, the default loss.match), weight
# chosen on validation in round 10 of the search: the main job's objective.
WITH_MATCH = dict(FULL, match=1.0)
NOISE = 0.02
# The CPU default: the length the recipe was chosen at on validation (round 10 of the search:
# 8,000 steps at batch 2048, FD/PV from step 4,000), about 15 minutes of training on 2 cores.
# The previous default, 16,000 steps, was not chosen on validation and scored worse on test.
CPU = {"train.steps": 8000, "train.batch_size": 2048, "train.checkpoint_every": 2000,
       "loss.dynamics_start": 4000}


# The paper's σ: its Table 1 compares the models with this noise and without it.
PAPER_NOISE = 5e-3


def ablation_members(seeds=(0, 1, 2, 3, 4), with_match=False):
  """The paper's ablations (full, no FD+PV, no NN; each with the paper's noise and without) ×
  seeds; `with_match`: one row more, the full model with the match term at the paper's noise."""
  variants = {
      "full": dict(weights=FULL, noise=PAPER_NOISE),
      "full_nonoise": dict(weights=FULL, noise=0.0),
      "no_fdpv": dict(weights=dict(FULL, fd=0.0, pv=0.0), noise=PAPER_NOISE),
      "no_fdpv_nonoise": dict(weights=dict(FULL, fd=0.0, pv=0.0), noise=0.0),
      "no_nn": dict(weights=dict(FULL, nn=0.0), noise=PAPER_NOISE),
      "no_nn_nonoise": dict(weights=dict(FULL, nn=0.0), noise=0.0),
  }
  if with_match:
    variants["full_match"] = dict(weights=WITH_MATCH, noise=PAPER_NOISE)
  return [dict(name=f"{v}/s{s}", group=v, seed=s, **cfg) for v, cfg in variants.items() for s in seeds]


def get_config(scale="full"):
  c = config_lib.base_config()
  c.systems = ("walker2d", "ostrich2d")
  c.model.latent_dim = 8
  c.loss.weights.update(WITH_MATCH)
  c.loss.noise = NOISE
  c.loss.reduction = "original"
  c.loss.dynamics_start = 36_000  # half of training, as in the CPU runs the recipe was chosen by
  c.train.steps = 72_000
  c.train.batch_size = 4096
  c.train.log_every = 100
  c.train.checkpoint_every = 2000
  c.train.eval_every = 1000
  return config_lib.at_scale(c, scale, CPU)
