"""l2cds-jax: Learning to Correspond Dynamical Systems in JAX, on MuJoCo/MJX."""

import os

# MuJoCo picks its GL backend when first imported: offscreen EGL unless the user chose one.
os.environ.setdefault("MUJOCO_GL", "egl")
# Loading an executable from the persistent compilation cache logs two multi-kilobyte ERROR
# lines per load on this CPU (XLA's AOT loader flags its own tuning pseudo-features such as
# +prefer-no-gather as missing from the host). They are harmless and drown every other line, so
# XLA's C++ logging is quiet unless the user asks for it; Python exceptions are unaffected.
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

__version__ = "0.1.0"
