"""Walking policies: the env, the reward, the inference round trip, and (slow) the shipped
checkpoints' quality bar under the collection's noise and pushes."""

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
from flax import struct

from l2cds_jax import systems
from l2cds_jax.errors import UserError
from l2cds_jax.systems.base import State
from l2cds_jax.data import protocol
from l2cds_jax.data.protocol import push_delta
from l2cds_jax.policies import checkpoint, inference, obs, reward
from l2cds_jax.policies.env import BipedEnv


@pytest.fixture(scope="module")
def walker_env():
  return BipedEnv("walker2d", action_noise=0.05, push_scale=1.0, push_prob=0.5)


# Slow (28 s of MJX compiles on 2 cores): the PPO env's MJX backend; the shipped policies train
# on the native one, whose check below stays in the fast suite.
@pytest.mark.slow
def test_env_builds_jits_and_steps(walker_env):
  env = walker_env
  assert env.observation_size == 17 + 20 and env.action_size == 6
  s = jax.jit(env.reset)(jax.random.PRNGKey(0))
  assert s.obs.shape == (env.observation_size,)
  assert 0 <= int(s.pipeline_state.phase) < 20
  step = jax.jit(env.step)
  s1 = step(s, jnp.zeros(6))
  s2 = step(s1, jnp.zeros(6))
  assert int(s2.pipeline_state.phase) == (int(s.pipeline_state.phase) + 2) % 20
  assert np.isfinite(float(s2.reward)) and 0.0 < float(s2.reward) <= 1.0
  assert float(s2.done) in (0.0, 1.0)
  # Deterministic for the same seed.
  again = step(step(jax.jit(env.reset)(jax.random.PRNGKey(0)), jnp.zeros(6)), jnp.zeros(6))
  np.testing.assert_array_equal(np.asarray(again.obs), np.asarray(s2.obs))


def test_native_env_trains_inside_brax_wrappers():
  """The native-physics env runs vmapped and jitted under brax's training wrappers (its step
  is a pure_callback), and its episodes end on a fall as the MJX env's do."""
  from brax.envs import training as brax_training

  env = brax_training.wrap(BipedEnv("walker2d", action_noise=0.05, push_scale=1.0, backend="native"),
                           episode_length=50)
  state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 8))
  step = jax.jit(env.step)
  for _ in range(30):
    state = step(state, jnp.zeros((8, env.action_size)))
  assert state.obs.shape == (8, 17 + 20 + 6) and np.isfinite(np.asarray(state.obs)).all()
  assert np.asarray(state.info["steps"]).max() <= 50
  with pytest.raises(ValueError, match="backend"):
    BipedEnv("walker2d", backend="warp")


@struct.dataclass
class _Filter:
  act: jax.Array  # the servos' filter state: all that observation reads of the physics data


def _state(phase, dim=17, nu=6):
  """A State whose physics data is only the filter state: observation and targets read s,
  the phase and data.act."""
  key = jax.random.PRNGKey(phase)
  return State(data=_Filter(act=jax.random.normal(jax.random.fold_in(key, 1), (nu,))),
                       s=jax.random.normal(key, (dim,)),
                       phase=jnp.asarray(phase, jnp.int32), t=jnp.asarray(0, jnp.int32))


def test_observation_is_state_then_phase_one_hot_then_filter_state():
  system = systems.get("walker2d")
  st = _state(7)
  o = np.asarray(obs.observe(system, st))
  assert o.shape == (obs.observation_size(system),) == (17 + 20 + 6,)
  np.testing.assert_array_equal(o[:17], np.asarray(st.s))
  assert o[17:37].argmax() == 7 and o[17:37].sum() == 1.0
  np.testing.assert_array_equal(o[37:], np.asarray(st.data.act))
  # Mirrored in the second half cycle: the filter state's legs swap with the state's.
  late = st.replace(phase=jnp.asarray(13, jnp.int32))
  o = np.asarray(obs.observe(system, late, mirror=True))
  np.testing.assert_array_equal(o[-6:], np.asarray(obs.mirror_action(system, st.data.act)))


