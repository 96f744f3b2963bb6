"""walker2d <-> pendulum (paper Sec. 4.2): latent 2, AE/NN/FD/PV = 1/1/1/1, σ 0.1.

The original code used FD/PV weights 1; the paper's table says 1e-3. We follow the code;
override with --config.loss.weights="{'ae':1,'nn':1,'fd':1e-3,'pv':1e-3,'speed':0}".
"""

from l2cds_jax import config as config_lib

CPU = {"train.steps": 6000, "train.batch_size": 2048, "train.checkpoint_every": 1000}


def get_config(scale="full"):
  c = config_lib.base_config()
  c.systems = ("walker2d", "pendulum")
  c.state_dims = {"walker2d": 17, "pendulum": 2}
  c.model.latent_dim = 2
  c.loss.weights = dict(ae=1.0, nn=1.0, fd=1.0, pv=1.0, speed=0.0)
  c.loss.noise = 0.1
  c.train.steps = 72_000
  c.train.batch_size = 4096
  c.train.log_every = 100
  c.train.checkpoint_every = 2000
  c.train.eval_every = 1000
  return config_lib.at_scale(c, scale, CPU)
