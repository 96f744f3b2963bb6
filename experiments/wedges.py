"""The aperiodic wedges pair of the paper's appendix C: two mirror-image contracting swirls."""

from l2cds_jax import config as config_lib


def get_config():
  c = config_lib.base_config()
  c.systems = ("wedges_a", "wedges_b")
  c.state_dims = {"wedges_a": 2, "wedges_b": 2}
  c.model.latent_dim = 2
  c.model.hidden = (64, 64)
  # A first-order system: no pose/velocity split in its state, so no PV term.
  c.loss.weights = dict(ae=1.0, nn=1.0, fd=10.0, pv=0.0, speed=0.0)
  c.loss.noise = 0.01
  c.train.steps = 3000
  c.train.batch_size = 1024
  c.train.log_every = 100
  c.train.checkpoint_every = 1000
  return c
