"""A planar biped driven by PD servos that track a reference walking cycle.

The default controller sends the reference pose of the next phase as PD targets (open-loop
tracking: it falls after a few steps; a trained policy adds offsets to these targets)."""

import jax
import jax.numpy as jnp

from l2cds_jax.systems import gaits
from l2cds_jax.systems.base import State, next_phase
from l2cds_jax.systems.mjx_system import MjxSystem

RESET_NOISE = 0.02   # uniform noise on the reference pose and velocity at reset
FALL_HEIGHT = -0.45  # root height offset below which a biped has fallen (m)
FALL_TILT = 1.0      # root rotation beyond which a biped has fallen (rad)


class Biped(MjxSystem):
  action_noise = 0.05
  push_scale = 1.0

  def __init__(self, xml_path=None):
    super().__init__(xml_path)
    gait = gaits.load(self.name)
    if gait.joint_names != self.joint_names:
      raise ValueError(f"gait joints {gait.joint_names} != model joints {self.joint_names}")
    self.gait = gait
    self.ref_qpos = jnp.asarray(gait.qpos)
    self.ref_qvel = jnp.asarray(gait.qvel)
    self.actuated = jnp.arange(3, self.nq)  # every joint after the root's three
    lo, hi = self.mj_model.jnt_range[3:].T
    self.ctrl_low, self.ctrl_high = jnp.asarray(lo), jnp.asarray(hi)

  def reference_action(self, phase):
    """PD targets: the reference joint angles of the next phase."""
    return self.ref_qpos[next_phase(phase), 3:]

  def reset(self, rng, phase=0):
    phase = jnp.asarray(phase, jnp.int32)
    k_pos, k_vel = jax.random.split(rng)
    qpos = self.ref_qpos[phase].at[0].set(0.0)
    qpos = qpos + jax.random.uniform(k_pos, qpos.shape, minval=-RESET_NOISE, maxval=RESET_NOISE)
    qvel = self.ref_qvel[phase]
    qvel = qvel + jax.random.uniform(k_vel, qvel.shape, minval=-RESET_NOISE, maxval=RESET_NOISE)
    return self.make_state(qpos, qvel, phase)

  def controller(self, state: State):
    return self.reference_action(state.phase)

  def fallen(self, state):
    qpos = state.data.qpos
    return (qpos[1] < FALL_HEIGHT) | (jnp.abs(qpos[2]) > FALL_TILT)
