"""Every system builds, jits and steps; the pendulum settles on a 20-step limit cycle;
the reference gaits are periodic, mirrored and plant their feet; the servos follow them."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from l2cds_jax import systems
from l2cds_jax.systems import gaits, servo
from l2cds_jax.systems.base import CYCLE_STEPS

STATE_DIMS = {"walker2d": 17, "ostrich2d": 21, "pendulum": 2, "wedges_a": 2, "wedges_b": 2}


def run_controller(system, rng, steps):
  def body(state, _):
    state = system.step(state, system.controller(state))
    return state, (state.s, state.phase)

  return jax.jit(lambda k: jax.lax.scan(body, system.reset(k), None, length=steps))(rng)


# The pendulum's variants of another tempo are built and stepped by the limit-cycle test (slow). The
# walker's MJX program takes 20 s to compile on a CPU, and the fast suite's pipeline smoke test
# builds, steps and collects the walker already: its own check runs with `make test-slow`.
@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n == "walker2d" else n
                                  for n in systems.NAMES if n not in ("pendulum16", "pendulum25")])
def test_builds_jits_and_steps(name):
  system = systems.get(name)
  assert system.state_dim == STATE_DIMS[name] == systems.state_dim(name) == len(set(system.state_names))
  final, (s, phase) = run_controller(system, jax.random.PRNGKey(0), 100)
  assert s.shape == (100, STATE_DIMS[name])
  assert np.isfinite(np.asarray(s)).all()
  np.testing.assert_array_equal(np.asarray(phase), (np.arange(100) + 1) % CYCLE_STEPS)
  assert int(final.t) == 100


def test_biped_joint_layout():
  walker, ostrich = systems.get("walker2d"), systems.get("ostrich2d")
  assert (walker.nq, walker.nv, walker.action_dim) == (9, 9, 6)
  assert (ostrich.nq, ostrich.nv, ostrich.action_dim) == (11, 11, 8)
  assert walker.state_names[:3] == ("q_root_z", "q_root_rot", "q_thigh_r")
  assert walker.state_names[walker.push_index] == "v_root_x"
  assert systems.get("pendulum").state_names == ("q_theta", "v_theta")


# The variants of another tempo differ from the pendulum by one parameter (cycle_steps); each
# costs a program of its own, so they run with `make test-slow`.
@pytest.mark.parametrize("name, period", [("pendulum", CYCLE_STEPS), pytest.param("pendulum16", 16, marks=pytest.mark.slow),
                                          pytest.param("pendulum25", 25, marks=pytest.mark.slow)])
def test_pendulum_limit_cycle_period_is_its_cycle(name, period):
  """The pendulum settles on a cycle of its cycle_steps (20, the bipeds'; 16 and 25 for the
  variants of another tempo), and its phase clock counts in that cycle."""
  pendulum = systems.get(name)
  assert pendulum.cycle_steps == systems.cycle_steps(name) == period
  _, (s, phase) = run_controller(pendulum, jax.random.PRNGKey(3), 400)
  np.testing.assert_array_equal(np.asarray(phase), (np.arange(1, 401)) % period)
  theta = np.asarray(s[200:, 0])  # settled
  theta = theta - theta.mean()
  # Autocorrelation over lags 2..60: its first peak is the period.
  lags = np.arange(2, 61)
  ac = np.array([np.dot(theta[:-lag], theta[lag:]) / (len(theta) - lag) for lag in lags])
  assert lags[np.argmax(ac)] == period
  np.testing.assert_allclose(s[-period:], s[-2 * period:-period], atol=1e-4)


@pytest.mark.parametrize("name", ["walker2d", "ostrich2d"])
def test_gait_is_closed_and_mirrored(name):
  gait = gaits.shipped_reference(name)
  half = CYCLE_STEPS // 2
  names = gait.joint_names
  assert gait.qpos.shape == (CYCLE_STEPS, len(names))
  for i, n in enumerate(names):
    if n.endswith("_r"):
      j = names.index(n[:-2] + "_l")
      np.testing.assert_allclose(gait.qpos[half:, i], gait.qpos[:half, j], atol=1e-6)
      np.testing.assert_allclose(gait.qvel[half:, i], gait.qvel[:half, j], atol=1e-4)
  np.testing.assert_array_equal(gait.planted[half:, 0], gait.planted[:half, 1])
  # Closed: one step past the last phase is the first phase, one cycle ahead.
  fine = gait.fine_qpos
  np.testing.assert_allclose(fine[-1, 3:] + (fine[-1, 3:] - fine[-2, 3:]), fine[0, 3:], atol=2e-3)


@pytest.mark.parametrize("name", ["walker2d", "ostrich2d"])
def test_reference_plants_the_stance_foot_and_advances_at_the_target_speed(name):
  """Measured on the MJCF by MuJoCo's forward kinematics, not by the gait's own construction."""
  model = systems.get(name).mj_model
  gait = gaits.shipped_reference(name)
  speed = gaits.stance_foot_speed(model, gait)
  assert speed[gait.planted].max() < 0.05, f"{name}: a planted foot moves at {speed[gait.planted].max():.3f} m/s"
  # A foot is planted on every phase, both feet at each switch (double support), and the
  # planted foot is the lower one, resting on its sole; the swing foot clears the floor.
  assert gait.planted.any(axis=1).all() and gait.planted.all(axis=1).sum() >= 2
  z = np.stack([gaits.foot_positions(model, gait.qpos, gait.foot_body, side)[:, 1] for side in "rl"], axis=1)
  sole = model.geom(gait.foot_body).size[0]
  np.testing.assert_allclose(z[gait.planted], sole, atol=1e-3)
  assert z.max() > sole + 0.05
  # The root at v* +- 5 %, from the poses alone (x travelled per control step).
  step = np.diff(gait.qpos[:, 0]) / 0.05
  assert np.all(np.abs(step - gaits.TARGET_SPEED) < 0.05 * gaits.TARGET_SPEED)
  assert abs(gait.advance - gaits.TARGET_SPEED * CYCLE_STEPS * 0.05) < 1e-6


@pytest.mark.parametrize("name", ["walker2d", "ostrich2d"])
def test_servo_targets_pass_a_first_order_filter(name):
  """data.act follows a held target as exp(-t / timeconst): one control step (5 physics steps
  of 0.01 s at timeconst 0.05) closes 1 - e^-1 of the gap. A reset starts the filter where the
  railed reference cycle has it at that phase."""
  system = systems.get(name)
  assert system.filter_dim == system.action_dim
  np.testing.assert_allclose(system.mj_model.actuator_dynprm[:, 0], 0.05)
  # One jitted program: MJX's reset run eagerly, op by op, took 35 s on this CPU.
  state, nxt = jax.jit(lambda key: (lambda st: (st, system.step(st, st.data.act + 0.3)))(
      system.reset(key, 4)))(jax.random.PRNGKey(0))
  np.testing.assert_allclose(np.asarray(state.data.act), np.asarray(system.ref_act[4]))
  target = state.data.act + 0.3
  want = target + (state.data.act - target) * np.exp(-1.0)
  np.testing.assert_allclose(np.asarray(nxt.data.act), np.asarray(want), atol=1e-5)


def test_keyframe_reference_fails_the_planted_foot_check():
  # The check above can fail: the original's keyframes slide the walker's lower foot at about
  # 0.66 m/s on average, and the ostrich's root does not advance.
  model = systems.get("walker2d").mj_model
  walker = gaits.keyframe_gait("walker2d")
  speed = gaits.stance_foot_speed(model, walker)
  assert speed[walker.planted].mean() > 0.3
  assert gaits.keyframe_gait("ostrich2d").advance == 0.0


@pytest.mark.parametrize("name", ["walker2d", "ostrich2d"])
def test_servos_track_the_reference_on_a_rail(name):
  """The root carried along the reference, no offsets: the feedforward targets reproduce the
  reference's joint angles; the reference pose itself as target does not (the check can fail)."""
  system = systems.get(name)
  gait, rail = system.gait, servo.floorless(system.mj_model)
  rms, _ = servo.rail_tracking(rail, gait, np.asarray(system.ref_ctrl))
  plain, _ = servo.rail_tracking(rail, gait, np.roll(gait.qpos[:, 3:], -1, axis=0))
  assert rms < 0.1, f"{name}: feedforward leaves {rms:.3f} rad RMS"
  assert plain > 0.1


