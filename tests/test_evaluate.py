"""MSNN against a plain loop and a hand value; evaluate() over paths and members."""

import jax
import numpy as np
import pytest

import core_helpers
from l2cds_jax.errors import UserError
from l2cds_jax.data import dataset
from l2cds_jax.core import correspond, metrics, outlier_defaults, outliers, rundir, train
from l2cds_jax.core import model as model_lib
from l2cds_jax.evaluation import evaluate
from l2cds_jax.pipeline import tables


def _msnn_loop(real, recon):
  def one_way(x, y):
    return sum(min(float(np.linalg.norm(p - q)) for q in y) for p in x) / len(x)
  return 0.5 * (one_way(real, recon) + one_way(recon, real))


def test_msnn_hand_value():
  real = np.array([[0.0], [1.0]])
  recon = np.array([[0.0]])
  # real -> recon: 0, 1 (mean 0.5); recon -> real: 0
  assert metrics.msnn(real, recon) == pytest.approx(0.25)
  assert metrics.msnn(real, real) == pytest.approx(0.0, abs=1e-7)


def test_msnn_matches_plain_loop():
  rng = np.random.default_rng(0)
  real = rng.normal(size=(60, 5))
  recon = rng.normal(size=(45, 5)) + 0.3
  assert metrics.msnn(real, recon) == pytest.approx(_msnn_loop(real, recon), rel=1e-9)
  # the blockwise path (more rows than one block) gives the same
  assert metrics.min_dists(real, recon, block=7) == pytest.approx(metrics.min_dists(real, recon), rel=1e-12)


def test_paths_for_three_systems():
  keys = [evaluate.path_key(p) for p in evaluate.all_paths(("a", "b", "c"))]
  assert keys[:3] == ["a>a", "b>b", "c>c"]
  assert "a>c" in keys and "c>b" in keys and "b>a>b" in keys and "a>c>a" in keys
  assert len(keys) == 3 + 6 + 6 and len(set(keys)) == len(keys)


def test_subsample_is_deterministic_and_bounded():
  s = np.arange(5000)[:, None].astype(np.float32)
  a, b = metrics.subsample(s, 1000), metrics.subsample(s, 1000)
  assert len(a) == 1000 and np.array_equal(a, b) and len(np.unique(a)) == 1000
  assert len(metrics.subsample(s[:10], 1000)) == 10


@pytest.fixture(scope="module")
def members_run(tmp_path_factory):
  """A tiny three-member run (two of group "full", one without NN), its training data and test
  states: shared, since every run trained costs a compile."""
  data = {n: core_helpers.wedges_dataset(n, seed=i) for i, n in enumerate(("wedges_a", "wedges_b"))}
  config = core_helpers.tiny_config(steps=10)
  config.members = [dict(name="s0", group="full", seed=0), dict(name="s1", group="full", seed=1),
                    dict(name="nonn", seed=0, weights=dict(nn=0.0))]
  workdir = tmp_path_factory.mktemp("members") / "run"
  train.train(config, workdir, data, progress=False)
  run = rundir.load_run(workdir)
  tests = {n: core_helpers.wedges_dataset(n, episodes=5, seed=50 + i).s for i, n in enumerate(run.spec.systems)}
  return run, data, tests


def test_evaluate_run_over_members(members_run):
  run, _, tests = members_run
  result = evaluate.evaluate(run, tests, n=30)
  assert result["n"] == {"wedges_a": 30, "wedges_b": 30}
  assert set(result["paths"]) == {"wedges_a>wedges_a", "wedges_b>wedges_b", "wedges_a>wedges_b",
                                  "wedges_b>wedges_a", "wedges_a>wedges_b>wedges_a", "wedges_b>wedges_a>wedges_b"}
  st = result["paths"]["wedges_a>wedges_b"]
  vals = np.array(list(st["members"].values()))
  assert st["mean"] == pytest.approx(vals.mean()) and st["std"] == pytest.approx(vals.std())
  full = result["groups"]["full"]["wedges_a>wedges_b"]
  assert full["n"] == 2 and full["mean"] == pytest.approx(vals[:2].mean())
  assert set(result["groups"]) == {"full", "nonn"}


