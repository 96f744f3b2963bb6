"""A walking reference for one biped made through a trained correspondence (`l2cds retarget`).

Two ways to a cycle of the target's states, each indexed by a phase clock of CYCLE_STEPS:
* from states (`from_states`): a source's states mapped through the model
  (correspond.correspond), folded onto one cycle by the source's own phase clock: the mean of
  the mapped states at each phase;
* from the latent dynamics (`from_rollout`): F's limit cycle decoded into the target (the
  export's decoded latent rollout, export.export), started from the target's built reference at
  phase 0 and kept for ROLLOUT_CYCLES cycles after SETTLE steps; each step's phase is read from
  its nearest state of the target's built reference cycle (in the run's scaled units), and the
  rollout's clock is shifted by the circular mean of those offsets, so its phase 0 is the
  target's.
Either is refused (a UserError saying by how much) where it does not close into one cycle: the
states at one phase spread over more than DISPERSION_LIMIT of the cycle's own motion, the step
from the last phase back to the first is over WRAP_LIMIT times the largest within the cycle, or
the joints hardly move (a rollout that sank to a fixed point).

The cycle is then made a reference (`reference_cycle`): root_x integrated from the decoded root
speed (its mean sets the advance); symmetrized, phase p and the mirror of phase p + 10 both
replaced by their mean (the symmetric policies and the servo feedforward need phase p + 10 to
mirror phase p), refused where that moves a joint by more than SYMMETRY_LIMIT at some phase; set on the floor (root_z shifted at each phase so that the lower foot rests on its
sole), since a decoded root height is not exact to the centimetre a reset needs; refused where a
joint leaves the MJCF's range. Velocities and the fine grid are the positions' spline
(reference.from_cycle): the decoded velocities are kept only as a measure of their agreement.
"""

import numpy as np

from l2cds_jax.errors import UserError
from l2cds_jax.core import correspond, export
from l2cds_jax.systems import gaits, reference
from l2cds_jax.systems.base import CONTROL_DT, CYCLE_STEPS

SETTLE = 40          # rollout steps left out before the cycle is read (analysis.rollout_gait's skip)
ROLLOUT_CYCLES = 3   # cycles of the rollout folded into one
DISPERSION_LIMIT = 0.5   # within-phase spread over the cycle's motion (RMS over the joints)
WRAP_LIMIT = 2.0         # the last-to-first phase step over the cycle's largest step
SYMMETRY_LIMIT = 0.5     # rad: the most symmetrizing may move a joint at one phase
MIN_MOTION = 0.05        # rad: a cycle whose joints move less has no gait


def joint_columns(state_names):
  """Indices of the state's joint angles (q_* but the root's)."""
  return [i for i, n in enumerate(state_names) if n.startswith("q_") and not n.startswith("q_root")]


