"""Shared tiny data, configs and command lines for the core tests (model, losses, train, evaluate,
CLI); the CLI tests' fixtures are in conftest.py."""

import jax
import numpy as np

from l2cds_jax import systems
from l2cds_jax.data import dataset
from l2cds_jax.config import loader as config_lib


def wedges_dataset(name, episodes=20, horizon=10, seed=0):
  """Transitions of a wedges system under its default controller."""
  sysm = systems.get(name)
  keys = jax.random.split(jax.random.PRNGKey(seed), episodes)

  def episode(k):
    st = sysm.reset(k)

    def body(st, _):
      nxt = sysm.step(st, sysm.controller(st))
      return nxt, (st.s, nxt.s, st.phase)

    return jax.lax.scan(body, st, None, length=horizon)[1]

  s, s_next, phase = jax.vmap(episode)(keys)
  n = episodes * horizon
  return dataset.Dataset(
      s=np.asarray(s).reshape(n, -1), s_next=np.asarray(s_next).reshape(n, -1),
      phase=np.asarray(phase).reshape(n).astype(np.int32),
      episode=np.repeat(np.arange(episodes), horizon).astype(np.int32),
      state_names=sysm.state_names, meta={"system": name, "seed": seed})


def synthetic_dataset(name, dim, n=200, seed=0):
  """Random linear-ish transitions of any size, for systems whose simulator is not needed."""
  rng = np.random.default_rng(seed)
  s = rng.normal(size=(n, dim)).astype(np.float32)
  return dataset.Dataset(s=s, s_next=(0.9 * s + 0.01).astype(np.float32),
                         phase=np.zeros(n, np.int32), episode=np.zeros(n, np.int32),
                         state_names=tuple(f"x{i}" for i in range(dim)), meta={"system": name})


def tiny_config(**train):
  """The wedges config shrunk to test size."""
  c = config_lib.from_file("wedges")
  c.members = []  # one run, unless a test asks for more
  c.model.hidden = (16, 16)
  c.loss.weights = dict(ae=1.0, nn=1.0, fd=1.0, pv=1.0, speed=0.0)
  c.loss.noise = 0.05
  c.loss.nn_block = 32
  c.train.steps = 20
  c.train.batch_size = 64
  c.train.log_every = 10
  c.train.checkpoint_every = 10
  for k, v in train.items():
    c.train[k] = v
  return c


def write_wedges(tmp_path, seed=0):
  """Train and test files for both wedges systems; returns {name: (train_path, test_path)}."""
  out = {}
  for i, name in enumerate(("wedges_a", "wedges_b")):
    tr, te = tmp_path / f"{name}.npz", tmp_path / f"{name}_test.npz"
    dataset.save(tr, wedges_dataset(name, seed=seed + i))
    dataset.save(te, wedges_dataset(name, episodes=5, seed=seed + 100 + i))
    out[name] = (tr, te)
  return out


# `l2cds train` overrides that shrink the wedges config to test size: 10 steps, a checkpoint
# and a holdout evaluation every 5.
TINY = ["--config.model.hidden=(16,16)", "--config.train.steps=10", "--config.train.batch_size=32",
        "--config.train.log_every=5", "--config.train.checkpoint_every=5", "--config.train.eval_every=5",
        "--config.loss.nn_block=16", "--config.members=[]"]


def data_args(files, split=0):
  """--data flags for both wedges systems; split 0 the train files, 1 the test files."""
  return ["--data", f"wedges_a={files['wedges_a'][split]}", "--data", f"wedges_b={files['wedges_b'][split]}"]


def evaluate_args(files):
  """--test flags for both wedges systems' test files."""
  return ["--test", f"wedges_a={files['wedges_a'][1]}", "--test", f"wedges_b={files['wedges_b'][1]}"]


def cycling_states(period, episodes=40, length=200, noise=0.05, half_step=False, seed=0):
  """States repeating a cycle of `period` rows, each episode at its own phase, with noise; with
  `half_step`, a walker-like pair of legs half a cycle apart and a strong feature (its pitch,
  say) that repeats every step, twice a cycle."""
  rng = np.random.default_rng(seed)
  rows, ids = [], []
  for e in range(episodes):
    w = 2 * np.pi * (np.arange(length) + rng.uniform(0, period)) / period
    cols = [np.sin(w), np.cos(w)] if not half_step else [np.sin(w), np.sin(w + np.pi), 2 * np.cos(2 * w)]
    rows.append(np.stack(cols, axis=1) + noise * rng.normal(size=(length, len(cols))))
    ids.append(np.full(length, e))
  return np.concatenate(rows), np.concatenate(ids)
