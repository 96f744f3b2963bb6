"""Batched collection: schema, determinism, no cross-reset pairs, vmap == a lone episode,
and bad input refused with one clear line and exit code 2."""

import dataclasses
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from l2cds_jax import cli, systems
from l2cds_jax.errors import UserError
from l2cds_jax.systems.wedges import Wedges
from l2cds_jax.data import collect, dataset, protocol

SMALL = dict(episodes=5, horizon=30, burn_in=7, push_every=11)


def small_dataset(name="pendulum", seed=0, **kw):
  system = systems.get(name)
  plan = protocol.Protocol(seed=seed, **{**SMALL, **kw})
  return collect.collect(system, system.controller, plan, chunk=2, progress=False)


def test_same_seed_same_data_other_seed_differs():
  a, b, c = small_dataset(seed=1), small_dataset(seed=1), small_dataset(seed=2)
  np.testing.assert_array_equal(a.s, b.s)
  np.testing.assert_array_equal(a.s_next, b.s_next)
  assert not np.allclose(a.s, c.s)


def test_chunking_does_not_change_the_data():
  # The chunk loop does not depend on the system: the wedges compile in a second, where every
  # other chunk size of the pendulum would cost a program of its own.
  system = systems.get("wedges_a")
  plan = protocol.Protocol(seed=4, **SMALL)
  # chunks of 2 do not divide the 5 episodes; one chunk padded past them (pad=True) must leave
  # the padding out
  a = collect.collect(system, system.controller, plan, chunk=2, progress=False)
  c = collect.collect(system, system.controller, plan, chunk=3 * plan.episodes, pad=True, progress=False)
  np.testing.assert_array_equal(a.s, c.s)
  np.testing.assert_array_equal(a.episode, c.episode)


def test_no_pair_spans_a_reset_and_layout():
  data = small_dataset()
  h = SMALL["horizon"]
  assert len(data) == SMALL["episodes"] * h
  np.testing.assert_array_equal(data.episode, np.repeat(np.arange(SMALL["episodes"]), h))
  same = data.episode[1:] == data.episode[:-1]
  # Within an episode, each pair continues the previous one, except where a push changed the
  # velocity in between (at t % push_every == 0); across episodes, it never does.
  t_next = SMALL["burn_in"] + np.tile(np.arange(h), SMALL["episodes"])[1:]
  smooth = same & (t_next % SMALL["push_every"] != 0)
  np.testing.assert_array_equal(data.s_next[:-1][smooth], data.s[1:][smooth])
  pushed = same & ~smooth
  assert pushed.sum() > 0 and np.all(data.s_next[:-1][pushed][:, 0] == data.s[1:][pushed][:, 0])
  assert not np.any(np.all(data.s_next[:-1][~same] == data.s[1:][~same], axis=1))
  np.testing.assert_array_equal(data.phase[1:][same], (data.phase[:-1][same] + 1) % 20)