def fold(states, phase, state_names, what):
  """(the mean state at each of the CYCLE_STEPS phases, closure figures), refused where the
  path does not close into one cycle (module docstring). `what` names the states in a refusal."""
  states, phase = np.asarray(states, np.float64), np.asarray(phase)
  counts = np.bincount(phase, minlength=CYCLE_STEPS)
  if (counts == 0).any():
    raise UserError(f"{what}: no state at phase {int(np.argmin(counts))}; folding onto a cycle needs "
                    f"every phase of 0..{CYCLE_STEPS - 1}")
  cycle = np.stack([states[phase == p].mean(axis=0) for p in range(CYCLE_STEPS)])
  j = joint_columns(state_names)
  motion = float(np.sqrt(np.mean(cycle[:, j].var(axis=0))))
  if np.ptp(cycle[:, j], axis=0).max() < MIN_MOTION:
    raise UserError(f"{what}: no gait to retarget: the cycle's joints move at most "
                    f"{np.ptp(cycle[:, j], axis=0).max():.3f} rad (a fixed point; at least {MIN_MOTION} needed)")
  figures = {"states_per_phase": int(counts.min())}
  if counts.min() >= 2:
    within = np.mean([states[phase == p][:, j].var(axis=0) for p in range(CYCLE_STEPS)], axis=0)
    spread = float(np.sqrt(within.mean())) / motion
    figures["dispersion"] = round(spread, 4)
    if spread > DISPERSION_LIMIT:
      raise UserError(f"{what}: the path does not close into one cycle: at the same phase the states "
                      f"spread {spread:.2f} of the cycle's motion (RMS over the joints; limit {DISPERSION_LIMIT})")
  steps = np.abs(np.diff(cycle[:, j], axis=0)).max(axis=1)
  wrap = float(np.abs(cycle[0, j] - cycle[-1, j]).max())
  ratio = wrap / max(float(steps.max()), 1e-12)
  figures["wrap_step_ratio"] = round(ratio, 4)
  if ratio > WRAP_LIMIT:
    raise UserError(f"{what}: the cycle does not close: its step from phase {CYCLE_STEPS - 1} to 0 is {wrap:.3f} rad, "
                    f"{ratio:.1f}x its largest step within the cycle (limit {WRAP_LIMIT}x)")
  return cycle, figures


def symmetrize(qpos, names, advance):
  """(qpos with phase p and the mirror of phase p + 10 replaced by their mean, the change at
  each phase): root_x compared less its steady advance."""
  half = CYCLE_STEPS // 2
  perm = gaits.leg_swap(names)
  trend = np.zeros_like(qpos)
  trend[:, 0] = advance * np.arange(CYCLE_STEPS) / CYCLE_STEPS
  y = qpos - trend
  first = 0.5 * (y[:half] + y[half:][:, perm])
  sym = np.concatenate([first, first[:, perm]]) + trend
  return sym, sym - qpos


def reference_cycle(target, model, cycle, state_names):
  """(the Gait of `target` made from a cycle of its raw states (CYCLE_STEPS, d), what was done to
  it): module docstring."""
  names = tuple(model.joint(i).name for i in range(model.njnt))
  nq = model.nq
  expect = tuple(f"q_{n}" for n in names[1:]) + tuple(f"v_{n}" for n in names)
  if tuple(state_names) != expect:
    raise ValueError(f"{target}: state names {tuple(state_names)} are not qpos[1:] + qvel {expect}")
  cycle = np.asarray(cycle, np.float64)
  vx = cycle[:, nq - 1]
  speed = float(vx.mean())
  period = CYCLE_STEPS * CONTROL_DT
  advance = speed * period
  if advance < 0:
    raise UserError(f"the {target} cycle walks backwards ({speed:.2f} m/s); a walking reference advances")
  root_x = np.concatenate([[0.0], np.cumsum(0.5 * (vx[:-1] + vx[1:]) * CONTROL_DT)])
  qpos = np.concatenate([root_x[:, None], cycle[:, : nq - 1]], axis=1)
  sym, change = symmetrize(qpos, names, advance)
  j = np.arange(3, nq)
  motion = float(np.sqrt(np.mean(qpos[:, j].var(axis=0))))
  rms = float(np.sqrt(np.mean(change[:, j] ** 2)))
  p, k = np.unravel_index(np.argmax(np.abs(change[:, j])), change[:, j].shape)
  largest = float(abs(change[p, j[k]]))
  if largest > SYMMETRY_LIMIT:
    raise UserError(f"the {target} cycle is too far from symmetric: making phase p + {CYCLE_STEPS // 2} the mirror "
                    f"of phase p moves {names[j[k]]} by {largest:.3f} rad at phase {p} (limit {SYMMETRY_LIMIT} rad; "
                    f"RMS over the joints {rms:.3f} rad)")
  heights = reference.feet_heights(model, target, sym)
  shift = -heights.min(axis=1)
  sym[:, 1] += shift
  out, joint, phase = reference.range_gap(model, sym)
  if out > reference.RANGE_TOLERANCE:
    lo, hi = model.jnt_range[joint]
    raise UserError(f"the {target} cycle leaves the range of {names[joint]} by {out:.3f} rad at phase {phase} "
                    f"({sym[phase, joint]:.3f} not in [{lo:.3f}, {hi:.3f}], the MJCF's)")
  gait = reference.from_cycle(target, model, sym, advance)
  decoded_v = cycle[:, nq - 1:]
  slide = gaits.stance_foot_speed(model, gait)
  report = {
      "root_speed": round(speed, 4),
      "symmetrized": {"rms_rad": round(rms, 4), "rms_over_motion": round(rms / motion, 4),
                      "max_rad": round(largest, 4), "max_joint": names[j[k]], "max_phase": int(p)},
      "floor_shift_m": {"rms": round(float(np.sqrt(np.mean(shift ** 2))), 4),
                        "max": round(float(np.abs(shift).max()), 4)},
      # How far the decoded velocities are from the positions' own (the reference keeps the latter).
      "decoded_velocity_rms_error": round(float(np.sqrt(np.mean((decoded_v[:, 3:] - gait.qvel[:, 3:]) ** 2))), 4),
      "planted_foot_speed_mean": round(float(slide[gait.planted].mean()) if gait.planted.any() else float("nan"), 4),
      "phases_with_a_planted_foot": int(gait.planted.any(axis=1).sum()),
  }
  return gait, report


