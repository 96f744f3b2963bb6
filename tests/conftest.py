import os

os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402

from l2cds_jax import paths  # noqa: E402

# Compiles dominate the fast tests on a CPU: persist them across runs.
jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("JAX_COMPILATION_CACHE_DIR", str(paths.REPO_DIR / ".jax_cache")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