def _knn_loop(codes, k):
  """Leave-one-out k-NN by plain loops (ties: the tied label with the closest voter)."""
  n = min(len(c) for c in codes)
  x = np.concatenate([metrics.subsample(np.asarray(c, np.float64), n) for c in codes])
  labels = np.repeat(np.arange(len(codes)), n)
  right = 0
  for i in range(len(x)):
    d = [(float(np.sum((x[i] - x[j]) ** 2)), j) for j in range(len(x)) if j != i]
    near = [j for _, j in sorted(d)[:k]]
    votes = {}
    for j in near:
      votes[labels[j]] = votes.get(labels[j], 0) + 1
    top = max(votes.values())
    winner = next(labels[j] for j in near if votes[labels[j]] == top)  # closest tied voter
    right += winner == labels[i]
  return right / len(x)


def test_knn_accuracy_hand_values():
  a = np.array([[0.0], [10.0], [20.0]])
  # each code's nearest neighbour is its twin in the other system: never the same label
  assert metrics.knn_accuracy([a, a + 0.1], k=1) == 0.0
  # two far-apart clusters: every neighbourhood is one system
  assert metrics.knn_accuracy([a, a + 1000.0], k=2) == 1.0
  with pytest.raises(ValueError, match="at least two systems"):
    metrics.knn_accuracy([a])


def test_knn_accuracy_matches_plain_loop_and_chance():
  rng = np.random.default_rng(3)
  codes = [rng.normal(size=(40, 3)), rng.normal(size=(50, 3)) + 0.5, rng.normal(size=(45, 3))]
  for k in (1, 4, 5):
    assert metrics.knn_accuracy(codes, k=k) == pytest.approx(_knn_loop(codes, k))
  # three samples of one distribution: about chance (1/3); 600 codes give a std of about 0.02
  same = [rng.normal(size=(200, 2)) for _ in range(3)]
  assert abs(metrics.knn_accuracy(same) - 1 / 3) < 0.08


def test_floors_and_ratios(members_run):
  run, data, tests = members_run
  refs = {n: data[n].s for n in run.spec.systems}
  result = evaluate.evaluate(run, tests, n=30, references=refs)
  for n in run.spec.systems:
    floor = metrics.msnn(metrics.subsample(tests[n], 30), metrics.subsample(refs[n], 30, seed=1))
    assert result["floors"][n] == pytest.approx(floor)
  cross = result["paths"]["wedges_a>wedges_b"]
  assert cross["floor"] == result["floors"]["wedges_b"]
  assert cross["ratio"] == pytest.approx(cross["mean"] / cross["floor"])
  assert "ratio" not in result["paths"]["wedges_a>wedges_a"]
  assert "ratio" not in result["paths"]["wedges_a>wedges_b>wedges_a"]
  lo = result["latent_overlap"]
  assert lo["chance"] == 0.5 and set(lo["members"]) == {"s0", "s1", "nonn"}
  overlaps = np.array(list(lo["members"].values()))
  assert lo["mean"] == pytest.approx(overlaps.mean()) and lo["std"] == pytest.approx(overlaps.std())
  # each member's overlap is the k-NN accuracy of its (subsampled) test states' codes
  for i, m in enumerate(run.members):
    params = rundir.member_params(run, i)
    codes = [np.asarray(model_lib.encode(run.spec, params, n,
                                         run.scalers[n].scale(metrics.subsample(tests[n], 30))))
             for n in run.spec.systems]
    assert lo["members"][m.name] == pytest.approx(metrics.knn_accuracy(codes, k=evaluate.KNN_K))
  # without references there are no floors, and the table still prints
  plain = evaluate.evaluate(run, tests, n=30)
  assert plain["floors"] == {} and "ratio" not in plain["paths"]["wedges_a>wedges_b"]
  assert "5-NN accuracy" in tables.evaluation_table(result)


def _circle(phase, period, noise=0.0, seed=0):
  """States on a unit circle, a `period`-step cycle (2-D), with a little noise."""
  rng = np.random.default_rng(seed)
  angle = 2 * np.pi * np.asarray(phase, np.float64) / period
  return np.stack([np.cos(angle), np.sin(angle)], 1) + noise * rng.normal(size=(len(angle), 2))