def from_states(run, source, target, states, phase, model, member=0):
  """(Gait, report) of `target` from raw `source` states (N, d) at their phases (N,)."""
  mapped = correspond.correspond(run, source, target, states, member=member)
  lost = np.flatnonzero(~np.isfinite(mapped).all(axis=1))
  if len(lost):
    raise UserError(f"{len(lost)} of {len(states)} {source} state(s) map to non-finite {target} states "
                    f"(first: row {lost[0]} of --in)")
  cycle, closure = fold(mapped, phase, run.state_names[target], f"the {source} states mapped to {target}")
  gait, report = reference_cycle(target, model, cycle, run.state_names[target])
  return gait, {"mode": "states", "source": source, "states": int(len(states)), "closure": closure, **report}


def from_rollout(run, target, model, member=0):
  """(Gait, report) of `target` from F's latent limit cycle decoded into it (module docstring)."""
  built = gaits.build(target, model)
  ref_states = np.concatenate([built.qpos[:, 1:], built.qvel], axis=1).astype(np.float32)
  steps = SETTLE + ROLLOUT_CYCLES * CYCLE_STEPS
  arrays = export.export(run, {target: ref_states[:1]}, steps, target, member=member)
  path = np.asarray(arrays[f"rollout_{target}"], np.float64)[SETTLE + 1:]
  if not np.isfinite(path).all():
    raise UserError(f"the latent rollout decoded into {target} is not finite after {SETTLE} steps")
  scaler = run.scalers[target]
  a, b = np.asarray(scaler.scale(path), np.float64), np.asarray(scaler.scale(ref_states), np.float64)
  nearest = np.argmin(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1), axis=1)
  t = np.arange(len(path))
  z = np.exp(2j * np.pi * (nearest - t) / CYCLE_STEPS).mean()
  shift = int(round(np.angle(z) / (2 * np.pi) * CYCLE_STEPS)) % CYCLE_STEPS
  phase = (t + shift) % CYCLE_STEPS
  cycle, closure = fold(path, phase, run.state_names[target], f"the latent rollout decoded into {target}")
  gait, report = reference_cycle(target, model, cycle, run.state_names[target])
  alignment = {"shift": shift, "R": round(float(np.abs(z)), 4)}
  return gait, {"mode": "rollout", "steps": steps, "kept": int(len(path)), "closure": closure,
                "phase_alignment": alignment, **report}
