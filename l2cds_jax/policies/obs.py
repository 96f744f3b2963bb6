"""The one place where a policy's input and output are defined, shared by training and
inference so the two cannot drift apart.

Input: the L2CDS state vector `s` followed by a one-hot of the phase. The phase is a discrete
clock with CYCLE_STEPS values and the reference the policy tracks is a table indexed by it, so a
one-hot lets the network carry an exact per-phase correction (sin/cos would force neighbouring
phases to share one smooth feature and make phase 0 vs 19 hard to tell apart near the wrap).

Output: an action, clipped to [-1, 1]^nu (the policy is a Gaussian whose mean is the
deterministic action), scaled by ACTION_SCALE radians and added to the reference PD targets of
the next phase, then clipped to the joint ranges.
"""

import jax
import jax.numpy as jnp

from l2cds_jax.systems.base import CYCLE_STEPS

ACTION_SCALE = 0.5  # radians of PD-target offset at |action| = 1


def observation_size(system) -> int:
  return system.state_dim + CYCLE_STEPS


def observe(system, state) -> jax.Array:
  """Policy input for one system State."""
  del system
  return jnp.concatenate([state.s, jax.nn.one_hot(state.phase, CYCLE_STEPS, dtype=state.s.dtype)])


def pd_targets(system, state, action, scale=ACTION_SCALE) -> jax.Array:
  """Absolute PD targets for an action in [-1, 1]: reference of the next phase + offset."""
  target = system.reference_action(state.phase) + scale * jnp.clip(action, -1.0, 1.0)
  return jnp.clip(target, system.ctrl_low, system.ctrl_high)
