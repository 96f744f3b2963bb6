"""The data protocol of the original implementation, in one place: its constants, its push,
and `Protocol`, the settings of one collection (collect.py), which the experiment configs'
`data` section (config.base_config) and the pipeline build from; the walking policies' training
env and their evaluation use the same push and constants. A system's own action noise and push
scale, in the units of its action and state, are attributes of the system (systems/), read only
through `Protocol.resolved`.

Each episode starts from `reset`, runs BURN_IN control steps that are not recorded, then
records HORIZON transitions; EPISODES episodes make the 100,000 transitions of a training set.
Every PUSH_EVERY control steps (counted from the reset) the pushed velocity (a biped's root
x-velocity, the pendulum's θ̇) changes by clip(N(-p, p), -p, p) — the original's draw as
written: mean -p, std p, so about half of the pushes are -p and most are backward.
"""

import dataclasses

import numpy as np

from l2cds_jax.errors import UserError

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
NOISE_SHAPES = ("joint", "scalar")
# Episodes per compiled batch of a collection: a chunk is one program, its progress step and
# its memory bound. The data do not depend on it (each episode has its own key).
CHUNK = 256


@dataclasses.dataclass(frozen=True)
class Protocol:
  """One collection's settings; None: the system's own value (`resolved`)."""
  episodes: int = EPISODES
  horizon: int = HORIZON
  burn_in: int = BURN_IN
  action_noise: float | None = None
  push_every: int = PUSH_EVERY  # 0: no pushes
  push_scale: float | None = None
  seed: int = 0
  noise_shape: str = NOISE_SHAPE
  reset_on_fall: bool = True
  max_resets: int = MAX_RESETS

  def resolved(self, system, name=lambda field: field):
    """The protocol with the system's defaults filled in, checked; an error names a field as
    `name(field)` says (the CLI: its flag)."""
    p = dataclasses.replace(
        self,
        action_noise=system.action_noise if self.action_noise is None else self.action_noise,
        push_scale=system.push_scale if self.push_scale is None else self.push_scale)
    for field, low in (("episodes", 1), ("horizon", 1), ("burn_in", 0), ("push_every", 0),
                       ("max_resets", 0)):
      if getattr(p, field) < low:
        raise UserError(f"{name(field)} must be at least {low}, got {getattr(p, field)}")
      if getattr(p, field) > 2 ** 31 - 1:  # a step count of a jitted loop: 32 bits
        raise UserError(f"{name(field)} must be at most 2^31 - 1, got {getattr(p, field)}")
    for field in ("action_noise", "push_scale"):
      if not np.isfinite(getattr(p, field)) or getattr(p, field) < 0:
        raise UserError(f"{name(field)} must be a finite number >= 0, got {getattr(p, field)}")
    if p.noise_shape not in NOISE_SHAPES:
      raise UserError(f"{name('noise_shape')} must be one of {', '.join(NOISE_SHAPES)}, got {p.noise_shape!r}")
    if not 0 <= p.seed <= 2 ** 32 - 1:
      raise UserError(f"{name('seed')} must lie in [0, 2^32 - 1] (a PRNG key holds 32 bits), got {p.seed}")
    if p.episodes * p.horizon > 2 ** 31 - 1:
      raise UserError(f"{name('episodes')} x {name('horizon')} = {p.episodes * p.horizon} transitions: "
                      "too many for one file")
    return p


def data_config():
  """The defaults of an experiment config's `data` section: what the pipeline collects. Splits
  "train" and "test" have their own episodes and seed; system i of an experiment collects with
  seed + i * seed_stride."""
  return dict(train_episodes=EPISODES, horizon=HORIZON, burn_in=BURN_IN, push_every=PUSH_EVERY,
              test_episodes=TEST_EPISODES, train_seed=0, test_seed=1000, seed_stride=0)


def for_split(data, split, index=0, seed=None):
  """The Protocol of `split` ("train" or "test") of an experiment config's `data` section (a
  run_config.DataConfig), for its index-th system; `seed` replaces the split's (a validation
  set's own)."""
  if split not in ("train", "test"):
    raise ValueError(f"split must be 'train' or 'test', got {split!r}")
  seed = getattr(data, f"{split}_seed") if seed is None else seed
  return Protocol(episodes=getattr(data, f"{split}_episodes"), horizon=data.horizon, burn_in=data.burn_in,
                  push_every=data.push_every, seed=int(seed + index * data.seed_stride))


def push_delta(rng, scale):
  """The original's push: clip(N(-scale, scale), -scale, scale)."""
  import jax  # here, not at the top: the CLI's parsers read this module's constants before jax loads
  import jax.numpy as jnp
  return jnp.clip(-scale + scale * jax.random.normal(rng, ()), -scale, scale)


def push_due(t, every=PUSH_EVERY):
  """Is a push due before control step t (t steps since the reset)? Never at the reset."""
  import jax.numpy as jnp
  return (every > 0) & (t > 0) & (t % jnp.maximum(every, 1) == 0)
