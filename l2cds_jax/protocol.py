"""The data protocol of the original implementation: the one definition of its constants and
of its push, used by collection, by the walking policies' training env and by their evaluation.

Each episode starts from `reset`, runs BURN_IN control steps that are not recorded, then
records HORIZON transitions; EPISODES episodes make the 100,000 transitions of a training set.
Every PUSH_EVERY control steps (counted from the reset) the pushed velocity (a biped's root
x-velocity, the pendulum's θ̇) changes by clip(N(-p, p), -p, p) — the original's draw as
written: mean -p, std p, so about half of the pushes are -p and most are backward.
"""

import jax
import jax.numpy as jnp

EPISODES = 500
HORIZON = 200
BURN_IN = 40
PUSH_EVERY = 61
TEST_EPISODES = 5  # x HORIZON = the paper's n = 1000 test states
# A fall ends the recording of a stretch: reset, burn in again, record on (collect.py). An
# episode that falls more often than this is dropped.
MAX_RESETS = 5
# Action noise: "joint", an independent N(0, σ) per action entry, or "scalar", the original's
# one N(0, σ) draw added to every joint at once (docs/systems.md says why "joint").
NOISE_SHAPE = "joint"


def push_delta(rng, scale):
  """The original's push: clip(N(-scale, scale), -scale, scale)."""
  return jnp.clip(-scale + scale * jax.random.normal(rng, ()), -scale, scale)


def push_due(t, every=PUSH_EVERY):
  """Is a push due before control step t (t steps since the reset)? Never at the reset."""
  return (every > 0) & (t > 0) & (t % jnp.maximum(every, 1) == 0)
