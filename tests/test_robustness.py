"""Bad input and damaged run directories end in one line and exit code 2, never a traceback;
a run survives a damaged checkpoint; and a fuzz test feeds random damage to every verb."""

import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys

import numpy as np
import orbax.checkpoint as ocp
import pytest

import l2cds_jax
from core_helpers import TINY, data_args, evaluate_args
from l2cds_jax import cli, errors
from l2cds_jax.errors import UserError
from l2cds_jax.io import paths, writing, render
from l2cds_jax.data import dataset
from l2cds_jax.config import loader as config_lib
from l2cds_jax.pipeline import stages, stage_cache

def _copy(trained, tmp_path, name="copy"):
  target = tmp_path / name
  shutil.copytree(trained, target)
  return target


def _variant(path, out, **change):
  """A copy of the npz at `path` with some arrays replaced."""
  with np.load(path) as z:
    arrays = {k: z[k] for k in z.files}
  arrays.update(change)
  np.savez(out, **arrays)
  return out


# ---------------------------------------------------------------------------------------------
# Values of the wrong type or out of range


@pytest.mark.parametrize("override,needle", [
    ("--config.members=[{'name':'a','seed':'x'}]", "members[0].seed"),
    ("--config.members=[{'name':'a','weights':{'nn':-1}}]", "members[0].weights.nn"),
    ("--config.members={'name':'a'}", "members"),
    ("--config.members=[3]", "members[0]"),
    ("--config.loss.weights={'ae':'x'}", "loss.weights.ae"),
    ("--config.loss.weights={'typo':1.0}", "typo"),
    ("--config.model.hidden=(0,)", "model.hidden[0]"),
    ("--config.model.hidden=(16.5,)", "model.hidden[0]"),
    ("--config.seed=4294967296", "seed"),
    ("--config.seed=-1", "seed"),
    ("--config.train.batch_size=100000000", "train.batch_size"),
    ("--config.systems=['wedges_a',3]", "systems"),
    ("--config.state_dims={'wedges_a':'two'}", "state_dims.wedges_a"),
    ("--config.loss.noise=nan", "loss.noise"),
    ("--config.train.lr=1e999", "train.lr"),
    ("--config.train.lr_schedule=linear", "lr_schedule"),
    ("--config.loss.reduction=median", "reduction"),
])
def test_bad_values_anywhere_in_the_config(files, tmp_path, refused, override, needle):
  refused(["train", "--config", "wedges", "--workdir", tmp_path / "w", "--no-progress",
           *data_args(files), *TINY, override], needle)
  assert not (tmp_path / "w").exists()


def test_seeds_that_would_wrap_are_refused(tmp_path, refused):
  refused(["collect", "--system", "wedges_a", "--episodes", 2, "--seed", 2 ** 32,
           "--out", tmp_path / "a.npz"], "--seed", "2^32")
  refused(["collect", "--system", "wedges_a", "--episodes", 2, "--seed", -1,
           "--out", tmp_path / "a.npz"], "--seed")


def test_data_files_of_the_wrong_kind(files, trained, tmp_path, refused):
  test_a = files["wedges_a"][1]
  with np.load(test_a) as z:
    s, meta = z["s"], json.loads(str(z["meta"]))
  cases = {
      "complex": (dict(s=s.astype(np.complex64)), "real numbers"),
      "phase_float": (dict(phase=np.zeros(len(s), np.float32)), "'phase' must hold integers"),
      "one_row": (dict(s=s[:1], s_next=s[:1], phase=np.zeros(1, np.int32), episode=np.zeros(1, np.int32)),
                  "at least 2"),
      "no_system": (dict(meta=np.asarray(json.dumps({k: v for k, v in meta.items() if k != "system"}))),
                    "names no system"),
      "overflow": (dict(s=s.astype(np.float64) * 1e300), "non-finite"),
      "meta_number": (dict(meta=np.asarray(5)), "strings"),
      "names_int": (dict(state_names=np.arange(2)), "strings"),
  }
  for name, (change, needle) in cases.items():
    bad = _variant(test_a, tmp_path / f"{name}.npz", **change)
    refused(["evaluate", "--workdir", trained, "--test", f"wedges_a={bad}",
             "--test", f"wedges_b={files['wedges_b'][1]}", "--out", tmp_path / "e.json"], needle)
  one_row = tmp_path / "one_row.npz"
  refused(["train", "--config", "wedges", "--workdir", tmp_path / "w", "--no-progress",
           "--data", f"wedges_a={one_row}", "--data", f"wedges_b={files['wedges_b'][0]}", *TINY],
          "at least 2")
  assert not (tmp_path / "e.json").exists() and not (tmp_path / "w").exists()


def test_correspond_and_export_check_the_system_a_file_holds(files, trained, tmp_path, refused):
  other = files["wedges_b"][1]
  refused(["correspond", "--workdir", trained, "--source", "wedges_a", "--target", "wedges_b",
           "--in", other, "--out", tmp_path / "c.npz"], "holds system 'wedges_b'")
  refused(["export", "--workdir", trained, "--data", f"wedges_a={other}", "--steps", 3,
           "--out", tmp_path / "x.npz"], "holds system 'wedges_b'")
  np.savez(tmp_path / "strings.npz", s=np.array([["a", "b"]]))
  refused(["correspond", "--workdir", trained, "--source", "wedges_a", "--target", "wedges_b",
           "--in", tmp_path / "strings.npz", "--out", tmp_path / "c.npz"], "real numbers")


def test_collect_refuses_a_policy_for_a_system_without_one(tmp_path, refused):
  refused(["collect", "--system", "pendulum", "--episodes", 2, "--policy", "reference",
           "--out", tmp_path / "p.npz"], "pendulum has no learned policy")


# ---------------------------------------------------------------------------------------------
# Outputs that cannot be written; requests too large for the machine


def test_unwritable_outputs_name_the_path(files, trained, tmp_path, refused, monkeypatch):
  blocker = tmp_path / "a_file"
  blocker.write_text("")
  refused(["evaluate", "--workdir", trained, *evaluate_args(files), "--out", blocker / "e.json"],
          str(blocker), "not a directory")

  def full_disk(*_):
    raise OSError(28, "No space left on device")
  monkeypatch.setattr(os, "replace", full_disk)
  monkeypatch.setattr(os, "link", full_disk)  # the publish without --force
  refused(["evaluate", "--workdir", trained, *evaluate_args(files), "--out", tmp_path / "e.json"],
          "e.json", "No space left")
  monkeypatch.undo()
  assert not list(tmp_path.glob(".e.json*"))  # no temporary left behind


def test_requests_too_large_are_refused_with_the_figure(files, trained, tmp_path, refused):
  refused(["export", "--workdir", trained, "--data", f"wedges_a={files['wedges_a'][1]}",
           "--steps", 2 * 10 ** 9, "--out", tmp_path / "x.npz"], "GiB", "--steps")
  refused(["collect", "--system", "wedges_a", "--episodes", 10 ** 5, "--horizon", 10 ** 4,
           "--out", tmp_path / "a.npz"], "GiB")
  refused(["train", "--config", "wedges", "--workdir", tmp_path / "w", "--no-progress",
           *data_args(files), *TINY, "--config.train.batch_size=1000000",
           "--config.model.hidden=(4096,4096)"], "GiB", "batch_size")
  # A model too large at a small batch: its parameters and Adam's state alone (issue 32).
  refused(["train", "--config", "wedges", "--workdir", tmp_path / "w", "--no-progress",
           *data_args(files), *TINY, "--config.model.hidden=(16384,16384)"], "GiB")
  assert not (tmp_path / "x.npz").exists() and not (tmp_path / "w").exists()


# ---------------------------------------------------------------------------------------------
# Damaged run directories


def _damage_newest_checkpoint(workdir):
  newest = max(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())
  for f in (workdir / "checkpoints" / str(newest)).rglob("*"):
    if f.is_file() and f.stat().st_size > 200:
      with open(f, "r+b") as handle:
        handle.truncate(100)
  return newest


def test_a_damaged_newest_checkpoint_falls_back_for_every_reader(files, trained, tmp_path, run_cli):
  run = _copy(trained, tmp_path)
  assert _damage_newest_checkpoint(run) == 10
  rc, out, err = run_cli(["evaluate", "--workdir", run, *evaluate_args(files), "--out", tmp_path / "e.json"])
  assert rc == 0 and "step 10" in err and "using step 5" in err
  assert json.loads((tmp_path / "e.json").read_text())["step"] == 5
  rc, _, err = run_cli(["export", "--workdir", run, "--data", f"wedges_a={files['wedges_a'][1]}",
                        "--steps", 3, "--out", tmp_path / "x.npz"])
  assert rc == 0 and "using step 5" in err
  rc, out, err = run_cli(["train", "--workdir", run, "--resume", "--no-progress", *data_args(files)])
  assert rc == 0 and "using step 5" in err and "to step 10" in out
  assert (run / "damaged_checkpoints").is_dir()  # set aside, not deleted
  rc, _, err = run_cli(["evaluate", "--workdir", run, *evaluate_args(files), "--out", tmp_path / "e2.json"])
  assert rc == 0 and err == "" and json.loads((tmp_path / "e2.json").read_text())["step"] == 10


def test_resume_equals_unbroken_after_a_torn_metrics_line(files, trained, tmp_path, run_cli):
  run = _copy(trained, tmp_path)
  shutil.rmtree(run / "checkpoints" / "10")
  lines = (run / "metrics.jsonl").read_text().splitlines()
  (run / "metrics.jsonl").write_text(lines[0] + "\n" + lines[1][:17])  # a kill mid-append
  rc, out, err = run_cli(["train", "--workdir", run, "--resume", "--no-progress", *data_args(files)])
  assert rc == 0, err
  resumed = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
  unbroken = [json.loads(l) for l in (trained / "metrics.jsonl").read_text().splitlines()]
  assert [l["step"] for l in resumed] == [5, 10]
  assert resumed[1]["members"] == unbroken[1]["members"]


@pytest.mark.parametrize("damage,needle", [
    (lambda d: (d / "model.json").unlink(), "model.json"),
    (lambda d: (d / "model.json").write_text("{not json"), "model.json"),
    (lambda d: (d / "model.json").write_text('{"spec": 3}'), "model.json"),
    (lambda d: shutil.rmtree(d / "checkpoints"), "no checkpoint"),
])
def test_damaged_run_files_are_one_line(files, trained, tmp_path, refused, damage, needle):
  run = _copy(trained, tmp_path)
  damage(run)
  refused(["evaluate", "--workdir", run, *evaluate_args(files), "--out", tmp_path / "e.json"], needle)


def test_a_refused_resume_leaves_config_json_alone(files, trained, tmp_path, refused):
  run = _copy(trained, tmp_path)
  before = (run / "config.json").read_text()
  refused(["train", "--workdir", run, "--resume", "--no-progress", *data_args(files, split=1)],
          "differs")
  assert (run / "config.json").read_text() == before
  (run / "config.json").write_text("[1, 2")
  refused(["train", "--workdir", run, "--resume", "--no-progress", *data_args(files)], "config.json")


def test_a_damaged_policy_directory_is_one_line(tmp_path, refused):
  (tmp_path / "checkpoint").mkdir()  # what an interrupted `policy train` can leave
  refused(["policy", "evaluate", "--system", "walker2d", "--policy", tmp_path,
           "--episodes", 1, "--steps", 100], "damaged or incomplete policy")


