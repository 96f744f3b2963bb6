import os

import l2cds_jax  # noqa: F401  (first: sets MUJOCO_GL and quiets XLA's log before jax loads)
import jax

from l2cds_jax import paths

# Compiles dominate the fast tests on a CPU: persist them across runs.
jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("JAX_COMPILATION_CACHE_DIR", str(paths.REPO_DIR / ".jax_cache")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
