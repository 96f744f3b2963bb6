"""l2cds-jax: Learning to Correspond Dynamical Systems in JAX, on MuJoCo/MJX."""

import os

# The package's only import-time side effects: two environment defaults, each read once by a
# library when it is first loaded (MuJoCo, XLA), which the modules here import at their top;
# set any later, they would come too late. Each is a default: a value the user set is kept
# (an unknown MUJOCO_GL excepted, below).

# MuJoCo picks its GL backend when first imported: offscreen EGL unless the user chose one.
# A value MuJoCo does not know would make its import (and so every verb, --help too) fail:
# it is set aside here, and rendering, the only user of GL, refuses it when it runs (io/render.py).
GL_CHOICES = ("egl", "osmesa", "glx", "glfw", "", "enable", "enabled", "on", "true", "1", "disable",
              "disabled", "off", "false", "0")  # mujoco 3.x on Linux
os.environ.setdefault("MUJOCO_GL", "egl")
BAD_MUJOCO_GL = None
if os.environ["MUJOCO_GL"].lower().strip() not in GL_CHOICES:
  BAD_MUJOCO_GL = os.environ["MUJOCO_GL"]
  os.environ["MUJOCO_GL"] = "disable"
# Loading an executable from the persistent compilation cache logs two multi-kilobyte ERROR
# lines per load on this CPU (XLA's AOT loader flags its own tuning pseudo-features such as
# +prefer-no-gather as missing from the host). They are harmless and drown every other line, so
# XLA's C++ logging is quiet unless the user asks for it; Python exceptions are unaffected.
# jaxlib reads the level once, when it is first imported (compile_cache.enable() is too late): set here,
# it holds for every entry point (the CLI, the pipeline, benchmarks, tests) before any imports jax.
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

__version__ = "0.1.0"

# The Python API a notebook needs (docs/api.md), each name the library function it stands for,
# loaded when first used so that importing the package (and so the CLI's --help) loads no JAX.
_API = {
    "load_run": ("l2cds_jax.core.rundir", "load_run"),              # a trained run directory -> Run
    "load_dataset": ("l2cds_jax.data.dataset", "load"),             # a transition dataset (.npz) -> Dataset
    "map_states": ("l2cds_jax.core.correspond", "correspond"),      # raw states of one system -> another's
    "encode": ("l2cds_jax.core.correspond", "encode"),              # raw states -> latent codes
    "rollout": ("l2cds_jax.core.export", "export"),                 # codes and a decoded latent rollout
    "evaluate_run": ("l2cds_jax.evaluation.evaluate", "evaluate"),  # MSNN of every path, the floors, R
}
__all__ = ["__version__", *_API]


def __getattr__(name):
  if name not in _API:
    raise AttributeError(f"module 'l2cds_jax' has no attribute {name!r}")
  import importlib

  module, attr = _API[name]
  value = getattr(importlib.import_module(module), attr)
  globals()[name] = value
  return value


def __dir__():
  return sorted(__all__)
