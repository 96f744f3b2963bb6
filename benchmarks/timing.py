"""Timing helpers shared by the benchmarks."""

import statistics
import time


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
