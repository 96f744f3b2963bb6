"""The train/evaluate/correspond/export verbs end to end, and bad input refused in one line."""

import json
import shutil

import numpy as np
import pytest

import core_helpers
from core_helpers import TINY, data_args, evaluate_args
from l2cds_jax import cli, dataset

@pytest.mark.parametrize("verb", ["train", "evaluate", "correspond", "export"])
def test_help(verb, capsys):
  with pytest.raises(SystemExit) as e:
    cli.main([verb, "--help"])
  assert e.value.code == 0
  assert "--workdir" in capsys.readouterr().out


def test_train_evaluate_correspond_export(trained, files, tmp_path, run_cli, refused):
  assert json.loads((trained / "config.json").read_text())["train"]["steps"] == 10
  test_args = evaluate_args(files)
  rc, out, err = run_cli(["evaluate", "--workdir", trained, *test_args, "--out", tmp_path / "e.json"])
  assert rc == 0, err
  result = json.loads((tmp_path / "e.json").read_text())
  assert "wedges_a>wedges_b>wedges_a" in result["paths"] and "wedges_a>wedges_b" in out
  refused(["evaluate", "--workdir", trained, *test_args, "--out", tmp_path / "e.json"], "exists", "--force")

  src = dataset.load(files["wedges_a"][1])
  bare = tmp_path / "states.npz"
  np.savez(bare, s=src.s[:7])  # a bare file of states, not a dataset
  rc, _, err = run_cli(["correspond", "--workdir", trained, "--source", "wedges_a", "--target", "wedges_b",
                        "--in", bare, "--out", tmp_path / "c.npz"])
  assert rc == 0, err
  with np.load(tmp_path / "c.npz") as z:
    assert z["s"].shape == (7, 2) and np.isfinite(z["s"]).all()
  refused(["correspond", "--workdir", trained, "--source", "wedges_a", "--target", "pendulum",
           "--in", bare, "--out", tmp_path / "c2.npz"], "--target", "pendulum")

  rc, _, err = run_cli(["export", "--workdir", trained, "--data", f"wedges_a={files['wedges_a'][1]}",
                        "--steps", 12, "--start", "wedges_a:3", "--out", tmp_path / "l.npz"])
  assert rc == 0, err
  with np.load(tmp_path / "l.npz") as z:
    assert z["z_wedges_a"].shape == (len(src), 2)
    assert z["rollout_z"].shape == (13, 2)
    assert z["rollout_wedges_b"].shape == (13, 2)
    np.testing.assert_allclose(z["rollout_z"][0], z["z_wedges_a"][3], rtol=1e-6)


def test_bad_data_refused(files, tmp_path, refused):
  good_b = f"wedges_b={files['wedges_b'][0]}"
  base = ["train", "--config", "wedges", "--workdir", tmp_path / "w", "--no-progress", *TINY]
  wide = core_helpers.synthetic_dataset("wedges_a", 3, n=50)
  dataset.save(tmp_path / "wide.npz", wide)
  refused([*base, "--data", f"wedges_a={tmp_path / 'wide.npz'}", "--data", good_b],
          "wide.npz", "state size 3, expected 2")
  nan = core_helpers.synthetic_dataset("wedges_a", 2, n=50)
  nan.s[4, 1] = np.nan
  dataset.save(tmp_path / "nan.npz", nan)
  refused([*base, "--data", f"wedges_a={tmp_path / 'nan.npz'}", "--data", good_b], "nan.npz", "non-finite")
  np.savez(tmp_path / "nokeys.npz", s=np.zeros((3, 2), np.float32))
  refused([*base, "--data", f"wedges_a={tmp_path / 'nokeys.npz'}", "--data", good_b], "missing key")
  refused([*base, "--data", f"walker9={files['wedges_a'][0]}", "--data", good_b], "walker9")
  refused([*base, "--data", good_b], "no dataset", "wedges_a")
  refused([*base, "--data", f"wedges_a={files['wedges_b'][0]}", "--data", good_b],
          "holds system 'wedges_b'")
  assert not (tmp_path / "w").exists()


def test_bad_configs_refused(files, tmp_path, refused):
  data = data_args(files)
  base = ["train", "--workdir", tmp_path / "w", "--no-progress", *data]
  refused([*base, "--config", "nosuch"], "nosuch")
  refused([*base, "--config", "wedges", "--config.train.stepz=3"], "train.stepz", "no such config key")
  refused([*base, "--config", "wedges", "--config.train.steps=abc"], "train.steps", "number")
  refused([*base, "--config", "wedges", "--config.train.steps=2.5"], "integer")
  refused([*base, "--config", "wedges", "--config.model.latent_dim=3",
           "--config.loss.weights.pv=1.0"], "latent_dim=3", "odd", "PV")
  refused([*base, "--config", "wedges", "--config.systems=('wedges_a','pendulm')"], "unknown system", "pendulm")
  refused([*base, "--config", "wedges", "--config.systems=('wedges_a',)"], "at least 2")
  refused([*base, "--config", "wedges", "--config.model.activation=swish9"], "activation")
  refused([*base, "--config", "wedges", "--config.members=[{'name':'a','sed':1}]"], "sed")
  refused([*base, "--config", "wedges", "--bogus"], "unrecognized")
  refused([*base, "--config", "wedges", "--config.train.checkpoint_every=7"], "multiple")


def test_refuses_non_empty_workdir(trained, files, refused):
  argv = ["train", "--config", "wedges", "--workdir", trained, "--no-progress",
          *data_args(files), *TINY]
  refused(argv, "not empty", "--force", "--resume")
  refused(["evaluate", "--workdir", trained / "nope", "--out", trained / "x.json"], "no trained run")


def test_resume_via_cli_extends_a_run(trained, files, tmp_path, run_cli, refused):
  workdir = tmp_path / "copy"
  shutil.copytree(trained, workdir)
  data = data_args(files)
  rc, out, err = run_cli(["train", "--workdir", workdir, "--resume", "--no-progress", *data,
                          "--config.train.steps=15"])
  assert rc == 0, err
  assert "to step 15" in out
  lines = (workdir / "metrics.jsonl").read_text().splitlines()
  assert [json.loads(l)["step"] for l in lines] == [5, 10, 15]
  refused(["train", "--workdir", workdir, "--resume", "--force", *data], "exclude")


def test_evaluate_refuses_wrong_test_data(trained, files, tmp_path, refused):
  wide = core_helpers.synthetic_dataset("wedges_a", 3, n=20)
  dataset.save(tmp_path / "wide.npz", wide)
  refused(["evaluate", "--workdir", trained, "--test", f"wedges_a={tmp_path / 'wide.npz'}",
           "--test", f"wedges_b={files['wedges_b'][1]}", "--out", tmp_path / "e.json"],
          "wide.npz", "state size 3, expected 2")
  refused(["evaluate", "--workdir", trained, "--test", f"wedges_b={files['wedges_b'][1]}",
           "--out", tmp_path / "e.json"], "no test data", "wedges_a")
  assert not (tmp_path / "e.json").exists()