def test_pd_targets_offset_scaled_and_clipped():
  system = systems.get("walker2d")
  st = _state(3)
  ref = np.asarray(system.reference_action(3))
  np.testing.assert_allclose(np.asarray(obs.pd_targets(system, st, jnp.zeros(6))), ref, atol=1e-6)
  a = jnp.full(6, 0.2)
  want = np.clip(ref + 0.5 * 0.2, np.asarray(system.ctrl_low), np.asarray(system.ctrl_high))
  np.testing.assert_allclose(np.asarray(obs.pd_targets(system, st, a, 0.5)), want, atol=1e-6)
  big = np.asarray(obs.pd_targets(system, st, jnp.full(6, 50.0), 0.5))  # |a| clipped to 1
  np.testing.assert_allclose(big, np.minimum(ref + 0.5, np.asarray(system.ctrl_high)), atol=1e-6)


@pytest.mark.parametrize("name", ["walker2d", "ostrich2d"])
def test_mirror_swaps_the_legs_and_twice_is_the_identity(name):
  system = systems.get(name)
  s = jax.random.normal(jax.random.PRNGKey(1), (system.state_dim,))
  m = obs.mirror_state(system, s)
  np.testing.assert_array_equal(np.asarray(obs.mirror_state(system, m)), np.asarray(s))
  names = system.state_names
  for i, n in enumerate(names):  # each leg entry takes its partner's value; the root keeps its own
    partner = n.replace("_r", "_l") if n.endswith("_r") else n.replace("_l", "_r") if n.endswith("_l") else n
    assert float(m[i]) == float(s[names.index(partner)])
  a = jnp.arange(system.action_dim, dtype=jnp.float32)
  np.testing.assert_array_equal(np.asarray(obs.mirror_action(system, obs.mirror_action(system, a))), np.asarray(a))
  half = system.action_dim // 2
  np.testing.assert_array_equal(np.asarray(obs.mirror_action(system, a)),
                                np.concatenate([np.asarray(a)[half:], np.asarray(a)[:half]]))


@pytest.mark.parametrize("name", ["walker2d", "ostrich2d"])
def test_reference_second_half_is_the_mirror_of_the_first(name):
  system = systems.get(name)
  for p in range(10):
    np.testing.assert_allclose(np.asarray(system.reference_action(p + 10)),
                               np.asarray(obs.mirror_action(system, system.reference_action(p))), atol=1e-6)


def test_symmetric_policy_acts_as_the_mirror_of_itself_half_a_cycle_later():
  """At phase p + 10 on the mirrored state, a symmetric policy's targets are the mirror of its
  targets at phase p: whatever the network (here a random linear map, in the action's range)."""
  system = systems.get("walker2d")
  n_obs = obs.observation_size(system, mirror=True)
  assert n_obs == 17 + 10 + 6
  w = 0.3 * jax.random.normal(jax.random.PRNGKey(4), (n_obs, system.action_dim))
  net = lambda o: jnp.tanh(o @ w)

  def targets(state):
    return obs.pd_targets(system, state, net(obs.observe(system, state, mirror=True)), 0.5, mirror=True)

  for p in (0, 3, 9):
    st = _state(p)
    flipped = st.replace(s=obs.mirror_state(system, st.s), phase=jnp.asarray(p + 10, jnp.int32),
                         data=_Filter(act=obs.mirror_action(system, st.data.act)))
    np.testing.assert_allclose(np.asarray(targets(flipped)),
                               np.asarray(obs.mirror_action(system, targets(st))), atol=1e-6)
    # The network sees the same input in both: the folded phase and the reflected state.
    np.testing.assert_array_equal(np.asarray(obs.observe(system, flipped, mirror=True)),
                                  np.asarray(obs.observe(system, st, mirror=True)))
  # Without the mirror, phase p + 10 is a phase of its own.
  assert obs.observation_size(system) == 17 + 20 + 6


def test_reward_is_highest_at_the_reference_pose():
  w = reward.WEIGHTS["walker2d"]
  ref = jnp.array([0.0, -0.1, 0.0, 0.3, -0.2, 0.1, -0.3, -0.6, 0.0])
  qvel = jnp.zeros(9).at[0].set(1.0)
  r_ref, terms = reward.imitation_reward(ref, qvel, ref, w)
  np.testing.assert_allclose(float(r_ref), 1.0, rtol=1e-6)  # 0.05 + 0.05 + 0.90
  # Hand check: thigh_r off by 0.1 rad -> pose term exp(-10 * 0.3 * 0.01) (c normalised: sum 1).
  r1, t1 = reward.imitation_reward(ref.at[3].add(0.1), qvel, ref, w)
  np.testing.assert_allclose(float(t1["r_pose"]), np.exp(-0.03), rtol=1e-5)
  np.testing.assert_allclose(float(r1), 0.1 + 0.9 * np.exp(-0.03), rtol=1e-5)
  # Tilt and speed: exp(-0.5^2) orientation, exp(-(0 - 1)^2) velocity.
  r2, _ = reward.imitation_reward(ref.at[2].set(0.5), jnp.zeros(9), ref, w)
  np.testing.assert_allclose(float(r2), 0.05 * np.exp(-1) + 0.05 * np.exp(-0.25) + 0.9, rtol=1e-5)
  # Random poses around the reference all score lower.
  noise = jax.random.normal(jax.random.PRNGKey(0), (64, 9)) * 0.2
  rs = jax.vmap(lambda q: reward.imitation_reward(q, qvel, ref, w)[0])(ref + noise)
  assert float(rs.max()) < float(r_ref)


