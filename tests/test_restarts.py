"""Restarts (train.candidates): the choice's rule, and that the kept candidate's run is the run
its seed gives alone, resumable at every stage."""

import json

import jax
import numpy as np
import pytest

import core_helpers
from l2cds_jax.errors import UserError
from l2cds_jax.config import loader as config_lib
from l2cds_jax.config import schema
from l2cds_jax.core import metrics, restarts, rundir, train


@pytest.fixture(scope="module")
def wedges():
  return {n: core_helpers.wedges_dataset(n, seed=i) for i, n in enumerate(("wedges_a", "wedges_b"))}


def _row(ratio, agreement):
  return {"knn": 0.5, "ratio/a>b": ratio[0], "ratio/b>a": ratio[1],
          "agreement/a>b": agreement[0], "agreement/b>a": agreement[1]}


def test_a_candidate_that_keeps_its_steps_beats_a_closer_one_that_does_not():
  trust = metrics.AGREEMENT_TRUST
  members = [schema.Member(name="s0", group="s0", seed=3, weights={}, noise=0.0)]
  rows = [_row((1.1, 1.2), (0.99, trust - 0.01)),  # closest, but one map's steps wander
          _row((1.5, 1.3), (0.95, 0.97)),
          _row((1.4, 1.6), (0.95, 0.97))]
  kept, record = restarts.choose(members, 3, rows, step=40)
  assert kept.tolist() == [1]  # worst ratio 1.5 < 1.6 among those that keep their steps
  assert record["members"]["s0"]["kept"] == 1 and record["members"]["s0"]["seed"] == 3 + restarts.SEED_STRIDE
  assert record["members"]["s0"]["figures"][2]["worst_ratio"] == 1.6
  # a diverged candidate (NaN figures) ranks after every finite one
  kept, _ = restarts.choose(members, 2, [_row((np.nan, np.nan), (np.nan, np.nan)), _row((9.0, 9.0), (0.1, 0.1))], 0)
  assert kept.tolist() == [1]


def _config(**train_settings):
  return core_helpers.tiny_config(**{"steps": 40, "checkpoint_every": 20, "holdout_episodes": 2,
                                     "eval_every": 20, **train_settings})


def test_the_kept_candidate_trains_as_its_seed_alone(wedges, tmp_path):
  config = _config(candidates=3, choose_at=20)
  state = train.train(config, tmp_path / "restarts", wedges, progress=False)
  choice = restarts.read_choice(tmp_path / "restarts")
  kept = choice["members"]["run"]
  assert choice["step"] == 20 and len(kept["figures"]) == 3
  scores = [(f["worst_agreement"] < metrics.AGREEMENT_TRUST, f["worst_ratio"]) for f in kept["figures"]]
  assert kept["kept"] == min(range(3), key=lambda j: scores[j])
  # the same seed trained alone, no restarts: the very same parameters
  alone = _config()
  alone.seed = kept["seed"]
  lone = train.train(alone, tmp_path / "alone", wedges, progress=False)
  for a, b in zip(jax.tree_util.tree_leaves(state.params), jax.tree_util.tree_leaves(lone.params)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
  # the run's log names its own member only, from step 10 on, as the lone run's does
  lines = rundir.read_metrics(tmp_path / "restarts")
  assert [l["step"] for l in lines] == [10, 20, 30, 40] and all(set(l["members"]) == {"run"} for l in lines)
  lone_lines = rundir.read_metrics(tmp_path / "alone")
  assert lines[1]["members"]["run"]["loss"] == pytest.approx(lone_lines[1]["members"]["run"]["loss"], rel=1e-5)
  # the candidates' own log keeps every candidate
  cand = rundir.read_metrics(tmp_path / "restarts" / restarts.DIR)
  assert set(cand[-1]["members"]) == {"run~0", "run~1", "run~2"} and cand[-1]["step"] == 20
  assert rundir.load_run(tmp_path / "restarts").step == 40


@pytest.mark.parametrize("kill_at", [10, 30])
def test_restarts_resume_where_they_stopped(wedges, tmp_path, monkeypatch, kill_at):
  # 10: among the candidates (after their step-10 checkpoint); 30: after the choice
  config = _config(candidates=2, choose_at=20, checkpoint_every=10)
  unbroken = train.train(config, tmp_path / "unbroken", wedges, progress=False)

  def kill(step):
    if step == kill_at:
      raise KeyboardInterrupt
  monkeypatch.setattr(train, "_on_chunk", kill)
  with pytest.raises(KeyboardInterrupt):
    train.train(config, tmp_path / "killed", wedges, progress=False)
  monkeypatch.setattr(train, "_on_chunk", lambda step: None)
  resumed = train.train(config, tmp_path / "killed", wedges, resume=True, progress=False)
  for a, b in zip(jax.tree_util.tree_leaves(resumed), jax.tree_util.tree_leaves(unbroken)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  assert restarts.read_choice(tmp_path / "killed") == restarts.read_choice(tmp_path / "unbroken")
  strip = lambda p: [{k: v for k, v in l.items() if k != "wall_s"} for l in rundir.read_metrics(p)]
  assert strip(tmp_path / "killed") == strip(tmp_path / "unbroken")


def test_restarts_need_a_choice_step_and_held_out_episodes(wedges, tmp_path):
  with pytest.raises(UserError, match="choose_at"):
    config_lib.validate(_config(candidates=2, choose_at=40))  # not below train.steps
  with pytest.raises(UserError, match="holdout_episodes"):
    config_lib.validate(_config(candidates=2, choose_at=20, holdout_episodes=0))
  # resumed with another number of candidates: refused, naming both
  config = _config(candidates=2, choose_at=20, checkpoint_every=10)

  def kill(step):
    if step == 10:
      raise KeyboardInterrupt
  train._on_chunk, saved = kill, train._on_chunk
  try:
    with pytest.raises(KeyboardInterrupt):
      train.train(config, tmp_path / "run", wedges, progress=False)
  finally:
    train._on_chunk = saved
  with pytest.raises(UserError, match=r"run~0, run~1.*run~0, run~1, run~2"):
    train.train(_config(candidates=3, choose_at=20, checkpoint_every=10), tmp_path / "run", wedges,
                resume=True, progress=False)
  # --force starts it over (the candidates' directory is the run's own)
  train.train(config, tmp_path / "run", wedges, force=True, progress=False)
  assert json.loads((tmp_path / "run" / restarts.CHOICE).read_text())["candidates"] == 2