def test_step_agreement_tells_one_map_from_maps_that_wander_stall_or_jump():
  # The target cycles at 20 steps (a unit circle). A faithful map of a 20-step source moves one
  # target step per source step along the cycle; a map of a 16-step source moves faster but the
  # same way; a map whose offset jumps by 0.4 of a cycle twice a cycle, one that runs the cycle
  # backwards, and one collapsed onto a few points (its steps mostly zero or across the cycle)
  # do not move as the target does.
  t = np.arange(1000)
  own, own_next = _circle(t, 20, 0.001), _circle(t + 1, 20, 0.001, seed=1)
  scale = np.ones(2)
  agree = lambda phase, nxt, noise=0.0: metrics.step_agreement(_circle(phase, 20, noise, seed=2),
                                                               _circle(nxt, 20, noise, seed=3), own, own_next, scale)
  faithful = agree(t, t + 1, noise=0.01)
  tempo = agree(t * 20 / 16, (t + 1) * 20 / 16)
  offset = lambda p: p + 8.0 * ((p % 10) >= 5)
  torn = agree(offset(t), offset(t + 1))
  backwards = agree(-t, -(t + 1))
  collapsed = agree(np.floor(t / 7) * 7, np.floor((t + 1) / 7) * 7, noise=0.01)
  assert faithful > 0.95 and tempo > 0.95
  assert torn < metrics.AGREEMENT_TRUST and collapsed < 0.5 and backwards < -0.9


def test_evaluate_scores_the_step_agreement_of_every_member_given_transitions(members_run):
  run, _, _ = members_run
  sets = {n: core_helpers.wedges_dataset(n, episodes=5, seed=50 + i) for i, n in enumerate(run.spec.systems)}
  result = evaluate.evaluate(run, {n: d.s for n, d in sets.items()}, n=30,
                             transitions={n: (d.s, d.s_next) for n, d in sets.items()})
  assert set(result["step_agreement"]) == {"wedges_a>wedges_b", "wedges_b>wedges_a"}
  st = result["step_agreement"]["wedges_a>wedges_b"]
  assert set(st["members"]) == {"s0", "s1", "nonn"} and all(-1 <= v <= 1 for v in st["members"].values())
  # member s1's score is the step agreement of its own map on the (subsampled) transitions
  pairs = {n: np.split(metrics.subsample(np.concatenate([d.s, d.s_next], 1).astype(np.float32), 30), 2, axis=1)
           for n, d in sets.items()}
  mapped = [correspond.correspond(run, "wedges_a", "wedges_b", x, member=1) for x in pairs["wedges_a"]]
  want = metrics.step_agreement(*mapped, *pairs["wedges_b"], scale=np.asarray(run.scalers["wedges_b"].std))
  assert st["members"]["s1"] == pytest.approx(want, rel=1e-5)
  assert "step agreement wedges_a>wedges_b" in tables.evaluation_table(result)


def test_nearest_other_leaves_out_the_own_group():
  x = np.array([[0.0], [0.5], [3.0], [10.0]])
  np.testing.assert_allclose(outliers.nearest_other(x, [0, 0, 1, 1], block=3), [3.0, 2.5, 2.5, 9.5])
  # one group only: the nearest other row
  np.testing.assert_allclose(outliers.nearest_other(x, [0, 0, 0, 0]), [0.5, 0.5, 2.5, 7.0])


