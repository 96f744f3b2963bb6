"""A brax training env for one biped, on MJX through our System.

reset: reference state initialisation at a uniformly random phase (the system's own reset adds
small noise). step: action -> PD targets around the reference (obs.pd_targets), optional
training perturbations (Gaussian target noise, random root x-velocity pushes with the
collection's distribution), one control step, the imitation reward, done on a fall, and
(optionally) done once the biped lags too far behind a point moving at the target speed.

The lag is the distance the root fell short of TARGET_SPEED, leaky so that a push's setback is
forgiven over a few seconds: lag <- max(0, leak * lag + (TARGET_SPEED * dt - dx)). At a steady
speed v it settles at (1 - v) dt / (1 - leak), so a limit L ends every episode slower than
1 - L (1 - leak) / dt m/s (0.8 m/s at the defaults): stepping in place no longer pays.

The reference is the biped's built one, or the cycle in a reference file (`reference`:
systems/reference.py, its servo feedforward fitted for it). The speed asked for, in the reward
and in the lag, is the reference's own root speed (Biped.target_speed: TARGET_SPEED for the
built references) unless `target_speed` names another.

brax's training wrapper (vmap, episode length, auto-reset) goes on top; `pipeline_state` holds
our System State, so the auto-reset `where` works on it as on any pytree.
"""

import jax
import jax.numpy as jnp
from brax.envs import base as brax_base

from l2cds_jax import systems
from l2cds_jax.systems import native
from l2cds_jax.systems import reference as reference_lib
from l2cds_jax.systems.base import CONTROL_DT, CYCLE_STEPS
from l2cds_jax.systems.gaits import TARGET_SPEED
from l2cds_jax.data import protocol
from l2cds_jax.policies import obs as obs_lib
from l2cds_jax.policies import reward as reward_lib

BACKENDS = ("mjx", "native")  # physics of training: MJX, or native MuJoCo (systems/native.py)
LAG_LEAK = 0.98   # per control step: a setback is forgiven with a time constant of 2.5 s


def update_lag(lag, dx, t, speed=TARGET_SPEED):
  """The leaky lag after a control step that moved the root by dx and left the clock at t,
  behind a point moving at `speed` (m/s)."""
  lag = jnp.where(t == 1, 0.0, lag)  # brax's auto-reset restores pipeline_state, not info
  return jnp.maximum(0.0, LAG_LEAK * lag + speed * CONTROL_DT - dx)


class BipedEnv(brax_base.Env):

  def __init__(self, system_name: str, action_scale: float = obs_lib.ACTION_SCALE,
               action_noise: float = 0.0, push_scale: float = 0.0,
               push_prob: float = 1.0 / protocol.PUSH_EVERY, lag_limit: float = 0.0, weights=None,
               backend: str = "mjx", mirror: bool = False, action_rate: float = 0.0,
               reference=None, target_speed=None):
    if backend not in BACKENDS:
      raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    self._backend = backend
    if reference:  # a reference file: the biped tracks its cycle
      self.system = reference_lib.system(system_name, reference, backend)
    else:
      self.system = systems.get(system_name) if backend == "mjx" else native.get(system_name)
    self.target_speed = float(target_speed or self.system.target_speed)  # m/s
    self.weights = weights or reward_lib.WEIGHTS[system_name]  # default: the original's
    self.action_scale = action_scale
    self.action_noise = action_noise  # std of Gaussian noise on the PD targets (rad)
    self.push_scale = push_scale      # p of the push distribution; 0 = no pushes
    self.push_prob = push_prob        # per-step chance of a push (1/61: the protocol's rate)
    self.lag_limit = lag_limit        # metres of leaky lag that end an episode; 0 = never
    self.mirror = bool(mirror)        # a symmetric policy (obs.py): one half cycle, reflected
    # Weight of the action-rate penalty, action_rate * mean(((o_t - o_{t-1}) / action_scale)^2)
    # on the PD-target offsets o in the body's frame: 0 = the plain reward. A policy free of it
    # alternates its targets from one control step to the next (experiments/results/recipe_search.md).
    self.action_rate = float(action_rate)

  def reset(self, rng):
    k_phase, k_sys, k_next = jax.random.split(rng, 3)
    phase = jax.random.randint(k_phase, (), 0, CYCLE_STEPS)
    ps = self.system.reset(k_sys, phase)
    zero = jnp.zeros(())
    metrics = {"r_pose": zero, "r_orient": zero, "r_vel": zero, "v_x": zero}
    return brax_base.State(pipeline_state=ps, obs=obs_lib.observe(self.system, ps, self.mirror), reward=zero,
                           done=zero, metrics=metrics,
                           info={"rng": k_next, "lag": zero, "offset": jnp.zeros(self.action_size)})

  def step(self, state, action):
    ps = state.pipeline_state
    rng, k_noise, k_push, k_when = jax.random.split(state.info["rng"], 4)
    target = obs_lib.pd_targets(self.system, ps, action, self.action_scale, self.mirror)
    offset = obs_lib.body_offset(self.system, ps, action, self.action_scale, self.mirror)
    # brax's auto-reset restores pipeline_state (t = 0), not info: no previous offset then
    rate = jnp.where(ps.t == 0, 0.0, jnp.mean(((offset - state.info["offset"]) / self.action_scale) ** 2))
    if self.action_noise > 0:
      target = target + self.action_noise * jax.random.normal(k_noise, target.shape)
    if self.push_scale > 0:
      hit = jax.random.uniform(k_when) < self.push_prob
      ps = self.system.push(ps, jnp.where(hit, protocol.push_delta(k_push, self.push_scale), 0.0))
    x_before = ps.data.qpos[0]
    ps = self.system.step(ps, target)
    qpos, qvel = ps.data.qpos, ps.data.qvel
    lag = update_lag(state.info["lag"], qpos[0] - x_before, ps.t, self.target_speed)
    r, terms = imitation_reward(qpos, qvel, self.system.ref_qpos[ps.phase], self.weights, self.target_speed)
    r = r - self.action_rate * rate
    fallen = self.system.fallen(ps)
    # Physics that blew up counts as a fall, so a NaN never reaches the learner.
    bad = ~jnp.all(jnp.isfinite(ps.s))
    behind = (self.lag_limit > 0) & (lag > self.lag_limit)
    done = (fallen | bad | behind).astype(jnp.float32)
    r = jnp.where(bad, 0.0, r)
    metrics = dict(state.metrics, **terms, v_x=qvel[0])  # wrappers add their own keys
    info = dict(state.info, rng=rng, lag=jnp.where(bad, 0.0, lag), offset=offset)
    return state.replace(pipeline_state=ps, obs=obs_lib.observe(self.system, ps, self.mirror), reward=r,
                         done=done, metrics=metrics, info=info)

  @property
  def observation_size(self):
    return obs_lib.observation_size(self.system, self.mirror)

  @property
  def action_size(self):
    return self.system.action_dim

  @property
  def backend(self):
    return self._backend


imitation_reward = reward_lib.imitation_reward