def test_a_policy_whose_checkpoint_changed_is_refused_by_every_reader(tmp_path, refused):
  """Issue 54, class 6: a bit-flipped copy of the shipped walker2d policy evaluated with exit 0
  and other numbers. The checkpoint's checksums (written by policy train; the shipped policies
  carry theirs) are checked by every verb that loads a policy: one flipped bit or a missing file
  is one line naming the file."""
  shipped = paths.EXPERIMENTS_DIR / "policies" / "walker2d"
  assert (shipped / "checksums.json").is_file() and (shipped / "walk" / "checksums.json").is_file()
  flipped = tmp_path / "flipped"
  shutil.copytree(shipped, flipped)
  biggest = max((p for p in (flipped / "checkpoint").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
  raw = bytearray(biggest.read_bytes())
  raw[len(raw) // 2] ^= 0x10
  biggest.write_bytes(bytes(raw))
  name = str(biggest.relative_to(flipped / "checkpoint"))
  refused(["policy", "evaluate", "--system", "walker2d", "--policy", flipped, "--episodes", 1, "--steps", 100],
          "damaged policy", name, "differs from its checksum")
  refused(["collect", "--system", "walker2d", "--policy", flipped, "--episodes", 1, "--horizon", 5,
           "--out", tmp_path / "c.npz"], "damaged policy", name)
  gone = tmp_path / "gone"
  shutil.copytree(shipped, gone)
  (gone / "checkpoint" / "_sharding").unlink()
  refused(["policy", "evaluate", "--system", "walker2d", "--policy", gone, "--episodes", 1, "--steps", 100],
          "checkpoint/_sharding is missing")
  assert not (tmp_path / "c.npz").exists()


# ---------------------------------------------------------------------------------------------
# Fuzz: random damage to data files, run directories and overrides, fed to every verb


NASTY = ["", "-1", "0", "1e999", "nan", "'x'", "[]", "{}", "None", "(1,", "True", "2**40", "1.5",
         "[{'name': 3}]", "{'ae': 'x'}", "(0, -3)", "'a' * 3", "[[[]]]", "1" * 30]
KEYS = ["seed", "train.steps", "train.batch_size", "train.lr", "train.log_every", "model.hidden",
        "model.latent_dim", "model.activation", "loss.weights", "loss.noise", "members", "systems",
        "state_dims", "train.holdout_episodes", "loss.dynamics_start", "train.lr_final", "nosuch.key"]


def _corrupt_npz(rng, src, out):
  raw = bytearray(pathlib.Path(src).read_bytes())
  kind = rng.integers(4)
  if kind == 0:  # flip bytes
    for i in rng.integers(0, len(raw), size=20):
      raw[i] ^= 0xFF
    pathlib.Path(out).write_bytes(bytes(raw))
  elif kind == 1:  # truncate
    pathlib.Path(out).write_bytes(bytes(raw[: int(rng.integers(0, len(raw)))]))
  else:  # drop a key or change an array's dtype or shape
    with np.load(src) as z:
      arrays = {k: z[k] for k in z.files}
    key = list(arrays)[int(rng.integers(len(arrays)))]
    if kind == 2:
      arrays.pop(key)
    else:
      a = arrays[key]
      arrays[key] = [a.astype(np.complex64) if a.dtype.kind in "fiu" else a, a.reshape(-1)[:3],
                     np.asarray(["x"] * max(a.size, 1))][int(rng.integers(3))]
    np.savez(out, **arrays)


# Half the rounds in the fast suite, all of them (other draws too) with `make test-slow`.
@pytest.mark.parametrize("rounds", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_fuzz_every_verb_ends_in_0_or_2(files, trained, tmp_path, run_cli, rounds):
  rng = np.random.default_rng(rounds)
  test_a, test_b = files["wedges_a"][1], files["wedges_b"][1]
  before = _snapshot(trained)
  for i in range(3 * rounds):
    bad = tmp_path / f"bad{i}.npz"
    _corrupt_npz(rng, test_a, bad)
    for argv in (["evaluate", "--workdir", trained, "--test", f"wedges_a={bad}", "--test", f"wedges_b={test_b}",
                  "--out", tmp_path / f"e{i}.json"],
                 ["correspond", "--workdir", trained, "--source", "wedges_a", "--target", "wedges_b",
                  "--in", bad, "--out", tmp_path / f"c{i}.npz"],
                 ["export", "--workdir", trained, "--data", f"wedges_a={bad}", "--steps", 2,
                  "--out", tmp_path / f"x{i}.npz"],
                 ["train", "--config", "wedges", "--workdir", tmp_path / f"t{i}", "--no-progress",
                  "--data", f"wedges_a={bad}", "--data", f"wedges_b={files['wedges_b'][0]}", *TINY]):
      rc, _, err = run_cli(argv)
      assert rc in (0, 2), (argv, err)
      if rc == 2 and argv[0] != "train":  # a refused verb leaves no output behind
        assert not pathlib.Path(argv[argv.index("--out") + 1]).exists(), (argv, err)
  for i in range(2 * rounds):  # damaged run directories
    run = _copy(trained, tmp_path, f"run{i}")
    victims = [p for p in run.rglob("*") if p.is_file()]
    for victim in rng.choice(victims, size=3, replace=False):
      if rng.integers(2):
        victim.unlink()
      else:
        victim.write_bytes(victim.read_bytes()[: int(rng.integers(0, max(victim.stat().st_size, 1)))])
    for argv in (["evaluate", "--workdir", run, *evaluate_args(files), "--out", tmp_path / f"re{i}.json"],
                 ["export", "--workdir", run, "--data", f"wedges_a={test_a}", "--steps", 2,
                  "--out", tmp_path / f"rx{i}.npz"],
                 ["train", "--workdir", run, "--resume", "--no-progress", *data_args(files)]):
      rc, _, err = run_cli(argv)
      assert rc in (0, 2), (argv, err)
  for i in range(6 * rounds):  # overrides
    key, value = KEYS[int(rng.integers(len(KEYS)))], NASTY[int(rng.integers(len(NASTY)))]
    rc, _, err = run_cli(["train", "--config", "wedges", "--workdir", tmp_path / f"o{i}", "--no-progress",
                          *data_args(files), *TINY, f"--config.{key}={value}"])
    assert rc in (0, 2), (key, value, err)
  assert _snapshot(trained) == before  # the readers changed nothing in the run they read


# ---------------------------------------------------------------------------------------------
# Nothing lost, second round (issue 21): --force, locks, overwrites, paths, signals, settings


def _snapshot(root):
  """{relative path: bytes} of every file below `root`, to show a refusal changed nothing."""
  root = pathlib.Path(root)
  return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _pipeline_refused(capsys, argv, *needles):
  capsys.readouterr()
  rc = cli.main(["pipeline", *map(str, argv)])
  err = capsys.readouterr().err
  assert rc == 2 and "Traceback" not in err and err.count("\n") == 1, err
  for n in needles:
    assert n in err, err
  return err


def test_pipeline_force_removes_only_what_the_pipeline_wrote(tmp_path, capsys):
  work = tmp_path / "w"
  (work / "data").mkdir(parents=True)
  (work / "data" / "a.npz").write_bytes(b"ours")
  (work / "pipeline.json").write_text("{}")
  (work / stage_cache.MANIFEST).write_text("data\npipeline.json\n")
  (work / "notes.txt").write_text("the user's")
  before = _snapshot(tmp_path)
  _pipeline_refused(capsys, ["wedges", "--workdir", work, "--scale", "smoke", "--force"],
                    "notes.txt", "did not write")
  assert _snapshot(tmp_path) == before
  (work / "notes.txt").unlink()
  writing.remove(stage_cache.claim(work, force=True))
  assert list(work.iterdir()) == []
  # A folder that is no pipeline's workdir (the current folder, say) is refused with or
  # without --force, and left as it was.
  mine = tmp_path / "mine"
  mine.mkdir()
  (mine / "README.md").write_text("mine")
  before = _snapshot(tmp_path)
  _pipeline_refused(capsys, ["wedges", "--workdir", mine, "--scale", "smoke"], "not empty")
  _pipeline_refused(capsys, ["wedges", "--workdir", mine, "--scale", "smoke", "--force"], "README.md")
  assert _snapshot(tmp_path) == before


def test_a_workdir_that_is_a_file_or_below_one(files, tmp_path, refused, capsys):
  blocker = tmp_path / "a_file"
  blocker.write_text("keep")
  for workdir, needle in ((blocker, "is a file"), (blocker / "run", "lies below")):
    refused(["train", "--config", "wedges", "--workdir", workdir, "--no-progress",
             *data_args(files), *TINY], needle)
    _pipeline_refused(capsys, ["wedges", "--workdir", workdir, "--scale", "smoke"], needle)
  assert blocker.read_text() == "keep"


def test_a_run_directory_has_one_writer(files, trained, tmp_path, refused, capsys):
  run = _copy(trained, tmp_path)
  before = _snapshot(run)
  with writing.locked(run, "l2cds train"):
    refused(["train", "--workdir", run, "--resume", "--no-progress", *data_args(files)],
            "in use by another l2cds train", f"process {os.getpid()}")
    _pipeline_refused(capsys, ["wedges", "--workdir", run / "..", "--scale", "smoke"], "not empty")
  assert _snapshot(run) == before and not (run / writing.LOCK).exists()  # released
  work = tmp_path / "pipe"
  with writing.locked(work, "pipeline run"):
    _pipeline_refused(capsys, ["wedges", "--workdir", work, "--scale", "smoke"], "in use")
  # A lock file left by a killed process holds no lock: the next writer goes ahead.
  (work / writing.LOCK).write_text("process 999999 on elsewhere\n")
  with writing.locked(work, "pipeline run"):
    pass
  assert list(work.iterdir()) == []


def test_outputs_are_not_overwritten_without_force(tmp_path, run_cli, refused):
  for flag in ("--json", "--png", "--mp4"):
    existing = tmp_path / f"mine.{flag[2:]}"
    existing.write_text("mine")
    refused(["policy", "evaluate", "--system", "walker2d", "--policy", "reference",
             "--episodes", 1, "--steps", 100, flag, existing], str(existing), "--force")
    assert existing.read_text() == "mine"
  out = tmp_path / "policy"
  out.mkdir()
  (out / "progress.jsonl").write_text('{"step": 1}\n')
  refused(["policy", "train", "--system", "walker2d", "--out", out], "not empty", "--force")
  (out / "notes.txt").write_text("mine")
  before = _snapshot(out)
  refused(["policy", "train", "--system", "walker2d", "--out", out, "--force",
           "--config.num_timesteps=0"], "num_timesteps")  # the config first
  refused(["policy", "train", "--system", "walker2d", "--out", out, "--force"], "notes.txt")
  assert _snapshot(out) == before
  # collect: a link counts as a file; with --force the data go where it points, the link stays.
  target, link = tmp_path / "target.npz", tmp_path / "link.npz"
  link.symlink_to(target)
  refused(["collect", "--system", "wedges_a", "--episodes", 2, "--horizon", 5, "--out", link],
          "exists", "--force")
  assert link.is_symlink() and not target.exists()
  rc, _, err = run_cli(["collect", "--system", "wedges_a", "--episodes", 2, "--horizon", 5,
                        "--out", link, "--force"])
  assert rc == 0, err
  assert link.is_symlink() and np.load(target)["s"].shape == (10, 2)


@pytest.mark.parametrize("override,needle", [
    ("--config.num_envs=0", "num_envs"),
    ("--config.num_minibatches=3", "multiple of num_envs"),
    ("--config.learning_rate=-1", "learning_rate"),
    ("--config.policy_hidden=(0,)", "policy_hidden[0]"),
    ("--config.backend='gpu'", "backend"),
    ("--config.discounting=1.5", "discounting"),
    ("--config.restore_from='nowhere'", "restore_from"),
])
def test_policy_train_checks_its_config_before_its_output(tmp_path, refused, override, needle):
  refused(["policy", "train", "--system", "walker2d", "--out", tmp_path / "p", override], needle)
  assert not (tmp_path / "p").exists()


def test_config_is_an_experiment_name_or_a_py_file(trained, tmp_path, refused, monkeypatch):
  refused(["train", "--config", trained / "config.json", "--workdir", tmp_path / "w"],
          "neither an experiment", "--resume")
  monkeypatch.chdir(tmp_path)
  pathlib.Path("wedges").write_text("not a config")  # named like an experiment: no shadow
  assert config_lib.resolve("wedges") == paths.EXPERIMENTS_DIR / "wedges.py"
  # experiments/ also holds scripts (the recipe search): they are not offered as experiments.
  assert "wedges" in config_lib.experiment_names() and "recipe_search" not in config_lib.experiment_names()
  pathlib.Path("mine.py").write_text("x = 1\n")
  refused(["train", "--config", "mine.py", "--workdir", tmp_path / "w"], "get_config")
  assert not (tmp_path / "w").exists()


def test_a_stage_is_done_only_when_all_its_outputs_are(tmp_path):
  outputs = {"analysis": [tmp_path / "analysis.json", tmp_path / "phase_offsets_a_b.npy"],
             "figures": [tmp_path / "plots" / "x.png", tmp_path / "plots" / "DONE"]}
  (tmp_path / "plots").mkdir()

  def run(plan):  # the stages as the pipeline runs them: each writes its outputs when not reused
    reused = []
    for stage, files in outputs.items():
      if plan.reuse(stage):
        reused.append(stage)
        continue
      for f in files:
        f.write_text("" if f.name == "DONE" else '{"ok": 1}')
    plan.finish()
    return reused
  assert run(stage_cache.Plan(outputs, retrained=False, root=tmp_path)) == []
  assert run(stage_cache.Plan(outputs, retrained=False, root=tmp_path)) == ["analysis", "figures"]
  (tmp_path / "phase_offsets_a_b.npy").unlink()  # an intermediate file lost
  plan = stage_cache.Plan(outputs, retrained=False, root=tmp_path)
  assert not plan.reuse("analysis") and not plan.reuse("figures")
  # Redoing a stage removes the later stages' outputs first: a rerun cannot skip them.
  assert not (tmp_path / "plots" / "DONE").exists() and not (tmp_path / "analysis.json").exists()
  (tmp_path / "analysis.json").write_text("{not json")
  assert not stage_cache.intact([tmp_path / "analysis.json"])


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_removes_temporaries_and_says_interrupted(tmp_path, run_cli, monkeypatch, signum):

  def killed(*_, **__):
    os.kill(os.getpid(), signum)
  monkeypatch.setattr(dataset.np, "savez", killed)
  rc, _, err = run_cli(["collect", "--system", "wedges_a", "--episodes", 2, "--horizon", 5,
                        "--out", tmp_path / "a.npz"])
  monkeypatch.undo()
  assert rc == 128 + signum and err.strip() == "l2cds collect: interrupted", err
  assert list(tmp_path.iterdir()) == []  # no hidden temporary left


def test_ctrl_c_in_the_pipeline_is_one_line(tmp_path, capsys, monkeypatch):

  def interrupted(*_):
    raise KeyboardInterrupt
  monkeypatch.setattr(stages, "stage_data", interrupted)
  capsys.readouterr()
  assert cli.main(["pipeline", "wedges", "--workdir", str(tmp_path / "w"), "--scale", "smoke"]) == 130
  err = capsys.readouterr().err
  assert "interrupted" in err and "Traceback" not in err and err.count("\n") == 1, err
  assert not (tmp_path / "w" / writing.LOCK).exists()


def test_a_bad_mujoco_gl_breaks_only_rendering(tmp_path, monkeypatch):
  env = dict(os.environ, MUJOCO_GL="bogus")
  done = subprocess.run([sys.executable, "-c", "import l2cds_jax, mujoco, l2cds_jax.io.render; "
                         "print(l2cds_jax.BAD_MUJOCO_GL)"], env=env, capture_output=True, text=True,
                        cwd=paths.REPO_DIR, timeout=120)
  assert done.returncode == 0 and done.stdout.strip() == "bogus", done.stderr
  monkeypatch.setattr(l2cds_jax, "BAD_MUJOCO_GL", "bogus")
  with pytest.raises(UserError, match="MUJOCO_GL='bogus'.*egl"):
    render.renderer(None, 10, 10)


def test_a_full_disk_during_a_checkpoint_save_is_one_line(files, tmp_path, refused, monkeypatch):

  def full(*_, **__):
    raise ValueError("[Errno 28] No space left on device")
  monkeypatch.setattr(ocp.CheckpointManager, "save", full)
  refused(["train", "--config", "wedges", "--workdir", tmp_path / "w", "--no-progress",
           *data_args(files), *TINY], "cannot write checkpoint step 5", "No space left")
  assert not (tmp_path / "w" / writing.LOCK).exists()


def test_resume_names_the_setting_that_changed_the_optimiser(files, trained, tmp_path, refused):
  run = _copy(trained, tmp_path)
  before = _snapshot(run)
  refused(["train", "--workdir", run, "--resume", "--no-progress", *data_args(files),
           "--config.train.decoder_lr_scale=2.0"], "train.decoder_lr_scale", "resume with")
  # with train.log_every changed too: a trial of checkpoint_every=4 alone breaks the multiple rule
  # (the run's log_every is 5), which must not hide the setting that changed the optimiser
  refused(["train", "--workdir", run, "--resume", "--no-progress", *data_args(files),
           "--config.train.decoder_lr_scale=2.0", "--config.train.log_every=2",
           "--config.train.checkpoint_every=4", "--config.train.eval_every=4"], "train.decoder_lr_scale", "resume with")
  refused(["train", "--workdir", run, "--resume", "--no-progress", *data_args(files),
           "--config.train.steps=5"], "step 10", "train.steps=5")
  assert _snapshot(run) == before


PPO_KEYS = ["num_envs", "num_minibatches", "batch_size", "num_timesteps", "learning_rate", "discounting",
            "policy_hidden", "backend", "seed", "max_grad_norm", "walk_timesteps", "restore_from",
            "mirror", "num_evals", "episode_length", "no_such_key"]


def test_fuzz_policy_train_and_the_pipeline_end_in_2(tmp_path, run_cli, capsys):
  rng = np.random.default_rng(1)
  blocker = tmp_path / "a_file"  # --out: a config that passes every check still trains nothing
  blocker.write_text("keep")
  for i in range(25):
    key, value = PPO_KEYS[int(rng.integers(len(PPO_KEYS)))], NASTY[int(rng.integers(len(NASTY)))]
    rc, _, err = run_cli(["policy", "train", "--system", "walker2d", "--out", blocker,
                          f"--config.{key}={value}"])
    assert rc == 2 and err.count("\n") == 1, (key, value, err)
  mine = tmp_path / "mine"
  mine.mkdir()
  (mine / "notes.txt").write_text("mine")
  workdirs = [blocker, blocker / "below", mine, tmp_path]
  extras = [[], ["--force"], ["--policy", "walker2d"], ["--policy", "nope=x"], ["--scale", "big"]]
  for i in range(12):
    argv = ["wedges" if rng.integers(4) else "nope", "--workdir", workdirs[int(rng.integers(len(workdirs)))],
            "--scale", "smoke", *extras[int(rng.integers(len(extras)))]]
    capsys.readouterr()
    try:
      rc = cli.main(["pipeline", *map(str, argv)])
    except SystemExit as e:  # argparse's usage errors: one line, code 2
      rc = e.code
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err and err.count("\n") == 1, (argv, err)
  assert blocker.read_text() == "keep" and (mine / "notes.txt").read_text() == "mine"
  assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "mine"]


def test_evaluate_never_writes_nan_or_a_meaningless_classifier(files, trained, tmp_path, run_cli, refused):
  """Issue-32 cases: --reference equal to --test (a floor of 0), states near the float32 limit
  (non-finite maps), and a test set too small for the 5-NN classifier."""
  test_args = ["--test", f"wedges_a={files['wedges_a'][1]}", "--test", f"wedges_b={files['wedges_b'][1]}"]
  base = ["evaluate", "--workdir", trained, *test_args]
  refused([*base, "--reference", f"wedges_b={files['wedges_b'][1]}", "--out", tmp_path / "same.json"],
          "sampling floor of wedges_b is", "are its test states")
  huge = tmp_path / "huge.npz"
  with np.load(files["wedges_a"][1]) as z:
    _variant(files["wedges_a"][1], huge, s=np.full_like(z["s"], 3e38))
  refused(["evaluate", "--workdir", trained, "--test", f"wedges_a={huge}", "--test",
           f"wedges_b={files['wedges_b'][1]}", "--out", tmp_path / "huge.json"], "non-finite", "wedges_a")
  assert not (tmp_path / "same.json").exists() and not (tmp_path / "huge.json").exists()
  rc, out, err = run_cli([*base, "--n", "3", "--out", tmp_path / "small.json"])
  assert rc == 0, err
  result = _strict_json(tmp_path / "small.json")
  lo = result["latent_overlap"]
  assert lo["mean"] is None and lo["members"] == {} and "fewer than 6 test states" in lo["undefined"]
  assert "undefined" in out
  rc, _, err = run_cli([*base, "--n", "6", "--out", tmp_path / "six.json"])
  assert rc == 0, err
  assert 0.0 <= _strict_json(tmp_path / "six.json")["latent_overlap"]["mean"] <= 1.0


def _strict_json(path):
  """The JSON in `path`, refusing NaN and Infinity (which json.loads takes by default)."""
  def refuse(name):
    raise AssertionError(f"{path} holds {name}: not strict JSON")
  return json.loads(pathlib.Path(path).read_text(), parse_constant=refuse)


def test_non_finite_maps_are_refused_or_flagged(files, trained, tmp_path, run_cli, refused):
  """States near the float32 limit: correspond refuses them in one line, or with --outliers
  flags them (score inf); export refuses a non-finite rollout; a model.json whose scaler has a
  zero std is damaged."""
  states = tmp_path / "states.npz"
  good = dataset.load(files["wedges_a"][1]).s[:5]
  np.savez(states, s=np.concatenate([good, np.full((2, 2), 3e38, np.float32)]))
  base = ["correspond", "--workdir", trained, "--source", "wedges_a", "--target", "wedges_b", "--in", states]
  refused([*base, "--out", tmp_path / "m.npz"], "2 of 7 wedges_a state(s) map to non-finite", "row 5")
  assert not (tmp_path / "m.npz").exists()
  rc, _, err = run_cli([*base, "--out", tmp_path / "r.npz", "--outliers", "report"])
  assert rc == 0, err
  with np.load(tmp_path / "r.npz") as z:
    assert z["outlier"][5:].all() and np.isinf(z["outlier_score"][5:]).all()
    assert np.isfinite(z["outlier_score"][:5]).all()
  rc, _, err = run_cli([*base, "--out", tmp_path / "d.npz", "--outliers", "drop"])
  assert rc == 0, err
  with np.load(tmp_path / "d.npz") as z:
    assert set(z["index"].tolist()) <= set(range(5))  # the two huge states are left out
    assert np.isfinite(z["s"]).all()
  refused(["export", "--workdir", trained, "--data", f"wedges_a={states}", "--start", "wedges_a:5",
           "--steps", "5", "--out", tmp_path / "e.npz"], "non-finite", "nothing written")
  assert not (tmp_path / "e.npz").exists()
  broken = _copy(trained, tmp_path, "zero_std")
  model = json.loads((broken / "model.json").read_text())
  model["scalers"]["wedges_a"]["std"] = [0.0, 1.0]
  (broken / "model.json").write_text(json.dumps(model))
  refused(["correspond", "--workdir", broken, "--source", "wedges_a", "--target", "wedges_b", "--in", states,
           "--out", tmp_path / "z.npz"], "model.json", "std that is not a positive number")


def test_evaluate_out_never_overwrites_the_run_it_reads(files, trained, tmp_path, refused):
  run = _copy(trained, tmp_path)
  before = (run / "model.json").read_bytes()
  refused(["evaluate", "--workdir", run, *evaluate_args(files), "--out", run / "model.json", "--force"],
          "a file of the run it reads")
  assert (run / "model.json").read_bytes() == before


def test_small_input_mistakes_are_one_line(files, tmp_path, run_cli, refused):
  """Issue-32's smaller items: a directory as data, --num-processes 0, a legal 254-byte --out."""
  (tmp_path / "adir.npz").mkdir()
  refused(["train", "--config", "wedges", "--workdir", tmp_path / "w", "--no-progress", "--data",
           f"wedges_a={tmp_path / 'adir.npz'}", "--data", f"wedges_b={files['wedges_b'][0]}", *TINY],
          "adir.npz: a directory, not a dataset file")
  refused(["collect", "--system", "wedges_a", "--episodes", "2", "--out", tmp_path / "c.npz",
           "--coordinator", "localhost:1234", "--num-processes", "0", "--process-id", "0"],
          "--num-processes", "at least 1, got 0")
  long_name = tmp_path / ("x" * 250 + ".npz")  # 254 bytes: legal
  rc, _, err = run_cli(["collect", "--system", "wedges_a", "--episodes", "2", "--horizon", "5", "--out", long_name])
  assert rc == 0, err
  assert long_name.is_file() and [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_user_configs_paths_and_backends_at_fault_are_one_line(files, trained, tmp_path, refused):
  """Issue-32 tracebacks that blamed the tool: a user config that raises or returns a plain
  dict, --coordinator without a port, an npz member that is not an npy array, a path component
  over 255 bytes, and a JAX backend the machine lacks."""
  raising = tmp_path / "raising.py"
  raising.write_text("def get_config():\n  x = 1\n  raise RuntimeError('boom')\n")
  plain = tmp_path / "plain.py"
  plain.write_text("def get_config():\n  return {'a': 1}\n")
  train = ["train", "--workdir", tmp_path / "w", *data_args(files)]
  refused([*train, "--config", raising], "raising.py, line 3", "get_config() raised RuntimeError: boom")
  refused([*train, "--config", plain], "plain.py", "must return an ml_collections.ConfigDict, not dict")
  refused(["collect", "--system", "wedges_a", "--episodes", "2", "--out", tmp_path / "c.npz",
           "--coordinator", "localhost", "--num-processes", "1", "--process-id", "0"], "expected HOST:PORT")
  import zipfile
  with zipfile.ZipFile(tmp_path / "raw.npz", "w") as z:
    z.writestr("s.npy", b"not an npy array")
  refused(["correspond", "--workdir", trained, "--source", "wedges_a", "--target", "wedges_b",
           "--in", tmp_path / "raw.npz", "--out", tmp_path / "o.npz"], "raw.npz", "not npy arrays")
  refused(["collect", "--system", "wedges_a", "--episodes", "2", "--out", tmp_path / ("a" * 300) / "c.npz"],
          "File name too long")
  problem = errors.environment_problem(RuntimeError("Unable to initialize backend 'cuda': no GPU"))
  assert problem.startswith("JAX could not start the backend") and "no GPU" in problem
  assert errors.environment_problem(RuntimeError("a bug")) is None


def test_a_pipeline_killed_mid_stage_still_owns_what_it_began(tmp_path, capsys, monkeypatch):
  """kill -9 during the train stage: no `finally` runs, so only what the manifest held before
  the stage is known. The stage's outputs are recorded before it starts, so --force may remove
  them; a temporary that an atomic write of one of ours left is ours too, and nothing else."""
  work = tmp_path / "w"

  def killed_in_training(config, files, data):
    monkeypatch.setattr(stage_cache.Manifest, "record", lambda self: None)  # kill -9: nothing after
    (files.model / "checkpoints").mkdir(parents=True)
    raise KeyboardInterrupt
  monkeypatch.setattr(stages, "stage_train", killed_in_training)
  assert cli.main(["pipeline", "wedges", "--workdir", str(work), "--scale", "smoke"]) == 130
  monkeypatch.undo()
  assert "model/**" in (work / stage_cache.MANIFEST).read_text().split()
  assert {p.name for p in stage_cache.claim(work, force=True)} == {"model", "data", "pipeline.json", stage_cache.MANIFEST}
  manifest = stage_cache.Manifest(work)
  (work / "eval.json").write_text("{}")
  manifest.record()
  assert manifest.ours(pathlib.Path(".eval.json.abc123.json")) and not manifest.ours(pathlib.Path(".notes.txt.abc123"))
  assert "model/**" not in (work / stage_cache.MANIFEST).read_text().split()  # recorded file by file now
  capsys.readouterr()


@pytest.mark.slow
def test_sigterm_at_many_points_of_training_exits_cleanly(files, tmp_path):
  """SIGTERM sent to `l2cds train` at 20 moments, from start-up through compilation to the
  middle of training: every process exits within seconds, with 143 (or 0 if it had finished),
  no traceback, and the workdir's lock released. About 3 minutes."""
  for i, delay in enumerate(np.linspace(0.5, 12.0, 20)):
    workdir = tmp_path / f"w{i}"
    argv = [sys.executable, "-m", "l2cds_jax.cli", "train", "--config", "wedges", "--workdir", str(workdir),
            "--no-progress", *map(str, data_args(files)), *TINY, "--config.train.steps=100000",
            "--config.train.checkpoint_every=50", "--config.train.log_every=5"]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
      proc.wait(timeout=delay)
    except subprocess.TimeoutExpired:
      proc.send_signal(signal.SIGTERM)
    try:
      _, err = proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
      proc.kill()
      raise AssertionError(f"l2cds train hung after SIGTERM at {delay:.1f} s")
    # -SIGTERM: killed by the default action, before Python's handler was installed (the
    # shell shows 143 for both).
    assert proc.returncode in (128 + signal.SIGTERM, -signal.SIGTERM, 0), (delay, proc.returncode, err)
    assert "Traceback" not in err, (delay, err)
    assert not (workdir / writing.LOCK).exists(), delay


def _status_bytes(key):
  """A figure of /proc/self/status (VmRSS:, VmHWM:) in bytes."""
  for line in pathlib.Path("/proc/self/status").read_text().splitlines():
    if line.startswith(key):
      return int(line.split()[1]) * 1024
  raise KeyError(key)


@pytest.mark.slow
@pytest.mark.skipif(not os.access("/proc/self/clear_refs", os.W_OK), reason="needs Linux's peak-RSS reset")
def test_export_memory_estimate_holds_against_measured_peak(files, trained):
  """What export() adds to the process's resident memory at its peak (VmHWM, reset just before
  the call) lies within 2x of export.memory_bytes, at 2e6 and 8e6 steps. About a minute."""
  from l2cds_jax.core import export, checkpoint, rundir
  run = rundir.load_run(trained)
  states = {"wedges_a": dataset.load(files["wedges_a"][1]).s}
  export.export(run, states, 1000, "wedges_a")  # the first call's imports and set-up
  for steps in (2_000_000, 8_000_000):
    before = _status_bytes("VmRSS:")
    pathlib.Path("/proc/self/clear_refs").write_text("5")  # VmHWM := VmRSS
    out = export.export(run, states, steps, "wedges_a")
    grown = _status_bytes("VmHWM:") - before
    del out
    estimated = export.memory_bytes(run.spec, len(states["wedges_a"]), steps)
    assert estimated / 2 <= grown <= 2 * estimated, (steps, grown, estimated)


@pytest.mark.parametrize("line, needle", [('{"members": {}}', 'no integer "step"'), ('[1, 2]', 'no integer "step"'),
                                          (b"\xff\xfe", "not UTF-8")])
def test_a_damaged_metrics_log_refuses_resume_in_one_line(files, trained, tmp_path, refused, line, needle):
  run = _copy(trained, tmp_path)
  log = run / "metrics.jsonl"
  good = log.read_bytes()
  damage = line if isinstance(line, bytes) else line.encode()
  log.write_bytes(damage + b"\n" + good)  # not the last line: no torn write
  refused(["train", "--config", "wedges", "--workdir", run, "--no-progress", "--resume", *data_args(files),
           *TINY, "--config.train.steps=20"], "metrics.jsonl", needle)


def test_a_looping_symlink_as_data_is_named(files, tmp_path, refused):
  loop = tmp_path / "loop.npz"
  loop.symlink_to(loop)
  refused(["train", "--config", "wedges", "--workdir", tmp_path / "w", "--no-progress", "--data",
           f"wedges_a={loop}", "--data", f"wedges_b={files['wedges_b'][0]}", *TINY], "looping symbolic link")


# ---------------------------------------------------------------------------------------------
# Nothing hangs, nothing lies, fourth round (issue 46): full disks, stale temporaries, names that
# do not match, races on --out, signals in long calls, integer flags, the environment


def _cli(args, env=None, timeout=300, **kw):
  """`l2cds ARGS` in a fresh process (this repository's package): the CompletedProcess."""
  return subprocess.run([sys.executable, "-m", "l2cds_jax.cli", *map(str, args)], capture_output=True,
                        text=True, cwd=paths.REPO_DIR, env=env or dict(os.environ), timeout=timeout, **kw)


def _one_line(err, *needles):
  lines = err.strip().splitlines()
  assert len(lines) == 1 and "Traceback" not in err, err
  for n in needles:
    assert n in lines[0], lines[0]


def _hidden(directory):
  return sorted(p.name for p in pathlib.Path(directory).iterdir() if p.name.startswith("."))


def _full_disk(*_, **__):
  raise OSError(28, "No space left on device")


def test_a_full_disk_in_train_is_one_line_and_resumable(files, tmp_path, run_cli, refused, monkeypatch):
  """Class 1: ENOSPC where train writes its log ends in one line naming the file, exit 2, the
  lock released, and --resume goes on once there is room (the tmpfs itself: a slow test)."""
  work = tmp_path / "w"

  def append_text(path, text):
    raise writing.cannot_write(path, OSError(28, "No space left on device"))
  monkeypatch.setattr(writing, "append_text", append_text)
  refused(["train", "--config", "wedges", "--workdir", work, "--no-progress", *data_args(files), *TINY],
          "metrics.jsonl", "No space left", "--resume continues")
  assert not (work / writing.LOCK).exists()
  monkeypatch.undo()
  rc, out, err = run_cli(["train", "--workdir", work, "--resume", "--no-progress", *data_args(files)])
  assert rc == 0 and "to step 10" in out and "starts over from step 0" in err, err


def test_every_write_of_train_meets_a_full_disk_in_one_line(tmp_path, monkeypatch):
  """Class 1, the other writers: TensorBoard's curves (written here, no thread to die and no
  queue to block), a checkpoint the disk has no room for (refused before orbax starts), the
  lock's holder line (only a refusal's message reads it: no error)."""
  import shutil as shutil_lib
  from l2cds_jax.io import tensorboard
  from l2cds_jax.core import checkpoint, rundir
  board = tensorboard.Curves(tmp_path)

  class Full:
    def write(self, data):
      _full_disk()
  board._file = Full()
  with pytest.raises(writing.WriteError, match="events.out.tfevents.*No space left"):
    board.write(5, {"run": {"loss": 1.0}})
  usage = shutil_lib.disk_usage(tmp_path)
  monkeypatch.setattr(checkpoint.shutil, "disk_usage", lambda p: usage._replace(free=10_000))
  with pytest.raises(UserError, match="no room for checkpoint step 5 .*KiB free.*--resume"):
    checkpoint._check_room(tmp_path / "checkpoints", {"a": np.zeros(10_000, np.float32)}, 5)
  real_write = os.write
  monkeypatch.setattr(os, "write", lambda fd, data: _full_disk() if data.startswith(b"process ") else real_write(fd, data))
  with writing.locked(tmp_path / "run", "l2cds train"):
    assert (tmp_path / "run" / writing.LOCK).read_text() == ""
  assert not (tmp_path / "run" / writing.LOCK).exists()


def test_a_run_stopped_before_its_first_checkpoint_resumes_from_step_0(files, trained, tmp_path, run_cli, refused):
  """Class 2: killed after config.json, or after model.json too, before any checkpoint: --resume
  checks it is the same run and starts it over; with nothing of a run there, it is refused."""
  for name, keep in (("both", ("config.json", "model.json", "metrics.jsonl")), ("config", ("config.json",))):
    run = tmp_path / name
    run.mkdir()
    for f in keep:
      shutil.copy(trained / f, run / f)
    (run / "checkpoints").mkdir()
    rc, out, err = run_cli(["train", "--workdir", run, "--resume", "--no-progress", *data_args(files)])
    assert rc == 0 and "to step 10" in out and "starts over from step 0" in err, (name, err)
    assert [json.loads(l)["step"] for l in (run / "metrics.jsonl").read_text().splitlines()] == [5, 10]
  other = tmp_path / "other"  # an earlier version's kill: model.json alone
  other.mkdir()
  shutil.copy(trained / "model.json", other / "model.json")
  refused(["train", "--workdir", other, "--resume", "--no-progress", *data_args(files)], "config.json",
          "give --config")
  refused(["train", "--workdir", other, "--resume", "--no-progress", *data_args(files), "--config", "wedges",
           *TINY, "--config.model.latent_dim=3"], "another model")
  shutil.copy(trained / "config.json", other / "config.json")
  refused(["train", "--workdir", other, "--resume", "--no-progress", *data_args(files),
           "--config", "wedges", *TINY, "--config.model.latent_dim=3"], "config differs")
  refused(["train", "--workdir", tmp_path / "empty", "--resume", "--no-progress", *data_args(files),
           "--config", "wedges", *TINY], "no run to resume")


def test_temporaries_a_kill_left_block_nothing(files, trained, tmp_path, run_cli, capsys):
  """Class 3: atomic_path's temporaries (this version's names and earlier ones) and the write
  probe's, left by kill -9, are ours: --force, --resume, a fresh train and the pipeline remove
  them; a user's hidden files are not taken for them."""
  ours = [".config.json.abc1_xyz.json", ".model.json.k2j3h4g5.l2cds-tmp.json", ".write-check.a1b2c3d4",
          ".a1b2c3d4.l2cds-tmp.npz"]
  theirs = [".notes.txt.abc123", ".eval.json.bak", ".config.json.json", "notes.json", ".model.json.abcdefgh.npz"]
  assert all(writing.is_temporary(n) for n in ours) and not any(writing.is_temporary(n) for n in theirs)
  for flag in ("--force", "--resume"):
    run = _copy(trained, tmp_path, f"run_{flag}")
    for n in ours:
      (run / n).write_text("half")
    if flag == "--resume":
      (run / "checkpoints" / "checksums" / ".5.json.qwertyui.l2cds-tmp.json").write_text("half")
      (run / "checkpoints" / "10.orbax-checkpoint-tmp").mkdir()
    argv = ["train", "--workdir", run, "--no-progress", *data_args(files), flag]
    rc, out, err = run_cli(argv if flag == "--resume" else [*argv, "--config", "wedges", *TINY])
    assert rc == 0, (flag, err)
    assert _hidden(run) == [], (flag, _hidden(run))
    assert not [p for p in (run / "checkpoints").rglob("*") if "tmp" in p.name], flag
  fresh = tmp_path / "fresh"  # nothing but temporaries: no --force needed
  fresh.mkdir()
  for n in ours:
    (fresh / n).write_text("half")
  from l2cds_jax.core import checkpoint, rundir
  assert [p.name for p in rundir.prepare(fresh, False, False)[1]] == sorted(ours)
  # The pipeline: a temporary at the top of its workdir, and one in its model directory.
  work = tmp_path / "pipe"
  (work / "model").mkdir(parents=True)
  (work / "pipeline.json").write_text("{}")
  (work / stage_cache.MANIFEST).write_text("model\npipeline.json\n")
  (work / ".summary.txt.zxcvbnm1.l2cds-tmp.txt").write_text("half")
  (work / "model" / ".config.json.abc1_xyz.json").write_text("half")
  assert {p.name for p in stage_cache.claim(work, force=True)} >= {".summary.txt.zxcvbnm1.l2cds-tmp.txt", "model"}
  assert [p.name for p in rundir.prepare(work / "model", True, False)[1]] == [".config.json.abc1_xyz.json"]


@pytest.mark.parametrize("verb", ["evaluate", "correspond", "export", "collect"])
def test_a_file_that_appears_at_out_meanwhile_is_kept(files, trained, tmp_path, run_cli, refused, monkeypatch, verb):
  """Class 4: --out is free at the start, and the user writes a file there while the verb runs:
  it is kept (exit 2, one line), unless --force; a file system without hard links is checked too."""
  from l2cds_jax.data import collect
  from l2cds_jax.core import correspond, export
  from l2cds_jax.evaluation import evaluate
  out = tmp_path / ("e.json" if verb == "evaluate" else "o.npz")
  argv = {"evaluate": ["evaluate", "--workdir", trained, *evaluate_args(files)],
          "correspond": ["correspond", "--workdir", trained, "--source", "wedges_a", "--target", "wedges_b",
                         "--in", files["wedges_a"][1]],
          "export": ["export", "--workdir", trained, "--data", f"wedges_a={files['wedges_a'][1]}", "--steps", 3],
          "collect": ["collect", "--system", "wedges_a", "--episodes", 2, "--horizon", 5]}[verb] + ["--out", out]
  module, name = {"evaluate": (evaluate, "evaluate"), "correspond": (correspond, "correspond"),
                  "export": (export, "export"), "collect": (collect, "collect")}[verb]
  real = getattr(module, name)

  def meanwhile(*args, **kwargs):
    result = real(*args, **kwargs)
    out.write_text("the user's")
    return result
  monkeypatch.setattr(module, name, meanwhile)
  line = refused(argv, str(out), "--force")
  assert "appeared while this ran" in line or "exists" in line  # at the rename, or when the write begins
  assert out.read_text() == "the user's" and _hidden(tmp_path) == []
  if verb != "correspond":
    return
  monkeypatch.setattr(module, name, real)
  real_savez = np.savez
  monkeypatch.setattr(np, "savez", lambda f, **arrays: out.write_text("the user's") or np.save(f, 0))
  out.unlink()
  refused(argv, str(out), "appeared while this ran")  # between the temporary's start and the rename
  assert out.read_text() == "the user's"
  out.unlink()
  real_link = os.link

  def no_links(*_):
    raise OSError(1, "Operation not permitted")
  monkeypatch.setattr(os, "link", no_links)
  refused(argv, "appeared while this ran")  # no hard links here: checked a moment before the rename
  assert out.read_text() == "the user's"
  monkeypatch.setattr(os, "link", real_link)
  monkeypatch.setattr(np, "savez", real_savez)
  rc, _, err = run_cli([*argv, "--force"])
  assert rc == 0 and out.read_text(errors="replace") != "the user's", err


def test_state_names_must_be_the_runs(files, trained, tmp_path, run_cli, refused):
  """Class 5: a file whose columns are named otherwise than the run's (reversed and renamed,
  or other names) is refused by every verb that reads states for a run; a bare file of `s`
  is still taken."""
  test_a = files["wedges_a"][1]
  with np.load(test_a) as z:
    s = z["s"]
  rev = _variant(test_a, tmp_path / "rev.npz", s=s[:, ::-1].copy(), s_next=s[:, ::-1].copy(),
                 state_names=np.asarray(["y", "x"]))
  pq = _variant(test_a, tmp_path / "pq.npz", state_names=np.asarray(["p", "q"]))
  np.savez(tmp_path / "bare.npz", s=s)
  np.savez(tmp_path / "bare_pq.npz", s=s, state_names=np.asarray(["p", "q"]))
  for bad, got in ((rev, "(y, x)"), (pq, "(p, q)")):
    for argv in (["evaluate", "--workdir", trained, "--test", f"wedges_a={bad}", "--test",
                  f"wedges_b={files['wedges_b'][1]}", "--out", tmp_path / "e.json"],
                 ["evaluate", "--workdir", trained, *evaluate_args(files), "--reference", f"wedges_a={bad}",
                  "--out", tmp_path / "e.json"],
                 ["correspond", "--workdir", trained, "--source", "wedges_a", "--target", "wedges_b", "--in", bad,
                  "--out", tmp_path / "c.npz"],
                 ["export", "--workdir", trained, "--data", f"wedges_a={bad}", "--steps", 2, "--out", tmp_path / "x.npz"]):
      refused(argv, str(bad), got, "(x, y)")
  refused(["correspond", "--workdir", trained, "--source", "wedges_a", "--target", "wedges_b", "--in",
           tmp_path / "bare_pq.npz", "--out", tmp_path / "c.npz"], "bare_pq.npz", "(p, q)")
  # correspond's own output names the target's columns: fed back as the source, it is refused
  rc, _, err = run_cli(["correspond", "--workdir", trained, "--source", "wedges_a", "--target", "wedges_b",
                        "--in", tmp_path / "bare.npz", "--out", tmp_path / "mapped.npz"])
  assert rc == 0, err
  with np.load(tmp_path / "mapped.npz") as z:
    assert list(z["state_names"]) == ["x", "y"]  # both wedges name theirs (x, y): taken back as wedges_b's
  rc, _, err = run_cli(["correspond", "--workdir", trained, "--source", "wedges_b", "--target", "wedges_a",
                        "--in", tmp_path / "mapped.npz", "--out", tmp_path / "back.npz"])
  assert rc == 0, err
  assert not (tmp_path / "e.json").exists() and not (tmp_path / "c.npz").exists()
  # train --resume: the same transitions, their columns renamed
  run = _copy(trained, tmp_path)
  renamed = _variant(files["wedges_a"][0], tmp_path / "renamed.npz", state_names=np.asarray(["p", "q"]))
  refused(["train", "--workdir", run, "--resume", "--no-progress", "--data", f"wedges_a={renamed}",
           "--data", f"wedges_b={files['wedges_b'][0]}"], "renamed.npz", "(p, q)", "(x, y)")


def test_reused_stage_outputs_are_checked(files, tmp_path, capsys):
  """Class 6 (the pipeline's reuse, its parts): a dataset of another system, seed or size in the
  place of one is collected again, one as the experiment collects it is reused; a stage's
  output that parses but is not what it wrote is redone (Plan, in
  test_a_stage_is_done_only_when_all_its_outputs_are; end to end in a slow test)."""
  from l2cds_jax.data import protocol
  from l2cds_jax import systems
  plan = protocol.Protocol(episodes=20, horizon=10, burn_in=0, seed=0)
  system = systems.get("wedges_a")
  data = tmp_path / "wedges_a_train.npz"
  shutil.copy(files["wedges_b"][0], data)
  assert stage_cache.reusable_data(data, system, plan) is None
  shutil.copy(files["wedges_a"][0], data)  # core_helpers' data: no protocol meta, 20 x 10
  assert stage_cache.reusable_data(data, system, plan) is not None
  assert stage_cache.reusable_data(data, system, protocol.Protocol(episodes=21, horizon=10)) is None
  with np.load(data) as z:
    meta = json.loads(str(z["meta"]))
  _variant(data, data, meta=np.asarray(json.dumps({**meta, "seed": 7})))
  assert stage_cache.reusable_data(data, system, plan) is None
  log = capsys.readouterr().out
  assert "holds system 'wedges_b'" in log and "meta seed 7, not 0" in log


def test_a_looping_link_as_out_or_workdir_is_one_line(files, trained, tmp_path, refused, capsys):
  """Class 7: a link that loops, as --out or on the way to it, for every verb that writes."""
  for name in ("loop.json", "loop.npz", "loop.mp4", "dir"):
    (tmp_path / name).symlink_to(tmp_path / name)
  for force in ([], ["--force"]):
    for argv in (["evaluate", "--workdir", trained, *evaluate_args(files), "--out", tmp_path / "loop.json"],
                 ["correspond", "--workdir", trained, "--source", "wedges_a", "--target", "wedges_b",
                  "--in", files["wedges_a"][1], "--out", tmp_path / "loop.npz"],
                 ["export", "--workdir", trained, "--data", f"wedges_a={files['wedges_a'][1]}", "--steps", 2,
                  "--out", tmp_path / "dir" / "x.npz"],
                 ["collect", "--system", "wedges_a", "--episodes", 2, "--out", tmp_path / "loop.npz"],
                 ["policy", "evaluate", "--system", "walker2d", "--mp4", tmp_path / "loop.mp4"],
                 ["train", "--config", "wedges", "--workdir", tmp_path / "dir", *data_args(files), *TINY]):
      refused([*argv, *force], "symbolic link that loops")
  _pipeline_refused(capsys, ["wedges", "--workdir", tmp_path / "dir" / "w", "--scale", "smoke"], "loops")


def test_a_long_computation_stops_at_a_signal(monkeypatch):
  """Class 8, the mechanism (errors.interruptible): a computation that blocks outside Python is
  left at once when a signal raises, and after GRACE_S when one is held (a chunk that ends in
  time is kept); the process then ends at once with the signal's code, not at the shutdown
  that would meet the computation in XLA."""
  import threading
  import time
  release = threading.Event()
  monkeypatch.setattr(errors, "GRACE_S", 0.3)
  threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGTERM)).start()
  start = time.monotonic()
  with pytest.raises(errors.Interrupted):
    with errors.sigterm_raises():
      errors.interruptible(release.wait, 30)
  assert time.monotonic() - start < 2
  threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGTERM)).start()
  start = time.monotonic()
  with pytest.raises(errors.Interrupted):
    with errors.deferred_signals():
      errors.interruptible(release.wait, 30)  # held: left after the grace
      raise AssertionError("not stopped")
  assert 0.45 < time.monotonic() - start < 3
  threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGTERM)).start()
  with pytest.raises(errors.Interrupted):
    with errors.deferred_signals():
      assert errors.interruptible(time.sleep, 0.3) is None  # ends within the grace: kept
      errors.raise_if_signalled()
  exits = []
  monkeypatch.setattr(os, "_exit", exits.append)
  errors.end_if_abandoned(143)
  assert exits == [143]  # the first wait is still running
  release.set()
  time.sleep(0.2)
  errors.end_if_abandoned(143)
  assert exits == [143]