def test_outlier_scores_flag_states_far_from_the_training_data(tmp_path):
  data = {n: core_helpers.wedges_dataset(n, episodes=40, seed=i) for i, n in enumerate(("wedges_a", "wedges_b"))}
  config = core_helpers.tiny_config(steps=200, holdout_episodes=5)
  config.members = [dict(name="s0", seed=0), dict(name="s1", seed=1)]
  train.train(config, tmp_path / "run", data, progress=False)
  run = rundir.load_run(tmp_path / "run")
  ref = outliers.read(run)
  assert ref.meta["step"] == 200 and ref.meta["calibration"] == {"wedges_a": "holdout", "wedges_b": "holdout"}
  assert ref.codes["wedges_b"].shape == (2, 35 * 10, 2)  # every training state: fewer than 2048
  # The reconstruction errors of the 5 held-out episodes, per member, sorted.
  _, held = train.split_holdout(data["wedges_b"], 5)
  for member in (0, 1):
    want = np.sort(correspond.reconstruction_errors(run, "wedges_b", held.s, member=member))
    np.testing.assert_allclose(ref.reconstruction["wedges_b"][member], want, rtol=1e-4, atol=1e-6)
    # and their transitions' one-step dynamics residuals
    want = np.sort(correspond.dynamics_residuals(run, "wedges_b", held.s, held.s_next, member=member))
    np.testing.assert_allclose(ref.dynamics["wedges_b"][member], want, rtol=1e-4, atol=1e-6)
  assert ref.dynamics_meta["wedges_b"] == {"from": "holdout", "transitions": len(held)}
  tests = {n: core_helpers.wedges_dataset(n, episodes=10, seed=50 + i).s for i, n in enumerate(run.spec.systems)}
  # states of A far outside its wedge (other quadrants, 3-7x its largest radius)
  angles = np.linspace(2.0, 6.0, 12)
  far = (np.stack([np.cos(angles), np.sin(angles)], 1) * np.linspace(5.0, 10.0, 12)[:, None]).astype(np.float32)
  for member in (0, 1):
    own = correspond.outlier_scores(run, "wedges_b", "wedges_b", tests["wedges_b"], member=member, reference=ref)
    mapped = correspond.outlier_scores(run, "wedges_a", "wedges_b", tests["wedges_a"], member=member, reference=ref)
    outside = correspond.outlier_scores(run, "wedges_a", "wedges_b", far, member=member, reference=ref)
    assert own.shape == (100,) and np.mean(own <= 1) >= 0.9, own
    assert np.median(mapped) < 1, mapped
    # Most, not all: the score sees codes only, and an encoder may fold a far state into the
    # code cloud (in one such run, 1 of these 12 scored 0.97).
    assert np.mean(outside > 1) >= 0.75 and np.median(outside) > 3, outside
  # a lower quantile divides by a smaller spread: larger scores
  assert np.all(correspond.outlier_scores(run, "wedges_b", "wedges_b", tests["wedges_b"], member=1,
                                          reference=ref, quantile=0.5) >= own)  # own: member 1's
  # The default (combined) on this clean model flags every far state (new to A). A model this
  # small and short-trained leaves a fifth to a third of A's codes beyond 3 x the median
  # distance to B's, so its neighbour part flags 12-16 % of the clean states too (the shipped
  # model's test, test_shipped_model.py, checks the precision on a trained model).
  angles = np.linspace(2.0, 6.0, 100)
  far = (np.stack([np.cos(angles), np.sin(angles)], 1) * np.linspace(5.0, 10.0, 100)[:, None]).astype(np.float32)
  for member in (0, 1):
    clean, outside = (correspond.outlier_scores(run, "wedges_a", "wedges_b", x, member=member, reference=ref)
                      for x in (tests["wedges_a"], far))
    assert np.mean(outside > 1) >= 0.9 and np.mean(clean > 1) <= 0.25, (clean, outside)


def _precision_recall(clean, outside):
  """Precision and recall of the flags (score > 1), the `outside` states the positives."""
  tp, fp = int(np.sum(outside > 1)), int(np.sum(clean > 1))
  return tp / max(tp + fp, 1), tp / len(outside)


def _stationary_blob(n, seed):
  """n states of wedges_a held still (s_next = s) in a small blob of the third quadrant, where
  wedges_b has no state: the wedges' "fallen walker"."""
  return (np.array([-2.0, -2.0]) + 0.05 * np.random.default_rng(seed).normal(size=(n, 2))).astype(np.float32)


