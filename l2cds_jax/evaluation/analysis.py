"""Analyses of a trained correspondence beyond MSNN.

* `perturbation_regression` (paper appendix B): perturb the source's pushed velocity (root
  x-velocity) by uniform draws, correspond, and regress the target's root x-velocity on the
  source's, with and without intercept. A slope well above zero means a push on one system maps
  to a push the same way on the other. A system whose pushed velocity swings (the pendulum's θ̇
  changes sign each half cycle) is read along its motion: each state's velocity times the sign
  of its own unpushed one (the source's state, or the target's correspondence of it), so that
  "faster" means faster along the swing in either half, and not a sign convention.
* `phase_consistency` (not in the paper): map source test states to the target, take the phase
  of the nearest real target state, and measure how constant the offset Δφ is: the mean
  resultant length R = |mean exp(2πi·Δφ)|, 1 for a perfectly consistent timing, near 0 for
  none. It turns "qualitatively poor timing" into a number. Phases are cycle fractions (the
  phase clock over the system's cycle_steps), so systems of different tempo compare.
"""

import itertools

import numpy as np
from scipy import stats

from l2cds_jax import systems
from l2cds_jax.systems.base import CYCLE_STEPS
from l2cds_jax.core.correspond import correspond
from l2cds_jax.core.losses import nearest_index


def ordered_pairs(systems):
  """Every (source, target) pair of distinct systems, in a fixed order."""
  return list(itertools.permutations(systems, 2))


def perturbation_regression(run, source, target, s_source, *, push_index_source,
                            push_index_target, width=1.0, draws=10, seed=0, member=0,
                            swings_source=False, swings_target=False):
  """Target root x-velocity ~ source root x-velocity under perturbation (appendix B).

  Each state gets `draws` copies with U(-width, width) added to its root x-velocity; the fits
  are those of `regression_statistics`, beside the regressed x and y. `swings_source` /
  `swings_target` (System.swings): that side's velocity is read along the motion, times the
  sign of the state's unpushed velocity (the target's: of the unpushed state's correspondence)."""
  rng = np.random.default_rng(seed)
  s0 = np.asarray(s_source, np.float32)
  s = np.repeat(s0, draws, axis=0)
  s[:, push_index_source] += rng.uniform(-width, width, len(s)).astype(np.float32)
  x = s[:, push_index_source].astype(np.float64)
  y = correspond(run, source, target, s, member=member)[:, push_index_target].astype(np.float64)
  if swings_source:
    x = x * np.repeat(_direction(s0[:, push_index_source]), draws)
  if swings_target:
    y0 = correspond(run, source, target, s0, member=member)[:, push_index_target]
    y = y * np.repeat(_direction(y0), draws)
  return {**regression_statistics(x, y, draws), "x": x, "y": y,
          "along_motion": {"source": bool(swings_source), "target": bool(swings_target)}}


def _direction(v):
  """±1: the sign of each velocity (+1 at exactly 0)."""
  return np.where(np.asarray(v, np.float64) < 0, -1.0, 1.0)