SECOND_SIGNAL = """
import os, signal, sys, threading, time
from l2cds_jax import errors
errors.set_label("l2cds train")
with errors.deferred_signals():
  threading.Timer(0.3, os.kill, (os.getpid(), signal.SIG{first})).start()
  threading.Timer(0.9, os.kill, (os.getpid(), signal.SIG{second})).start()
  errors.interruptible(time.sleep, 3.0)  # a computation the first signal lets finish (grace 4 s)
sys.exit(99)
"""


@pytest.mark.parametrize("first, second", [("TERM", "TERM"), ("INT", "INT"), ("INT", "TERM")])
def test_a_second_signal_in_the_grace_period_stops_at_once(first, second):
  """Issue 54, class 1: a second SIGTERM or Ctrl-C while train held the first raised through
  XLA's frames and aborted the process (exit 134, `terminate called after throwing ...`). It
  now ends the process at once with the second signal's code and one line."""
  import time
  start = time.monotonic()
  done = subprocess.run([sys.executable, "-c", SECOND_SIGNAL.format(first=first, second=second)],
                        capture_output=True, text=True, timeout=60)
  assert done.returncode == 128 + getattr(signal, f"SIG{second}"), done.stderr
  assert done.stderr.strip().splitlines() == [
      "l2cds train: interrupted again: stopped at once (finished checkpoints are kept; --resume, "
      "or the same pipeline command, continues)"]
  assert time.monotonic() - start < 30