def test_combined_outlier_flags_find_a_regime_the_training_data_held_without_counterpart(tmp_path):
  """A contaminated training set: 4 of wedges_a's 40 episodes replaced by states held still in a
  blob that wedges_b never visits, trained with the NN term trimmed by the median once the codes
  have met (the median3_late recipe). New states of that blob lie close to A's training codes
  (not novel) but those codes lie far from B's: the default flags them by its neighbour part."""
  clean = core_helpers.wedges_dataset("wedges_a", episodes=40, seed=0)
  s, s_next = clean.s.copy(), clean.s_next.copy()
  held = np.isin(clean.episode, np.arange(4))
  s[held] = s_next[held] = _stationary_blob(int(held.sum()), seed=1)
  dirty = dataset.Dataset(s=s, s_next=s_next, phase=clean.phase, episode=clean.episode,
                          state_names=clean.state_names, meta=clean.meta)
  data = {"wedges_a": dirty, "wedges_b": core_helpers.wedges_dataset("wedges_b", episodes=40, seed=1)}
  config = core_helpers.tiny_config(steps=300, holdout_episodes=5)
  config.loss.nn_trim_factor, config.loss.nn_trim_start = 3.0, 150
  train.train(config, tmp_path / "run", data, progress=False)
  run = rundir.load_run(tmp_path / "run")
  ref = outliers.read(run)
  test_clean = core_helpers.wedges_dataset("wedges_a", episodes=10, seed=50).s
  test_blob = _stationary_blob(30, seed=2)
  clean_scores, blob_scores = (correspond.outlier_scores(run, "wedges_a", "wedges_b", x, reference=ref)
                               for x in (test_clean, test_blob))
  precision, recall = _precision_recall(clean_scores, blob_scores)
  assert precision >= 0.9 and recall >= 0.9, (clean_scores, blob_scores)
  # The novelty part alone misses them (they are like A's training states); "target" flags a
  # large share of the clean states (A's codes are not fused with B's).
  novelty = ref.scores("wedges_a", correspond.encode(run, "wedges_a", test_blob), calibration="target")
  assert np.mean(novelty > 1) < 0.5, novelty
  target = [correspond.outlier_scores(run, "wedges_a", "wedges_b", x, reference=ref, calibration="target")
            for x in (test_clean, test_blob)]
  assert _precision_recall(*target)[0] < 0.9


def test_pair_threshold_is_a_quantile_of_the_sources_distances():
  """The pair threshold: the quantile of the source's reference codes' distances to the target's
  nearest one, by default 1 - the run's nn_trim (0.99 untrimmed); with a tenth of the source's
  codes far from every target code and a trim of 0.1, those score above 1 and the rest not."""
  target = np.zeros((1, 1, 2), np.float32)                      # one target code, at the origin
  radii = np.random.default_rng(0).uniform(0.01, 0.1, 200)
  radii[:20] = np.linspace(1.0, 2.0, 20)                        # 10 %: no counterpart
  source = np.stack([radii, np.zeros_like(radii)], 1)[None].astype(np.float32)
  plain = outliers.Reference(codes={"a": source, "b": target}, calibration={}, meta={})
  trimmed = outliers.Reference(codes={"a": source, "b": target}, calibration={}, meta={"nn_trim": 0.1})
  assert plain.pair_quantile() == 0.99 and trimmed.pair_quantile() == pytest.approx(0.9)
  d = source[0, :, 0].astype(np.float64)
  assert plain.pair_threshold("a", "b") == pytest.approx(np.quantile(d, 0.99), rel=1e-6)
  assert trimmed.pair_threshold("a", "b") == pytest.approx(np.quantile(d, 0.9), rel=1e-6)
  assert plain.pair_threshold("a", "b", quantile=0.5) == pytest.approx(np.median(d), rel=1e-6)
  scores = trimmed.scores("b", source[0], calibration="pair", source="a")
  assert np.all(scores[:20] > 1) and np.all(scores[20:] <= 1)
  with pytest.raises(UserError, match="two systems"):
    plain.pair_threshold("a", "a")
  # A run trained with nn_trim_factor c: the threshold is c × the median, the training rule itself.
  median = outliers.Reference(codes={"a": source, "b": target}, calibration={}, meta={"nn_trim_factor": 3.0})
  assert median.pair_threshold("a", "b") == pytest.approx(3.0 * np.median(d), rel=1e-6)
  assert median.calibrated("b", calibration="pair", source="a") == (None, median.pair_threshold("a", "b"))
  assert median.pair_threshold("a", "b", quantile=0.9) == pytest.approx(np.quantile(d, 0.9), rel=1e-6)
  scores = median.scores("b", source[0], calibration="pair", source="a")
  assert np.all(scores[:20] > 1) and np.all(scores[20:] <= 1)


