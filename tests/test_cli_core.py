"""The train/evaluate/correspond/export verbs end to end, and bad input refused in one line."""

import ast
import json
import shutil

import numpy as np
import pytest

import l2cds_jax

import core_helpers
from core_helpers import TINY, data_args, evaluate_args
from l2cds_jax import cli
from l2cds_jax.io import paths
from l2cds_jax.data import dataset
from l2cds_jax.core import correspond, metrics, outlier_defaults, outliers, rundir
from l2cds_jax.cli import correspond as correspond_cli


def _imports(path):
  """The modules a source file imports (for `from a import b`, both a and a.b)."""
  names = set()
  for node in ast.walk(ast.parse(path.read_text())):
    if isinstance(node, ast.Import):
      names.update(a.name for a in node.names)
    elif isinstance(node, ast.ImportFrom) and node.module:
      names.add(node.module)
      names.update(f"{node.module}.{a.name}" for a in node.names)
  return names


def test_the_library_knows_nothing_of_the_command_line():
  """Arrows run one way: cli/ calls the library; no library module imports argparse or a verb
  module (the pipeline's flags too are a verb's, cli/pipeline.py)."""
  package = paths.REPO_DIR / "l2cds_jax"
  library = [f for f in package.rglob("*.py") if "cli" not in f.relative_to(package).parts]
  assert len(library) > 30
  for f in library:
    imported = _imports(f)
    verbs = {n for n in imported if n == "l2cds_jax.cli" or n.startswith("l2cds_jax.cli.")}
    assert not verbs and "argparse" not in imported, (f, verbs)
  verb_modules = {f"l2cds_jax.cli.{f.stem}" for f in (package / "cli").glob("*.py")
                  if f.stem not in ("__init__", "__main__", "args")}
  assert set(cli.VERB_MODULES) == verb_modules


@pytest.mark.parametrize("verb", ["train", "evaluate", "correspond", "calibrate", "export", "pipeline"])
def test_help(verb, capsys):
  with pytest.raises(SystemExit) as e:
    cli.main([verb, "--help"])
  assert e.value.code == 0
  assert "--workdir" in capsys.readouterr().out


def test_version(capsys):
  with pytest.raises(SystemExit) as e:
    cli.main(["--version"])
  assert e.value.code == 0
  assert capsys.readouterr().out.strip() == f"l2cds-jax {l2cds_jax.__version__}"


HEAVY = ("jax", "jaxlib", "mujoco", "flax", "orbax", "brax", "optax")


def test_help_loads_no_heavy_library():
  """`l2cds --help` and every verb's --help build their parsers without importing JAX, MuJoCo
  or Flax (seconds of import on a CPU): checked in a fresh interpreter, on the modules it
  loaded. The same interpreter then imports jax, so a module named here that is not loaded is
  known to be importable: the check can fail."""
  import subprocess
  import sys
  code = ("import sys\n"
          "from l2cds_jax import cli\n"
          "cli.build_parser()\n"
          f"heavy = [m for m in {HEAVY!r} if m in sys.modules]\n"
          "import jax\n"
          "print(','.join(heavy) + '|' + str('jax' in sys.modules))\n")
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
  heavy, jax_after = out.split("|")
  assert heavy == "", f"building the CLI's parsers imported {heavy}"
  assert jax_after == "True"


def test_the_api_example_runs(monkeypatch, capsys):
  """docs/api.md's example runs as written, from the repository root, and says what it shows."""
  import re
  text = (paths.REPO_DIR / "docs" / "api.md").read_text()
  blocks = re.findall(r"```python\n(.*?)```", text, re.S)
  assert len(blocks) == 1
  monkeypatch.chdir(paths.REPO_DIR)
  exec(compile(blocks[0], "docs/api.md", "exec"), {})
  lines = capsys.readouterr().out.splitlines()
  assert lines[0] == "(20, 21) (20, 8) (41, 21)"
  assert float(lines[1].split()[-1]) < 1.0  # a round trip about the walker's own states
  assert "walker2d>ostrich2d" in lines[2]