def test_export_and_correspond_write_nothing_while_they_compute(files, trained, tmp_path, run_cli, monkeypatch):
  """Class 8, the files: the long work runs before the output's temporary exists, so a kill -9
  then leaves nothing (and a Ctrl-C in it leaves nothing either)."""
  from l2cds_jax.core import correspond, export
  for module, name, argv in (
      (export, "export", ["export", "--workdir", trained, "--data", f"wedges_a={files['wedges_a'][1]}", "--steps", 2]),
      (correspond, "correspond", ["correspond", "--workdir", trained, "--source", "wedges_a", "--target",
                                  "wedges_b", "--in", files["wedges_a"][1]])):
    seen = []

    def computing(*_, **__):
      seen.append(_hidden(tmp_path))
      raise KeyboardInterrupt
    monkeypatch.setattr(module, name, computing)
    rc, _, err = run_cli([*argv, "--out", tmp_path / "o.npz"])
    assert rc == 130 and seen == [[]] and list(tmp_path.iterdir()) == [], err


@pytest.mark.parametrize("argv, flag, bound", [
    (["collect", "--system", "wedges_a", "--push-every", 2 ** 31], "--push-every", "at most 2^31 - 1"),
    (["collect", "--system", "wedges_a", "--seed", 2 ** 64], "--seed", "at most 2^32 - 1"),
    (["collect", "--system", "wedges_a", "--episodes", 10 ** 12], "--episodes", "at most 2^31 - 1"),
    (["collect", "--system", "wedges_a", "--burn-in", -1], "--burn-in", "at least 0"),
    (["collect", "--system", "wedges_a", "--chunk", "1e3"], "--chunk", "expected an integer"),
    (["collect", "--system", "wedges_a", "--horizon", "9" * 5000], "--horizon", "expected an integer"),
    (["policy", "evaluate", "--system", "walker2d", "--seed", "99999999999999999999"], "--seed", "2^32 - 1"),
    (["policy", "evaluate", "--system", "walker2d", "--steps", 10 ** 12], "--steps", "at most 2^31 - 1"),
    (["policy", "evaluate", "--system", "walker2d", "--steps", 80], "--steps", "at least 81"),
    (["policy", "evaluate", "--system", "walker2d", "--push-every", 2 ** 40], "--push-every", "at most"),
    (["export", "--workdir", "w", "--data", "a=b", "--steps", 2 ** 31], "--steps", "at most 2^31 - 1"),
    (["evaluate", "--workdir", "w", "--n", 2 ** 63], "--n", "at most"),
    (["collect", "--system", "wedges_a", "--num-processes", 2 ** 40], "--num-processes", "at most"),
])
def test_integer_flags_name_their_range(tmp_path, refused, argv, flag, bound):
  """Class 9: every integer flag is parsed in one place (cli/args.integer), within what JAX's
  32-bit counts and seeds hold."""
  line = refused([*argv, "--out", tmp_path / "o.npz"] if "--out" not in argv and argv[0] != "policy" else argv,
                 flag, bound)
  assert "Traceback" not in line and list(tmp_path.iterdir()) == []


