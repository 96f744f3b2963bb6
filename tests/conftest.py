import os

# The fast tests are compile-bound on a CPU: most programs run for a few steps, and LLVM's
# optimisation of the code XLA emits costs more time than it saves there (alone on 2 cores, the
# ostrich's MJX build test and the pendulum's collection test took 50.5 s at level 0 against
# 57.9 s at the default, cold caches). XLA's own passes run as before and there is no fast
# math; results may differ in the last bit (LLVM fuses multiply-adds only when optimising), which
# no test depends on. Set before the backend starts; an XLA_FLAGS that names the level already is
# left as it is.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
  os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

import l2cds_jax  # noqa: F401  (first: sets MUJOCO_GL and quiets XLA's log before jax loads)
import jax
import pytest

import core_helpers
from l2cds_jax import cli
from l2cds_jax.runtime import compile_cache

# Compiles dominate the fast tests on a CPU: persist them across runs.
compile_cache.enable()
# The backend starts here, so that the CLI's check of the environment (backend.check_backend,
# which forks a child to start one) never forks the test process.
jax.devices()


# Fixtures of the CLI tests (test_cli_core, test_robustness). Plain helpers, which the sharding
# worker's child process needs too, are in core_helpers.py: a conftest is not for importing.


@pytest.fixture
def run_cli(capsys):
  """run_cli(argv) runs an `l2cds` verb in-process: (exit code, stdout, stderr), a usage
  error's too. Bad input may end in 0, 1 or 2 but never in a traceback."""

  def run(argv):
    capsys.readouterr()
    try:
      rc = cli.main([str(a) for a in argv])
    except SystemExit as e:  # a usage error (argparse: a flag's value out of range, say)
      rc = e.code
    out, err = capsys.readouterr()
    assert "Traceback" not in err, err
    return rc, out, err
  return run


@pytest.fixture
def refused(run_cli):
  """refused(argv, *needles): the verb ends in exit code 2 and one line on stderr holding every
  needle; returns that line."""

  def check(argv, *needles):
    rc, _, err = run_cli(argv)
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for n in needles:
      assert n in lines[0], lines[0]
    return lines[0]
  return check


@pytest.fixture(scope="module")
def files(tmp_path_factory):
  """{system: (train file, test file)} for both wedges systems."""
  return core_helpers.write_wedges(tmp_path_factory.mktemp("data"))


@pytest.fixture(scope="module")
def trained(files, tmp_path_factory):
  """A tiny wedges run trained by `l2cds train` on `files` (read it, do not change it: copy it)."""
  workdir = tmp_path_factory.mktemp("run") / "w"
  argv = ["train", "--config", "wedges", "--workdir", workdir, "--no-progress",
          *core_helpers.data_args(files), *core_helpers.TINY]
  assert cli.main([str(a) for a in argv]) == 0
  return workdir
