"""The experiment pipeline end to end at smoke scale: every stage runs and writes its output,
and a second run reuses what the first one made."""

import dataclasses
import hashlib
import json

import numpy as np
import pytest

from l2cds_jax import cli
from l2cds_jax.errors import UserError
from l2cds_jax.io import paths
from l2cds_jax.core import correspond, checkpoint, rundir
from l2cds_jax.evaluation import analysis
from l2cds_jax.pipeline import stages, publish, stage_cache, tables


def test_pipeline_smoke_runs_every_stage_and_resumes(tmp_path, capsys):
  workdir = tmp_path / "wp"
  assert cli.main(["pipeline", "walker_pendulum", "--workdir", str(workdir), "--scale", "smoke"]) == 0
  for name in ("eval.json", "analysis.json", "latents.npz", "summary.txt",
               "plots/latent_pca.png", "plots/perturbation.png", "plots/phase_offsets.png",
               "plots/latent_rollout.png", "videos/walker2d_to_pendulum.mp4"):
    assert (workdir / name).stat().st_size > 0, name
  evaluation = json.loads((workdir / "eval.json").read_text())
  assert set(evaluation["paths"]) >= {"walker2d>pendulum", "pendulum>walker2d>pendulum"}
  first = capsys.readouterr().out
  assert "MSNN" in first and "phase consistency" in first
  # What --publish ships of a main job's model: what correspond reads, one checkpoint, examples.
  shipped = tmp_path / "models" / "wp"
  publish.ship_model(stages.Files(workdir), shipped)
  assert not (shipped / "metrics.jsonl").exists() and (shipped / "README.md").is_file()
  assert checkpoint.checkpoint_steps(shipped) == checkpoint.checkpoint_steps(workdir / "model")[:1]
  example = np.load(shipped / "example_walker2d.npz")["s"]
  assert example.shape == (publish.EXAMPLE_STATES, 17)
  mapped = correspond.correspond(rundir.load_run(shipped), "walker2d", "pendulum", example)
  assert mapped.shape == (publish.EXAMPLE_STATES, 2) and np.isfinite(mapped).all()
  capsys.readouterr()
  assert cli.main(["pipeline", "walker_pendulum", "--workdir", str(workdir), "--scale", "smoke"]) == 0
  second = capsys.readouterr().out
  assert "reusing" in second and "collecting" not in second
  assert "evaluate:" not in second and "analysis:" not in second and "figures:" not in second
  # A smoke run is a test, never a published result.
  assert cli.main(["pipeline", "walker_pendulum", "--workdir", str(workdir), "--scale", "smoke", "--publish"]) == 2
  assert "smoke" in capsys.readouterr().err
  with pytest.raises(UserError, match="smoke run"):
    publish.publish("walker_pendulum", workdir)
  # A workdir made at one scale is not silently reused at another.
  assert cli.main(["pipeline", "walker_pendulum", "--workdir", str(workdir), "--scale", "cpu"]) == 2
  err = capsys.readouterr().err
  assert "was made with" in err and "--force" in err and err.count("\n") == 1


def test_publish_copies_a_finished_runs_small_results(tmp_path, monkeypatch):
  """publish: eval, analysis, summary and plots into experiments/results/NAME/, the ablation
  table beside them; a workdir with no finished run is refused."""
  workdir = tmp_path / "run"
  (workdir / "plots").mkdir(parents=True)
  (workdir / "pipeline.json").write_text(json.dumps({"scale": "cpu"}))
  (workdir / "eval.json").write_text("{}")
  (workdir / "plots" / "latent_pca.png").write_bytes(b"png")
  (workdir / "ablation.md").write_text("| table |")
  monkeypatch.setattr(paths, "EXPERIMENTS_DIR", tmp_path / "experiments")
  with pytest.raises(UserError, match="no finished pipeline run"):
    publish.publish("ablation", workdir)
  (workdir / "summary.txt").write_text("summary")
  publish.publish("ablation", workdir)
  results = tmp_path / "experiments" / "results"
  assert sorted(p.name for p in (results / "ablation").iterdir()) == ["eval.json", "latent_pca.png", "summary.txt"]
  assert (results / publish.ABLATION_TABLE).read_text() == "| table |"


def test_pipeline_refuses_an_unknown_experiment(tmp_path, capsys):
  assert cli.main(["pipeline", "nope", "--workdir", str(tmp_path / "x")]) == 2
  err = capsys.readouterr().err
  assert "unknown experiment 'nope'" in err and err.count("\n") == 1