def test_the_api_is_curated():
  assert set(l2cds_jax.__all__) == {"__version__", "load_run", "load_dataset", "map_states", "encode",
                                    "rollout", "evaluate_run"}
  assert dir(l2cds_jax) == sorted(l2cds_jax.__all__)
  assert l2cds_jax.map_states is correspond.correspond and l2cds_jax.load_run is rundir.load_run
  with pytest.raises(AttributeError, match="no attribute 'nope'"):
    l2cds_jax.nope


@pytest.mark.slow
def test_a_wheel_maps_states_outside_the_clone(tmp_path):
  """`pip wheel .` (setup.py copies envs_xml/ and experiments/ into it), unpacked apart from the
  clone and run from elsewhere: correspond maps with the shipped model inside the wheel. (The
  venv's own packages stand in for the dependencies a `pip install` would fetch.)"""
  import subprocess
  import sys
  wheels, target, work = tmp_path / "wheels", tmp_path / "site", tmp_path / "work"
  work.mkdir()
  subprocess.run([sys.executable, "-m", "pip", "wheel", str(paths.REPO_DIR), "--no-deps", "-q", "-w", str(wheels)],
                 check=True, capture_output=True)
  subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target),
                  *map(str, wheels.glob("*.whl"))], check=True, capture_output=True)
  code = ("import sys, l2cds_jax.io.paths as p\n"
          f"assert p.PACKAGE_DIR.parent == __import__('pathlib').Path({str(target)!r}).resolve(), p.PACKAGE_DIR\n"
          "m = p.EXPERIMENTS_DIR / 'models' / 'walker_ostrich'\n"
          "from l2cds_jax import cli\n"
          "sys.exit(cli.main(['correspond', '--workdir', str(m), '--source', 'walker2d', '--target', 'ostrich2d',\n"
          "                   '--in', str(m / 'example_walker2d.npz'), '--out', 'o.npz']))\n")
  env = {**__import__("os").environ, "PYTHONPATH": str(target)}
  done = subprocess.run([sys.executable, "-c", code], cwd=work, env=env, capture_output=True, text=True)
  assert done.returncode == 0, done.stderr
  assert np.load(work / "o.npz")["s"].shape == (20, 21)


def test_each_verb_says_what_it_does_and_what_it_wrote(trained, files, tmp_path, run_cli, monkeypatch):
  """Shown progress (a terminal's stderr, patched here) begins each verb's work with a line that
  says what it does; each says what it wrote on stdout; --no-progress silences the former."""
  from l2cds_jax.cli import args as cli_args
  monkeypatch.setattr(cli_args.sys.stderr, "isatty", lambda: True)
  a = files["wedges_a"][1]
  for verb, argv, said, wrote in (
      ("evaluate", ["evaluate", "--workdir", trained, *evaluate_args(files), "--out", tmp_path / "e.json"],
       "evaluate: every path of", f"wrote {tmp_path / 'e.json'}"),
      ("correspond", ["correspond", "--workdir", trained, "--source", "wedges_a", "--target", "wedges_b",
                      "--in", a, "--out", tmp_path / "c.npz"], "correspond: ", str(tmp_path / "c.npz")),
      ("export", ["export", "--workdir", trained, "--data", f"wedges_a={a}", "--steps", 3,
                  "--out", tmp_path / "x.npz"], "export: codes of", str(tmp_path / "x.npz"))):
    rc, out, err = run_cli(argv)
    assert rc == 0 and err.startswith(said) and wrote in out.splitlines()[-1], (verb, out, err)
    rc, out, err = run_cli([*argv, "--force", "--no-progress"])
    assert rc == 0 and said not in err, (verb, err)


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
  refused([*base, "--config", "wedges", "--config.train.stepz=3"], "train.stepz", "no such config key",
          "did you mean 'steps'")
  refused([*base, "--config", "wedges", "--config.train.get=1"], "train.get", "no such config key")
  refused([*base, "--config", "wedges", "--config.model.hidden[0]=64"], "model.hidden[0]",
          "--config.model.hidden=")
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
  for bad in ("1.0", "-0.1", "nan"):
    refused([*base, "--config", "wedges", f"--config.loss.nn_trim={bad}"], "loss.nn_trim")
  refused([*base, "--config", "wedges", "--config.loss.nn_trim_factor=0.5"], "loss.nn_trim_factor", ">= 1")
  refused([*base, "--config", "wedges", "--config.loss.nn_trim=0.1", "--config.loss.nn_trim_factor=2.0"],
          "nn_trim", "set one")
  refused([*base, "--config", "wedges", "--config.loss.nn_trim_start=-1"], "loss.nn_trim_start")
  refused([*base, "--config", "wedges", "--config.loss.match=wasserstein"], "loss.match", "sinkhorn")
  refused([*base, "--config", "wedges", "--config.loss.match_blur=0"], "loss.match_blur")
  refused([*base, "--config", "wedges", "--config.loss.match_points=-4"], "loss.match_points")
  refused([*base, "--config", "wedges", "--config.loss.match_iterations=0"], "loss.match_iterations")
  refused([*base, "--config", "wedges", "--config.loss.weights.match=-1"], "loss.weights.match")
  refused([*base, "--config", "wedges", "--config.loss.nn_trim_start=5"], "loss.nn_trim_start", "neither")
  refused([*base, "--config", "wedges", "--config.model.tempo=maybe"], "model.tempo")
  refused([*base, "--config", "wedges", "--config.loss.decoder_noise_scale={'pendulum':0.2}"],
          "loss.decoder_noise_scale", "'pendulum' is not one of the systems")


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
  with np.load(workdir / "reference.npz") as z:  # stored again for the resumed run's end
    assert json.loads(str(z["meta"]))["step"] == 15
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


