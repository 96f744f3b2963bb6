"""XLA's persistent compilation cache: compiles dominate short runs on a CPU, so every entry
point (the CLI, the pipeline, the benchmarks, the tests) keeps them across runs."""

import os
import pathlib
import tempfile


def directory():
  """$JAX_COMPILATION_CACHE_DIR if set, else the user's cache directory
  ($XDG_CACHE_HOME or ~/.cache)/l2cds-jax/xla; without a home, one under the temporary
  directory. A few hundred MB after the experiments; safe to delete (it only saves compiles)."""
  if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    return os.environ["JAX_COMPILATION_CACHE_DIR"]
  base = os.environ.get("XDG_CACHE_HOME")
  if not base:
    try:
      base = str(pathlib.Path.home() / ".cache")
    except RuntimeError:  # no HOME and no passwd entry
      base = tempfile.gettempdir()
  return os.path.join(base, "l2cds-jax", "xla")


def enable():
  """Cache compilations in directory()."""
  import jax  # here, not at the top: importing the CLI module stays free of jax (import time)

  jax.config.update("jax_compilation_cache_dir", directory())
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