def test_the_dynamics_part_flags_transitions_whose_successor_does_not_follow(tmp_path):
  """A clean state whose s_next is not its successor (the true one turned half a turn about the
  origin: a jump across it, where A's points only contract and turn a little): the novelty,
  neighbour and reconstruction parts see s only and score it as the clean transition; the
  dynamics part, over the largest of A's held-out residuals, flags it, and few clean ones (this
  300-step model predicts a step poorly: the threshold is 1.6 of the scaler's std)."""
  data = {n: core_helpers.wedges_dataset(n, episodes=40, seed=i) for i, n in enumerate(("wedges_a", "wedges_b"))}
  train.train(core_helpers.tiny_config(steps=300, holdout_episodes=5), tmp_path / "run", data, progress=False)
  run = rundir.load_run(tmp_path / "run")
  ref = outliers.read(run)
  test = core_helpers.wedges_dataset("wedges_a", episodes=10, seed=50)
  swapped = -test.s_next
  clean, mixed = (correspond.outlier_parts(run, "wedges_a", "wedges_b", test.s, reference=ref, s_next=x)
                  for x in (test.s_next, swapped))
  assert list(clean) == ["novelty", "neighbour", "reconstruction", "dynamics"]
  for part in ("novelty", "neighbour", "reconstruction"):  # the same states: the same scores
    np.testing.assert_array_equal(clean[part], mixed[part])
  assert np.mean(clean["dynamics"] > 1) <= 0.1 and np.mean(mixed["dynamics"] > 1) >= 0.9, (clean["dynamics"],
                                                                                           mixed["dynamics"])
  # Without successors the default has no dynamics part.
  assert list(correspond.outlier_parts(run, "wedges_a", "wedges_b", test.s, reference=ref)) == [
      "novelty", "neighbour", "reconstruction"]


def test_dynamics_residual_is_the_rms_of_the_one_step_prediction():
  run_spec = model_lib.Spec(systems=("a",), state_dims=(3,), latent_dim=2, hidden=(4,))
  params = model_lib.init(run_spec, jax.random.PRNGKey(0))
  x, y = np.random.default_rng(0).normal(size=(2, 5, 3)).astype(np.float32)
  z = model_lib.encode(run_spec, params, "a", x)
  pred = model_lib.decode(run_spec, params, "a", z + model_lib.dynamics(run_spec, params, z))
  np.testing.assert_allclose(outliers.dynamics_residual(run_spec, params, "a", x, y),
                             np.sqrt(np.mean((np.asarray(pred) - y) ** 2, axis=1)), rtol=1e-5)


def _regime_reference(reconstruction=None, dynamics=None):
  """A reference on a line (A's own calibration distances 0.1 ... 0.2), one target code at 0.5.
  A's codes: a walking cluster of 20 at 0 ... 0.19 (pair distances 0.31 ... 0.5), a regime of
  NEIGHBOUR_K codes at 10 ... 10.1 without counterpart (pair distances about 9.5), and one lone
  code at -5 (pair distance 5.5), the walker's lone training state far from the ostrich."""
  k = outlier_defaults.NEIGHBOUR_K
  source = np.concatenate([np.linspace(0.0, 0.19, 20), np.linspace(10.0, 10.1, k), [-5.0]])[None, :, None]
  target = np.asarray([[[0.5]]], np.float32)
  cal = {"a": np.linspace(0.1, 0.2, 11, dtype=np.float32)[None], "b": np.ones((1, 3), np.float32)}
  return outliers.Reference(codes={"a": source.astype(np.float32), "b": target}, calibration=cal, meta={},
                            reconstruction=reconstruction or {}, dynamics=dynamics or {})


def test_combined_scores_are_the_larger_of_novelty_and_neighbour():
  """A code at 0.1 is neither new nor without counterpart; one at 10.05 is like A's regime far
  from B; one at 30 is new to A. One at -5 sits on A's lone code far from B: "neighbour" alone
  (its nearest code's verdict) flags it, the combined part (the median of the NEIGHBOUR_K
  nearest codes' pair distances, 10 of them in the cluster) does not."""
  ref = _regime_reference()
  z = np.asarray([[0.1], [10.05], [30.0], [-5.0]])
  pair = np.abs(ref.codes["a"][0, :, 0].astype(np.float64) - 0.5)
  q, thresholds = ref.calibrated("b", source="a")  # the default
  assert q == 1.0 and thresholds["neighbour"] == pytest.approx(3 * np.median(pair))
  assert thresholds["novelty"] == pytest.approx(0.2, rel=1e-5)  # the largest calibration distance
  gap = np.abs(z - ref.codes["a"][0, :, 0][None])
  novelty = gap.min(axis=1) / 0.2
  nearest_k = np.argsort(gap, axis=1, kind="stable")[:, :outlier_defaults.NEIGHBOUR_K]
  neighbour = np.median(pair[nearest_k], axis=1) / thresholds["neighbour"]
  parts = ref.parts("b", z, source="a")
  np.testing.assert_allclose(parts["neighbour"], neighbour, rtol=1e-5)
  scores = ref.scores("b", z, source="a")
  np.testing.assert_allclose(scores, np.maximum(novelty, neighbour), rtol=1e-5, atol=1e-5)
  assert (scores > 1).tolist() == [False, True, True, False]
  alone = ref.scores("b", z, calibration="neighbour", source="a", factor=3.0)
  assert (alone > 1).tolist() == [False, True, True, True]
  # A factor sets the neighbour part, a quantile the novelty part.
  assert ref.calibrated("b", source="a", factor=20.0)[1]["neighbour"] == pytest.approx(20 * np.median(pair))
  assert ref.calibrated("b", source="a", quantile=0.0)[1]["novelty"] == pytest.approx(0.1)
  # Within one system it is the novelty score alone; it needs a source.
  np.testing.assert_allclose(ref.scores("a", z, source="a"), novelty, rtol=1e-5, atol=1e-5)
  with pytest.raises(ValueError, match="source"):
    ref.scores("b", z)