def test_wedges_are_mirror_images():
  a, b = systems.get("wedges_a"), systems.get("wedges_b")
  key = jax.random.PRNGKey(1)
  sa, sb = a.reset(key), b.reset(key)
  np.testing.assert_allclose(np.asarray(b.mirror(sa.s)), np.asarray(sb.s))
  na, nb = a.step(sa, jnp.zeros(2)), b.step(sb, jnp.zeros(2))
  np.testing.assert_allclose(np.asarray(b.mirror(na.s)), np.asarray(nb.s), atol=1e-6)
  assert np.linalg.norm(na.s) < np.linalg.norm(sa.s)  # drifting to the common point


def _contact_slip_speeds(system, steps=10):
  """|x-velocity| of the foot at every floor contact point while open-loop PD tracking the
  reference for `steps` control steps from every other phase (native MuJoCo on the system's
  own model, so on the MJCF's solver options)."""
  model = system.mj_model
  ref_qpos, ref_qvel = np.asarray(system.ref_qpos), np.asarray(system.ref_qvel)
  data = mujoco.MjData(model)
  floor = model.geom("floor").id
  vel6 = np.zeros(6)
  speeds = []
  for start in range(0, CYCLE_STEPS, 2):
    data.qpos[:] = ref_qpos[start]
    data.qpos[0] = 0.0
    data.qvel[:] = ref_qvel[start]
    data.act[:] = np.asarray(system.ref_act[start])
    mujoco.mj_forward(model, data)
    for t in range(steps):
      data.ctrl[:] = np.asarray(system.reference_action((start + t) % CYCLE_STEPS))
      for _ in range(system.substeps):
        mujoco.mj_step(model, data)
        for c in data.contact[: data.ncon]:
          if floor not in (c.geom1, c.geom2):
            continue
          g = c.geom2 if c.geom1 == floor else c.geom1
          mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_GEOM, g, vel6, 0)
          point_vel = vel6[3:] + np.cross(vel6[:3], c.pos - data.geom_xpos[g])
          speeds.append(abs(point_vel[0]))
  return np.asarray(speeds)


