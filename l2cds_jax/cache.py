"""XLA's persistent compilation cache: compiles dominate short runs on a CPU, so every entry
point (the CLI, the pipeline, the benchmarks) keeps them across runs."""

import os

from l2cds_jax import paths


def enable():
  """Cache compilations in $JAX_COMPILATION_CACHE_DIR (default: .jax_cache in the repository)."""
  import jax  # here, not at the top: importing the CLI module stays free of jax (import time)

  cache = os.environ.get("JAX_COMPILATION_CACHE_DIR", str(paths.REPO_DIR / ".jax_cache"))
  jax.config.update("jax_compilation_cache_dir", cache)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