def test_phase_consistency_by_hand():
  """Offsets in cycle fractions."""
  assert abs(analysis.phase_consistency([0.15, 0.15, 0.15])["R"] - 1.0) < 1e-12
  assert abs(analysis.phase_consistency([0.15, 0.15, 0.15])["mean_offset"] - 0.15) < 1e-9
  # Offsets spread evenly round the cycle carry no timing at all.
  assert analysis.phase_consistency(np.arange(20) / 20)["R"] < 1e-9
  # Two offsets half a cycle apart cancel.
  assert analysis.phase_consistency([0.0, 0.5])["R"] < 1e-9
  # Either side of 0 is a small offset, not half a cycle.
  assert analysis.phase_consistency([0.95, 0.05])["R"] > 0.95


def test_ablation_table_layout():
  groups = {g: {key: {"mean": 1.0, "std": 0.1} for _, key in tables.COLUMNS} for g, _, _ in tables.ROWS}
  phase = {key: {f"{g}/s0": {"R": 0.5, "group": g} for g, _, _ in tables.ROWS}
           for key in ("walker2d>ostrich2d", "ostrich2d>walker2d")}
  text = tables.ablation_markdown({"groups": groups}, {"phase": phase}, note="note")
  rows = [line for line in text.splitlines() if line.startswith("| with")]
  assert len(rows) == 7 + 6  # ours (the paper's six and full + match), the paper's six
  assert sum("full + match" in r for r in rows) == 1
  assert rows[0].count("1.00 ± 0.10") == 6 and "0.50 ± 0.00" in rows[0]


def test_wedges_pipeline_smoke_scores_the_mirror(tmp_path, capsys):
  workdir = tmp_path / "wedges"
  assert cli.main(["pipeline", "wedges", "--workdir", str(workdir), "--scale", "smoke"]) == 0
  mirror = json.loads((workdir / "mirror.json").read_text())
  assert len(mirror["members"]) == 4 and (workdir / "plots" / "wedges.png").stat().st_size > 0
  evaluation = json.loads((workdir / "eval.json").read_text())
  assert set(evaluation["floors"]) == {"wedges_a", "wedges_b"}
  assert "ratio" in evaluation["paths"]["wedges_a>wedges_b"]
  assert "latent 5-NN accuracy" in capsys.readouterr().out
  # A stage is done only when all its outputs are: a lost figure redoes the mirror stage.
  (workdir / "plots" / "wedges.png").unlink()
  assert cli.main(["pipeline", "wedges", "--workdir", str(workdir), "--scale", "smoke"]) == 0
  assert (workdir / "plots" / "wedges.png").stat().st_size > 0
  assert "train: reusing" in capsys.readouterr().out
  # --force removes what the pipeline wrote (its manifest), and nothing else.
  written = set((workdir / stage_cache.MANIFEST).read_text().split())
  assert {"data/wedges_a_train.npz", "model/config.json", "eval.json", "mirror.json", "plots/wedges.png",
          "pipeline.json"} <= written
  assert not [line for line in written if line.endswith("/**")]  # every pending claim recorded file by file
  (workdir / "notes.txt").write_text("mine")
  assert cli.main(["pipeline", "wedges", "--workdir", str(workdir), "--scale", "smoke", "--force"]) == 2
  assert "notes.txt" in capsys.readouterr().err
  (workdir / "notes.txt").unlink()
  assert cli.main(["pipeline", "wedges", "--workdir", str(workdir), "--scale", "smoke", "--force"]) == 0
  assert "collecting" in capsys.readouterr().out


def test_a_workdir_made_before_later_config_keys_is_still_recognised():
  """A workdir's record holds the digest of the config's dict as it was then, without the keys
  added since: the fingerprint of today's config, those keys at their defaults, is that digest."""
  from l2cds_jax.config import loader as config_lib
  from l2cds_jax.config import schema
  config = config_lib.validate(config_lib.from_file("walker_ostrich", "cpu"))
  older = config_lib.from_file("walker_ostrich", "cpu").to_dict()  # as a config from before those keys
  for (*parents, key), default in schema.later_keys().items():
    node = older
    for part in parents:
      node = node[part]
    if node[key] == default:  # a key the experiment sets away from its default was never absent
      del node[key]
  recorded = hashlib.sha1(schema.dict_to_json(older).encode()).hexdigest()[:12]
  assert stage_cache.fingerprint(config) == recorded
  # a later key away from its default does change the fingerprint
  trimmed = dataclasses.replace(config, loss=dataclasses.replace(config.loss, nn_trim=0.1))
  assert stage_cache.fingerprint(trimmed) != recorded
