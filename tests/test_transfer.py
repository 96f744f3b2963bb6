"""experiments/transfer.py (`make transfer`) end to end at --tiny: every stage's output, a
complete run refused, a run cut off resumed at the stage it was in, other settings refused.

The bipeds' data are their built cycles: the walker's test states are the cycle that
tests/test_retarget.py's tiny transfer maps, so the retarget, PPO and calm evaluation are that
test's programs (the compile cache shares them)."""

import importlib.util
import json

import numpy as np

from l2cds_jax import systems
from l2cds_jax.data import dataset
from l2cds_jax.io import paths
from l2cds_jax.systems import gaits
from l2cds_jax.systems.base import CONTROL_DT, CYCLE_STEPS

RUN = "walker2d_to_ostrich2d"
OUTPUTS = ("settings.json", "stages.json", "gait.npz", "policy/COMMAND.txt", "evaluation_walk.json",
           "evaluation.json", "states.npz", "figures.json", "side_by_side.mp4", "learning_curves.png", "summary.json")


def _script():
  spec = importlib.util.spec_from_file_location("_script_transfer", paths.EXPERIMENTS_DIR / "transfer.py")
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def _cycle_split(root, name, split, plan, offset=0):
  """A biped's built cycle as one episode of the tiny plan's `split`: its 20 phases, or (offset
  k) the points k fine steps past them (another sample of the same gait, for a floor above 0)."""
  gait = gaits.shipped_reference(name)
  rows = np.arange(CYCLE_STEPS) * gaits.FINE + offset
  qpos, qvel = (gait.fine_qpos[rows], gait.fine_qvel[rows]) if offset else (gait.qpos, gait.qvel)
  s = np.concatenate([qpos[:, 1:], qvel], axis=1).astype(np.float32)
  episodes, horizon, seed = plan[split]
  assert (episodes, horizon) == (1, CYCLE_STEPS)
  meta = {"system": name, "dt": CONTROL_DT, "cycle_steps": CYCLE_STEPS, "seed": seed, "episodes": episodes,
          "horizon": horizon, "policy": "the built reference's cycle"}
  dataset.save(root / "data" / f"{name}_{split}.npz",
               dataset.Dataset(s, np.roll(s, -1, axis=0), np.arange(CYCLE_STEPS, dtype=np.int32),
                               np.zeros(CYCLE_STEPS, np.int32), systems.get(name).state_names, meta))


def test_make_transfer_tiny_end_to_end_resumes_and_refuses(tmp_path, capsys):
  script = _script()
  root = tmp_path / "transfer"
  # The shared data, made here (collecting them costs 15 s a file; the script's own collection
  # runs for the transferred states).
  _cycle_split(root, "walker2d", "test", script.TINY)
  _cycle_split(root, "ostrich2d", "test", script.TINY)
  _cycle_split(root, "ostrich2d", "train", script.TINY, offset=gaits.FINE // 2)
  argv = [RUN, "--tiny", "--out-root", str(root)]
  assert script.main(argv) == 0
  out = capsys.readouterr().out
  assert f"{RUN}: collect ostrich2d train: done already" in out
  assert f"{RUN}: collect the transferred states: starting" in out
  run = root / RUN
  for name in OUTPUTS:
    assert (run / name).is_file(), name
  summary = json.loads((run / "summary.json").read_text())
  assert summary["settings"]["tiny"] and summary["settings"]["reference"] == "source states"
  assert len(summary["bars"]) == 8 and all(set(b) == {"value", "met"} for b in summary["bars"].values())
  assert summary["steps_to_calm_95"]["hand_built"] > 0  # read off experiments/policies/ostrich2d/walk/
  figures = summary["states"]
  assert figures["floor"] > 0 and 0 <= figures["transferred"]["R"] <= 1
  assert figures["own_policy_same_keys"]["ratio"] > 0
  assert json.loads((run / "evaluation_walk.json").read_text())["push_period"] == 0
  assert json.loads((run / "evaluation.json").read_text())["push_period"] == 61

  # Complete: refused in one line, before any work.
  assert script.main(argv) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and "complete already" in err[0] and "--force" in err[0]

  # Cut off after the collection of the transferred states: the stages after it are redone, none before.
  for name in ("figures.json", "learning_curves.png", "summary.json"):
    (run / name).unlink()
  policy_time = (run / "policy" / "COMMAND.txt").stat().st_mtime_ns
  assert script.main(argv) == 0
  out = capsys.readouterr().out
  for stage in ("retarget", "train", "evaluate calm", "evaluate pushed", "collect the transferred states", "video"):
    assert f"{RUN}: {stage}: done already" in out, stage
  for stage in ("figures", "learning curves", "summary"):
    assert f"{RUN}: {stage}: starting" in out, stage
  assert (run / "policy" / "COMMAND.txt").stat().st_mtime_ns == policy_time
  assert json.loads((run / "figures.json").read_text()) == figures

  # Resumed with other settings, or with a file the script did not write: refused.
  (run / "summary.json").unlink()
  assert script.main([*argv, "--target-speed", "ostrich2d=1.0"]) == 2
  assert "started with other settings" in capsys.readouterr().err
  (run / "notes.txt").write_text("mine")
  assert script.main(argv) == 2
  assert "holds notes.txt, which experiments/transfer.py did not write" in capsys.readouterr().err
