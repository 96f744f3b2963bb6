"""walker2d <-> pendulum (paper Sec. 4.2): latent 4, AE/NN/FD/PV = 1/1/1/1, σ 0.1.

The recipe of the main pair (experiments/walker_ostrich.py), chosen for this pair on validation
data in round 7 of experiments/results/recipe_search.md: the original code's reductions (AE/FD/PV
means over coordinates, NN a sum) and its speed term (weight 1), FD/PV switched on halfway, and
a latent of 4 instead of the paper's 2 (latent 2: the cross paths 3.2x / 1.4x their floors on
validation, against 1.95x / 1.19x). The FD/PV weights are the original code's 1 (the paper's
table says 1e-3; 1e3, the main pair's, was worse here: 4.1x / 2.0x).

The paper's objective as written: --config.model.latent_dim=2 --config.loss.reduction=paper
--config.loss.weights.speed=0 --config.loss.dynamics_start=0.
"""

from l2cds_jax import config as config_lib

# The CPU default: the length the recipe was chosen at (8,000 steps at batch 2048).
CPU = {"train.steps": 8000, "train.batch_size": 2048, "train.checkpoint_every": 1000,
       "loss.dynamics_start": 4000}


def get_config(scale="full"):
  walker_ostrich = config_lib.load_module("walker_ostrich")
  c = walker_ostrich.get_config()  # the main pair's recipe, length and batch at full scale
  c.systems = ("walker2d", "pendulum")
  c.model.latent_dim = 4
  c.loss.weights.update(ae=1.0, nn=1.0, fd=1.0, pv=1.0, speed=1.0, match=0.0)  # chosen without the match term
  c.loss.noise = 0.1
  return config_lib.at_scale(c, scale, CPU)