def test_correspond_outlier_scores(trained, files, tmp_path, run_cli, refused):
  src = dataset.load(files["wedges_a"][1])
  far = np.array([[-6.0, -6.0], [8.0, -8.0], [-9.0, 2.0]], np.float32)
  states = tmp_path / "states.npz"
  np.savez(states, s=np.concatenate([src.s[:20], far]))
  base = ["correspond", "--workdir", trained, "--source", "wedges_a", "--target", "wedges_b", "--in", states]
  rc, out, err = run_cli([*base, "--out", tmp_path / "plain.npz"])
  assert rc == 0, err
  rc, out, err = run_cli([*base, "--out", tmp_path / "report.npz", "--outliers", "report"])
  assert rc == 0, err
  # A bare file of states has no successors: no dynamics part, and one line saying so.
  assert err.strip().splitlines() == [f"--in {states}: holds no s_next, so the flags leave out the dynamics score "
                                      "(it needs each state's successor: a dataset, or an npz with s and s_next)"], err
  with np.load(tmp_path / "plain.npz") as plain, np.load(tmp_path / "report.npz") as report:
    np.testing.assert_array_equal(report["s"], plain["s"])  # the mapped states are unchanged
    assert "outlier_score" not in plain.files
    score, flagged = report["outlier_score"], report["outlier"]
    assert score.shape == (23,) and np.isfinite(score).all() and (score >= 0).all()
    np.testing.assert_array_equal(flagged, score > 1)
    assert flagged[-3:].any() and score[-3:].max() > score[:20].max()  # the far states stand out
    meta = json.loads(str(report["meta"]))["outliers"]
    assert meta["calibration"] == "combined" and meta["quantile"] == 1.0 and meta["median_factor"] == 3.0
    assert meta["neighbours"] == outlier_defaults.NEIGHBOUR_K
    assert set(meta["threshold"]) == set(meta["parts"]) == {"novelty", "neighbour", "reconstruction"}
    parts = {k: report[f"outlier_score_{k}"] for k in meta["parts"]}
    mapped = report["s"]
  assert f"{int(flagged.sum())} of 23 wedges_a state(s) score above 1" in out
  # Which part flagged each state: a line per flagged row (few here), naming the parts above 1.
  for i in np.flatnonzero(flagged):
    line = next(x for x in out.splitlines() if x.startswith(f"  row {i}: "))
    assert all((f"{k} " in line) == bool(v[i] > 1) for k, v in parts.items()), line
  rc, out, err = run_cli([*base, "--out", tmp_path / "drop.npz", "--outliers", "drop"])
  assert rc == 0, err
  keep = np.flatnonzero(score <= 1)
  with np.load(tmp_path / "drop.npz") as drop:
    np.testing.assert_array_equal(drop["index"], keep)
    np.testing.assert_array_equal(drop["s"], mapped[keep])
    np.testing.assert_allclose(drop["outlier_score"], score[keep])
  assert f"left out {23 - len(keep)} of 23 wedges_a state(s)" in out.splitlines()[0]
  for calibration in ("target", "pair"):
    rc, out, err = run_cli([*base, "--out", tmp_path / f"{calibration}.npz", "--outliers", "report",
                            "--outlier-calibration", calibration])
    assert rc == 0, err
  run = rundir.load_run(trained)
  reference = outliers.read(run)
  with np.load(tmp_path / "pair.npz") as pair, np.load(tmp_path / "target.npz") as target:
    meta = json.loads(str(pair["meta"]))["outliers"]
    assert meta["calibration"] == "pair" and meta["quantile"] == 0.99  # an untrimmed run
    assert meta["threshold"] == pytest.approx(reference.pair_threshold("wedges_a", "wedges_b"))
    target_meta = json.loads(str(target["meta"]))["outliers"]
    assert target_meta["threshold"] == pytest.approx(reference.threshold("wedges_b"))
    # Both divide the same distance (to the target's nearest code) by their own thresholds.
    np.testing.assert_allclose(pair["outlier_score"] * meta["threshold"],
                               target["outlier_score"] * target_meta["threshold"], rtol=1e-5)
  # The default is the largest of the novelty, neighbour and reconstruction scores, each over
  # its threshold; its neighbour part takes the median pair distance of A's NEIGHBOUR_K
  # reference codes nearest to a code ("neighbour" alone: the nearest one's).
  x = np.concatenate([src.s[:20], far])
  codes = correspond.encode(run, "wedges_a", x)
  novelty = reference.scores("wedges_a", codes, calibration="target", quantile=1.0)  # A's own spread
  pair = reference.pair_distances("wedges_a", "wedges_b")
  gap = np.linalg.norm(codes.astype(np.float64)[:, None] - reference.codes["wedges_a"][0][None], axis=-1)
  nearest_k = np.argsort(gap, axis=1)[:, :outlier_defaults.NEIGHBOUR_K]
  neighbour = np.median(pair[nearest_k], axis=1) / (3.0 * np.median(pair))
  np.testing.assert_allclose(neighbour, parts["neighbour"], rtol=1e-5)
  recon = correspond.outlier_scores(run, "wedges_a", "wedges_b", x, reference=reference,
                                    calibration="reconstruction")
  np.testing.assert_allclose(recon, parts["reconstruction"], rtol=1e-5)
  np.testing.assert_allclose(score, np.maximum(np.maximum(novelty, neighbour), recon), rtol=1e-5)
  # A dataset (s and s_next) adds it: each transition's residual over the largest stored one.
  test = dataset.load(files["wedges_a"][1])
  rc, out, err = run_cli(["correspond", "--workdir", trained, "--source", "wedges_a", "--target", "wedges_b", "--in",
                          files["wedges_a"][1], "--out", tmp_path / "steps.npz", "--outliers", "report"])
  assert rc == 0 and "s_next" not in err, err
  with np.load(tmp_path / "steps.npz") as z:
    meta = json.loads(str(z["meta"]))["outliers"]
    assert meta["parts"] == ["novelty", "neighbour", "reconstruction", "dynamics"] and meta["dynamics_quantile"] == 1.0
    residuals = correspond.dynamics_residuals(run, "wedges_a", test.s, test.s_next)
    np.testing.assert_allclose(z["outlier_score_dynamics"], residuals / reference.dynamics_threshold("wedges_a"),
                               rtol=1e-5)
    assert meta["threshold"]["dynamics"] == pytest.approx(float(np.max(reference.dynamics["wedges_a"][0])))
  refused([*base, "--out", tmp_path / "q.npz", "--outlier-quantile", "0.9"], "--outlier-quantile", "--outliers")
  refused([*base, "--out", tmp_path / "q.npz", "--outliers", "report", "--outlier-quantile", "1.5"],
           "--outlier-quantile", "(0, 1]")
  for calibration in ("target", "reconstruction"):
    refused([*base, "--out", tmp_path / "q.npz", "--outliers", "report", "--outlier-calibration", calibration,
             "--outlier-factor", "3"], "--outlier-factor", "pair, neighbour or combined")
  refused([*base, "--out", tmp_path / "q.npz", "--outliers", "report", "--outlier-calibration", "pair",
           "--outlier-factor", "3", "--outlier-quantile", "0.9"], "--outlier-factor", "--outlier-quantile")
  refused([*base, "--out", tmp_path / "q.npz", "--outliers", "report", "--outlier-calibration", "neighbour",
           "--outlier-factor", "nan"], "--outlier-factor nan", "positive")
  assert not (tmp_path / "q.npz").exists()