def test_ostrich_joint_weights_are_normalised():
  w = reward.WEIGHTS["ostrich2d"]
  ref = jnp.zeros(11)
  r, t = reward.imitation_reward(ref.at[6].add(1.0), jnp.zeros(11).at[0].set(1.0), ref, w)
  np.testing.assert_allclose(float(t["r_pose"]), np.exp(-10 * 0.01 / 1.02), rtol=1e-5)


def test_push_distribution_is_clipped_normal_with_mean_minus_p():
  d = jax.vmap(lambda k: push_delta(k, 1.0))(jax.random.split(jax.random.PRNGKey(0), 20000))
  d = np.asarray(d)
  assert d.min() >= -1.0 and d.max() <= 1.0
  assert np.mean(d == -1.0) == pytest.approx(0.5, abs=0.02)  # half the mass sits below -p


def _tiny_cfg(system):
  c = ml_collections.ConfigDict()
  c.system, c.action_scale, c.normalize_observations = system, 0.5, True
  c.policy_hidden, c.value_hidden, c.init_noise_std = (8,), (8,), 0.3
  return c


def test_inference_round_trip(tmp_path):
  from brax.training.acme import running_statistics, specs

  system = systems.get("walker2d")
  cfg = _tiny_cfg("walker2d")
  n_obs, n_act = obs.observation_size(system), system.action_dim
  nets = checkpoint.network_factory(cfg)(n_obs, n_act,
                                         preprocess_observations_fn=running_statistics.normalize)
  k1, k2 = jax.random.split(jax.random.PRNGKey(0))
  norm = running_statistics.init_state(specs.Array((n_obs,), jnp.float32))
  params = (norm, nets.policy_network.init(k1), nets.value_network.init(k2))
  checkpoint.save(tmp_path, params, 7, n_obs, n_act, cfg)
  policy = inference.load_policy("walker2d", tmp_path)
  # The policy reads only s, the phase and the filter state: a State without the rest of the
  # physics data keeps this test fast.
  states = State(data=_Filter(act=jax.random.normal(jax.random.PRNGKey(3), (3, 6))),
                         s=jax.random.normal(jax.random.PRNGKey(2), (3, 17)),
                         phase=jnp.array([0, 9, 19], jnp.int32), t=jnp.zeros(3, jnp.int32))
  got = jax.jit(jax.vmap(policy))(states)
  # The same thing by hand from the in-memory params.
  logits = nets.policy_network.apply(norm, params[1], jax.vmap(lambda s: obs.observe(system, s))(states))
  mean = jnp.clip(nets.parametric_action_distribution.mode(logits), -1, 1)
  want = jax.vmap(lambda s, a: obs.pd_targets(system, s, a, 0.5))(states, mean)
  np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-6)
  assert np.all(np.asarray(got) >= np.asarray(system.ctrl_low) - 1e-6)
  assert np.all(np.asarray(got) <= np.asarray(system.ctrl_high) + 1e-6)
  with pytest.raises(UserError, match="trained for"):
    inference.load_policy("ostrich2d", tmp_path)
  with pytest.raises(UserError, match="no policy checkpoint"):
    inference.load_policy("walker2d", tmp_path / "missing")


def test_gait_period_of_a_clean_cycle():
  from l2cds_jax.policies.walk_eval import gait_period

  t = np.arange(400)
  angles = np.stack([np.sin(2 * np.pi * t / 20), np.cos(2 * np.pi * t / 20 + 1.0)], 1)
  assert gait_period(angles + 0.05 * np.random.default_rng(0).normal(size=angles.shape)) == 20


