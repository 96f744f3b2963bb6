"""The aperiodic pair of the paper's appendix C: points in a wedge drifting to a common point.

System A (`wedges_a`) starts points in a wedge of the upper-right quadrant; each control step
contracts them towards the origin and turns them a little counter-clockwise. System B
(`wedges_b`) is its mirror image (x -> -x), so it turns them clockwise. The true
correspondence A -> B is therefore the mirror map (x, y) -> (-x, y); the swirl makes it the only
map that also matches the dynamics (a rotation would keep the turning direction).
Pure JAX: `data` is the state vector itself.
"""

import jax
import jax.numpy as jnp

from l2cds_jax.systems.base import State, System, next_phase

CONTRACTION = 0.9         # radius factor per control step
SWIRL = 0.1               # radians turned per control step (A: +, B: -)
ANGLES = (0.35, 1.22)     # wedge of start directions for A, radians from the +x axis
RADII = (0.5, 1.5)


class Wedges(System):
  action_dim = 2      # an additive displacement per step; the default controller adds none
  action_noise = 0.0
  push_scale = 0.0
  push_index = 0
  state_names = ("x", "y")

  def __init__(self, mirrored: bool):
    self.mirrored = mirrored
    self.name = "wedges_b" if mirrored else "wedges_a"
    self._sign = -1.0 if mirrored else 1.0

  def mirror(self, s):
    """The true correspondence between the pair: x -> -x."""
    return s * jnp.array([-1.0, 1.0], s.dtype)

  def reset(self, rng, phase=0):
    k_angle, k_radius = jax.random.split(rng)
    angle = jax.random.uniform(k_angle, (), minval=ANGLES[0], maxval=ANGLES[1])
    radius = jax.random.uniform(k_radius, (), minval=RADII[0], maxval=RADII[1])
    s = radius * jnp.array([jnp.cos(angle), jnp.sin(angle)], jnp.float32)
    if self.mirrored:
      s = self.mirror(s)
    return State(data=s, s=s, phase=jnp.asarray(phase, jnp.int32), t=jnp.asarray(0, jnp.int32))

  def step(self, state, action):
    c, sn = jnp.cos(self._sign * SWIRL), jnp.sin(self._sign * SWIRL)
    rot = jnp.array([[c, -sn], [sn, c]], jnp.float32)
    s = CONTRACTION * (rot @ state.s) + action
    return State(data=s, s=s, phase=next_phase(state.phase), t=state.t + 1)

  def controller(self, state):
    return jnp.zeros((2,), state.s.dtype)

  def push(self, state, delta):
    s = state.s.at[self.push_index].add(delta)
    return state.replace(data=s, s=s)