def test_correspond_pair_flags_of_a_median_trimmed_run(trained, files, tmp_path, run_cli):
  """A run trained with loss.nn_trim_factor C: the pair threshold is C × the median of the
  source's reference distances, and the meta says so (quantile null, median_factor C)."""
  run_dir = tmp_path / "median"
  shutil.copytree(trained, run_dir)
  ref = run_dir / "reference.npz"
  with np.load(ref) as z:
    arrays = dict(z)
  meta = json.loads(str(arrays["meta"]))
  arrays["meta"] = np.asarray(json.dumps({**meta, "nn_trim_factor": 3.0}))  # as such a run stores it
  with open(ref, "wb") as f:
    np.savez(f, **arrays)
  states = tmp_path / "states.npz"
  np.savez(states, s=dataset.load(files["wedges_a"][1]).s[:20])
  rc, _, err = run_cli(["correspond", "--workdir", run_dir, "--source", "wedges_a", "--target", "wedges_b",
                        "--in", states, "--out", tmp_path / "pair.npz", "--outliers", "report",
                        "--outlier-calibration", "pair"])
  assert rc == 0, err
  reference = outliers.read(rundir.load_run(run_dir))
  d = np.median(metrics.min_dists(reference.codes["wedges_a"][0], reference.codes["wedges_b"][0]))
  with np.load(tmp_path / "pair.npz") as pair:
    got = json.loads(str(pair["meta"]))["outliers"]
  assert got["quantile"] is None and got["median_factor"] == 3.0
  assert got["threshold"] == pytest.approx(3.0 * d, rel=1e-6)
  # --outlier-factor overrides the run's factor, for pair and neighbour alike.
  rc, _, err = run_cli(["correspond", "--workdir", run_dir, "--source", "wedges_a", "--target", "wedges_b",
                        "--in", states, "--out", tmp_path / "neighbour.npz", "--outliers", "report",
                        "--outlier-calibration", "neighbour", "--outlier-factor", "7"])
  assert rc == 0, err
  with np.load(tmp_path / "neighbour.npz") as got:
    meta = json.loads(str(got["meta"]))["outliers"]
    assert meta["calibration"] == "neighbour" and meta["median_factor"] == 7.0
    assert meta["threshold"] == pytest.approx(7.0 * d, rel=1e-6)
    # Each state scores one of the source's reference codes' distances to the target, over it.
    pair = metrics.min_dists(reference.codes["wedges_a"][0], reference.codes["wedges_b"][0])
    gaps = np.abs(got["outlier_score"][:, None] * meta["threshold"] - pair[None])
    assert np.all(gaps.min(axis=1) < 1e-5 * max(pair.max(), 1.0))


