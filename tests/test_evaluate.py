"""MSNN against a plain loop and a hand value; evaluate() over paths and members."""

import numpy as np
import pytest

import core_helpers
from l2cds_jax import evaluate, train


def _msnn_loop(real, recon):
  def one_way(x, y):
    return sum(min(float(np.linalg.norm(p - q)) for q in y) for p in x) / len(x)
  return 0.5 * (one_way(real, recon) + one_way(recon, real))


def test_msnn_hand_value():
  real = np.array([[0.0], [1.0]])
  recon = np.array([[0.0]])
  # real -> recon: 0, 1 (mean 0.5); recon -> real: 0
  assert evaluate.msnn(real, recon) == pytest.approx(0.25)
  assert evaluate.msnn(real, real) == pytest.approx(0.0, abs=1e-7)


def test_msnn_matches_plain_loop():
  rng = np.random.default_rng(0)
  real = rng.normal(size=(60, 5))
  recon = rng.normal(size=(45, 5)) + 0.3
  assert evaluate.msnn(real, recon) == pytest.approx(_msnn_loop(real, recon), rel=1e-9)
  # the blockwise path (more rows than one block) gives the same
  assert evaluate._min_dists(real, recon, block=7) == pytest.approx(evaluate._min_dists(real, recon), rel=1e-12)


def test_paths_for_three_systems():
  keys = [evaluate.path_key(p) for p in evaluate.all_paths(("a", "b", "c"))]
  assert keys[:3] == ["a>a", "b>b", "c>c"]
  assert "a>c" in keys and "c>b" in keys and "b>a>b" in keys and "a>c>a" in keys
  assert len(keys) == 3 + 6 + 6 and len(set(keys)) == len(keys)


def test_subsample_is_deterministic_and_bounded():
  s = np.arange(5000)[:, None].astype(np.float32)
  a, b = evaluate.subsample(s, 1000), evaluate.subsample(s, 1000)
  assert len(a) == 1000 and np.array_equal(a, b) and len(np.unique(a)) == 1000
  assert len(evaluate.subsample(s[:10], 1000)) == 10


def test_evaluate_run_over_members(tmp_path):
  data = {n: core_helpers.wedges_dataset(n, seed=i) for i, n in enumerate(("wedges_a", "wedges_b"))}
  config = core_helpers.tiny_config(steps=10)
  config.members = [dict(name="s0", group="full", seed=0), dict(name="s1", group="full", seed=1),
                    dict(name="nonn", seed=0, weights=dict(nn=0.0))]
  train.train(config, tmp_path / "run", data, progress=False)
  run = train.load_run(tmp_path / "run")
  tests = {n: core_helpers.wedges_dataset(n, episodes=5, seed=50 + i).s for i, n in enumerate(run.spec.systems)}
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
