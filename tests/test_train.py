"""The training step and loop: jit == no jit, resume == unbroken, members == lone runs."""

import dataclasses
import json

import jax
import numpy as np
import pytest

import core_helpers
from l2cds_jax.errors import UserError
from l2cds_jax.config import schema
from l2cds_jax.config import loader as config_lib
from l2cds_jax.core import metrics, rundir, train, train_step
from l2cds_jax.core import model as model_lib


@pytest.fixture(scope="module")
def wedges():
  return {n: core_helpers.wedges_dataset(n, seed=i) for i, n in enumerate(("wedges_a", "wedges_b"))}


def _setup(config, datasets):
  state, hp, kw = train_step.setup(config_lib.validate(config))
  scalers = {n: model_lib.Scaler.fit(d.s) for n, d in datasets.items()}
  return state, train_step.scale_data(datasets, scalers), hp, kw


def _step(state, data, hp, kw):
  """One jitted batched step. The state, data and hyperparameters enter as arguments, not as
  constants of the program, so steps of the same static settings compile to the same program
  and the persistent compilation cache serves every one after the first."""
  return jax.jit(lambda st, d, h: train_step.batched_step(st, d, h, **kw))(state, data, hp)


def _leaves(tree):
  return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def _read_events(path):
  """The scalars of a TensorBoard event file: {tag: [(step, value)]}. The file is a TFRecord
  stream (u64 length, u32 crc, payload, u32 crc) of Event protos."""
  import struct
  from tensorboardX.proto import event_pb2
  raw, pos, out = path.read_bytes(), 0, {}
  while pos < len(raw):
    (n,) = struct.unpack("<Q", raw[pos:pos + 8])
    event = event_pb2.Event.FromString(raw[pos + 12:pos + 12 + n])
    pos += 12 + n + 4
    for v in event.summary.value:
      out.setdefault(v.tag, []).append((event.step, v.simple_value))
  return out


