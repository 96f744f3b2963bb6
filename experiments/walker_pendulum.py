"""walker2d <-> pendulum (paper Sec. 4.2): the main pair's objective, latent 8, AE/NN/FD/PV =
1/1/1e3/1e3, σ 0.02, the Sinkhorn match term at weight 10 (the main pair's: 1).

Chosen on validation states in round 12 of experiments/results/recipe_search.md: with the main
pair's objective (experiments/walker_ostrich.py) two seeds mapped walker -> pendulum at 1.27x /
1.20x the sampling floor and pendulum -> walker at 1.22x / 1.24x, R >= 0.99 both ways, where the
round-7 recipe (latent 4, FD/PV 1, σ 0.1, no match term) gave 2.01x / 1.16x with R 0.81 / 0.83.

The match weight 10 was chosen in round 18, validation states of seeds 10-12: at weight 1 every
seed's map is thrown when FD/PV switch on and one seed in three does not come back (round 13:
8.46x / 3.15x, R 0.59); at 10 all three come back, to 1.34-1.55x / 1.25-1.28x, R >= 0.99.
--config.loss.weights.match=1 gives round 12's objective.

The round-7 recipe: --config.model.latent_dim=4 --config.loss.weights.fd=1 --config.loss.weights.pv=1
--config.loss.weights.match=0 --config.loss.noise=0.1. The paper's objective as written adds
--config.model.latent_dim=2 --config.loss.reduction=paper --config.loss.weights.speed=0
--config.loss.dynamics_start=0.
"""

from l2cds_jax.config import loader as config_lib

# The CPU default: the length the recipe was chosen at (8,000 steps at batch 2048).
CPU = {"train.steps": 8000, "train.batch_size": 2048, "train.checkpoint_every": 1000,
       "loss.dynamics_start": 4000}


def get_config(scale="full"):
  walker_ostrich = config_lib.load_module("walker_ostrich")
  c = walker_ostrich.get_config()  # the main pair's objective, length and batch at full scale
  c.systems = ("walker2d", "pendulum")
  c.loss.weights.match = 10.0  # holds the two systems' maps through FD/PV's switch (round 18)
  return config_lib.at_scale(c, scale, CPU)
