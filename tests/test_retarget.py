"""`l2cds retarget` and reference cycle files: the file format's round trip and refusals, the
retargeting's refusals (a path that does not close, one too far from symmetric, one that leaves
the joint ranges), the trainer's setup rebuilt from a file, and a tiny transfer end to end:
the shipped model's walker -> ostrich cycle, a few PPO iterations on it, an evaluation."""

import dataclasses
import hashlib
import json
import re

import numpy as np
import pytest

from l2cds_jax import systems
from l2cds_jax.core import retarget
from l2cds_jax.errors import UserError
from l2cds_jax.io import paths
from l2cds_jax.systems import biped, gaits, reference
from l2cds_jax.systems.base import CYCLE_STEPS

MODEL = paths.EXPERIMENTS_DIR / "models" / "walker_ostrich"
# A few PPO iterations of the shipped config, one stage, tiny networks (about 30 s on 2 cores).
TINY_PPO = ["--config.walk_timesteps=0", "--config.num_timesteps=400", "--config.num_envs=8",
            "--config.batch_size=8", "--config.num_minibatches=2", "--config.unroll_length=5",
            "--config.num_evals=1", "--config.num_eval_envs=8", "--config.episode_length=20",
            "--config.num_updates_per_batch=1", "--config.policy_hidden=(8,)", "--config.value_hidden=(8,)"]


def _model(name):
  return reference.model_of(name)


def _states(gait):
  """A biped's state vectors (qpos[1:], qvel) of a gait's phases."""
  return np.concatenate([gait.qpos[:, 1:], gait.qvel], axis=1).astype(np.float32)


def _write(path, **changes):
  """The walker's built reference as a file, with `changes` to its arrays (None: key left out)."""
  gait = gaits.shipped_reference("walker2d")
  reference.save(path, gait, "walker2d")
  with np.load(path) as z:
    arrays = dict(z)
  for k, v in changes.items():
    if v is None:
      arrays.pop(k)
    else:
      arrays[k] = v
  with open(path, "wb") as f:
    np.savez(f, **arrays)
  return path


@pytest.mark.parametrize("name", ["walker2d", "ostrich2d"])
def test_a_built_gait_written_and_read_back_gives_the_trainers_setup(tmp_path, name):
  model, gait = _model(name), gaits.shipped_reference(name)
  table, act = np.asarray(systems.get(name).ref_ctrl), np.asarray(systems.get(name).ref_act)
  reference.save(tmp_path / "g.npz", gait, name, meta={"note": "built"})
  back = reference.load(tmp_path / "g.npz", name, model)
  for field in ("qpos", "qvel", "planted", "fine_qpos", "fine_qvel"):
    np.testing.assert_array_equal(getattr(back, field), getattr(gait, field))
  assert back.advance == gait.advance and back.joint_names == gait.joint_names
  got_table, got_act = biped.feedforward(model, back)
  np.testing.assert_allclose(got_table, table, atol=1e-6)
  np.testing.assert_allclose(got_act, act, atol=1e-6)
  # Without its fine grid the file's 20 phases are interpolated (a periodic spline): the
  # feedforward learnt on it stays within a few hundredths of a radian of the built one's.
  bare = dataclasses.replace(gait, fine_qpos=np.zeros((0, 0)), fine_qvel=np.zeros((0, 0)))
  reference.save(tmp_path / "bare.npz", bare, name)
  with np.load(tmp_path / "bare.npz") as z:
    assert "fine_qpos" not in z.files
  interpolated = reference.load(tmp_path / "bare.npz", name, model)
  assert interpolated.fine_qpos.shape == gait.fine_qpos.shape
  np.testing.assert_allclose(interpolated.fine_qpos, gait.fine_qpos, atol=0.02)
  got_table, _ = biped.feedforward(model, interpolated)
  assert np.sqrt(np.mean((got_table - table) ** 2)) < 0.02 and np.abs(got_table - table).max() < 0.06


@pytest.mark.parametrize("changes, needle", [
    ({"qpos": None}, "missing key(s) qpos"),
    ({"schema": np.asarray(2)}, "key 'schema' is 2"),
    ({"system": np.asarray("ostrich2d")}, "key 'system' is 'ostrich2d'"),
    ({"joint_names": np.asarray(["a"] * 9)}, "key 'joint_names'"),
    ({"qpos": np.zeros((19, 9))}, "key 'qpos' must have shape (20, 9), got (19, 9)"),
    ({"qvel": np.full((20, 9), np.nan)}, "key 'qvel' holds 180 non-finite"),
    ({"advance": np.asarray(-1.0)}, "key 'advance' is -1"),
    ({"planted": np.zeros((20, 2))}, "key 'planted' must be bool"),
    ({"foot_body": np.asarray("shin_r")}, "key 'foot_body' is 'shin_r'"),
    ({"fine_qvel": None}, "key 'fine_qpos' without its partner"),
    ({"meta": np.asarray("{oops")}, "key 'meta' is not a JSON string"),
])
def test_a_reference_file_is_refused_naming_the_key(tmp_path, changes, needle):
  path = _write(tmp_path / "g.npz", **changes)
  with pytest.raises(UserError, match="^" + re.escape(str(path))) as e:
    reference.load(path, "walker2d")
  assert needle in str(e.value), str(e.value)


