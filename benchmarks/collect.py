"""Collector throughput: MJX (jax.vmap over R episodes of one lax.scan) against native MuJoCo
(`mujoco.rollout`, one MjData per thread) stepping the same walker2d model from the same start
states, under the same PD servos, reference targets and action noise, for the same number of
steps.

  .venv/bin/python benchmarks/collect.py [--episodes 64 256 1024] [--steps 100] [--repeats 3]

Prints control steps/s (one control step = `substeps` physics steps) and the ratio MJX/native,
medians over repeats, each measured in this run. Pushes are off in both (rollout cannot inject
them without splitting the call); compile time is excluded and reported separately.
"""

import l2cds_jax  # noqa: F401  (first: quiets XLA's C++ log before jax loads)
import argparse
import os
import statistics
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from l2cds_jax import systems
from l2cds_jax.runtime import compile_cache
from l2cds_jax.data import collect, protocol


def action_noise(system):
  """The protocol's action noise σ of `system`."""
  return protocol.Protocol().resolved(system).action_noise


def time_mjx(system, episodes, steps, repeats):
  keys = jax.vmap(lambda e: jax.random.fold_in(jax.random.PRNGKey(0), e))(jnp.arange(episodes))
  # Every step recorded (no burn-in), no pushes and no resets: `steps` steps of each episode.
  run = lambda: jax.block_until_ready(collect.run_chunk(
      keys, jnp.float32(action_noise(system)), jnp.float32(0.0), system=system,
      policy=system.controller, burn_in=0, horizon=steps, push_every=0, reset_on_fall=False))
  start = time.perf_counter()
  run()
  compile_s = time.perf_counter() - start
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    run()
    times.append(time.perf_counter() - start)
  return statistics.median(times), compile_s


def reset_states(system, episodes):
  """qpos, qvel of the collector's own start states (the keys `collect` gives episodes)."""
  keys = jax.vmap(lambda e: jax.random.fold_in(jax.random.PRNGKey(0), e))(jnp.arange(episodes))
  states = jax.jit(jax.vmap(lambda k: system.reset(jax.random.split(k)[0])))(keys)
  return np.asarray(states.data.qpos), np.asarray(states.data.qvel)


def time_native(system, episodes, steps, repeats, nthread):
  model = system.mj_model
  data = mujoco.MjData(model)
  spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
  initial = np.empty((episodes, mujoco.mj_stateSize(model, spec)))
  for e, (qpos, qvel) in enumerate(zip(*reset_states(system, episodes))):
    data.qpos[:], data.qvel[:] = qpos, qvel
    mujoco.mj_forward(model, data)
    mujoco.mj_getState(model, data, initial[e], spec)
  # The same open-loop controller: the reference's targets of each step, plus noise, held for
  # `substeps` physics steps.
  phases = np.arange(steps) % 20
  targets = np.asarray(system.ref_ctrl)[phases]
  rng = np.random.default_rng(0)
  ctrl = targets[None] + action_noise(system) * rng.standard_normal((episodes, steps, system.action_dim))
  ctrl = np.repeat(ctrl, system.substeps, axis=1)
  datas = [mujoco.MjData(model) for _ in range(nthread)]
  times = []
  with mj_rollout.Rollout(nthread=nthread) as runner:
    for _ in range(repeats + 1):
      start = time.perf_counter()
      runner.rollout(model, datas, initial, ctrl)
      times.append(time.perf_counter() - start)
  return statistics.median(times[1:])


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--episodes", type=int, nargs="+", default=[64, 256, 1024])
  parser.add_argument("--steps", type=int, default=100, help="control steps per episode")
  parser.add_argument("--repeats", type=int, default=3)
  parser.add_argument("--threads", type=int, default=os.cpu_count())
  args = parser.parse_args()
  compile_cache.enable()
  system = systems.get("walker2d")
  print(f"walker2d, {args.steps} control steps x {system.substeps} physics steps of "
        f"{system.mj_model.opt.timestep} s, native with {args.threads} threads, "
        f"jax {jax.__version__} on {jax.devices()[0].platform}")
  print(f"{'R':>6} {'MJX steps/s':>12} {'native steps/s':>15} {'MJX/native':>11} {'MJX compile s':>14}")
  for r in args.episodes:
    mjx_s, compile_s = time_mjx(system, r, args.steps, args.repeats)
    native_s = time_native(system, r, args.steps, args.repeats, args.threads)
    n = r * args.steps
    print(f"{r:>6} {n / mjx_s:>12,.0f} {n / native_s:>15,.0f} {native_s / mjx_s:>11.3f} {compile_s:>14.1f}",
          flush=True)


if __name__ == "__main__":
  main()