def test_correspond_outliers_refused_for_a_run_without_reference(trained, files, tmp_path, run_cli, refused):
  old = tmp_path / "old"
  shutil.copytree(trained, old)
  (old / "reference.npz").unlink()  # as a run trained before the reference was stored
  bare = tmp_path / "states.npz"
  np.savez(bare, s=dataset.load(files["wedges_a"][1]).s[:5])
  base = ["correspond", "--workdir", old, "--source", "wedges_a", "--target", "wedges_b", "--in", bare]
  refused([*base, "--out", tmp_path / "c.npz", "--outliers", "report"], str(old / "reference.npz"), "missing")
  assert not (tmp_path / "c.npz").exists()
  rc, _, err = run_cli([*base, "--out", tmp_path / "c.npz"])  # without scores, as before
  assert rc == 0, err
  (old / "reference.npz").write_bytes(b"not an npz")
  refused([*base, "--out", tmp_path / "d.npz", "--outliers", "drop"], "reference.npz", "damaged")
  with np.load(trained / "reference.npz") as z:  # a reference of another step than the checkpoint's
    arrays = dict(z)
  arrays["meta"] = np.asarray(json.dumps({**json.loads(str(arrays["meta"])), "step": 5}))
  np.savez(old / "reference.npz", **arrays)
  refused([*base, "--out", tmp_path / "d.npz", "--outliers", "drop"], "step 5", "step 10", "--resume")
  # A reference stored before the reconstruction errors: the default scores its two code-space
  # parts and says how to store the third; the reconstruction score alone is refused.
  with np.load(trained / "reference.npz") as z:
    arrays = {k: z[k] for k in z.files if not k.startswith("reconstruction_")}
  np.savez(old / "reference.npz", **arrays)
  rc, _, err = run_cli([*base, "--out", tmp_path / "e.npz", "--outliers", "report"])
  assert rc == 0 and "reconstruction" in err and "--resume" in err, err
  with np.load(tmp_path / "e.npz") as z:
    assert json.loads(str(z["meta"]))["outliers"]["parts"] == ["novelty", "neighbour"]
  refused([*base, "--out", tmp_path / "f.npz", "--outliers", "report", "--outlier-calibration", "reconstruction"],
          "reconstruction errors", "--resume")
  assert not (tmp_path / "f.npz").exists()
  # One stored before the dynamics residuals reads, and scores a dataset's states with three
  # parts, saying in one line how to store the fourth.
  with np.load(trained / "reference.npz") as z:
    arrays = {k: z[k] for k in z.files if not k.startswith("dynamics_")}
  np.savez(old / "reference.npz", **arrays)
  data_in = ["correspond", "--workdir", old, "--source", "wedges_a", "--target", "wedges_b", "--in", files["wedges_a"][1]]
  rc, _, err = run_cli([*data_in, "--out", tmp_path / "g.npz", "--outliers", "report"])
  assert rc == 0 and len(err.strip().splitlines()) == 1 and "dynamics" in err and "l2cds calibrate" in err, err
  with np.load(tmp_path / "g.npz") as z:
    assert json.loads(str(z["meta"]))["outliers"]["parts"] == ["novelty", "neighbour", "reconstruction"]