def test_memory_guards_of_correspond_and_export(files, trained, tmp_path, refused, monkeypatch):
  """Class 10: correspond has a memory guard and export's counts the given states (both now map
  a block of rows at a time, which model.in_blocks does exactly)."""
  import jax
  from l2cds_jax.core import correspond, model, checkpoint, rundir
  from l2cds_jax.runtime import memory
  x = np.arange(46, dtype=np.float32).reshape(23, 2)
  double = jax.jit(lambda v: v * 2)
  np.testing.assert_array_equal(model.in_blocks(double, x, block=5), 2 * x)
  assert model.in_blocks(double, x[:0], block=5).shape == (0, 2)
  spec = rundir.load_run(trained).spec  # the 60 million states: well under a GiB, blockwise
  assert correspond.memory_bytes(spec, "wedges_a", "wedges_b", 60_000_000) < 2 ** 30
  monkeypatch.setattr(memory, "physical_bytes", lambda: 16 << 10)  # a 16 KiB machine
  refused(["correspond", "--workdir", trained, "--source", "wedges_a", "--target", "wedges_b", "--in",
           files["wedges_a"][1], "--out", tmp_path / "c.npz"], "correspond of 50 state(s)", "GiB")
  refused(["export", "--workdir", trained, "--data", f"wedges_a={files['wedges_a'][1]}", "--steps", 2,
           "--out", tmp_path / "x.npz"], "export of 50 state(s)", "GiB")
  assert list(tmp_path.iterdir()) == []