def test_a_reference_file_that_is_not_mirrored_or_leaves_the_ranges_is_refused(tmp_path):
  gait = gaits.shipped_reference("walker2d")
  qpos = gait.qpos.copy()
  qpos[12, 4] += 0.1  # shin_r at phase 12: no longer the mirror of shin_l at phase 2
  path = _write(tmp_path / "a.npz", qpos=qpos, fine_qpos=None, fine_qvel=None)
  with pytest.raises(UserError, match=r"phase 12 is not the mirror of phase 2: q_shin_r differs by 0\.1"):
    reference.load(path, "walker2d")
  qpos = gait.qpos.copy()
  qpos[3, 5] = qpos[13, 8] = 1.0  # foot_r (and its mirror): the range is [-0.785, 0.785]
  path = _write(tmp_path / "b.npz", qpos=qpos, fine_qpos=None, fine_qvel=None)
  with pytest.raises(UserError, match=r"leaves the range of foot_r by 0\.215 rad at phase 3"):
    reference.load(path, "walker2d")
  for bad, needle in ((tmp_path / "none.npz", "no such reference cycle file"),
                      (tmp_path, "a directory"),
                      (tmp_path / "c.npz", "not a readable npz file")):
    if bad.name == "c.npz":
      bad.write_text("not a zip")
    with pytest.raises(UserError, match=needle):
      reference.load(bad, "walker2d")
  with pytest.raises(UserError, match="for a biped"):
    reference.load(tmp_path / "a.npz", "pendulum")


def _walker_cycle():
  return _states(gaits.shipped_reference("walker2d")).astype(np.float64)


def test_fold_refuses_a_path_that_does_not_close():
  names = systems.get("walker2d").state_names
  cycle = _walker_cycle()
  rng = np.random.default_rng(0)
  # Two noisy cycles (noise of opposite signs) fold back onto the cycle.
  noise = 0.01 * rng.normal(size=cycle.shape)
  states = np.concatenate([cycle + noise, cycle - noise])
  phase = np.tile(np.arange(CYCLE_STEPS), 2)
  folded, figures = retarget.fold(states, phase, names, "x")
  np.testing.assert_allclose(folded, cycle, atol=1e-9)
  assert figures["dispersion"] < 0.1 and figures["states_per_phase"] == 2
  with pytest.raises(UserError, match=r"does not close into one cycle: at the same phase the states spread"):
    retarget.fold(states, rng.permutation(phase), names, "x")  # phases that say nothing of the motion
  drift = cycle + np.linspace(0, 1.5, CYCLE_STEPS)[:, None]  # a path that goes somewhere else
  with pytest.raises(UserError, match=r"does not close: its step from phase 19 to 0 is 1\.\d+ rad, \d+\.\dx"):
    retarget.fold(drift, np.arange(CYCLE_STEPS), names, "x")
  with pytest.raises(UserError, match="no gait to retarget"):
    retarget.fold(np.tile(cycle[:1], (CYCLE_STEPS, 1)), np.arange(CYCLE_STEPS), names, "x")
  with pytest.raises(UserError, match="no state at phase 7"):
    retarget.fold(cycle[np.arange(20) != 7], np.delete(np.arange(20), 7), names, "x")


def test_reference_cycle_symmetrizes_sets_on_the_floor_and_refuses_the_ranges_and_a_limp():
  model, names = _model("walker2d"), systems.get("walker2d").state_names
  built = gaits.shipped_reference("walker2d")
  cycle = _walker_cycle()
  cycle[:, 0] += 0.03  # 3 cm too high: set back on the floor
  joints = retarget.joint_columns(names)
  cycle[10:, joints] += 0.05  # a little off its mirror
  gait, report = retarget.reference_cycle("walker2d", model, cycle, names)
  gap, _, _ = reference.mirror_gap(gait.qpos, gait.qvel, gait.joint_names, gait.advance)
  assert gap < 1e-4 and report["symmetrized"]["max_rad"] < 0.2
  assert report["floor_shift_m"]["max"] > 0.02
  assert np.abs(reference.feet_heights(model, "walker2d", gait.qpos).min(axis=1)).max() < 1e-6
  assert report["root_speed"] == pytest.approx(1.0, abs=0.01) and gait.advance == pytest.approx(1.0, abs=0.01)
  # What a reference of the built cycle's own poses gives back: its poses, its planted feet.
  again, _ = retarget.reference_cycle("walker2d", model, _walker_cycle(), names)
  np.testing.assert_allclose(again.qpos[:, 1:], built.qpos[:, 1:], atol=1e-5)
  assert (again.planted == built.planted).mean() >= 0.9
  limp = _walker_cycle()
  limp[:, names.index("q_shin_l")] -= 1.2  # the left knee bent 1.2 rad more all along
  with pytest.raises(UserError, match=r"too far from symmetric: .* moves shin_\w by 0\.6\d* rad"):
    retarget.reference_cycle("walker2d", model, limp, names)
  out = _walker_cycle()
  out[:, names.index("q_foot_r")] += 1.0
  out[:, names.index("q_foot_l")] += 1.0
  with pytest.raises(UserError, match=r"leaves the range of foot_\w by 0\.\d+ rad at phase \d+"):
    retarget.reference_cycle("walker2d", model, out, names)


