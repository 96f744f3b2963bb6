"""The policy a collector runs: a pure function from a system State to absolute PD targets.

    act = inference.load_policy("walker2d", inference.default_policy_dir("walker2d"))
    targets = jax.vmap(act)(states)   # jittable, vmappable, deterministic
"""

import pathlib
from typing import Callable

import jax

from l2cds_jax import systems
from l2cds_jax.errors import UserError
from l2cds_jax.io import paths
from l2cds_jax.policies import checkpoint
from l2cds_jax.policies import obs as obs_lib


def default_policy_dir(system_name: str) -> pathlib.Path:
  """The shipped policy of a biped: experiments/policies/<system>/."""
  d = paths.EXPERIMENTS_DIR / "policies" / system_name
  if not (d / checkpoint.CKPT).is_dir():
    raise UserError(f"no shipped policy for {system_name!r} (expected {d / checkpoint.CKPT}); "
                    f"train one with `l2cds policy train --system {system_name} --out {d}`")
  return d


def load_raw(system_name: str, policy_dir) -> Callable[[jax.Array], jax.Array]:
  """obs -> deterministic action in [-1, 1] (before the reference is added)."""
  params, nets, train_cfg = checkpoint.restore(policy_dir)
  if train_cfg.get("system") != system_name:
    raise UserError(f"{policy_dir}: policy was trained for {train_cfg.get('system')!r}, "
                    f"not {system_name!r}")
  policy = nets.policy_network
  dist = nets.parametric_action_distribution

  def act(observation):
    logits = policy.apply(params[0], params[1], observation)
    return jax.numpy.clip(dist.mode(logits), -1.0, 1.0)

  return act, train_cfg


def load_policy(system_name: str, policy_dir) -> Callable:
  """State -> absolute PD targets (reference + scaled offset, clipped to the ctrl range); the
  function's `action_scale` is the offset at |action| = 1 (rad)."""
  system = systems.get(system_name)
  act, train_cfg = load_raw(system_name, policy_dir)
  scale = float(train_cfg.get("action_scale", obs_lib.ACTION_SCALE))
  mirror = bool(train_cfg.get("mirror", False))  # policies trained before the mirror have none

  def policy(state):
    observation = obs_lib.observe(system, state, mirror)
    return obs_lib.pd_targets(system, state, act(observation), scale, mirror)

  policy.action_scale = scale  # read by `l2cds policy evaluate` for the share of offsets at the bound
  return policy
