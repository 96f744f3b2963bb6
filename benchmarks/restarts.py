"""What restarts (config train.candidates) cost a run's training: one member's step against the
K candidates' step (the candidates of one member train vmapped together, as the run does),
on the walker2d <-> pendulum experiment's CPU config with every term on.

  .venv/bin/python benchmarks/restarts.py [--candidates 2] [--choose-at 5000] [--repeats 5] [--steps 5]

Prints the median ms/step of each, interleaved round-robin, the CPU's 2048² matmul rate in the
same run, and the training time of a restart run (K candidates to --choose-at, then the kept
one alone to train.steps) over a single run's. Synthetic data: the step's cost does not depend
on the values.
"""

import l2cds_jax  # noqa: F401  (first: quiets XLA's C++ log before jax loads)
import argparse
import os
import sys

import jax

from l2cds_jax.config import loader as config_lib
from l2cds_jax.core import train_step
from timing import chunk_runner, round_robin, synthetic_data
from train_step import matmul_runner

EXPERIMENT = "walker_pendulum"


def runner(members, steps):
  """A callable running `steps` steps of `members` members of the experiment's CPU config."""
  config = config_lib.from_file(EXPERIMENT, "cpu")
  config.loss.dynamics_start = 0  # every term on, as after the warm-up
  config.members = [dict(name=f"m{i}", seed=i) for i in range(members)]
  state, hp, kw = train_step.setup(config_lib.validate(config))
  return chunk_runner(train_step.make_chunk(steps, **kw), state, synthetic_data(config), hp), config


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--candidates", type=int, default=2, help="K, the candidates per member (default 2)")
  p.add_argument("--choose-at", type=int, default=5000, help="the step the candidates are compared at (default 5000)")
  p.add_argument("--steps", type=int, default=5, help="steps per timed repeat (default 5)")
  p.add_argument("--repeats", type=int, default=5, help="timed repeats, medians reported (default 5)")
  args = p.parse_args(argv)
  one, config = runner(1, args.steps)
  k, _ = runner(args.candidates, args.steps)
  t = round_robin({"one": one, "k": k, "matmul": matmul_runner(2048)}, args.repeats)
  total = int(config.train.steps)
  if not 0 < args.choose_at < total:
    raise SystemExit(f"--choose-at {args.choose_at}: must lie between 0 and train.steps ({total})")
  ms_one, ms_k = 1e3 * t["one"] / args.steps, 1e3 * t["k"] / args.steps
  ratio = (ms_k * args.choose_at + ms_one * (total - args.choose_at)) / (ms_one * total)
  print(f"jax {jax.__version__} on {jax.devices()[0].platform} ({os.cpu_count()} cores); medians of "
        f"{args.repeats} repeats of {args.steps} steps; matmul 2048² f32: {2 * 2048 ** 3 / t['matmul'] / 1e9:.0f} GFLOP/s")
  print(f"{EXPERIMENT} (batch {config.train.batch_size}): 1 member {ms_one:.0f} ms/step, "
        f"{args.candidates} candidates {ms_k:.0f} ms/step ({ms_k / ms_one:.2f}x)")
  print(f"restarts of {args.candidates} chosen at step {args.choose_at} of {total}: training "
        f"{ratio:.2f}x a single run's")
  return 0


if __name__ == "__main__":
  sys.exit(main())
