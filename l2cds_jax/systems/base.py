"""What every system shares: the State pytree, the clock, and the System interface.

A system is pure: `reset(rng) -> State` and `step(state, action) -> State`, both jittable
and vmappable. Every system runs on one control period. The bipeds' cycles are CYCLE_STEPS
control steps, the paper's setting (its method needs equal cycles, a limitation it states); a
system may complete its cycle in another number of steps (`cycle_steps`: the pendulum variants),
and its phase clock then counts in its own cycle.
"""

import abc
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

CONTROL_DT = 0.05  # seconds per control step (the original: 25 physics steps of 0.002 s)
CYCLE_STEPS = 20   # control steps per gait cycle; left/right mirror at CYCLE_STEPS // 2


@struct.dataclass
class State:
  data: Any          # physics state: mjx.Data, or the state vector of a pure-JAX system
  s: jax.Array       # the L2CDS state vector (state_dim,), float32
  phase: jax.Array   # int32 phase clock of `s`, in [0, the system's cycle_steps)
  t: jax.Array       # int32 control steps since reset


class System(abc.ABC):
  """A dynamical system with a fixed state layout and a default (open-loop) controller."""

  name: str
  state_names: tuple[str, ...]
  action_dim: int
  cycle_steps: int = CYCLE_STEPS  # control steps per cycle of this system's phase clock
  # The protocol's action noise σ and push scale p for this system, in the units of its action
  # and state; read through protocol.Protocol.resolved, which fills them into a collection's plan.
  action_noise: float = 0.0
  push_scale: float = 0.0
  # Index into `s` of the velocity that a push changes (root x-velocity, or θ̇).
  push_index: int = 0
  # Whether that velocity changes sign within a cycle (a swing: the pendulum's θ̇), so that its
  # sign says which half of the cycle a state is in, not faster or slower. The appendix-B
  # regression then reads it along the motion (analysis.perturbation_regression).
  swings: bool = False
  # Size of the actuators' filter state (State.data.act): the bipeds' low-passed PD targets.
  filter_dim: int = 0

  @property
  def state_dim(self) -> int:
    return len(self.state_names)

  @abc.abstractmethod
  def reset(self, rng: jax.Array, phase: jax.Array | int = 0) -> State:
    """A start state at `phase`, randomised by `rng`."""

  @abc.abstractmethod
  def step(self, state: State, action: jax.Array) -> State:
    """Advances one control step under `action`, and the phase clock by one."""

  @abc.abstractmethod
  def controller(self, state: State) -> jax.Array:
    """The default action: reference PD targets for a biped, PD torque for the pendulum."""

  @abc.abstractmethod
  def push(self, state: State, delta: jax.Array) -> State:
    """Adds `delta` to the pushed velocity (s[push_index]) and returns the new state."""

  def fallen(self, state: State) -> jax.Array:
    """True once the system can no longer recover (a biped on the ground). Default: never."""
    del state
    return jnp.asarray(False)


def next_phase(phase, cycle_steps=CYCLE_STEPS):
  return (phase + 1) % cycle_steps