def test_policy_evaluate_writes_strict_json_and_checks_its_outputs_first(tmp_path, refused):
  """Class 11: every episode fallen gives null figures with the reason, never NaN; an output of
  an unknown format, or a request too large, is refused before any rollout or JSON is written."""
  from l2cds_jax import systems
  from l2cds_jax.policies import walk_eval
  system = systems.get("walker2d")
  e, t = 3, 90
  fallen = np.ones((e, t + 1), bool)
  m = walk_eval.metrics(system, np.zeros((e, t + 1, system.nq)), np.zeros((e, t + 1, system.nv)), fallen,
                        np.zeros((e, t, system.action_dim)), 0.5)
  json.dumps(m, allow_nan=False)
  assert m["mean_speed"] is None and m["offset_mean_abs"] is None and "3 episode(s) fell" in m["undefined"]["mean_speed"]
  base = ["policy", "evaluate", "--system", "walker2d", "--policy", "reference", "--json", tmp_path / "r.json"]
  refused([*base, "--mp4", tmp_path / "vid"], "--mp4", "must end in .mp4 or .gif")
  refused([*base, "--png", tmp_path / "strip.jpg"], "--png", ".png")
  refused([*base, "--episodes", 64, "--steps", 2 * 10 ** 9], "GiB", "--steps")
  assert list(tmp_path.iterdir()) == []


