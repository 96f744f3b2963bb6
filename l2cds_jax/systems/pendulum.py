"""pendulum: one hinge, m = 10, l = 0.6, state [θ, θ̇]; θ = 0 hangs straight down.

The action is a motor torque. The default controller is a PD law tracking
θ*(φ) = (π/3)·cos(2πφ/T), so the pendulum settles on a limit cycle of T control steps
(T = cycle_steps: CYCLE_STEPS, the bipeds' cycle, for `pendulum`; 16 and 25 for the variants
`pendulum16` and `pendulum25`, systems of another tempo); collection noise is added to this
torque (σ = 10 N·m in the original)."""

import jax
import jax.numpy as jnp

from l2cds_jax.io import paths
from l2cds_jax.systems.base import CYCLE_STEPS, State, next_phase
from l2cds_jax.systems.mjx_system import MjxSystem

# The original's servo gains (kp 75, kd 7.5) put the pendulum's resonance
# (6.1 rad/s) right on the 1 Hz forcing: it swung +-1.79 rad instead of tracking +-1.05. These
# gains keep the swing near the target (measured +-1.14 rad) and keep the 20-step limit cycle.
KP, KD, TORQUE_LIMIT = 300.0, 30.0, 300.0
AMPLITUDE = jnp.pi / 3


def target_angle(phase, cycle_steps=CYCLE_STEPS):
  return AMPLITUDE * jnp.cos(2 * jnp.pi * phase / cycle_steps)


class Pendulum(MjxSystem):
  name = "pendulum"
  action_dim = 1
  joint_names = ("theta",)
  action_noise = 10.0
  push_scale = 4.0
  swings = True  # θ̇ > 0 on one half of the swing, < 0 on the other

  def __init__(self, name="pendulum", cycle_steps=CYCLE_STEPS):
    # Every variant is the same body (pendulum.xml) on another cycle.
    self.name, self.cycle_steps = name, int(cycle_steps)
    super().__init__(paths.XML_DIR / "pendulum.xml")

  def reset(self, rng, phase=0):
    k_pos, k_vel = jax.random.split(rng)
    theta = jax.random.uniform(k_pos, (1,), minval=-AMPLITUDE, maxval=AMPLITUDE)
    theta_dot = jax.random.uniform(k_vel, (1,), minval=-1.0, maxval=1.0)
    return self.make_state(theta, theta_dot, phase)

  def controller(self, state: State):
    theta, theta_dot = state.s[0], state.s[1]
    # Track the target of the next phase: the angle to reach by the end of this control step.
    torque = KP * (target_angle(next_phase(state.phase, self.cycle_steps), self.cycle_steps) - theta) - KD * theta_dot
    return jnp.clip(torque, -TORQUE_LIMIT, TORQUE_LIMIT)[None]