def _zip_members(path):
  """{member name: its bytes} of an npz."""
  import zipfile
  with zipfile.ZipFile(path) as z:
    return {m: z.read(m) for m in z.namelist()}


def test_calibrate_refuses_bad_input_and_rewrites_only_the_dynamics_keys(trained, files, tmp_path, run_cli, refused,
                                                                         monkeypatch):
  run_dir = tmp_path / "run"
  shutil.copytree(trained, run_dir)
  clean = tmp_path / "clean.npz"  # clean transitions of another seed than training's
  dataset.save(clean, core_helpers.wedges_dataset("wedges_a", episodes=25, seed=7))
  base = ["calibrate", "--workdir", run_dir, "--system", "wedges_a"]
  before = _zip_members(run_dir / "reference.npz")
  np.savez(tmp_path / "bare.npz", s=dataset.load(clean).s)
  dataset.save(tmp_path / "short.npz", core_helpers.wedges_dataset("wedges_a", episodes=5, seed=7))
  dataset.save(tmp_path / "wide.npz", core_helpers.synthetic_dataset("wedges_a", 3, n=300))
  for argv, needles in [
      ([*base, "--in", files["wedges_b"][0]], ("holds system", "wedges_b")),      # another system's file
      ([*base, "--in", tmp_path / "bare.npz"], ("no s_next", "transitions")),
      ([*base, "--in", tmp_path / "short.npz"], ("50 transition(s)", f"at least {outlier_defaults.MIN_CALIBRATION_TRANSITIONS}")),
      ([*base, "--in", tmp_path / "wide.npz"], ("state size 3, expected 2",)),
      ([*base, "--in", files["wedges_a"][0]], ("the run's own wedges_a training data",)),
      (["calibrate", "--workdir", run_dir, "--system", "pendulum", "--in", clean], ("--system 'pendulum'", "not in this run"))]:
    refused(argv, *needles)
  assert _zip_members(run_dir / "reference.npz") == before  # untouched
  # A write that fails half-way leaves the old file and no temporary.
  monkeypatch.setattr(outliers, "_npy_bytes", lambda a: (_ for _ in ()).throw(OSError(28, "No space left on device")))
  refused([*base, "--in", clean], "reference.npz", "No space left")
  monkeypatch.undo()
  assert _zip_members(run_dir / "reference.npz") == before
  assert sorted(p.name for p in run_dir.iterdir()) == sorted(p.name for p in trained.iterdir())
  rc, out, err = run_cli([*base, "--in", clean, "--no-progress"])
  assert rc == 0 and err == "", err
  assert "calibrated the dynamics part of wedges_a on 250 transitions" in out
  after = _zip_members(run_dir / "reference.npz")
  changed = {k for k in before if before[k] != after.get(k)}
  assert changed == {"dynamics_wedges_a.npy", "dynamics_meta.npy"} and set(after) == set(before), changed
  run = rundir.load_run(run_dir)
  reference = outliers.read(run)
  data = dataset.load(clean)
  want = np.sort(correspond.dynamics_residuals(run, "wedges_a", data.s, data.s_next))
  np.testing.assert_allclose(reference.dynamics["wedges_a"][0], want, rtol=1e-5)
  assert reference.dynamics_meta["wedges_a"] == {"from": "calibrate", "transitions": 250, "input": str(clean),
                                                 "fingerprint": dataset.fingerprint(data), "seed": 7}
  assert reference.dynamics_meta["wedges_b"]["from"] == outliers.read(rundir.load_run(trained)).dynamics_meta["wedges_b"]["from"]
  assert sorted(p.name for p in run_dir.iterdir()) == sorted(p.name for p in trained.iterdir())


