"""The trained model shipped in experiments/models/ (the main job's, `make train-walker-ostrich`
remakes it) maps held-out states from a fresh clone, through the command line."""

import json

import numpy as np
import pytest

from l2cds_jax import cli
from l2cds_jax.io import paths
from l2cds_jax.core import correspond, outliers, rundir

SHIPPED = paths.EXPERIMENTS_DIR / "models" / "walker_ostrich"
SOURCE, TARGET = "walker2d", "ostrich2d"


@pytest.fixture(scope="module")
def run():
  return rundir.load_run(SHIPPED)


def _correspond(tmp_path, source, target):
  out = tmp_path / f"{source}_to_{target}.npz"
  assert cli.main(["correspond", "--workdir", str(SHIPPED), "--source", source, "--target", target,
                   "--in", str(SHIPPED / f"example_{source}.npz"), "--out", str(out)]) == 0
  return np.load(out)["s"]


def test_shipped_model_maps_held_out_states_into_the_other_body(run, tmp_path):
  states = np.load(SHIPPED / f"example_{SOURCE}.npz")["s"]
  mapped = _correspond(tmp_path, SOURCE, TARGET)
  assert mapped.shape == (len(states), run.spec.dims[TARGET]) and np.isfinite(mapped).all()
  # Inside the target's own training range (its scaler's mean ± 6 std) in every coordinate.
  z = run.scalers[TARGET].scale(mapped)
  assert np.abs(z).max() < 6.0, np.abs(z).max()
  # The mapped states differ from one another as the source states do (not one constant pose).
  assert np.std(z, axis=0).mean() > 0.2


def test_shipped_model_reconstructs_its_own_states(run, tmp_path):
  states = np.load(SHIPPED / f"example_{SOURCE}.npz")["s"]
  back = _correspond(tmp_path, SOURCE, SOURCE)
  scaler = run.scalers[SOURCE]
  err = np.mean((scaler.scale(back) - scaler.scale(states)) ** 2)
  assert err < 0.25, err  # per coordinate, in the scaler's units (1 = a state's own spread)


def test_shipped_model_records_its_provenance(run):
  config = json.loads((SHIPPED / "config.json").read_text())
  assert tuple(config["systems"]) == (SOURCE, TARGET) == tuple(run.spec.systems)
  assert run.step == config["train"]["steps"]  # the final checkpoint, not an earlier one


def test_shipped_model_flags_hand_made_fallen_states_by_default(tmp_path):
  """The default outlier flags on the clean main-job model: its 20 held-out walker states, and
  the same states made fallen by hand (pelvis a metre lower, on its back or front, lying
  still), which no training set held. "neighbour" alone would flag none of them."""
  states = np.load(SHIPPED / f"example_{SOURCE}.npz")["s"]
  fallen = states.copy()
  fallen[:, 0] -= 1.0                                                       # q_root_z
  fallen[:, 1] = np.where(np.arange(len(states)) % 2, 1.0, -1.0) * np.pi / 2  # q_root_rot
  fallen[:, 8:] = 0.0                                                        # every velocity
  mixed = tmp_path / "mixed.npz"
  np.savez(mixed, s=np.concatenate([states, fallen]))
  out = tmp_path / "flags.npz"
  assert cli.main(["correspond", "--workdir", str(SHIPPED), "--source", SOURCE, "--target", TARGET,
                   "--in", str(mixed), "--out", str(out), "--outliers", "report"]) == 0
  with np.load(out) as z:
    flagged = z["outlier"]
    assert json.loads(str(z["meta"]))["outliers"]["calibration"] == "combined"
  tp, fp = int(flagged[len(states):].sum()), int(flagged[:len(states)].sum())
  assert tp / max(tp + fp, 1) >= 0.9 and tp / len(states) >= 0.9, (tp, fp)


def test_shipped_model_reconstruction_flags_hand_made_outliers_of_two_kinds(run):
  """The reconstruction part of the default on the clean main-job model: its 20 held-out walker
  states, and two kinds made from them that no choice of the flags looked at: every velocity × 3,
  and one leg joint's angle 4 of its training std beyond its training mean (a joint per state, in
  turn, on alternate sides)."""
  states = np.load(SHIPPED / f"example_{SOURCE}.npz")["s"]
  mean, std = (np.asarray(x) for x in (run.scalers[SOURCE].mean, run.scalers[SOURCE].std))
  fast = states.copy()
  fast[:, 8:] *= 3.0
  bent = states.copy()
  rows, joints = np.arange(len(states)), 2 + np.arange(len(states)) % 6  # q_thigh_r .. q_foot_l
  bent[rows, joints] = mean[joints] + np.where(rows % 2, 4.0, -4.0) * std[joints]
  reference = outliers.read(run)
  parts = {name: correspond.outlier_parts(run, SOURCE, TARGET, x, reference=reference)
           for name, x in (("clean", states), ("fast", fast), ("bent", bent))}
  assert set(parts["clean"]) == {"novelty", "neighbour", "reconstruction"}
  assert np.sum(parts["clean"]["reconstruction"] > 1) <= 1, parts["clean"]["reconstruction"]
  # All 20 fast states and 18 of the 20 bent ones score above 1 here.
  for kind, recall in (("fast", 0.95), ("bent", 0.85)):
    assert np.mean(parts[kind]["reconstruction"] > 1) >= recall, (kind, parts[kind]["reconstruction"])
