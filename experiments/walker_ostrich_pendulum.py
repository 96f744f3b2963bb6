"""walker2d, ostrich2d and pendulum in one model: one shared latent, one latent dynamics F,
three encoder/decoder pairs; the NN loss runs over all three pairs. The method claims more
than pairs of systems; this checks it, with all six cross paths."""

from l2cds_jax.config import loader as config_lib

# Half the main job's CPU steps (a third system costs a third more per step); FD/PV from halfway.
CPU = {"train.steps": 8000, "train.batch_size": 2048, "train.checkpoint_every": 2000,
       "loss.dynamics_start": 4000}


def get_config(scale="full"):
  walker_ostrich = config_lib.load_module("walker_ostrich")
  c = walker_ostrich.get_config()  # the walker-ostrich model and objective
  c.systems = ("walker2d", "ostrich2d", "pendulum")
  # Not yet run with the main pair's match term: over three pairs it costs three times the main
  # job's, and the published three-system results were made without it.
  c.loss.weights.match = 0.0
  return config_lib.at_scale(c, scale, CPU)