def test_median_of_nearest_takes_the_k_nearest_rows_values():
  y = np.asarray([[0.0], [1.0], [2.0], [10.0], [11.0]])
  values = np.asarray([1.0, 2.0, 30.0, 40.0, 50.0])
  x = np.asarray([[0.4], [10.6], [1.9]])
  np.testing.assert_allclose(outliers.median_of_nearest(x, y, values, 1), [1.0, 50.0, 30.0])
  np.testing.assert_allclose(outliers.median_of_nearest(x, y, values, 3, block=2), [2.0, 40.0, 2.0])
  np.testing.assert_allclose(outliers.median_of_nearest(x, y, values, 9), [30.0] * 3)  # k > rows: all


def test_combined_scores_take_the_reconstruction_part_where_the_reference_holds_it():
  """The reference of test_combined_scores_are_the_larger_of_novelty_and_neighbour, with A's
  held-out reconstruction errors 0.1 ... 0.5: a code at 0.1 (neither new nor without
  counterpart) whose state comes back 2.0 from itself is flagged by that part alone."""
  ref = _regime_reference({"a": np.linspace(0.1, 0.5, 5, dtype=np.float32)[None]})
  z, errors = np.asarray([[0.1], [0.1], [10.05]]), np.asarray([0.25, 2.0, np.nan])
  _, thresholds = ref.calibrated("b", source="a")
  assert thresholds["reconstruction"] == pytest.approx(0.5)  # the largest held-out error
  parts = ref.parts("b", z, source="a", errors=errors)
  assert list(parts) == ["novelty", "neighbour", "reconstruction"]
  np.testing.assert_allclose(parts["reconstruction"], [0.5, 4.0, np.inf])  # a non-finite error: inf
  scores = ref.scores("b", z, source="a", errors=errors)
  assert (scores > 1).tolist() == [False, True, True]
  assert (np.maximum(parts["novelty"], parts["neighbour"]) > 1).tolist() == [False, False, True]
  # On its own, and at a lower quantile (the median error, 0.3).
  np.testing.assert_allclose(ref.scores("a", None, calibration="reconstruction", errors=errors, quantile=0.5),
                             [0.25 / 0.3, 2.0 / 0.3, np.inf], rtol=1e-6)
  with pytest.raises(ValueError, match="reconstruction errors"):
    ref.scores("b", z, source="a")
  # A reference stored before the errors: combined is its two code-space parts; alone, refused.
  old = _regime_reference()
  assert list(old.parts("b", z, source="a", errors=errors)) == ["novelty", "neighbour"]
  with pytest.raises(UserError, match="--resume"):
    old.scores("a", None, calibration="reconstruction", errors=errors)