@pytest.mark.parametrize("name", ["walker2d", "ostrich2d"])
def test_feet_grip_the_floor(name):
  # With CG at 4 iterations the friction cone did not converge and feet on the floor slid at a
  # median 0.18 (walker) / 0.19 (ostrich) m/s, so pushing off moved the feet, not the body.
  # Newton at 4 iterations: 0.018 / 0.051 m/s.
  speeds = _contact_slip_speeds(systems.get(name))
  assert speeds.size > 100, "the open-loop rollouts should touch the floor"
  assert np.median(speeds) < 0.1, f"{name}: median contact slip {np.median(speeds):.3f} m/s"


# Slow (43 s for the walker, three minutes for the ostrich on 2 cores): the twin is the env
# `make policies` trains on, and the shipped policies' checks run with `make test-slow` too.
@pytest.mark.slow
@pytest.mark.parametrize("name", ["walker2d", "ostrich2d"])
def test_native_physics_matches_mjx(name):
  """Resets start near the reference pose of their phase, and the native-MuJoCo twin the
  policies train on steps the same MJCF with the same solver: from the same states under the same targets the two agree to float precision for three
  control steps (contact events then amplify the last-bit differences chaotically)."""
  from l2cds_jax.systems import native

  mjx_sys, nat = systems.get(name), native.get(name)
  keys = jax.random.split(jax.random.PRNGKey(0), 16)
  phases = jnp.arange(16) % CYCLE_STEPS
  # jitted: op by op, the MJX reset (a forward pass) takes three times its compile
  s_mjx, s_nat = jax.jit(jax.vmap(mjx_sys.reset))(keys, phases), jax.vmap(nat.reset)(keys, phases)
  np.testing.assert_array_equal(np.asarray(s_mjx.s), np.asarray(s_nat.s))
  # Each reset starts near the reference pose of its phase (the root's x aside).
  ref = np.asarray(mjx_sys.ref_qpos)[np.asarray(phases)]
  np.testing.assert_allclose(np.asarray(s_mjx.data.qpos)[:, 1:], ref[:, 1:], atol=0.021)
  np.testing.assert_array_equal(np.asarray(s_mjx.phase), np.asarray(phases))
  step_mjx = jax.jit(jax.vmap(lambda s: mjx_sys.step(s, mjx_sys.controller(s))))
  step_nat = jax.jit(jax.vmap(lambda s: nat.step(s, nat.controller(s))))
  for _ in range(3):
    s_mjx, s_nat = step_mjx(s_mjx), step_nat(s_nat)
    diff = np.abs(np.asarray(s_mjx.s) - np.asarray(s_nat.s))
    assert np.median(diff) < 1e-5 and diff.max() < 5e-3, (np.median(diff), diff.max())
  np.testing.assert_array_equal(np.asarray(s_mjx.phase), np.asarray(s_nat.phase))
  # pushes and falls read the same fields
  pushed = jax.vmap(lambda s: nat.push(s, 0.5))(s_nat)
  np.testing.assert_allclose(np.asarray(pushed.s[:, nat.push_index] - s_nat.s[:, nat.push_index]), 0.5, rtol=1e-6)