def test_the_environment_is_checked_before_the_backend_starts(monkeypatch):
  """Class 12: XLA_FLAGS that XLA refuses (an unknown flag, a value of the wrong type, a file
  that is not there) and JAX_PLATFORMS naming what this machine lacks are one line naming them
  (a forked child starts the backend first); a lone SLURM_JOB_ID, or a one-process MPI job, is a
  single process that joins nothing. (The CLI with each: a slow test.)"""
  from l2cds_jax.runtime import hosts
  script = ("import os, sys, jax\n"
            "from l2cds_jax.runtime import backend\n"
            "for flags in sys.argv[1:]:\n"
            "  os.environ['XLA_FLAGS'] = flags\n"
            "  print(backend._probe_backend())\n"
            "os.environ['JAX_PLATFORMS'] = 'cuda'\n"
            "jax.config.update('jax_platforms', 'cuda')  # as jax reads JAX_PLATFORMS at its import\n"
            "backend.check_backend()\n")
  done = subprocess.run([sys.executable, "-c", script, "--no_such_flag", "--xla_backend_optimization_level=abc",
                         "--xla_cpu_enable_fast_math=maybe", "nofile", "--xla_backend_optimization_level=1"],
                        capture_output=True, text=True, cwd=paths.REPO_DIR, timeout=120)
  lines = done.stdout.splitlines()
  assert len(lines) == 5, done.stderr
  assert "Unknown flag in XLA_FLAGS: --no_such_flag" in lines[0]
  assert "--xla_backend_optimization_level=abc: not a valid int32 value" in lines[1]
  assert "--xla_cpu_enable_fast_math=maybe: not a valid bool value" in lines[2]
  assert "XLA_FLAGS='nofile'" in lines[3] and lines[4] == "None"
  assert "JAX_PLATFORMS='cuda'" in done.stderr and "set JAX_PLATFORMS=cpu" in done.stderr, done.stderr
  for name in ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS", "SLURM_PROCID", "SLURM_LOCALID",
               "OMPI_COMM_WORLD_SIZE", "OMPI_MCA_orte_hnp_uri", "JAX_COORDINATOR_ADDRESS"):
    monkeypatch.delenv(name, raising=False)
  monkeypatch.setenv("SLURM_JOB_ID", "123")
  assert not hosts._cluster_run()
  for k, v in (("SLURM_STEP_NODELIST", "node1"), ("SLURM_NTASKS", "1"), ("SLURM_PROCID", "0"), ("SLURM_LOCALID", "0")):
    monkeypatch.setenv(k, v)
  assert not hosts._cluster_run()  # a whole SLURM job, of one task
  monkeypatch.setenv("SLURM_NTASKS", "2")
  assert hosts._cluster_run()
  monkeypatch.delenv("SLURM_JOB_ID")
  monkeypatch.setenv("OMPI_COMM_WORLD_SIZE", "1")
  assert not hosts._cluster_run()


def test_a_closed_stdout_ends_a_verb_quietly(files, tmp_path, capsys, monkeypatch):
  """Class 13: `l2cds ... | head` whose reader has gone: no BrokenPipeError traceback, exit
  141 (SIGPIPE's code) after the output file is whole; --help too."""
  from l2cds_jax import cli

  def closed_pipe():
    read_end, write_end = os.pipe()
    os.close(read_end)
    return os.fdopen(write_end, "w")
  monkeypatch.setattr(sys, "stdout", closed_pipe())
  out = tmp_path / "a.npz"
  rc = cli.main(["collect", "--system", "wedges_a", "--episodes", "2", "--horizon", "5", "--out", str(out)])
  monkeypatch.setattr(sys, "stdout", closed_pipe())
  with pytest.raises(SystemExit) as e:
    cli.main(["collect", "--help"])
  monkeypatch.undo()
  err = capsys.readouterr().err
  assert rc == 141 and e.value.code == 0 and err == "", err
  assert dataset.load(out).s.shape == (10, 2)


def test_collect_memory_and_an_unresolvable_coordinator(tmp_path, refused, run_cli, monkeypatch):
  """Class 14: the unrecorded burn-in costs time, not memory (no refusal); a coordinator host
  that does not resolve is refused at once, naming it."""
  from l2cds_jax.data import collect
  monkeypatch.setattr(collect, "collect", lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt))
  rc, _, err = run_cli(["collect", "--system", "wedges_a", "--episodes", 2, "--horizon", 5,
                        "--burn-in", 10 ** 9, "--out", tmp_path / "a.npz"])
  assert rc == 130 and "GiB" not in err, err
  refused(["collect", "--system", "wedges_a", "--episodes", 2, "--out", tmp_path / "a.npz", "--coordinator",
           "no-such-host.invalid:1234", "--num-processes", 2, "--process-id", 1], "no-such-host.invalid",
          "does not resolve")


# Slow checks of issue 46 with the real thing: a full file system, signals, a closed pipe, the
# environment, kill -9, a pipeline whose outputs were changed.


def _train_argv(files, workdir, *extra):
  return ["train", "--config", "wedges", "--workdir", workdir, "--no-progress", *data_args(files), *TINY, *extra]


@pytest.mark.slow
@pytest.mark.skipif(os.geteuid() != 0 or not shutil.which("unshare"), reason="mounts a tmpfs: needs root and unshare")
def test_train_on_a_really_full_disk(files, tmp_path):
  """Class 1 on a small tmpfs (the issue's recipe, at 2 MiB so that the resumed run fits):
  filled once metrics.jsonl has a line, filled leaving about 40 KiB for the checkpoint, full
  before the run starts. Each ends within 10 s of the fill in one line, exit 2, no traceback;
  freed, --resume finishes the run."""
  argv = " ".join(f"'{a}'" for a in [sys.executable, "-m", "l2cds_jax.cli", *map(str, _train_argv(
      files, tmp_path / "full" / "w", "--config.train.steps=200", "--config.train.log_every=1",
      "--config.train.checkpoint_every=50"))])
  script = f"""
set -u
cd {paths.REPO_DIR}
mkdir -p {tmp_path}/full && mount -t tmpfs -o size=2m tmpfs {tmp_path}/full || exit 99
for case in log room before; do
  rm -rf {tmp_path}/full/w {tmp_path}/full/f
  if [ $case = before ]; then dd if=/dev/zero of={tmp_path}/full/f bs=4k 2>/dev/null; fi
  {argv} > {tmp_path}/out.$case 2> {tmp_path}/err.$case &
  pid=$!
  if [ $case != before ]; then
    for i in $(seq 1 600); do [ -s {tmp_path}/full/w/metrics.jsonl ] && break; sleep 0.05; done
    if [ $case = log ]; then dd if=/dev/zero of={tmp_path}/full/f bs=4k 2>/dev/null
    else dd if=/dev/zero of={tmp_path}/full/f bs=1k count=$(( $(df -k --output=avail {tmp_path}/full | tail -1) - 40 )) 2>/dev/null; fi
  fi
  start=$(date +%s)
  for i in $(seq 1 300); do kill -0 $pid 2>/dev/null || break; sleep 0.1; done
  if kill -0 $pid 2>/dev/null; then kill -9 $pid; echo "$case hung"; fi
  wait $pid; echo "$case rc=$? after $(( $(date +%s) - start )) s"
  rm -f {tmp_path}/full/f
  if [ $case != before ]; then
    {argv} --resume > /dev/null 2> {tmp_path}/resume.$case; echo "$case resume rc=$?"
  fi
done
umount {tmp_path}/full
"""
  done = subprocess.run(["unshare", "-m", "bash", "-c", script], capture_output=True, text=True, timeout=900)
  if "rc=" not in done.stdout and done.returncode == 99:
    pytest.skip("no tmpfs mount here")
  report = done.stdout
  for case in ("log", "room", "before"):
    assert f"{case} hung" not in report, report
    rc, seconds = report.split(f"{case} rc=")[1].split("\n")[0].split(" after ")
    err = (tmp_path / f"err.{case}").read_text()
    # A disk full before the start is met while the interpreter and JAX still load (15 s on a
    # loaded 2-core CPU): its bound counts from the start, not from a fault met mid-run.
    assert rc == "2" and int(seconds.split()[0]) <= (10 if case != "before" else 60), (case, report, err)
    _one_line(err)
    assert "No space left" in err or "no room" in err, (case, err)
  assert "log resume rc=0" in report and "room resume rc=0" in report, (report, done.stderr)