def test_lag1_autocorrelation_of_a_sinusoid_its_harmonic_and_chatter():
  from l2cds_jax.policies import walk_eval as evaluate

  t = np.arange(400)
  x = np.stack([np.sin(2 * np.pi * t / 20), np.sin(4 * np.pi * t / 20), (-1.0) ** t], axis=-1)
  ac = evaluate.lag1_autocorrelation(np.stack([x, 3 * x + 1]))  # two episodes, own means
  np.testing.assert_allclose(ac, [np.cos(2 * np.pi / 20), np.cos(4 * np.pi / 20), -1.0], atol=3e-3)


def test_cli_rejects_bad_overrides(tmp_path):
  from l2cds_jax import cli

  assert cli.main(["policy", "train", "--system", "walker2d", "--out", str(tmp_path),
                   "--config.no_such_key=3"]) == 2
  assert cli.main(["policy", "train", "--system", "walker2d", "--out", str(tmp_path),
                   "num_timesteps=3"]) == 2  # not an override: one syntax for every command
  assert cli.main(["policy", "train", "--system", "walker2d", "--out", str(tmp_path),
                   "--config", str(tmp_path / "none.py")]) == 2


def test_cli_refuses_to_train_over_a_policy(tmp_path, capsys):
  from l2cds_jax import cli

  (tmp_path / "checkpoint").mkdir()
  assert cli.main(["policy", "train", "--system", "walker2d", "--out", str(tmp_path)]) == 2
  assert "--force" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize("name", ["walker2d", "ostrich2d"])
def test_shipped_policy_meets_the_quality_bar(name):
  from l2cds_jax.policies import walk_eval as evaluate

  system = systems.get(name)
  policy = inference.load_policy(name, inference.default_policy_dir(name))
  # Walking: the protocol's action noise, no pushes.
  qp, qv, fl, off = evaluate.run_episodes(system, policy, jax.random.PRNGKey(1), 64, 1000, push_every=0)
  m = evaluate.metrics(system, qp, qv, fl, off, policy.action_scale)
  assert 1.0 - m["fall_rate"] >= 0.95, m
  assert abs(m["mean_speed"] - 1.0) <= 0.2, m
  assert m["gait_period"] == 20, m
  # The reference carries the gait: small offsets, seldom at the bound.
  assert m["offset_mean_abs"] <= 0.3 and m["offset_at_bound"] < 0.02, m
  # Smooth: lag-1 autocorrelation of every hip and knee velocity >= 0.8, of the root pitch rate
  # >= 0.7, of every other joint velocity >= 0.5 (a period-20 sinusoid: 0.95).
  for joint, ac in m["smoothness"].items():
    bar = 0.8 if joint.startswith(("v_thigh", "v_shin")) else 0.7 if joint == "v_root_rot" else 0.5
    assert ac >= bar, (joint, ac, m["smoothness"])
  # Under the protocol's pushes, every 61 steps.
  qp, qv, fl, _ = evaluate.run_episodes(system, policy, jax.random.PRNGKey(1), 64, 1000)
  m = evaluate.metrics(system, qp, qv, fl)
  assert 1.0 - m["fall_rate"] >= 0.80, m
  assert m["mean_speed"] >= 0.7, m


@pytest.mark.slow
@pytest.mark.parametrize("name", ["walker2d", "ostrich2d"])
def test_shipped_policy_collects_walking_data(name):
  """The collection itself (500 episodes of 40 + 200 steps, seed 0): at most 3 % of the episodes
  need a reset after a fall, none is dropped, and the recorded states move at 0.8-1.2 m/s."""
  from l2cds_jax.data import collect

  system = systems.get(name)
  data = collect.collect(system, inference.load_policy(name, inference.default_policy_dir(name)),
                         protocol.Protocol(seed=0), progress=False)
  assert data.meta["fallen_episodes"] <= 0.03 * 500, data.meta
  assert data.meta["dropped_episodes"] == []
  assert 0.8 <= data.s[:, system.state_names.index("v_root_x")].mean() <= 1.2


