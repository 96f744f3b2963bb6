"""l2cds-jax: Learning to Correspond Dynamical Systems in JAX, on MuJoCo/MJX."""

import os

# MuJoCo picks its GL backend when first imported: offscreen EGL unless the user chose one.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
