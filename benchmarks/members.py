"""How to run a batch of members on this device: vmapped into one program's products, or one
after another (lax.map) inside the same jitted program (config train.members_loop).

  .venv/bin/python benchmarks/members.py [--repeats 5] [--steps 5]

Two shapes, each timed both ways, interleaved round-robin, medians of `--repeats`:
  ablation   the ablation's CPU default: 30 members at batch 256 (experiments/ablation.py);
  seeds      5 seeds of the main job at its CPU batch 2048 (experiments/walker_ostrich.py).
Both run the walker2d + ostrich2d model on synthetic data; the two loops give the same numbers
(tests/test_train.py), so the faster one is the one to use.
"""

import l2cds_jax  # noqa: F401  (first: quiets XLA's C++ log before jax loads)
import argparse
import os
import sys

import jax

from l2cds_jax.config import loader as config_lib
from l2cds_jax.core import train_step
from timing import chunk_runner, round_robin, synthetic_data

SHAPES = {"ablation": dict(members=30, batch=256), "seeds": dict(members=5, batch=2048)}


def runner(members, batch, loop, steps):
  """A callable running `steps` steps of `members` members the `loop` way, in one jitted call."""
  config = config_lib.from_file("walker_ostrich")
  config.train.batch_size, config.train.members_loop = batch, loop
  config.loss.dynamics_start = 0  # every term on, as after the warm-up
  config.members = [dict(name=f"m{i}", seed=i) for i in range(members)]
  state, hp, kw = train_step.setup(config_lib.validate(config))
  return chunk_runner(train_step.make_chunk(steps, **kw), state, synthetic_data(config), hp)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--steps", type=int, default=5, help="steps per timed repeat")
  p.add_argument("--repeats", type=int, default=5)
  args = p.parse_args(argv)
  print(f"jax {jax.__version__} on {jax.devices()[0].platform} ({os.cpu_count()} cores); "
        f"medians of {args.repeats} repeats of {args.steps} steps", flush=True)
  for name, shape in SHAPES.items():
    runners = {loop: runner(shape["members"], shape["batch"], loop, args.steps) for loop in ("vmap", "map")}
    t = round_robin(runners, args.repeats)
    ms = {loop: 1e3 * v / args.steps for loop, v in t.items()}
    print(f"{name} ({shape['members']} members, batch {shape['batch']}): vmap {ms['vmap']:.0f} ms/step, "
          f"map {ms['map']:.0f} ms/step -> map is {t['vmap'] / t['map']:.2f}x the speed of vmap", flush=True)
  return 0


if __name__ == "__main__":
  sys.exit(main())