def test_retarget_refuses_its_command_line(tmp_path, refused):
  base = ["retarget", "--workdir", MODEL, "--no-progress"]
  example = MODEL / "example_walker2d.npz"
  refused([*base, "--target", "ostrich2d", "--out", tmp_path / "g.npz"], "--rollout")
  refused([*base, "--target", "ostrich2d", "--rollout", "--source", "walker2d", "--in", example,
           "--out", tmp_path / "g.npz"], "takes no --source")
  refused([*base, "--target", "ostrich2d", "--source", "pendulum", "--in", example, "--out", tmp_path / "g.npz"],
          "--source 'pendulum': not in this run")
  refused([*base, "--target", "ostrich2d", "--source", "walker2d", "--in", example, "--out", tmp_path / "g.npz"],
          "no key 'phase'")
  bad = tmp_path / "bad.npz"
  np.savez(bad, s=np.load(example)["s"], phase=np.full(20, 20))
  refused([*base, "--target", "ostrich2d", "--source", "walker2d", "--in", bad, "--out", tmp_path / "g.npz"],
          "key 'phase' must lie in [0, 20)")
  refused([*base, "--target", "ostrich2d", "--rollout", "--out", tmp_path / "g.txt"], "--out", ".npz")
  assert not (tmp_path / "g.npz").exists()


def test_a_tiny_transfer_end_to_end(tmp_path, run_cli, refused):
  """walker2d -> ostrich2d through the shipped model (the walker's built cycle as the source
  states), a few PPO iterations on the retargeted cycle, an evaluation on it; a policy and a
  reference that do not belong together are refused."""
  states = tmp_path / "walker.npz"
  np.savez(states, s=_states(gaits.shipped_reference("walker2d")), phase=np.arange(CYCLE_STEPS))
  gait = tmp_path / "gait.npz"
  rc, out, err = run_cli(["retarget", "--workdir", MODEL, "--target", "ostrich2d", "--source", "walker2d",
                          "--in", states, "--out", gait, "--no-progress"])
  assert rc == 0, err
  meta = json.loads(out)
  assert meta["mode"] == "states" and meta["source"] == "walker2d" and 0.5 < meta["root_speed"] < 1.5
  loaded = reference.load(gait, "ostrich2d")
  assert loaded.qpos.shape == (CYCLE_STEPS, 11) and loaded.fine_qpos.shape == (CYCLE_STEPS * gaits.FINE, 11)
  refused(["retarget", "--workdir", MODEL, "--target", "ostrich2d", "--rollout", "--out", gait, "--no-progress"],
          "exists", "--force")
  policy = tmp_path / "policy"
  rc, _, err = run_cli(["policy", "train", "--system", "ostrich2d", "--reference", gait, "--out", policy,
                        "--no-progress", *TINY_PPO])
  assert rc == 0, err
  sha = hashlib.sha256(gait.read_bytes()).hexdigest()
  assert json.loads((policy / "config.json").read_text())["reference_sha256"] == sha
  assert (policy / reference.POLICY_COPY).read_bytes() == gait.read_bytes()
  # Evaluated on the reference it was trained on: its own copy, found without --reference.
  result = tmp_path / "eval.json"
  rc, out, err = run_cli(["policy", "evaluate", "--system", "ostrich2d", "--policy", policy, "--episodes", "1",
                          "--steps", "81", "--push-every", "0", "--json", result, "--no-progress"])
  assert rc == 0, err
  evaluation = json.loads(result.read_text())
  assert evaluation["reference"] == paths.display(policy / reference.POLICY_COPY)
  assert 0.0 <= evaluation["fall_rate"] <= 1.0
  # Another reference (the same cycle, another file) and the shipped policy on this one: refused.
  other = tmp_path / "other.npz"
  reference.save(other, loaded, "ostrich2d", meta={"note": "another file"})
  refused(["policy", "evaluate", "--system", "ostrich2d", "--policy", policy, "--reference", other,
           "--no-progress"], "was trained on reference", "not on reference")
  refused(["collect", "--system", "ostrich2d", "--reference", gait, "--episodes", "1", "--out", tmp_path / "d.npz",
           "--no-progress"], "trained on ostrich2d's built reference")
  refused(["policy", "train", "--system", "ostrich2d", "--reference", tmp_path / "none.npz", "--out",
           tmp_path / "p2", "--no-progress"], "no such reference cycle file")
  refused(["policy", "train", "--system", "walker2d", "--reference", gait, "--out", tmp_path / "p3",
           "--no-progress"], "key 'system' is 'ostrich2d'")