def regression_statistics(x, y, draws):
  """The fits of y on x, where x and y hold `draws` consecutive values per state.

  The paper's two fits (through the origin, and with an intercept) and a third that answers the
  question more directly: the within-state slope, how the corresponded velocity responds to the
  perturbation of one state (x and y centred per state), with its p-value from a t-test over the
  per-state slopes — the draws of one state are not independent, so the pooled fits' p-values
  (n = states x draws) overstate significance."""
  x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
  n_states = len(x) // draws
  fit = stats.linregress(x, y)
  # Through the origin: beta = Σxy / Σx², t = beta / se with n - 1 degrees of freedom.
  beta = float(np.dot(x, y) / np.dot(x, x))
  resid = y - beta * x
  se = float(np.sqrt(resid @ resid / (len(x) - 1) / np.dot(x, x)))
  p_origin = float(2 * stats.t.sf(abs(beta / se), len(x) - 1)) if se > 0 else float("nan")
  xs, ys = x.reshape(n_states, draws), y.reshape(n_states, draws)
  xc, yc = xs - xs.mean(axis=1, keepdims=True), ys - ys.mean(axis=1, keepdims=True)
  per_state = np.sum(xc * yc, axis=1) / np.sum(xc * xc, axis=1)
  within = {"beta": float(np.sum(xc * yc) / np.sum(xc * xc)), "n_states": int(n_states),
            "p": float(stats.ttest_1samp(per_state, 0.0).pvalue)}
  return {
      "n": int(len(x)),
      "no_intercept": {"beta": beta, "se": se, "p": p_origin},
      "intercept": {"beta0": float(fit.intercept), "beta1": float(fit.slope),
                    "se1": float(fit.stderr), "p": float(fit.pvalue), "r": float(fit.rvalue)},
      "within_state": within,
  }


def phase_offsets(run, source, target, s_source, phase_source, s_target, phase_target, member=0):
  """Δφ in cycle fractions, in [0, 1), between each source state and the real target state
  nearest to its correspondence (in the target's raw state space); each phase clock counts
  over its own system's cycle_steps."""
  mapped = correspond(run, source, target, np.asarray(s_source, np.float32), member=member)
  nearest = np.asarray(nearest_index(mapped, np.asarray(s_target, np.float32)))
  frac_target = np.asarray(phase_target)[nearest] / systems.cycle_steps(target)
  return (frac_target - np.asarray(phase_source) / systems.cycle_steps(source)) % 1.0


def phase_consistency(offsets):
  """Mean resultant length R and circular mean offset (a cycle fraction) of phase offsets
  given in cycle fractions."""
  z = np.exp(2j * np.pi * np.asarray(offsets, np.float64)).mean()
  return {"R": float(np.abs(z)), "mean_offset": float(np.angle(z) / (2 * np.pi) % 1.0)}


def dominant_period(x):
  """The period (in steps) of the strongest non-constant Fourier component of x (T, k),
  summed over its columns; inf for a constant signal."""
  x = np.asarray(x, np.float64)
  power = np.sum(np.abs(np.fft.rfft(x - x.mean(axis=0), axis=0)) ** 2, axis=1)
  if power[1:].max() <= 1e-12:
    return float("inf")
  return float(len(x) / (1 + np.argmax(power[1:])))


def rollout_gait(states, state_names, data_states, skip=40, cycle_steps=CYCLE_STEPS):
  """Does a decoded latent rollout (T, d raw states) move like the system's data?

  After `skip` settling steps (and whole cycles of `cycle_steps` of what is left): the dominant
  period of the joint angles (q_* except the root's),
  their peak-to-peak amplitude as a fraction of the data's (5th-95th percentile range; near 0
  for a rollout that sank into a fixed point), the mean forward velocity (v_root_x, when the
  system has one) and the lowest root height (q_root_z, the offset from standing)."""
  names = list(state_names)
  x = np.asarray(states, np.float64)[skip:]
  x = x[len(x) % cycle_steps:]  # whole cycles, so the system's period falls on a Fourier bin
  joints = [i for i, n in enumerate(names) if n.startswith("q_") and not n.startswith("q_root")]
  joints = joints or [i for i, n in enumerate(names) if n.startswith("q_")]
  lo, hi = np.percentile(np.asarray(data_states)[:, joints], [5, 95], axis=0)
  out = {"steps": int(len(x)), "period": dominant_period(x[:, joints]),
         "amplitude": float(np.mean((x[:, joints].max(0) - x[:, joints].min(0)) / np.maximum(hi - lo, 1e-9)))}
  if "v_root_x" in names:
    out["mean_vx"] = float(x[:, names.index("v_root_x")].mean())
  if "q_root_z" in names:
    out["min_height"] = float(x[:, names.index("q_root_z")].min())
  return out
