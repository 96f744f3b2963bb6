"""Latent codes of every system, and a latent rollout decoded into every system (`l2cds export`).

Keys of the output npz (one member; --member picks which):
  z_<system>         (N, latent)     codes of the given states
  rollout_z          (T + 1, latent) s'_{t+1} = s'_t + F(s'_t) from the encoded start state
  rollout_<system>   (T + 1, d)      that rollout decoded into each system (raw state space);
                                     with the per-system tempo (model.tempo), each system's
                                     rollout runs at its own rate, s'_{t+1} = s'_t + τ F(s'_t)
  meta               JSON: member, step, start system and index, steps
"""


import jax
import jax.numpy as jnp
import numpy as np

from l2cds_jax.core import rundir
from l2cds_jax.core import model as model_lib


DECODE_BLOCK = model_lib.BLOCK  # states encoded, rollout steps decoded at a time (model.in_blocks)


def memory_bytes(spec, n_states, steps):
  """What export() holds in host memory at its peak, in bytes (float32), beside the given states
  themselves: their codes, each rollout (on a CPU the device's array is the host's), each
  decoded rollout, and one block's activations of the widest network (the encoder of the given
  states and the decoder of the rollouts run a block at a time). Checked against the measured
  peak by a slow test (tests/test_robustness.py), at many steps and at many states."""
  rollouts = len(spec.systems) if spec.tempo else 1
  per_step = 4 * (spec.latent_dim * rollouts + sum(spec.state_dims))
  rows = min(DECODE_BLOCK, max(steps + 1, n_states))
  block = 4 * rows * (len(spec.hidden) + 2) * max(*spec.hidden, *spec.state_dims, spec.latent_dim)
  return (steps + 1) * per_step + 4 * n_states * spec.latent_dim + block


def export(run, states, steps, start_system, start_index=0, member=0):
  """{key: array} as described in the module docstring. states: {system: raw (N, d)}."""
  spec, params = run.spec, rundir.member_params(run, member)
  encode = jax.jit(lambda p, x, name: model_lib.encode(spec, p, name, run.scalers[name].scale(x)),
                   static_argnums=2)
  out = {}
  for name, s in states.items():
    out[f"z_{name}"] = model_lib.in_blocks(lambda x: encode(params, x, name), np.asarray(s, np.float32),
                                           DECODE_BLOCK)
  z0 = jnp.asarray(out[f"z_{start_system}"][start_index])
  rollout = jax.jit(lambda p, z, name: model_lib.latent_rollout(spec, p, z, steps, name),
                    static_argnums=2)
  # One rollout per tempo: without model.tempo every system decodes the first system's.
  rollouts = {n: np.asarray(rollout(params, z0, n)) for n in (spec.systems if spec.tempo else spec.systems[:1])}
  out["rollout_z"] = rollouts[spec.systems[0]]
  decode = jax.jit(lambda p, z, name: run.scalers[name].unscale(model_lib.decode(spec, p, name, z)),
                   static_argnums=2)
  for name in spec.systems:  # a block at a time (memory_bytes)
    zs = rollouts.get(name, out["rollout_z"])
    out[f"rollout_{name}"] = model_lib.in_blocks(lambda z: decode(params, z, name), zs, DECODE_BLOCK)
  return out
