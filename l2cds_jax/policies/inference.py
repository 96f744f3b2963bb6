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
from l2cds_jax.systems import reference as reference_lib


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


def load_policy(system_name: str, policy_dir, system=None) -> Callable:
  """State -> absolute PD targets (reference + scaled offset, clipped to the ctrl range) of
  `system` (default: the biped on its built reference); the function's `action_scale` is the
  offset at |action| = 1 (rad). A policy trained on another reference than the system's is
  refused: its offsets are corrections of the reference it learned."""
  system = systems.get(system_name) if system is None else system
  act, train_cfg = load_raw(system_name, policy_dir)
  check_reference(policy_dir, train_cfg, system)
  scale = float(train_cfg.get("action_scale", obs_lib.ACTION_SCALE))
  mirror = bool(train_cfg.get("mirror", False))  # policies trained before the mirror have none

  def policy(state):
    observation = obs_lib.observe(system, state, mirror)
    return obs_lib.pd_targets(system, state, act(observation), scale, mirror)

  policy.action_scale = scale  # read by `l2cds policy evaluate` for the share of offsets at the bound
  return policy


def check_reference(policy_dir, train_cfg, system):
  """A UserError unless `system` tracks the reference the policy was trained on (the file whose
  sha256 its config records; none: the built reference)."""
  have, want = train_cfg.get("reference_sha256"), getattr(system, "reference_sha256", None)
  if have == want:
    return

  def said(sha, path):
    return f"reference {path} (sha256 {sha[:12]})" if sha else f"{system.name}'s built reference"
  hint = (f"give --reference the file it was trained on (its copy: {pathlib.Path(policy_dir) / reference_lib.POLICY_COPY})"
          if have else "train one on it (`l2cds policy train --reference`) or leave out --reference")
  raise UserError(f"{policy_dir}: policy was trained on {said(have, train_cfg.get('reference'))}, not on "
                  f"{said(want, system.reference_path)}; {hint}")