def test_lag_grows_standing_still_stays_zero_at_speed_and_restarts():
  from l2cds_jax.policies.env import LAG_LEAK, update_lag
  step = 0.05  # TARGET_SPEED * CONTROL_DT: the distance the moving point covers per step
  lag = jnp.zeros(())
  for t in range(2, 12):  # standing still: lag_n = step (1 - leak^n) / (1 - leak)
    lag = update_lag(lag, 0.0, t)
  np.testing.assert_allclose(float(lag), step * (1 - LAG_LEAK ** 10) / (1 - LAG_LEAK), rtol=1e-5)
  assert float(update_lag(lag, 0.0, 1)) == pytest.approx(step)  # t = 1: a new episode
  assert float(update_lag(jnp.zeros(()), step, 5)) == 0.0       # keeping pace: no lag
  assert float(update_lag(jnp.zeros(()), 3 * step, 5)) == 0.0   # running ahead banks nothing
  # A walker at 0.5 m/s settles at (1 - 0.5) step / (1 - leak) = 1.25 m: past a 0.5 m limit.
  lag = jnp.zeros(())
  for t in range(2, 400):
    lag = update_lag(lag, 0.5 * step, t)
  assert float(lag) == pytest.approx(0.5 * step / (1 - LAG_LEAK), rel=1e-3)


def test_env_ends_an_episode_that_lags_behind():
  # The lag rule is the env's own, above either physics backend: the native one compiles in
  # seconds where MJX's step takes half a minute on a CPU.
  env = BipedEnv("walker2d", lag_limit=1e-3, backend="native")
  s = jax.jit(env.reset)(jax.random.PRNGKey(3))
  mid = s.pipeline_state.replace(t=jnp.asarray(5, jnp.int32))  # mid-episode, far behind
  s = s.replace(pipeline_state=mid, info=dict(s.info, lag=jnp.asarray(10.0)))
  s1 = jax.jit(env.step)(s, jnp.zeros(6))
  assert float(s1.done) == 1.0 and float(s1.info["lag"]) > 1.0
  # Same state without the limit: the episode goes on (the walker has not fallen).
  s2 = jax.jit(BipedEnv("walker2d", backend="native").step)(s, jnp.zeros(6))
  assert float(s2.done) == 0.0


def test_action_rate_penalty_charges_the_change_of_the_offsets():
  """reward_action_rate w: w * mean(((o_t - o_{t-1}) / scale)^2) less reward, o the body-frame
  PD-target offsets; nothing on the first step of an episode; w = 0 is the plain reward."""
  plain = BipedEnv("walker2d", backend="native", mirror=True)
  rated = BipedEnv("walker2d", backend="native", mirror=True, action_rate=2.0)
  step_p, step_r = jax.jit(plain.step), jax.jit(rated.step)
  a0, a1 = jnp.full(6, 0.2), jnp.linspace(-0.5, 0.5, 6)
  s_p, s_r = jax.jit(plain.reset)(jax.random.PRNGKey(4)), jax.jit(rated.reset)(jax.random.PRNGKey(4))
  o0 = obs.body_offset(plain.system, s_p.pipeline_state, a0, plain.action_scale, True)
  s_p, s_r = step_p(s_p, a0), step_r(s_r, a0)
  assert float(s_r.reward) == pytest.approx(float(s_p.reward), abs=1e-6)  # the first step: no charge
  np.testing.assert_allclose(np.asarray(s_r.info["offset"]), np.asarray(o0), rtol=1e-6)
  o1 = obs.body_offset(plain.system, s_p.pipeline_state, a1, plain.action_scale, True)
  s_p, s_r = step_p(s_p, a1), step_r(s_r, a1)
  want = 2.0 * float(jnp.mean(((o1 - o0) / plain.action_scale) ** 2))
  assert want > 0.01 and float(s_p.reward) - float(s_r.reward) == pytest.approx(want, rel=1e-4)


def test_stages_walk_without_the_action_rate_penalty_then_push_with_it(tmp_path):
  from l2cds_jax.config import loader
  from l2cds_jax.policies import ppo as train

  # The shipped configs charge no action rate; a user's may, in the pushed stage only.
  cfg = loader.from_file(str(train.default_config_path("walker2d")))
  assert cfg.reward_action_rate == cfg.walk_reward_action_rate == 0.0
  cfg.reward_action_rate = 2.0
  (walk, walk_dir), (push, push_dir) = train.stages(cfg, tmp_path)
  assert walk_dir == tmp_path / train.WALK_STAGE and push_dir == tmp_path
  assert (walk.reward_action_rate, push.reward_action_rate) == (0.0, 2.0)
  assert walk.train_push_scale == 0.0 and push.train_push_scale == 1.0
  assert push.restore_from == str(walk_dir)
  # Without a walking-stage weight, both stages run the config's.
  del cfg["walk_reward_action_rate"]
  (walk, _), (push, _) = train.stages(cfg, tmp_path)
  assert walk.reward_action_rate == push.reward_action_rate == 2.0