def test_tensorboard_shows_the_loss_curves(wedges, tmp_path):
  train.train(core_helpers.tiny_config(steps=20), tmp_path / "run", wedges, progress=False)
  (events,) = (tmp_path / "run").glob("events.out.tfevents.*")
  curves = _read_events(events)
  logged = [json.loads(l) for l in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
  for term in ("loss", "ae", "nn", "fd", "pv"):
    assert [step for step, _ in curves[f"run/{term}"]] == [l["step"] for l in logged]
    np.testing.assert_allclose([v for _, v in curves[f"run/{term}"]],
                               [l["members"]["run"][term] for l in logged], rtol=1e-6)


# Op by op, each primitive compiles on its own: 15 s on a CPU, for what is mostly a check of jit
# itself. Every other test here compares jitted programs with each other.
@pytest.mark.slow
def test_jitted_step_equals_unjitted(wedges):
  state, data, hp, kw = _setup(core_helpers.tiny_config(), wedges)
  step = lambda st: train_step.batched_step(st, data, hp, **kw)
  jitted_state, jitted_metrics = jax.jit(step)(state)
  plain_state, plain_metrics = step(state)  # op by op: no outer jit, no fusion
  for a, b in zip(_leaves(jitted_state), _leaves(plain_state)):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
  for k in plain_metrics:
    np.testing.assert_allclose(jitted_metrics[k], plain_metrics[k], rtol=1e-5)


def test_same_seed_same_result_and_loss_falls(wedges, tmp_path):
  config = core_helpers.tiny_config(steps=40)
  a = train.train(config, tmp_path / "a", wedges, progress=False)
  b = train.train(config, tmp_path / "b", wedges, progress=False)
  for x, y in zip(_leaves(a.params), _leaves(b.params)):
    np.testing.assert_array_equal(x, y)
  lines = [json.loads(l) for l in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
  assert [l["step"] for l in lines] == [10, 20, 30, 40]
  first, last = lines[0]["members"]["run"], lines[-1]["members"]["run"]
  assert set(first) == {"loss", "ae", "nn", "fd", "pv", "speed", "match"}
  assert last["loss"] < first["loss"]
  stored = schema.from_json((tmp_path / "a" / "config.json").read_text())
  assert stored.train.steps == 40 and tuple(stored.systems) == ("wedges_a", "wedges_b")


@pytest.mark.parametrize("match", [0.0, 1.0])
def test_resume_after_kill_equals_unbroken_run(wedges, tmp_path, monkeypatch, match):
  # With the match term too: its Sinkhorn solves run to a tolerance, so a resumed step must
  # take the very iterations the unbroken one took.
  config = core_helpers.tiny_config(steps=40, checkpoint_every=20)
  config.loss.weights = dict(config.loss.weights, match=match)
  unbroken = train.train(config, tmp_path / "unbroken", wedges, progress=False)

  def kill(step):
    if step == 30:  # past the step-20 checkpoint, before the step-40 one
      raise KeyboardInterrupt
  monkeypatch.setattr(train, "_on_chunk", kill)
  with pytest.raises(KeyboardInterrupt):
    train.train(config, tmp_path / "killed", wedges, progress=False)
  monkeypatch.setattr(train, "_on_chunk", lambda step: None)
  with pytest.raises(UserError, match="not empty"):
    train.train(config, tmp_path / "killed", wedges, progress=False)
  resumed = train.train(config, tmp_path / "killed", wedges, resume=True, progress=False)
  assert int(resumed.step[0]) == 40
  for a, b in zip(_leaves(resumed), _leaves(unbroken)):
    np.testing.assert_array_equal(a, b)

  def strip(path):
    return [{k: v for k, v in json.loads(l).items() if k != "wall_s"} for l in path.read_text().splitlines()]
  assert strip(tmp_path / "killed" / "metrics.jsonl") == strip(tmp_path / "unbroken" / "metrics.jsonl")
  # the run reads back for evaluation at its last step
  run = rundir.load_run(tmp_path / "killed")
  assert run.step == 40
  for a, b in zip(_leaves(run.params), _leaves(unbroken.params)):
    np.testing.assert_array_equal(a, b)


def test_vmapped_members_equal_lone_runs(wedges, tmp_path):
  config = core_helpers.tiny_config(steps=20)
  config.members = [
      dict(name="full", seed=3),
      dict(name="no_nn", seed=4, weights=dict(nn=0.0), noise=0.0),
      dict(name="speed", seed=3, weights=dict(speed=1.0, pv=0.0), noise=0.2),
  ]
  batched = train.train(config, tmp_path / "batch", wedges, progress=False)
  for i, m in enumerate(config.members):
    lone_cfg = core_helpers.tiny_config(steps=20)
    lone_cfg.members = [m]
    lone = train.train(lone_cfg, tmp_path / m["name"], wedges, progress=False)
    member = jax.tree_util.tree_map(lambda x: x[i:i + 1], batched)
    for a, b in zip(_leaves(member.params), _leaves(lone.params)):
      np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-5)
  # and the members did differ from each other
  p = _leaves(batched.params)[0]
  assert not np.allclose(p[0], p[1])


def test_members_run_one_after_another_give_the_vmapped_numbers(wedges):
  config = core_helpers.tiny_config()
  config.members = [dict(name="full", seed=3), dict(name="no_nn", seed=4, weights=dict(nn=0.0), noise=0.0)]
  state, data, hp, kw = _setup(config, wedges)
  assert kw["members_loop"] == "vmap"  # the default
  runs = {}
  for loop in ("vmap", "map"):
    runs[loop] = train_step.make_chunk(5, **dict(kw, members_loop=loop))(jax.tree_util.tree_map(np.array, state), data, hp)
  for a, b in zip(_leaves(runs["vmap"]), _leaves(runs["map"])):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
  assert not np.allclose(_leaves(runs["map"][0].params)[0], _leaves(state.params)[0])  # it trained


def test_non_finite_loss_stops_and_keeps_last_good_checkpoint(wedges, tmp_path):
  config = core_helpers.tiny_config(steps=50, log_every=1, checkpoint_every=1)
  config.train.lr = 1e12
  with pytest.raises(UserError, match="non-finite") as e:
    train.train(config, tmp_path / "run", wedges, progress=False)
  assert "last good checkpoint" in str(e.value) and "\n" not in str(e.value)
  run = rundir.load_run(tmp_path / "run")
  assert 1 <= run.step < 50
  assert all(np.isfinite(x).all() for x in _leaves(run.params))  # the kept checkpoint is good


def test_workdir_refusals(wedges, tmp_path):
  config = core_helpers.tiny_config(steps=10)
  with pytest.raises(UserError, match="no run to resume"):
    train.train(config, tmp_path / "none", wedges, resume=True, progress=False)
  train.train(config, tmp_path / "run", wedges, progress=False)
  train.train(config, tmp_path / "run", wedges, force=True, progress=False)  # start over
  other = core_helpers.tiny_config(steps=10)
  other.model.latent_dim = 4
  with pytest.raises(UserError, match="config differs"):
    train.train(other, tmp_path / "run", wedges, resume=True, progress=False)


def test_dynamics_schedule():
  f = lambda step, start, ramp: float(train_step.dynamics_factor(step, start, ramp))
  assert [f(s, 3, 0) for s in (0, 2, 3, 10)] == [0.0, 0.0, 1.0, 1.0]
  assert [f(s, 2, 4) for s in (0, 1, 2, 3, 5, 9)] == pytest.approx([0.0, 0.0, 0.25, 0.5, 1.0, 1.0])
  assert f(0, 0, 0) == 1.0  # no warm-up: the paper's objective from the first step


def test_warmup_runs_without_dynamics_terms_first(wedges):
  """Before loss.dynamics_start the FD/PV terms pull nothing: the step equals the step of the
  same member with FD and PV weighted 0."""
  config = core_helpers.tiny_config()
  config.loss.dynamics_start = 5
  state, data, hp, kw = _setup(config, wedges)
  plain = core_helpers.tiny_config()
  plain.members = [dict(name="run", seed=0, weights=dict(fd=0.0, pv=0.0))]
  _, _, hp0, kw0 = _setup(plain, wedges)
  warm = _step(state, data, hp, kw)[0]
  zero = _step(state, data, hp0, kw0)[0]
  for a, b in zip(_leaves(warm.params), _leaves(zero.params)):
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
  later = state.replace(step=state.step + 5)
  warm = _step(later, data, hp, kw)[0]
  zero = _step(later, data, hp0, kw0)[0]
  assert not all(np.allclose(a, b) for a, b in zip(_leaves(warm.params), _leaves(zero.params)))


def test_speed_term_can_follow_the_dynamics_schedule(wedges):
  """With loss.speed_with_dynamics, a warm-up step also leaves the speed term out: it equals the
  step of the same member with FD, PV and speed weighted 0; without it, the speed term pulls."""
  def step(speed_weight, scheduled, weights=None):
    config = core_helpers.tiny_config()
    config.loss.dynamics_start = 5
    config.loss.speed_with_dynamics = scheduled
    config.members = [dict(name="run", seed=0, weights=dict(weights or {}, speed=speed_weight))]
    state, data, hp, kw = _setup(config, wedges)
    return _step(state, data, hp, kw)[0]

  scheduled = step(1.0, True)
  none = step(0.0, False, dict(fd=0.0, pv=0.0))
  for a, b in zip(_leaves(scheduled.params), _leaves(none.params)):
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
  unscheduled = step(1.0, False)
  assert not all(np.allclose(a, b) for a, b in zip(_leaves(unscheduled.params), _leaves(none.params)))


def test_cosine_schedule_decays_to_its_final_fraction():
  config = core_helpers.tiny_config(steps=100, lr_schedule="cosine", lr=1e-3, lr_final=0.1)
  lr = train_step.learning_rate(config)
  assert float(lr(0)) == pytest.approx(1e-3) and float(lr(100)) == pytest.approx(1e-4)
  assert train_step.learning_rate(core_helpers.tiny_config(lr=2e-4)) == pytest.approx(2e-4)


def test_holdout_episodes_are_not_trained_on_and_their_overlap_is_logged(wedges, tmp_path):
  data = wedges["wedges_a"]
  kept, held = train.split_holdout(data, 3)
  assert set(np.unique(held.episode)) == set(np.unique(data.episode)[-3:])
  assert len(kept) + len(held) == len(data) and not set(kept.episode) & set(held.episode)
  assert train.split_holdout(data, 6)[1] is None  # 20 episodes: too few to hold out 6
  config = core_helpers.tiny_config(steps=20, holdout_episodes=2, eval_every=20)
  train.train(config, tmp_path / "run", wedges, progress=False)
  saved = json.loads((tmp_path / "run" / "model.json").read_text())
  assert saved["holdout_states"] == {"wedges_a": 20, "wedges_b": 20}
  lines = [json.loads(l)["members"]["run"] for l in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
  assert "holdout_knn" not in lines[0]
  # the logged figure is the k-NN accuracy of the held-out states' codes under the step-20 model
  run = rundir.load_run(tmp_path / "run")
  assert run.step == 20
  codes = [np.asarray(model_lib.encode(run.spec, rundir.member_params(run, 0), n,
                                       run.scalers[n].scale(train.split_holdout(wedges[n], 2)[1].s)))
           for n in run.spec.systems]
  assert lines[1]["holdout_knn"] == pytest.approx(metrics.knn_accuracy(codes))
  # ... and the cross maps' label-free figures on the held-out transitions
  held = {n: train.split_holdout(wedges[n], 2)[1] for n in run.spec.systems}
  mapped = [np.asarray(model_lib.map_along(run.spec, rundir.member_params(run, 0), run.scalers,
                                           ("wedges_a", "wedges_b"), x)) for x in (held["wedges_a"].s, held["wedges_a"].s_next)]
  floor = metrics.msnn(held["wedges_b"].s, train.split_holdout(wedges["wedges_b"], 2)[0].s[
      metrics.subsample(np.arange(len(wedges["wedges_b"]) - 20), 20, seed=1)])
  assert lines[1]["holdout_ratio/wedges_a>wedges_b"] == pytest.approx(metrics.msnn(held["wedges_b"].s, mapped[0]) / floor, rel=1e-4)
  agreement = metrics.step_agreement(*mapped, held["wedges_b"].s, held["wedges_b"].s_next, scale=np.asarray(run.scalers["wedges_b"].std))
  assert lines[1]["holdout_agreement/wedges_a>wedges_b"] == pytest.approx(agreement, rel=1e-4)
  assert {"holdout_ratio/wedges_b>wedges_a", "holdout_agreement/wedges_b>wedges_a"} <= set(lines[1])
  # the scaler is fit on the training part only
  mean = np.asarray(saved["scalers"]["wedges_a"]["mean"])
  np.testing.assert_allclose(mean, train.split_holdout(data, 2)[0].s.mean(0), rtol=1e-5)


def test_decoder_lr_scale_scales_only_the_decoders_steps(wedges):
  base = core_helpers.tiny_config(lr=0.01)  # steps well above float32 rounding of the params
  scaled = core_helpers.tiny_config(lr=0.01, decoder_lr_scale=3.0)
  deltas = []
  for config in (base, scaled):
    state, data, hp, kw = _setup(config, wedges)
    after = _step(state, data, hp, kw)[0]
    deltas.append(jax.tree_util.tree_map(lambda a, b: np.asarray(a - b), after.params, state.params))
  for part in ("encoders", "dynamics"):
    for a, b in zip(jax.tree_util.tree_leaves(deltas[0][part]), jax.tree_util.tree_leaves(deltas[1][part])):
      np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
  for a, b in zip(jax.tree_util.tree_leaves(deltas[0]["decoders"]), jax.tree_util.tree_leaves(deltas[1]["decoders"])):
    np.testing.assert_allclose(3.0 * a, b, rtol=1e-3, atol=1e-6)


def test_nn_trim_reaches_the_step(wedges):
  """loss.nn_trim goes through step_kwargs into the loss: the same step's NN term, trimmed,
  is the smaller (its largest rows are left out), and the other terms are untouched."""
  config = core_helpers.tiny_config()
  state, data, hp, kw = _setup(config, wedges)
  assert kw["loss"].nn_trim == 0.0 and kw["loss"].decoder_noise_factors(("wedges_a", "wedges_b")) is None
  config.loss.nn_trim = 0.25
  config.loss.decoder_noise_scale = {"wedges_b": 0.5}
  loss = train_step.step_kwargs(config_lib.validate(config))["loss"]
  assert loss.nn_trim == 0.25 and loss.decoder_noise_factors(("wedges_a", "wedges_b")) == (1.0, 0.5)
  with_loss = lambda **options: dict(kw, loss=dataclasses.replace(kw["loss"], **options))
  step = lambda trim: _step(state, data, hp, with_loss(nn_trim=trim))[1]
  plain, trimmed = step(0.0), step(0.25)
  assert float(trimmed["nn"][0]) < float(plain["nn"][0])
  for k in ("ae", "fd", "pv"):
    assert float(trimmed[k][0]) == float(plain[k][0]), k
  # loss.nn_trim_start: before it the step's NN term is the plain one
  config.loss.nn_trim_start = 1
  assert train_step.step_kwargs(config_lib.validate(config))["loss"].nn_trim_start == 1
  late = _step(state, data, hp, with_loss(nn_trim=0.25, nn_trim_start=1))[1]
  assert float(late["nn"][0]) == pytest.approx(float(plain["nn"][0]), rel=1e-6)
  # ... and from it on, the trimmed one (the same step: its batch follows the step counter)
  later = state.replace(step=state.step + 1)
  on = _step(later, data, hp, with_loss(nn_trim=0.25, nn_trim_start=1))[1]
  always = _step(later, data, hp, with_loss(nn_trim=0.25))[1]
  assert float(on["nn"][0]) == pytest.approx(float(always["nn"][0]), rel=1e-6)
  assert float(on["nn"][0]) < float(_step(later, data, hp, kw)[1]["nn"][0])


def test_a_run_with_the_per_system_tempo_learns_its_rate_and_reads_back(wedges, tmp_path):
  """model.tempo through training, the checkpoint and the reader: each system's log τ is a
  trained parameter (it moves from 0), and the export's rollouts run at each tempo."""
  from l2cds_jax.core import export

  config = core_helpers.tiny_config(steps=20)
  config.model.tempo = True
  train.train(config_lib.validate(config), tmp_path / "run", wedges, progress=False)
  run = rundir.load_run(tmp_path / "run")
  assert run.spec.tempo
  log_tau = rundir.member_params(run, 0)["tempo"]
  assert float(log_tau["wedges_a"]) != 0.0 and float(log_tau["wedges_b"]) != 0.0
  out = export.export(run, {n: d.s[:4] for n, d in wedges.items()}, 3, "wedges_a")
  params = rundir.member_params(run, 0)
  want_b = model_lib.latent_rollout(run.spec, params, out["z_wedges_a"][0], 3, "wedges_b")
  np.testing.assert_allclose(out["rollout_wedges_b"], run.scalers["wedges_b"].unscale(
      model_lib.decode(run.spec, params, "wedges_b", want_b)), rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(out["rollout_z"], model_lib.latent_rollout(
      run.spec, params, out["z_wedges_a"][0], 3), rtol=1e-6)


def test_tempo_init_data_starts_each_rate_at_the_cycle_its_states_repeat():
  """model.tempo_init 'data': log τ_k starts at log(T_1 / T_k) of the measured cycles (wedges_a
  repeating every 20 rows, wedges_b every 16: ratio 1.25), in every member; 'equal' starts at 0;
  states with no cycle are refused by system."""
  import types

  def cycling(period, seed):
    s, episode = core_helpers.cycling_states(period, episodes=30, length=100, noise=0.0, seed=seed)
    return types.SimpleNamespace(s=s, episode=episode)

  config = core_helpers.tiny_config()
  config.model.tempo, config.model.tempo_init = True, "data"
  config.members = [dict(name="s0", seed=0), dict(name="s1", seed=1)]
  config = config_lib.validate(config)
  log_tempo = train.initial_tempo(config, {"wedges_a": cycling(20, 0), "wedges_b": cycling(16, 1)})
  assert log_tempo["wedges_a"] == pytest.approx(0.0)
  assert np.exp(log_tempo["wedges_b"]) == pytest.approx(1.25, rel=0.01)
  state, _, kw = train_step.setup(config, None, log_tempo)
  np.testing.assert_allclose(np.exp(state.params["tempo"]["wedges_b"]), [np.exp(log_tempo["wedges_b"])] * 2, rtol=1e-6)
  assert float(model_lib.tempo_ratio(kw["spec"], jax.tree_util.tree_map(lambda x: x[1], state.params),
                                     "wedges_b")) == pytest.approx(1.25, rel=0.01)
  noise = types.SimpleNamespace(s=np.random.default_rng(2).normal(size=(3000, 2)), episode=np.repeat(np.arange(30), 100))
  with pytest.raises(UserError, match="wedges_b training states repeat no cycle"):
    train.initial_tempo(config, {"wedges_a": cycling(20, 0), "wedges_b": noise})
  assert train.initial_tempo(config_lib.validate(core_helpers.tiny_config()), {}) is None
