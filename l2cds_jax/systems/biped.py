"""A planar biped driven by PD servos that track a reference walking cycle.

The default controller sends the reference's feedforward targets (systems/servo.py: the PD
targets under which the servos reproduce the reference when the root is carried along it).
Open loop, with nothing to balance it, it falls within a few steps; a trained policy adds
offsets to these targets.

The reference is the body's built one (gaits.build) unless another Gait is given (a retargeted
cycle read by systems/reference.py): its feedforward is then fitted for it the same way."""

import functools

import jax
import jax.numpy as jnp
import mujoco

from l2cds_jax.systems import gaits, servo
from l2cds_jax.systems.base import CONTROL_DT, CYCLE_STEPS, State
from l2cds_jax.systems.mjx_system import MjxSystem

RESET_NOISE = 0.02   # uniform noise on the reference pose and velocity at reset
FALL_HEIGHT = -0.45  # root height offset below which a biped has fallen (m)
FALL_TILT = 1.0      # root rotation beyond which a biped has fallen (rad)


class Biped(MjxSystem):
  action_noise = 0.05
  push_scale = 1.0
  # The reference file tracked (systems/reference.py sets them); None: the built reference.
  reference_sha256 = None
  reference_path = None

  def __init__(self, xml_path=None, gait=None):
    super().__init__(xml_path)
    built = gait is None
    gait = gaits.build(self.name, self.mj_model) if built else gait
    if gait.joint_names != self.joint_names:
      raise ValueError(f"gait joints {gait.joint_names} != model joints {self.joint_names}")
    self.gait = gait
    self.ref_qpos = jnp.asarray(gait.qpos)
    self.ref_qvel = jnp.asarray(gait.qvel)
    # The root speed the reward and the lag ask for: the reference's own (v* for the built one).
    self.target_speed = float(gait.advance / (CYCLE_STEPS * CONTROL_DT))
    ctrl, act = (_feedforward(self.name, str(self.xml_path)) if built
                 else feedforward(self.mj_model, gait))
    self.ref_ctrl, self.ref_act = jnp.asarray(ctrl), jnp.asarray(act)
    # The servos' first-order filter on their targets (MJCF `timeconst`): its state is
    # part of the physics state (data.act), so collection and resets carry it like qpos.
    self.filter_dim = int(self.mj_model.na)
    self.actuated = jnp.arange(3, self.nq)  # every joint after the root's three
    lo, hi = self.mj_model.jnt_range[3:].T
    self.ctrl_low, self.ctrl_high = jnp.asarray(lo), jnp.asarray(hi)

  def reference_action(self, phase):
    """PD targets of the control step that starts at `phase`: the reference's feedforward."""
    return self.ref_ctrl[phase]

  def reset(self, rng, phase=0):
    phase = jnp.asarray(phase, jnp.int32)
    k_pos, k_vel = jax.random.split(rng)
    qpos = self.ref_qpos[phase].at[0].set(0.0)
    qpos = qpos + jax.random.uniform(k_pos, qpos.shape, minval=-RESET_NOISE, maxval=RESET_NOISE)
    qvel = self.ref_qvel[phase]
    qvel = qvel + jax.random.uniform(k_vel, qvel.shape, minval=-RESET_NOISE, maxval=RESET_NOISE)
    act = self.ref_act[phase] if self.filter_dim else None
    return self.make_state(qpos, qvel, phase, act)

  def controller(self, state: State):
    return self.reference_action(state.phase)

  def fallen(self, state):
    qpos = state.data.qpos
    return (qpos[1] < FALL_HEIGHT) | (jnp.abs(qpos[2]) > FALL_TILT)


def feedforward(model, gait):
  """The servo target table of `gait` on MjModel `model` and the filter states of its railed
  cycle: what a reference gets fitted before a policy tracks it."""
  table = servo.learn_targets(model, gait)
  return table, servo.rail_activations(model, gait, table)


@functools.cache
def _feedforward(name, xml_path):
  """feedforward() of a biped's built reference on its MJCF (built once per process)."""
  model = mujoco.MjModel.from_xml_path(xml_path)
  return feedforward(model, gaits.build(name, model))