def _signalled(argv, sig, after, env=None):
  """Runs `l2cds ARGV`, sends `sig` `after` seconds in: (exit code, seconds from the signal to
  the exit, stderr)."""
  import time
  proc = subprocess.Popen([sys.executable, "-m", "l2cds_jax.cli", *map(str, argv)], cwd=paths.REPO_DIR,
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
  time.sleep(after)
  assert proc.poll() is None, "ended before the signal"
  proc.send_signal(sig)
  sent = time.monotonic()
  try:
    _, err = proc.communicate(timeout=30)
  except subprocess.TimeoutExpired:
    proc.kill()
    raise AssertionError(f"{argv[0]} still running 30 s after signal {sig}")
  return proc.returncode, time.monotonic() - sent, err


@pytest.mark.slow
def test_long_calls_stop_at_a_signal_within_seconds(files, trained, tmp_path):
  """Class 8: export during a long latent rollout (SIGINT, SIGTERM) and train in one long chunk
  (SIGTERM) end within 10 s of the signal, in one line, leaving no temporary and no lock."""
  for sig in (signal.SIGINT, signal.SIGTERM):
    out = tmp_path / f"x{sig}.npz"
    rc, seconds, err = _signalled(["export", "--workdir", trained, "--data", f"wedges_a={files['wedges_a'][1]}",
                                   "--steps", 10 ** 8, "--out", out], sig, 12)
    assert rc == 128 + sig and seconds < 10, (sig, rc, seconds, err)
    _one_line(err, "interrupted")
  work = tmp_path / "w"
  rc, seconds, err = _signalled(_train_argv(files, work, "--config.train.steps=4000000",
                                            "--config.train.log_every=2000000", "--config.train.checkpoint_every=2000000",
                                            "--config.train.eval_every=2000000"), signal.SIGTERM, 15)
  assert rc == 128 + signal.SIGTERM and seconds < 10, (rc, seconds, err)
  _one_line(err, "interrupted")
  assert _hidden(tmp_path) == [] and not (work / writing.LOCK).exists()


@pytest.mark.slow
def test_kill_9_at_any_moment_leaves_a_run_that_resumes(files, tmp_path):
  """Classes 2 and 3: train killed -9 as config.json, model.json, the first checkpoint or a
  temporary of ours appears: --resume (from step 0 where no checkpoint was made) and --force
  both finish it; so does a pipeline killed during its training stage, run again."""
  import time
  for moment in ("config.json", "model.json", "checkpoints/5", ".config.json."):
    for then in ("--resume", "--force"):
      work = tmp_path / f"w{moment.replace('/', '_')}{then}"
      proc = subprocess.Popen([sys.executable, "-m", "l2cds_jax.cli", *map(str, _train_argv(files, work))],
                              cwd=paths.REPO_DIR, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
      deadline = time.monotonic() + 120
      while time.monotonic() < deadline and proc.poll() is None:
        if moment.startswith(".") and work.is_dir():
          if any(p.name.startswith(moment) for p in work.iterdir()):
            break
        elif (work / moment).exists():
          break
        time.sleep(0.002)
      proc.kill()
      proc.wait()
      if not work.is_dir():
        continue
      argv = ["train", "--workdir", work, "--no-progress", *data_args(files)]
      if then == "--resume" and not (work / "config.json").is_file():
        then = ""  # killed before anything of the run was written: nothing to resume, nothing in the way
      done = _cli([*argv, then] if then == "--resume" else [*argv, *filter(None, [then]), "--config", "wedges", *TINY])
      assert done.returncode == 0 and "to step 10" in done.stdout, (moment, then, done.stderr)
      assert _hidden(work) == [], (moment, then)


@pytest.mark.slow
def test_the_environment_in_the_cli(files, tmp_path):
  """Class 12 in the command line: each spelling ends in one line naming the variable (or just
  works), for collect and train."""
  cases = [({"JAX_PLATFORMS": "cuda"}, "JAX_PLATFORMS='cuda'"), ({"JAX_PLATFORMS": "CUDA"}, "JAX_PLATFORMS='CUDA'"),
           ({"JAX_PLATFORMS": "gpu"}, "JAX_PLATFORMS='gpu'"), ({"JAX_PLATFORMS": "cuda,cpu"}, None),
           ({"XLA_FLAGS": "--no_such_flag"}, "--no_such_flag"),
           ({"XLA_FLAGS": "--xla_cpu_enable_fast_math=false --xla_backend_optimization_level=abc"}, "level=abc"),
           ({"SLURM_JOB_ID": "123"}, None), ({"OMPI_COMM_WORLD_SIZE": "1"}, None)]
  for i, (extra, needle) in enumerate(cases):
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_PLATFORMS")}
    env.update(extra)
    for argv in (["collect", "--system", "wedges_a", "--episodes", 2, "--horizon", 5, "--out", tmp_path / f"c{i}.npz"],
                 _train_argv(files, tmp_path / f"w{i}")):
      done = _cli(argv, env=env)
      if needle is None:
        assert done.returncode == 0, (extra, done.stderr)
      else:
        assert done.returncode == 2, (extra, done.stderr)
        _one_line(done.stderr, needle)


@pytest.mark.slow
def test_a_closed_pipe_in_the_shell(files, trained, tmp_path):
  """Class 13 with a real pipe whose reader has gone (`| true`): collect, evaluate, a usage
  error and --help end quietly; their files are whole."""
  for argv in (["collect", "--system", "wedges_a", "--episodes", 2, "--horizon", 5, "--out", tmp_path / "a.npz"],
               ["evaluate", "--workdir", trained, *evaluate_args(files), "--out", tmp_path / "e.json"],
               ["evaluate", "--help"]):
    proc = subprocess.Popen([sys.executable, "-m", "l2cds_jax.cli", *map(str, argv)], cwd=paths.REPO_DIR,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    proc.stdout.close()
    err = proc.stderr.read()
    proc.wait(timeout=300)
    assert proc.returncode in (0, 128 + signal.SIGPIPE) and err == "", (argv, proc.returncode, err)
  assert dataset.load(tmp_path / "a.npz").s.shape == (10, 2)
  assert json.loads((tmp_path / "e.json").read_text())["step"] == 10


@pytest.mark.slow
def test_a_pipeline_redoes_outputs_that_parse_but_are_wrong(tmp_path, capsys):
  """Class 6 end to end: `{}` as eval.json, `[]` as mirror.json and the other system's training
  data copied over one's are not reused: redone, exit 0, with a line saying why."""
  work = tmp_path / "w"
  argv = ["wedges", "--workdir", str(work), "--scale", "smoke"]
  assert cli.main(["pipeline", *argv]) == 0
  good = json.loads((work / "eval.json").read_text())
  (work / "eval.json").write_text("{}")
  (work / "mirror.json").write_text("[]")
  shutil.copy(work / "data" / "wedges_b_train.npz", work / "data" / "wedges_a_train.npz")
  capsys.readouterr()
  assert cli.main(["pipeline", *argv]) == 0
  out = capsys.readouterr().out
  assert "holds system 'wedges_b'" in out and "evaluate: " in out and "not as this stage wrote" in out, out
  assert json.loads((work / "eval.json").read_text()).keys() == good.keys()
  assert isinstance(json.loads((work / "mirror.json").read_text()), dict)
  assert dataset.load(work / "data" / "wedges_a_train.npz").system == "wedges_a"


@pytest.mark.parametrize("key, value", [("codes_wedges_b", np.nan), ("codes_wedges_a", np.inf),
                                        ("calibration_wedges_b", np.nan), ("reconstruction_wedges_a", np.nan),
                                        ("calibration_wedges_a", -1.0), ("dynamics_wedges_a", np.nan)])
def test_a_reference_with_values_that_cannot_score_is_refused(files, trained, tmp_path, refused, key, value):
  """Issue 54, class 3: NaN codes once gave "0 of 20 flagged" (report) and dropped every state
  (drop), exit 0. Any array the scores use that holds NaN (codes: anything not finite), or a
  negative distance, is refused by every calibration before a score is made."""
  run = _copy(trained, tmp_path)
  with np.load(trained / "reference.npz") as z:
    arrays = dict(z)
  arrays[key] = arrays[key].copy()
  arrays[key].flat[3] = value
  np.savez(run / "reference.npz", **arrays)
  states = tmp_path / "s.npz"
  np.savez(states, s=dataset.load(files["wedges_a"][1]).s[:20])
  base = ["correspond", "--workdir", run, "--source", "wedges_a", "--target", "wedges_b", "--in", states]
  for i, extra in enumerate([["--outliers", "report"], ["--outliers", "drop"],
                             ["--outliers", "report", "--outlier-calibration", "target"],
                             ["--outliers", "drop", "--outlier-calibration", "neighbour"]]):
    refused([*base, "--out", tmp_path / f"o{i}.npz", *extra], "reference.npz", key)
    assert not (tmp_path / f"o{i}.npz").exists()


def test_no_verb_writes_over_its_own_input(files, trained, tmp_path, refused):
  """Issue 54, class 7: `correspond --in a.npz --out a.npz --force` replaced its input with its
  output. Every verb's output is checked against its inputs (the same path, through a link, or
  a hard link), --force or not, and the input is left as it was."""
  states = tmp_path / "a.npz"
  np.savez(states, s=dataset.load(files["wedges_a"][1]).s[:5])
  link, hard = tmp_path / "link.npz", tmp_path / "hard.npz"
  link.symlink_to(states)
  os.link(states, hard)
  before = states.read_bytes()
  for out in (states, link, hard):
    refused(["correspond", "--workdir", trained, "--source", "wedges_a", "--target", "wedges_b", "--in", states,
             "--out", out, "--force"], f"--out {out}", "is the input --in")
    refused(["export", "--workdir", trained, "--data", f"wedges_a={states}", "--start", "wedges_a:0",
             "--steps", "3", "--out", out, "--force"], "is the input --data")
  test_file = files["wedges_b"][1]
  copy = tmp_path / "test_b.json"
  shutil.copy(test_file, copy)
  refused(["evaluate", "--workdir", trained, "--test", f"wedges_a={files['wedges_a'][1]}",
           "--test", f"wedges_b={copy}", "--out", copy, "--force"], "is the input --test")
  assert states.read_bytes() == before and copy.read_bytes() == pathlib.Path(test_file).read_bytes()


@pytest.mark.parametrize("field, value", [("activation", "tanh"), ("encoder_out", "none"), ("latent_dim", 3)])
def test_every_reader_checks_model_json_against_config_json(files, trained, tmp_path, refused, field, value):
  """Issue 54, class 5: with model.json's activation edited to tanh and its encoder output to
  none, correspond mapped through other functions with exit 0. Every verb that reads a run now
  checks model.json's spec against config.json's, as `train --resume` does."""
  run = _copy(trained, tmp_path)
  model = json.loads((run / "model.json").read_text())
  model["spec"][field] = value
  (run / "model.json").write_text(json.dumps(model))
  states = tmp_path / "a.npz"
  np.savez(states, s=dataset.load(files["wedges_a"][1]).s[:5])
  needles = ("model.json", field, "config.json")
  refused(["correspond", "--workdir", run, "--source", "wedges_a", "--target", "wedges_b", "--in", states,
           "--out", tmp_path / "c.npz"], *needles)
  refused(["export", "--workdir", run, "--data", f"wedges_a={states}", "--start", "wedges_a:0", "--steps", "3",
           "--out", tmp_path / "e.npz"], *needles)
  refused(["evaluate", "--workdir", run, *evaluate_args(files), "--out", tmp_path / "e.json"], *needles)
  assert not any((tmp_path / n).exists() for n in ("c.npz", "e.npz", "e.json"))


def test_arguments_that_are_not_utf8_are_refused_before_any_work(files, trained, tmp_path, refused, capsys):
  """Issue 54, class 4: `--workdir $'wd\\xff'` trained to its first checkpoint, then failed with a
  pybind11 cast message that advised freeing disk space. Such bytes reach Python as surrogates;
  every verb and the pipeline refuse them first, naming the flag, and create nothing."""
  bad = str(tmp_path) + "/wd\udcff"
  refused(["train", "--config", "wedges", "--workdir", bad, "--no-progress", *data_args(files), *TINY],
          "--workdir", "not valid UTF-8")
  states = tmp_path / "a.npz"
  np.savez(states, s=dataset.load(files["wedges_a"][1]).s[:5])
  refused(["correspond", "--workdir", trained, "--source", "wedges_a", "--target", "wedges_b", "--in", states,
           "--out", str(tmp_path) + "/c\udcff.npz"], "--out", "not valid UTF-8")
  refused(["export", "--workdir", trained, "--data", f"wedges_a={tmp_path}/s\udcff.npz", "--start", "wedges_a:0",
           "--steps", "3", "--out", tmp_path / "e.npz"], "--data", "not valid UTF-8")
  _pipeline_refused(capsys, ["wedges", "--workdir", bad, "--scale", "smoke"], "--workdir", "not valid UTF-8")
  assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz"]


def test_force_removes_only_the_tools_own_files_at_every_depth(files, tmp_path, refused, capsys):
  """Issue 54, class 2: the pipeline's manifest claimed data/, model/ and plots/ whole, so a
  user's pw/data/mine.npz, pw/model/notes.txt or pw/plots/my/k.txt vanished under --force, and
  `train --force` removed a user's checkpoints/NOTES.txt and a copied checkpoints/best_backup/.
  Each verb now judges every file at every depth: one it did not write is refused by name, and
  nothing is removed."""
  work = tmp_path / "pw"
  assert cli.main(["pipeline", "wedges", "--workdir", str(work), "--scale", "smoke"]) == 0
  for mine in ("data/mine.npz", "model/notes.txt", "plots/my/k.txt", "model/checkpoints/NOTES.txt"):
    (work / mine).parent.mkdir(parents=True, exist_ok=True)
    (work / mine).write_text("the user's")
    before = _snapshot(tmp_path)
    _pipeline_refused(capsys, ["wedges", "--workdir", work, "--scale", "smoke", "--force"], mine, "did not write")
    assert _snapshot(tmp_path) == before
    (work / mine).unlink()
  (work / "plots" / "my").rmdir()
  # train --force, on its own run directory: a note and a copied checkpoint beside orbax's
  run = tmp_path / "run"
  argv = ["train", "--config", "wedges", "--workdir", run, "--no-progress", *data_args(files), *TINY]
  assert cli.main([str(a) for a in argv]) == 0
  argv.append("--force")
  (run / "checkpoints" / "NOTES.txt").write_text("the user's")
  refused(argv, "checkpoints/NOTES.txt", "did not write")
  (run / "checkpoints" / "NOTES.txt").unlink()
  step = next(p for p in (run / "checkpoints").iterdir() if p.name.isdigit())
  shutil.copytree(step, run / "checkpoints" / "best_backup")
  refused(argv, "checkpoints/best_backup/", "did not write")
  assert (run / "checkpoints" / "best_backup").is_dir()
  shutil.rmtree(run / "checkpoints" / "best_backup")
  assert cli.main([str(a) for a in argv]) == 0
  capsys.readouterr()
  # What the tools wrote alone: --force starts over.
  assert cli.main(["pipeline", "wedges", "--workdir", str(work), "--scale", "smoke", "--force"]) == 0


def test_policy_train_force_claims_only_its_own_files(tmp_path):
  """Class 2 for `policy train --force`: its checkpoint's content and its files, at the top and
  in walk/ (the walking stage), are its own; a user's note anywhere among them is refused."""
  from l2cds_jax.cli import policy as policy_cli
  out = tmp_path / "p"
  shutil.copytree(paths.EXPERIMENTS_DIR / "policies" / "walker2d", out)
  (out / "train.log").unlink()  # the shipped policy's console log, kept by hand: not policy train's
  assert {p.name for p in writing.claim_dir(out, True, policy_cli._ours, "policy train")} == {p.name for p in out.iterdir()}
  for mine in ("walk/notes.txt", "checkpoint_backup/x", "walk/walk/config.json"):
    (out / mine).parent.mkdir(parents=True, exist_ok=True)
    (out / mine).write_text("the user's")
    with pytest.raises(UserError, match=mine):
      writing.claim_dir(out, True, policy_cli._ours, "policy train")
    (out / mine).unlink()