def test_correspond_report_lines_name_the_part_that_flagged_each_state():
  parts = {"novelty": np.array([0.5, 2.0, 0.1, 3.0]), "reconstruction": np.array([0.2, 1.5, 4.0, 0.9])}
  flagged = np.flatnonzero(np.maximum(*parts.values()) > 1)
  assert correspond_cli.flag_lines(flagged, parts) == ["  row 1: novelty 2, reconstruction 1.5",
                                                       "  row 2: reconstruction 4", "  row 3: novelty 3"]
  # More rows than are shown one by one: a count per part and its first rows.
  many = {"novelty": np.arange(30.0), "reconstruction": np.zeros(30)}
  lines = correspond_cli.flag_lines(np.flatnonzero(many["novelty"] > 1), many, shown=3)
  assert lines == ["  by novelty: 28 (rows 2, 3, 4, ...)", "  by reconstruction: 0"]


def test_the_compile_cache_goes_to_the_users_cache_directory(monkeypatch, tmp_path):
  from l2cds_jax.runtime import compile_cache
  monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
  monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
  assert compile_cache.directory() == str(tmp_path / "xdg" / "l2cds-jax" / "xla")
  monkeypatch.delenv("XDG_CACHE_HOME")
  monkeypatch.setenv("HOME", str(tmp_path / "home"))
  assert compile_cache.directory() == str(tmp_path / "home" / ".cache" / "l2cds-jax" / "xla")
  monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "mine"))
  assert compile_cache.directory() == str(tmp_path / "mine")


@pytest.mark.parametrize("verb", [["collect"], ["train"], ["evaluate"], ["correspond"], ["calibrate"], ["export"],
                                  ["policy", "train"], ["policy", "evaluate"]])
def test_every_verb_takes_no_progress(verb):
  parser = cli.build_parser()
  with pytest.raises(SystemExit):  # parses --no-progress, then stops at the missing required flags
    parser.parse_args([*verb, "--no-progress", "--help"])
  actions = parser._subparsers._group_actions[0].choices
  sub = actions[verb[0]]
  if len(verb) > 1:
    sub = sub._subparsers._group_actions[0].choices[verb[1]]
  assert any("--no-progress" in a.option_strings for a in sub._actions)
