"""Timing helpers shared by the benchmarks."""

import statistics
import time

import jax
import numpy as np


def warm(fn):
  fn()  # compiles
  return fn


def round_robin(runners, repeats):
  """Times every runner once per round, `repeats` rounds: load from other processes on the
  machine drifts, and interleaving spreads it over all runners alike. Returns medians (s)."""
  times = {k: [] for k in runners}
  for _ in range(repeats):
    for k, fn in runners.items():
      t = time.perf_counter()
      fn()
      times[k].append(time.perf_counter() - t)
  return {k: statistics.median(v) for k, v in times.items()}


def chunk_runner(chunk, state, data, hp, out=None):
  """A warmed callable running one call of a training chunk (train_step.make_chunk), which donates
  its state: each call carries the state on from the last. `out`, a dict, gets the last call's
  metrics (per-member means over the chunk's steps) under "metrics"."""
  box = [state]

  def go():
    box[0], metrics = chunk(box[0], data, hp)
    jax.block_until_ready(metrics)
    if out is not None:
      out["metrics"] = metrics

  return warm(go)


def synthetic_data(config, n=100_000, seed=0):
  """{system: (s, s_next)} of `n` random transitions for `config`'s systems: a training step's
  cost does not depend on the values."""
  rng = np.random.default_rng(seed)
  out = {}
  for name in config.systems:
    s = rng.normal(size=(n, config.state_dims[name])).astype(np.float32)
    out[name] = (s, (0.95 * s + 0.05 * rng.normal(size=s.shape)).astype(np.float32))
  return jax.tree_util.tree_map(jax.numpy.asarray, out)
