"""Measures a walking policy under the collection protocol's perturbations.

Each of `episodes` episodes starts from the reference at a random phase (RSI, as in training)
and runs `steps` control steps with Gaussian noise (the protocol's σ of the system) on the PD targets
and, every `push_every` steps (protocol.PUSH_EVERY; 0: none), the protocol's push on the root
x-velocity.
Reported: the fall rate (fraction of episodes that ever fall), the mean forward speed (root x
travelled / time, over the episodes that never fall), the gait period (the lag of the first
major peak of the actuated joint angles' autocorrelation), the smoothness (each velocity's
lag-1 autocorrelation across one control step: a pure period-20 sinusoid gives 0.95, its
second harmonic 0.81, step-to-step chatter goes negative) and how much the policy corrects its
reference (the mean |PD offset| and the share of offsets at the action bound). A figure that
no episode defines (every one fell) is null, and "undefined" says why: the result is strict JSON.
"""

import jax
import jax.numpy as jnp
import numpy as np

from l2cds_jax.systems.base import CONTROL_DT, CYCLE_STEPS
from l2cds_jax.data import protocol

# The layout of `policy evaluate`'s JSON; docs/policies.md lists its keys. Bumped when a key
# changes meaning or goes.
SCHEMA = 1


def run_episodes(system, policy, rng, episodes, steps, action_noise=None, push_scale=None,
                 push_every=protocol.PUSH_EVERY):
  """Batched rollouts; returns host arrays qpos (E, T+1, nq), qvel (E, T+1, nv), fallen (E, T+1)
  and offsets (E, T, nu): the policy's PD targets less the reference's, before the noise."""
  defaults = protocol.Protocol().resolved(system)
  noise = defaults.action_noise if action_noise is None else action_noise
  push = defaults.push_scale if push_scale is None else push_scale
  k_reset, k_phase, k_run = jax.random.split(rng, 3)
  phases = jax.random.randint(k_phase, (episodes,), 0, CYCLE_STEPS)

  def one(key, phase):
    k0, key = jax.random.split(key)
    s0 = system.reset(k0, phase)

    def body(carry, _):
      s, fell, key = carry
      key, k_n, k_p = jax.random.split(key, 3)
      clean = policy(s)
      target = clean + noise * jax.random.normal(k_n, (system.action_dim,))
      target = jnp.clip(target, system.ctrl_low, system.ctrl_high)
      due = protocol.push_due(s.t, push_every)
      s = system.push(s, jnp.where(due & (push > 0), protocol.push_delta(k_p, push), 0.0))
      offset = clean - system.reference_action(s.phase)  # the phase the step starts from
      s = system.step(s, target)
      fell = fell | system.fallen(s) | ~jnp.all(jnp.isfinite(s.s))
      return (s, fell, key), (s.data.qpos, s.data.qvel, fell, offset)

    init = (s0, system.fallen(s0), key)
    _, (qp, qv, fl, off) = jax.lax.scan(body, init, None, steps)
    qp = jnp.concatenate([s0.data.qpos[None], qp])
    qv = jnp.concatenate([s0.data.qvel[None], qv])
    fl = jnp.concatenate([init[1][None], fl])
    return qp, qv, fl, off

  keys = jax.random.split(k_run, episodes)
  out = jax.jit(jax.vmap(one))(keys, phases)
  del k_reset
  return tuple(np.asarray(a) for a in out)


def gait_period(angles, max_lag=None):
  """Period (control steps) of a (T, J) joint-angle series: the smallest lag whose summed
  per-joint autocorrelation is a local maximum within 80% of the largest such maximum."""
  x = angles - angles.mean(0)
  n = x.shape[0]
  max_lag = max_lag or min(n // 2, 5 * CYCLE_STEPS)
  acf = np.array([np.sum(x[: n - k] * x[k:]) / (n - k) for k in range(max_lag + 1)])
  if acf[0] <= 0:
    return 0
  acf = acf / acf[0]
  peaks = [k for k in range(2, max_lag) if acf[k] >= acf[k - 1] and acf[k] >= acf[k + 1]]
  if not peaks:
    return 0
  best = max(acf[k] for k in peaks)
  return int(min(k for k in peaks if acf[k] >= 0.8 * best))


def lag1_autocorrelation(x):
  """Per column of x (E, T, J): the lag-1 autocorrelation of each episode's series about its
  own mean, pooled over episodes."""
  x = x - x.mean(axis=1, keepdims=True)
  a, b = x[:, :-1], x[:, 1:]
  den = np.sqrt((a ** 2).sum(axis=(0, 1)) * (b ** 2).sum(axis=(0, 1)))
  return (a * b).sum(axis=(0, 1)) / np.where(den > 0, den, np.inf)


def metrics(system, qpos, qvel, fallen, offsets=None, action_scale=None):
  """The figures of the module docstring; `offsets` (E, T, nu) and the policy's `action_scale`
  (rad at |action| = 1) add the offset figures."""
  ever = fallen.any(axis=1)
  steps = qpos.shape[1] - 1
  ok = ~ever
  out = {"episodes": int(len(ever)), "steps": int(steps), "fall_rate": float(ever.mean())}
  if ok.any():
    dist = qpos[ok, -1, 0] - qpos[ok, protocol.BURN_IN, 0]
    speeds = dist / ((steps - protocol.BURN_IN) * CONTROL_DT)
    periods = [gait_period(qpos[i, protocol.BURN_IN:, 3:]) for i in np.flatnonzero(ok)]
    vals, counts = np.unique(periods, return_counts=True)
    out.update(
        mean_speed=float(speeds.mean()), speed_std=float(speeds.std()),
        gait_period=int(vals[np.argmax(counts)]),
        period_fraction_20=float(np.mean(np.asarray(periods) == CYCLE_STEPS)),
        mean_root_height=float(qpos[ok, protocol.BURN_IN:, 1].mean()))
    names = system.joint_names
    ac = lag1_autocorrelation(qvel[ok, protocol.BURN_IN:, 2:])  # root pitch, then every joint
    out["smoothness"] = {f"v_{n}": round(float(a), 3) for n, a in zip(names[2:], ac)}
  else:  # strict JSON: a figure that no episode defines is null, and "undefined" says why
    out.update(mean_speed=None, gait_period=None)
    out["undefined"] = {k: f"every one of the {len(ever)} episode(s) fell" for k in ("mean_speed", "gait_period")}
  # The mean root x-velocity over all steps before a fall, for policies that fall.
  alive = ~fallen[:, 1:]
  out["mean_vx_alive"] = float((qvel[:, 1:, 0] * alive).sum() / max(alive.sum(), 1))
  out["mean_steps_before_fall"] = float(alive.sum(1).mean())
  if offsets is not None:
    live = np.broadcast_to(alive[:, :, None], offsets.shape)  # the steps before any fall
    mag = np.abs(offsets)[live]
    if mag.size:
      out["offset_mean_abs"] = float(mag.mean())
      if action_scale is not None:
        out["offset_at_bound"] = float(np.mean(mag >= action_scale * (1 - 1e-3)))
    else:
      out["offset_mean_abs"] = None
      out.setdefault("undefined", {})["offset_mean_abs"] = "every episode fell at its first step"
  return out
