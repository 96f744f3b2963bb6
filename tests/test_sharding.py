"""Sharding changes speed, not answers: members split over 2 forced host devices, a lone run's
batch split over them, and a 2-process run on localhost (gloo) all end where one device ends."""

import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import core_helpers
from l2cds_jax.runtime import hosts, sharding
from l2cds_jax.core import rundir, train

WORKER = pathlib.Path(__file__).with_name("sharding_worker.py")


def _result(stdout):
  lines = [l for l in stdout.splitlines() if l.startswith("RESULT ")]
  assert lines, stdout[-3000:]
  return json.loads(lines[-1][len("RESULT "):])


def _env(**extra):
  env = dict(os.environ)
  env.pop("XLA_FLAGS", None)
  env.update(extra)
  return env


def test_mesh_uses_every_device_members_first():
  devices = [object() for _ in range(4)]
  shape = lambda m, b: dict(sharding.mesh_for(m, b, devices).shape)
  assert shape(30, 256) == {"members": 2, "data": 2}
  assert shape(4, 256) == {"members": 4, "data": 1}
  assert shape(1, 256) == {"members": 1, "data": 4}
  assert shape(1, 6) == {"members": 1, "data": 3}  # the data axis divides the batch
  assert shape(3, 7) == {"members": 1, "data": 1}


# Slow, as the two-process test below: the same worker over 2 forced host devices.
@pytest.mark.slow
def test_two_forced_devices_equal_one(tmp_path):
  proc = subprocess.run([sys.executable, str(WORKER), str(tmp_path)], capture_output=True, text=True,
                        env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=2"), timeout=600)
  assert proc.returncode == 0, proc.stderr[-3000:]
  r = _result(proc.stdout)
  assert r["devices"] == 2
  assert r["members_runtime"]["mesh"] == {"members": 2, "data": 1}
  assert r["lone_runtime"]["mesh"] == {"members": 1, "data": 2}
  assert r["members_max_rel_diff"] < 1e-5 and r["lone_max_rel_diff"] < 1e-5, r


def _free_port():
  with socket.socket() as s:
    s.bind(("localhost", 0))
    return s.getsockname()[1]


# Slow: two processes each import jax and compile four programs (47 s on 2 cores); the fast
# suite keeps the mesh layout (test_mesh_uses_every_device_members_first) and
# test_train's members-equal-lone-runs check.
@pytest.mark.slow
def test_two_processes_equal_one_process(tmp_path):
  port = _free_port()
  procs = [subprocess.Popen([sys.executable, str(WORKER), str(tmp_path), "--coordinator", f"localhost:{port}",
                             "--num-processes", "2", "--process-id", str(i)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
           for i in range(2)]
  outs = [p.communicate(timeout=600) for p in procs]
  for p, (_, err) in zip(procs, outs):
    assert p.returncode == 0, err[-3000:]
  r = _result(outs[0][0])
  assert r["processes"] == 2 and r["lone_runtime"]["processes"] == 2
  assert r["lone_runtime"]["mesh"] == {"members": 1, "data": 2}
  assert "RESULT" not in outs[1][0]  # only process 0 reports (and writes)
  data = {n: core_helpers.wedges_dataset(n, seed=i) for i, n in enumerate(("wedges_a", "wedges_b"))}
  for name, members in (("members", [dict(name=f"s{s}", seed=s) for s in range(4)]), ("lone", [])):
    config = core_helpers.tiny_config(steps=20, batch_size=64)
    config.members = members
    train.train(config, tmp_path / f"{name}_ref", data, progress=False)
    ref = jax.tree_util.tree_leaves(rundir.load_run(tmp_path / f"{name}_ref").params)
    got = jax.tree_util.tree_leaves(rundir.load_run(tmp_path / f"{name}_all").params)
    for a, b in zip(got, ref):
      np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def test_initialize_checks_its_arguments():
  from l2cds_jax.errors import UserError
  with pytest.raises(UserError, match="go together"):
    hosts.initialize("localhost:1", None, 0)
  with pytest.raises(UserError, match=r"process_id 5: must lie in \[0, num_processes=2\)"):
    hosts.initialize("localhost:1", 2, 5)
  # the CLI's check names its flags; the library's, its parameters
  import argparse
  from l2cds_jax.cli import args as cli_args
  with pytest.raises(UserError, match=r"--process-id 5: must lie in \[0, --num-processes=2\)"):
    cli_args.join_processes(argparse.Namespace(coordinator="localhost:1", num_processes=2, process_id=5))


@pytest.mark.slow
def test_two_process_cli_training_exits_0_in_both(tmp_path):
  """`l2cds train` over two localhost processes (the wedges experiment's model, 300 steps): both
  leave the coordination service in order (hosts.finish) and exit 0. Before, both aborted
  (exit 134): process 0 gathered the final step alone after process 1 had left. About a minute."""
  files = core_helpers.write_wedges(tmp_path)
  port = _free_port()
  argv = [sys.executable, "-m", "l2cds_jax.cli", "train", "--config", "wedges", "--workdir", str(tmp_path / "w"),
          "--no-progress", *map(str, core_helpers.data_args(files)), "--config.train.steps=300",
          "--config.train.checkpoint_every=100", "--coordinator", f"localhost:{port}", "--num-processes", "2"]
  procs = [subprocess.Popen([*argv, "--process-id", str(i)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=_env()) for i in range(2)]
  outs = [p.communicate(timeout=600) for p in procs]
  for p, (_, err) in zip(procs, outs):
    assert p.returncode == 0 and "DEADLINE_EXCEEDED" not in err, err[-3000:]
  assert rundir.load_run(tmp_path / "w").step == 300


@pytest.mark.slow
def test_a_process_waiting_for_a_missing_peer_honours_sigterm(tmp_path):
  """`l2cds collect` told to join two processes, the other never started: jax's rendezvous
  blocks in C++, yet SIGTERM ends it within seconds with one line and exit 143 (before, it was
  ignored for 5 minutes and the wait ended in an abort)."""
  argv = [sys.executable, "-m", "l2cds_jax.cli", "collect", "--system", "wedges_a", "--episodes", "2",
          "--out", str(tmp_path / "c.npz"), "--coordinator", f"localhost:{_free_port()}", "--num-processes", "2",
          "--process-id", "0"]
  proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
  time.sleep(15)  # imports, then the wait
  proc.send_signal(signal.SIGTERM)
  _, err = proc.communicate(timeout=20)
  assert proc.returncode == 128 + signal.SIGTERM, err
  assert err.strip().splitlines() == ["l2cds: interrupted while waiting for the multi-process run at "
                                      f"{argv[argv.index('--coordinator') + 1]}"], err
  assert not (tmp_path / "c.npz").exists()
