"""Env steps per second of the walking-policy env on its two physics backends, in one run.

  .venv/bin/python benchmarks/ppo_env.py [--system walker2d] [--envs 512] [--steps 20] [--repeats 5]

PPO spends most of its time stepping `--envs` envs `--steps` control steps at a time (brax's
unroll). Both backends run that here as one jitted `lax.scan` of the vmapped `BipedEnv.step`
under random actions, with the collection's noise and pushes, from the same reset states:
"mjx" (the MJX system) and "native" (the same MJCF stepped by `mujoco.rollout` through a
`jax.pure_callback`, systems/native.py). The two are timed round-robin, medians of
`--repeats` after a warm-up; the ratio is of medians. The policy and value networks' updates
are not included (they are the same on both).
"""

import l2cds_jax  # noqa: F401  (first: quiets XLA's C++ log before jax loads)
import argparse
import os
import sys

import jax

from l2cds_jax.runtime import compile_cache
from l2cds_jax.data import protocol
from l2cds_jax.policies.env import BipedEnv
from timing import round_robin, warm


def runner(system, backend, envs, steps):
  env = BipedEnv(system, action_noise=0.05, push_scale=1.0, backend=backend)
  reset = jax.jit(jax.vmap(env.reset))

  @jax.jit
  def unroll(state, key):
    def body(s, k):
      a = jax.random.uniform(k, (envs, env.action_size), minval=-1.0, maxval=1.0)
      return jax.vmap(env.step)(s, a), None
    return jax.lax.scan(body, state, jax.random.split(key, steps))[0]

  box = [reset(jax.random.split(jax.random.PRNGKey(0), envs)), jax.random.PRNGKey(1)]

  def go():
    box[1], k = jax.random.split(box[1])
    box[0] = jax.block_until_ready(unroll(box[0], k))

  return warm(go)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--system", default="walker2d", choices=("walker2d", "ostrich2d"))
  p.add_argument("--envs", type=int, default=512)
  p.add_argument("--steps", type=int, default=20)
  p.add_argument("--repeats", type=int, default=5)
  args = p.parse_args(argv)
  compile_cache.enable()
  print(f"jax {jax.__version__}, {os.cpu_count()} cores; {args.system}, {args.envs} envs x {args.steps} "
        f"control steps per call, noise 0.05, pushes 1 m/s at 1/{protocol.PUSH_EVERY}; "
        f"medians of {args.repeats}")
  runners = {b: runner(args.system, b, args.envs, args.steps) for b in ("mjx", "native")}
  med = round_robin(runners, args.repeats)
  for b, t in med.items():
    print(f"{b:>6}: {args.envs * args.steps / t:,.0f} env steps/s ({1e3 * t:.0f} ms per call)")
  print(f"-> native / mjx = {med['mjx'] / med['native']:.2f}x")
  return 0


if __name__ == "__main__":
  sys.exit(main())
