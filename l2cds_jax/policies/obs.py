"""The one place where a policy's input and output are defined, shared by training, inference
and evaluation so they cannot drift apart.

Input: the L2CDS state vector `s`, a one-hot of the phase, then the servos' filter state (the
PD targets as the actuators' first-order filter has smoothed them, `data.act`: systems/biped.py).
The phase is a discrete clock with CYCLE_STEPS values and the reference the policy tracks is a
table indexed by it, so a one-hot lets the network carry an exact per-phase correction (sin/cos would force neighbouring
phases to share one smooth feature and make phase 0 vs 19 hard to tell apart near the wrap).

Output: an action, clipped to [-1, 1]^nu (the policy is a Gaussian whose mean is the
deterministic action), scaled by ACTION_SCALE radians and added to the reference's PD targets
for the control step (its servo feedforward, systems/servo.py), then clipped to the joint ranges.

Symmetric policies (`mirror=True`, as the original's experts): in the second half of the cycle
(phase >= CYCLE_STEPS // 2) the state is reflected, every right-leg entry swapped with its
left-leg partner in q and in dq, and the phase folded onto the first half, before the policy
sees them; its action is reflected back before it is added to the reference. The reference's
second half is the mirror of its first (systems/gaits.py) and a push acts along x, which a leg
swap leaves alone, so the policy learns one half cycle and the gait is symmetric by
construction. The permutations are derived from the joint names (`_r` <-> `_l`).
"""

import functools

import jax
import jax.numpy as jnp

from l2cds_jax.systems import gaits
from l2cds_jax.systems.base import CYCLE_STEPS

ACTION_SCALE = 0.5  # radians of PD-target offset at |action| = 1
HALF_CYCLE = CYCLE_STEPS // 2


@functools.cache
def _perms(system):
  return gaits.leg_swap(system.state_names), gaits.leg_swap(system.joint_names[3:])


def mirror_state(system, s):
  """s with the legs swapped (its own inverse)."""
  return s[..., _perms(system)[0]]


def mirror_action(system, a):
  """An action (or PD targets) over the actuated joints with the legs swapped."""
  return a[..., _perms(system)[1]]


def is_mirrored(phase, mirror):
  """True where a symmetric policy sees the reflected state: the second half cycle."""
  return jnp.asarray(mirror) & (phase >= HALF_CYCLE)


def observation_size(system, mirror=False) -> int:
  return system.state_dim + (HALF_CYCLE if mirror else CYCLE_STEPS) + system.filter_dim


def observe(system, state, mirror=False) -> jax.Array:
  """Policy input for one system State: s, the phase one-hot, and the servos' filtered PD
  targets (the actuators' filter state, `data.act`), which the next targets move from."""
  act = state.data.act.astype(state.s.dtype) if system.filter_dim else jnp.zeros((0,), state.s.dtype)
  if not mirror:
    return jnp.concatenate([state.s, jax.nn.one_hot(state.phase, CYCLE_STEPS, dtype=state.s.dtype), act])
  flip = is_mirrored(state.phase, mirror)
  s = jnp.where(flip, mirror_state(system, state.s), state.s)
  act = jnp.where(flip, mirror_action(system, act), act) if system.filter_dim else act
  return jnp.concatenate([s, jax.nn.one_hot(state.phase % HALF_CYCLE, HALF_CYCLE, dtype=s.dtype), act])


def body_offset(system, state, action, scale=ACTION_SCALE, mirror=False) -> jax.Array:
  """The PD-target offset of an action in [-1, 1], in the body's own frame (reflected back
  where a symmetric policy saw the mirrored state)."""
  offset = scale * jnp.clip(action, -1.0, 1.0)
  if mirror:
    offset = jnp.where(is_mirrored(state.phase, mirror), mirror_action(system, offset), offset)
  return offset


def pd_targets(system, state, action, scale=ACTION_SCALE, mirror=False) -> jax.Array:
  """Absolute PD targets for an action in [-1, 1]: the reference's targets of the step + offset."""
  target = system.reference_action(state.phase) + body_offset(system, state, action, scale, mirror)
  return jnp.clip(target, system.ctrl_low, system.ctrl_high)