@pytest.mark.parametrize("name, small, atol", [
    ("pendulum", SMALL, 1e-5),
    # A walker with contacts, noise and a push at t = 1. Batched and lone programs are fused
    # differently by XLA, so they agree to float precision (~1e-6), and a biped's contact and
    # joint-limit events amplify that chaotically within a few steps (measured: up to 2e-4 after two
    # steps, 0.5 after three, both programs physically valid): compare two steps only. Its
    # two MJX programs take a minute to compile on a CPU (`make test-slow`); the pendulum runs
    # the same collection code in the fast suite.
    pytest.param("walker2d", dict(episodes=2, horizon=2, burn_in=0, push_every=1), 1e-3,
                 marks=pytest.mark.slow),
])
def test_vmapped_episodes_equal_each_episode_alone(name, small, atol):
  system = systems.get(name)
  plan = protocol.Protocol(seed=9, **small).resolved(system)
  data = collect.collect(system, system.controller, plan, chunk=2, progress=False)
  lone = jax.jit(lambda k: collect.episode(  # compiled once for every episode checked
      system, system.controller, k, burn_in=plan.burn_in, horizon=plan.horizon,
      action_noise=plan.action_noise, push_every=plan.push_every,
      push_scale=plan.push_scale))
  for e in sorted({0, plan.episodes // 2, plan.episodes - 1}):
    key = jax.random.fold_in(jax.random.PRNGKey(plan.seed), e)
    s, s_next, _, _, ok = lone(key)
    rows = data.episode == e
    assert bool(ok)
    np.testing.assert_allclose(data.s[rows], np.asarray(s), rtol=1e-5, atol=atol)
    np.testing.assert_allclose(data.s_next[rows], np.asarray(s_next), rtol=1e-5, atol=atol)


def test_pushes_change_the_pushed_velocity():
  # Pushes of scale 0, not push_every 0: the two collections then share one compiled program.
  quiet = small_dataset(push_scale=0.0, action_noise=0.0)
  pushed = small_dataset(action_noise=0.0)
  diff = np.abs(quiet.s - pushed.s).max(axis=1)
  assert diff[: 11 - SMALL["burn_in"]].max() == 0.0  # identical before the first push (t = 11)
  assert diff.max() > 0.1


def test_cli_writes_the_schema(tmp_path, capsys):
  out = tmp_path / "w.npz"
  rc = cli.main(["collect", "--system", "wedges_a", "--episodes", "3", "--horizon", "4",
                 "--burn-in", "2", "--seed", "5", "--out", str(out)])
  assert rc == 0
  with np.load(out) as z:
    assert sorted(z.files) == sorted(dataset.KEYS)
    assert z["s"].dtype == np.float32 and z["s"].shape == (12, 2)
    assert z["s_next"].dtype == np.float32 and z["s_next"].shape == (12, 2)
    assert z["phase"].shape == (12,) and z["phase"].min() >= 0 and z["phase"].max() < 20
    assert z["episode"].shape == (12,)
    assert list(z["state_names"]) == ["x", "y"]
    meta = json.loads(str(z["meta"]))
  for key in ("system", "dt", "cycle_steps", "seed", "episodes", "horizon", "burn_in",
              "action_noise", "push_every", "push_scale", "version"):
    assert key in meta
  assert meta["system"] == "wedges_a" and meta["seed"] == 5 and meta["burn_in"] == 2
  assert dataset.load(out).s.shape == (12, 2)


@pytest.mark.parametrize("args, message", [
    (["--system", "nope"], "unknown system 'nope'"),
    (["--system", "pendulum", "--episodes", "0"], "--episodes: must be at least 1"),
    (["--system", "pendulum", "--horizon", "-3"], "--horizon: must be at least 1"),
    (["--system", "pendulum", "--action-noise", "-1"], "--action-noise must be"),
])
def test_cli_refuses_bad_input(tmp_path, capsys, args, message):
  out = tmp_path / "x.npz"
  try:
    rc = cli.main(["collect", *args, "--out", str(out)])
  except SystemExit as e:  # an integer flag out of range is a usage error
    rc = e.code
  err = capsys.readouterr().err
  assert rc == 2
  assert message in err and err.count("\n") == 1
  assert list(tmp_path.iterdir()) == []


def test_load_refuses_a_phase_out_of_range(tmp_path):
  data = small_dataset()
  bad = dataset.Dataset(s=data.s, s_next=data.s_next, phase=data.phase + 20,
                        episode=data.episode, state_names=data.state_names, meta=data.meta)
  dataset.save(tmp_path / "bad.npz", bad)
  with pytest.raises(UserError, match=r"key 'phase' must lie in \[0, 20\)"):
    dataset.load(tmp_path / "bad.npz")
  # A system of another cycle (meta cycle_steps) counts its phase in that cycle.
  slow = dataset.Dataset(s=data.s, s_next=data.s_next, phase=(data.phase + 20) % 25,
                         episode=data.episode, state_names=data.state_names,
                         meta={**data.meta, "cycle_steps": 25})
  dataset.save(tmp_path / "slow.npz", slow)
  assert dataset.load(tmp_path / "slow.npz").phase.max() >= 20


def test_load_named_is_the_one_path_for_state_files(tmp_path):
  a, b = small_dataset("wedges_a"), small_dataset("wedges_b", seed=1)
  dataset.save(tmp_path / "a.npz", a)
  dataset.save(tmp_path / "b.npz", b)
  np.savez(tmp_path / "bare.npz", s=a.s[:3])
  dims = {"wedges_a": 2, "wedges_b": 2}
  files = {"wedges_b": tmp_path / "b.npz", "wedges_a": tmp_path / "a.npz"}
  got = dataset.load_named(files, dims, "--data")
  assert list(got) == ["wedges_b", "wedges_a"]  # in the order given
  np.testing.assert_array_equal(got["wedges_a"].s_next, a.s_next)
  np.testing.assert_array_equal(dataset.load_named(files, dims, "--test", states=True)["wedges_b"], b.s)
  with pytest.raises(UserError, match=r"^--test: no test data for system\(s\) wedges_b$"):
    dataset.load_named({"wedges_a": files["wedges_a"]}, dims, "--test", what="test data")
  with pytest.raises(UserError, match=r"^--data: system 'pendulum' is not in this model's systems \(wedges_a, wedges_b\)"):
    dataset.load_named({**files, "pendulum": files["wedges_a"]}, dims, "--data")
  with pytest.raises(UserError, match=r"b.npz: holds system 'wedges_b', given as 'wedges_a'"):
    dataset.load_named({"wedges_a": files["wedges_b"]}, dims, "--data", require_all=False)
  # a bare file of states only where the caller maps states (correspond, export)
  bare = {"wedges_a": tmp_path / "bare.npz"}
  np.testing.assert_array_equal(
      dataset.load_named(bare, dims, "--in", require_all=False, min_rows=1, states=True, bare=True)["wedges_a"],
      a.s[:3])
  with pytest.raises(UserError, match="bare.npz: missing key"):
    dataset.load_named(bare, dims, "--data", require_all=False, states=True)
  with pytest.raises(UserError, match=r"bare.npz: key 's' must have shape \(N >= 1, 3\), got \(3, 2\)"):
    dataset.load_named(bare, {"wedges_a": 3}, "--in", min_rows=1, states=True, bare=True)
  # with successors: (s, s_next), s_next None where a bare file holds none, checked where it does
  both = dict(states=True, bare=True, require_all=False, min_rows=1, successors=True)
  s, s_next = dataset.load_named({"wedges_a": files["wedges_a"]}, dims, "--in", **both)["wedges_a"]
  np.testing.assert_array_equal(s_next, a.s_next)
  assert dataset.load_named(bare, dims, "--in", **both)["wedges_a"][1] is None
  np.savez(tmp_path / "pairs.npz", s=a.s[:3], s_next=a.s_next[:3])
  np.testing.assert_array_equal(dataset.load_named({"wedges_a": tmp_path / "pairs.npz"}, dims, "--in", **both)
                                ["wedges_a"][1], a.s_next[:3])
  np.savez(tmp_path / "odd.npz", s=a.s[:3], s_next=a.s_next[:2])
  with pytest.raises(UserError, match=r"odd.npz: key 's_next' must hold real numbers of the shape of 's'"):
    dataset.load_named({"wedges_a": tmp_path / "odd.npz"}, dims, "--in", **both)


def test_cli_refuses_to_overwrite(tmp_path, capsys):
  out = tmp_path / "x.npz"
  out.write_bytes(b"precious")
  rc = cli.main(["collect", "--system", "wedges_a", "--out", str(out)])
  err = capsys.readouterr().err
  assert rc == 2 and "exists; pass --force" in err and err.count("\n") == 1
  assert out.read_bytes() == b"precious"


def test_cli_usage_error_is_one_line(capsys):
  with pytest.raises(SystemExit) as e:
    cli.main(["collect", "--system", "pendulum"])  # no --out
  assert e.value.code == 2
  assert capsys.readouterr().err.count("\n") == 1


@pytest.mark.parametrize("xml, message", [
    (None, "MJCF file not found"),
    ("<mujoco><worldbody><body></mujoco>", "malformed MJCF"),
])
def test_cli_refuses_missing_or_malformed_xml(tmp_path, xml, message):
  xml_dir = tmp_path / "xml"
  xml_dir.mkdir()
  if xml is not None:
    (xml_dir / "pendulum.xml").write_text(xml)
  out = tmp_path / "p.npz"
  env = {**os.environ, "L2CDS_XML_DIR": str(xml_dir)}
  proc = subprocess.run([sys.executable, "-m", "l2cds_jax.cli", "collect", "--system", "pendulum",
                         "--episodes", "1", "--horizon", "2", "--out", str(out)],
                        env=env, capture_output=True, text=True, timeout=120)
  assert proc.returncode == 2, proc.stderr
  lines = proc.stderr.strip().splitlines()
  assert len(lines) == 1 and message in lines[0]
  assert not out.exists()


def test_diverged_episodes_are_dropped_whole(capsys):
  system = systems.get("wedges_a")
  plan = protocol.Protocol(episodes=12, horizon=5, burn_in=0, push_every=0, seed=3)
  clean = collect.collect(system, system.controller, plan, chunk=4, progress=False)
  start_x = clean.s.reshape(12, 5, 2)[:, 0, 0]
  # A policy that blows up every episode starting right of x = 0.8.
  nan_right = lambda state: jax.numpy.where(state.s[0] > 0.8, jax.numpy.nan, 0.0) * jax.numpy.ones(2)
  data = collect.collect(system, nan_right, plan, chunk=4, progress=False)
  expected = [int(e) for e in np.flatnonzero(start_x > 0.8)]
  assert 0 < len(expected) < 12
  assert data.meta["dropped_episodes"] == expected
  assert np.isfinite(data.s).all() and np.isfinite(data.s_next).all()
  assert sorted(set(data.episode)) == sorted(set(range(12)) - set(expected))
  assert "dropped" in capsys.readouterr().err


class Sinking(Wedges):
  """Wedge points that 'fall' once they come within 0.3 of the origin (every start does, after
  5 to 16 steps): a system whose falls are known in advance."""

  def __init__(self):
    super().__init__(mirrored=False)

  def fallen(self, state):
    return jax.numpy.linalg.norm(state.s) < 0.3


def test_a_fall_resets_the_episode_and_no_fallen_state_is_recorded():
  system = Sinking()
  plan = protocol.Protocol(episodes=6, horizon=12, burn_in=2, push_every=0, seed=1)
  data = collect.collect(system, system.controller, plan, chunk=3, progress=False)
  assert len(data) == 6 * 12 and data.meta["dropped_episodes"] == []
  radius = np.linalg.norm(data.s_next, axis=1)
  assert radius.min() >= 0.3  # no fallen state, in s_next nor (hence) in s
  # Rows continue each other except where a fall restarted the episode: there the next row is
  # a fresh start (radius 0.5-1.5 after two burn-in steps of x0.9), never the fallen state.
  same = data.episode[1:] == data.episode[:-1]
  cont = np.all(data.s_next[:-1] == data.s[1:], axis=1)
  restarts = same & ~cont
  assert restarts.sum() == data.meta["fall_resets"] > 0
  assert data.meta["fallen_episodes"] == 6  # every start sinks within 16 steps
  np.testing.assert_array_less(0.5 * 0.81 - 1e-6, np.linalg.norm(data.s[1:][restarts], axis=1))
  # Recording through falls keeps the fallen states.
  through = collect.collect(system, system.controller,
                            dataclasses.replace(plan, reset_on_fall=False), chunk=3, progress=False)
  assert np.linalg.norm(through.s_next, axis=1).min() < 0.3 and through.meta["fall_resets"] == 0


def test_an_episode_that_keeps_falling_is_dropped(capsys):
  system = Sinking()
  # Two stretches of 3 to 14 recorded steps each: some episodes fill 15 rows, some do not.
  plan = protocol.Protocol(episodes=8, horizon=15, burn_in=2, push_every=0, seed=1, max_resets=1)
  data = collect.collect(system, system.controller, plan, chunk=4, progress=False)
  dropped = data.meta["dropped_episodes"]
  assert 0 < len(dropped) < 8 and len(data) == 15 * (8 - len(dropped))
  assert not set(dropped) & set(data.episode.tolist())
  assert "fell more than 1 times" in capsys.readouterr().err
  with pytest.raises(UserError, match="every episode of wedges_a was dropped"):
    collect.collect(system, system.controller, dataclasses.replace(plan, horizon=40), progress=False)


def test_scalar_noise_moves_every_joint_alike():
  system = systems.get("wedges_a")  # s_next = 0.9 R s + action: the noise is readable
  base = dict(episodes=2, horizon=5, burn_in=0, push_every=0, action_noise=0.1, seed=2)
  c, sn = np.cos(0.1), np.sin(0.1)
  rot = np.array([[c, -sn], [sn, c]])
  for shape, alike in (("scalar", True), ("joint", False)):
    data = collect.collect(system, system.controller, protocol.Protocol(noise_shape=shape, **base),
                           chunk=2, progress=False)
    noise = data.s_next - 0.9 * data.s @ rot.T
    assert np.abs(noise).max() > 1e-3
    assert np.allclose(noise[:, 0], noise[:, 1], atol=1e-5) == alike
  with pytest.raises(UserError, match="noise_shape must be one of"):  # the CLI's says --noise-shape
    protocol.Protocol(noise_shape="one").resolved(system)