def test_combined_scores_take_the_dynamics_part_where_the_residuals_are_given():
  """The reference above with A's stored residuals 0.1 ... 0.4: a state neither new, without
  counterpart nor badly reconstructed, whose residual is 1.2, is flagged by the dynamics part
  alone; without residuals (no s_next), or with a reference stored before them, the default
  has three parts."""
  recon = {"a": np.linspace(0.1, 0.5, 5, dtype=np.float32)[None]}
  ref = _regime_reference(recon, {"a": np.linspace(0.1, 0.4, 4, dtype=np.float32)[None]})
  z, errors, residuals = np.asarray([[0.1], [0.1], [0.1]]), np.asarray([0.25, 0.25, 0.25]), np.asarray([0.2, 1.2, np.inf])
  _, thresholds = ref.calibrated("b", source="a")
  assert thresholds["dynamics"] == pytest.approx(0.4)  # the largest stored residual
  parts = ref.parts("b", z, source="a", errors=errors, residuals=residuals)
  assert list(parts) == ["novelty", "neighbour", "reconstruction", "dynamics"]
  np.testing.assert_allclose(parts["dynamics"], [0.5, 3.0, np.inf], rtol=1e-6)
  assert (ref.scores("b", z, source="a", errors=errors, residuals=residuals) > 1).tolist() == [False, True, True]
  assert list(ref.parts("b", z, source="a", errors=errors)) == ["novelty", "neighbour", "reconstruction"]
  old = _regime_reference(recon)
  assert list(old.parts("b", z, source="a", errors=errors, residuals=residuals)) == [
      "novelty", "neighbour", "reconstruction"]
  with pytest.raises(UserError, match="l2cds calibrate"):
    old.dynamics_threshold("a")


def test_reconstruction_error_is_the_rms_of_the_own_round_trip():
  run_spec = model_lib.Spec(systems=("a",), state_dims=(3,), latent_dim=2, hidden=(4,))
  params = model_lib.init(run_spec, jax.random.PRNGKey(0))
  x = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
  back = model_lib.decode(run_spec, params, "a", model_lib.encode(run_spec, params, "a", x))
  np.testing.assert_allclose(outliers.reconstruction_error(run_spec, params, "a", x),
                             np.sqrt(np.mean((np.asarray(back) - x) ** 2, axis=1)), rtol=1e-5)


def test_neighbour_scores_take_the_pair_score_of_the_nearest_source_code():
  """"neighbour": a code scores what the source's nearest reference code scores under "pair".
  Source codes at 0, 1 and 10 on a line, one target code at 0.5: pair distances 0.5, 0.5 and
  9.5, median 0.5, so at factor 2 the threshold is 1.0."""
  source = np.asarray([[[0.0], [1.0], [10.0]]], np.float32)
  target = np.asarray([[[0.5]]], np.float32)
  ref = outliers.Reference(codes={"a": source, "b": target}, calibration={}, meta={})
  z = np.asarray([[0.9], [9.0], [20.0]])
  assert ref.calibrated("b", calibration="neighbour", source="a", factor=2.0) == (None, pytest.approx(1.0))
  np.testing.assert_allclose(ref.scores("b", z, calibration="neighbour", source="a", factor=2.0), [0.5, 9.5, 9.5])
  # "pair" scores each code's own distance: 0.4, 8.5, 19.5.
  np.testing.assert_allclose(ref.scores("b", z, calibration="pair", source="a", factor=2.0), [0.4, 8.5, 19.5])
  # Without a factor both take the pair quantile (0.99 for an untrimmed run).
  assert ref.calibrated("b", calibration="neighbour", source="a")[0] == 0.99
  with pytest.raises(ValueError, match="not both"):
    ref.pair_threshold("a", "b", quantile=0.5, factor=2.0)
  with pytest.raises(ValueError, match="factor"):
    ref.calibrated("b", calibration="target", factor=2.0)
  dist, index = metrics.nearest(z, source[0])
  np.testing.assert_allclose(dist, [0.1, 1.0, 10.0], rtol=1e-6)
  assert index.tolist() == [1, 2, 2]


@pytest.mark.parametrize("period, half_step", [(16, False), (25, False), (17.5, False), (20, True)])
def test_cycle_period_measures_the_cycle_from_the_states(period, half_step):
  s, episode = core_helpers.cycling_states(period, half_step=half_step)
  assert metrics.cycle_period(s, episode) == pytest.approx(period, rel=0.01)


def test_cycle_period_finds_no_cycle_in_noise_or_constants():
  rng = np.random.default_rng(1)
  episode = np.repeat(np.arange(20), 100)
  assert metrics.cycle_period(rng.normal(size=(2000, 3)), episode) is None
  assert metrics.cycle_period(np.ones((2000, 3)), episode) is None
  assert metrics.cycle_period(np.ones((4, 3)), np.zeros(4)) is None  # too short for any lag
