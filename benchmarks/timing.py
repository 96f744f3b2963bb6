"""Timing helpers shared by the benchmarks."""

import statistics
import time

import jax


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
