"""PD targets under which the servos reproduce the reference: the gait's feedforward.

A position servo (`kp (act - q) - kv q_dot`, its target `act` the command low-passed by the
MJCF's `timeconst`) lags and shrinks a swing near its own natural frequency, so sending the
reference pose as the command does not reproduce the reference. The table is built in two
passes on the body it drives, with the root carried along the reference (its three coordinates
set from the reference before every physics step: a kinematic rail) and the floor switched off,
since the rail already carries the weight:
1. inverse dynamics (`mj_inverse`) of the reference on its fine grid gives the joint torques;
   the target that makes the servo exert them, `q + (tau + kv q_dot) / kp`, is averaged over
   each control step (the target is held for a whole step);
2. iterative learning control removes what that leaves (the held targets and their filter):
   after each railed cycle the table is corrected by the joint error `ILC_LEAD` control steps
   later, low-passed to its first `ILC_HARMONICS` harmonics, and mirrored so it keeps the
   gait's left/right symmetry.

`table[p]` is the target held during the control step from phase p to p + 1. `rail_tracking` is
the measurement (tests/test_systems.py holds it below 0.1 rad RMS).
"""

import copy

import mujoco
import numpy as np

from l2cds_jax.systems import gaits
from l2cds_jax.systems.base import CONTROL_DT, CYCLE_STEPS

ILC_GAIN = 0.2
ILC_HARMONICS = 6
ILC_LEAD = 3        # control steps between a target and the error it is charged with
ILC_ITERATIONS = 80
WARM_CYCLES = 2     # cycles run before the measured one, so the start's transient has died


def floorless(model):
  """A copy of `model` without contacts: the rail's body."""
  m = copy.copy(model)
  m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
  return m


def _root_at(gait, t):
  """Reference root (x, z, pitch) and its rates at time t (s) since phase 0."""
  period = CYCLE_STEPS * CONTROL_DT
  u = (t % period) / CONTROL_DT
  k = int(np.floor(u)) % CYCLE_STEPS
  f = u - np.floor(u)
  nxt = (k + 1) % CYCLE_STEPS
  q = ((1 - f) * gait.qpos[k, :3] + f * gait.qpos[nxt, :3]).astype(np.float64)
  v = (1 - f) * gait.qvel[k, :3] + f * gait.qvel[nxt, :3]
  q[0] = gait.advance * t / period
  return q, v


def rail_cycle(model, gait, table, cycles=WARM_CYCLES + 1, with_act=False):
  """Actuated joint angles (cycles * CYCLE_STEPS + 1, nu) at each control step of a railed run
  from the reference's phase 0, with target table[p] held during the step from phase p (and,
  `with_act`, the actuators' filter states at the same instants)."""
  data = mujoco.MjData(model)
  data.qpos[:] = gait.qpos[0]
  data.qvel[:] = gait.qvel[0]
  data.act[:] = table[-1][: model.na]  # a filter state near its own cycle's
  substeps = int(round(CONTROL_DT / model.opt.timestep))
  out, acts = [data.qpos[3:].copy()], [data.act.copy()]
  for k in range(cycles * CYCLE_STEPS):
    data.ctrl[:] = table[k % CYCLE_STEPS]
    for j in range(substeps):
      data.qpos[:3], data.qvel[:3] = _root_at(gait, (k + j / substeps) * CONTROL_DT)
      mujoco.mj_step(model, data)
    out.append(data.qpos[3:].copy())
    acts.append(data.act.copy())
  return (np.asarray(out), np.asarray(acts)) if with_act else np.asarray(out)


def rail_activations(model, gait, table):
  """The actuators' filter state (CYCLE_STEPS, na) at each phase of the railed cycle under
  `table`: what a reset at that phase starts the filter from."""
  _, acts = rail_cycle(floorless(model), gait, table, with_act=True)
  return acts[-CYCLE_STEPS - 1:-1].astype(np.float32)


def rail_tracking(model, gait, table):
  """(RMS over phases and joints, RMS per joint) in rad of q - q_ref on the measured cycle."""
  q = rail_cycle(model, gait, table)[-CYCLE_STEPS - 1:-1]  # phases 0..19 of the last cycle
  err = q - gait.qpos[:, 3:]
  return float(np.sqrt(np.mean(err ** 2))), np.sqrt(np.mean(err ** 2, axis=0))


def _gains(model):
  """kp, kv of each position servo (gainprm[0]; biasprm = [0, -kp, -kv])."""
  return model.actuator_gainprm[:, 0].copy(), -model.actuator_biasprm[:, 2].copy()


def inverse_dynamics_table(model, gait):
  """Pass 1: the servo targets that exert the reference's inverse-dynamics torques."""
  kp, kv = _gains(model)
  data = mujoco.MjData(model)
  fine = len(gait.fine_qpos) // CYCLE_STEPS
  h = CONTROL_DT / fine
  qacc = (np.roll(gait.fine_qvel, -1, 0) - np.roll(gait.fine_qvel, 1, 0)) / (2 * h)
  u = np.zeros((len(gait.fine_qpos), model.nu))
  for i, (q, v, a) in enumerate(zip(gait.fine_qpos, gait.fine_qvel, qacc)):
    data.qpos[:], data.qvel[:], data.qacc[:] = q, v, a
    mujoco.mj_inverse(model, data)
    u[i] = q[3:] + (data.qfrc_inverse[3:] + kv * v[3:]) / kp
  return u.reshape(CYCLE_STEPS, fine, -1).mean(axis=1)


def learn_targets(model, gait, iterations=ILC_ITERATIONS):
  """The target table (CYCLE_STEPS, nu) that reproduces `gait` on the floorless rail: the best
  cycle of the learning run (lowest RMS), so it never ends worse than it started."""
  model = floorless(model)
  lo, hi = model.jnt_range[3:].T
  ref = gait.qpos[:, 3:].astype(np.float64)
  half = CYCLE_STEPS // 2
  mirror_perm = gaits.leg_swap(gait.joint_names[3:])
  table = np.clip(inverse_dynamics_table(model, gait), lo, hi)
  best = (np.inf, table)
  for _ in range(iterations):
    q = rail_cycle(model, gait, table)[-CYCLE_STEPS - 1:-1]
    err = ref - q
    rms = float(np.sqrt(np.mean(err ** 2)))
    if rms < best[0]:
      best = (rms, table)
    spectrum = np.fft.rfft(np.roll(err, -ILC_LEAD, axis=0), axis=0)
    spectrum[ILC_HARMONICS + 1:] = 0
    table = table + ILC_GAIN * np.fft.irfft(spectrum, n=CYCLE_STEPS, axis=0)
    sym = 0.5 * (table[:half] + table[half:][:, mirror_perm])
    table = np.clip(np.concatenate([sym, sym[:, mirror_perm]]), lo, hi)
  return best[1].astype(np.float32)
