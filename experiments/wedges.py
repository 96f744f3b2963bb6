"""The aperiodic wedges pair of the paper's appendix C: two mirror-image contracting swirls."""

from l2cds_jax.config import loader as config_lib


def get_config(scale="full"):
  c = config_lib.base_config()
  c.systems = ("wedges_a", "wedges_b")
  c.model.latent_dim = 2
  c.model.hidden = (64, 64)
  # A first-order system: no pose/velocity split in its state, so no PV term. FD weight 100:
  # in a trial run (docs/results.md) FD weight 10 settled on a wrong map (mirror error 0.23
  # vs 0.03).
  c.loss.weights.update(ae=1.0, nn=1.0, fd=100.0, pv=0.0, speed=0.0)
  c.loss.noise = 0.01
  # Three seeds of that model, and one with the original code's (mean |F| - 1)^2 term.
  c.members = [dict(name=f"full/s{s}", group="full", seed=s) for s in range(3)]
  c.members.append(dict(name="speed/s0", group="speed", seed=0, weights=dict(speed=1.0)))
  c.train.steps = 4000
  c.train.batch_size = 1024
  c.train.log_every = 100
  c.train.checkpoint_every = 1000
  # Particles contract by 0.9 per step: no burn-in, no pushes, 15 recorded steps; the two
  # mirror systems collect with different seeds, so their starts are not mirror images.
  c.data.train_episodes, c.data.test_episodes = 400, 100
  c.data.horizon, c.data.burn_in, c.data.push_every = 15, 0, 0
  c.data.test_seed, c.data.seed_stride = 100, 1
  c.outputs.figures = False
  c.outputs.mirror = True
  return config_lib.at_scale(c, scale, {})
