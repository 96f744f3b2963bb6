"""Registry of systems by name. Systems are built on first use (an XML load, an MJX put); this
file imports no JAX or MuJoCo (the CLI's parsers read its names before any heavy import). The
system classes and their constants live in base.py."""

import functools
import importlib

from l2cds_jax.errors import UserError

# name -> (module in this package, class, keyword arguments): the one list of systems.
_REGISTRY = {
    "walker2d": ("walker2d", "Walker2d", {}),
    "ostrich2d": ("ostrich2d", "Ostrich2d", {}),
    "pendulum": ("pendulum", "Pendulum", {}),
    # The pendulum at other tempi: cycles of 16 and 25 control steps against the bipeds' 20.
    "pendulum16": ("pendulum", "Pendulum", {"name": "pendulum16", "cycle_steps": 16}),
    "pendulum25": ("pendulum", "Pendulum", {"name": "pendulum25", "cycle_steps": 25}),
    "wedges_a": ("wedges", "Wedges", {"mirrored": False}),
    "wedges_b": ("wedges", "Wedges", {"mirrored": True}),
}
NAMES = tuple(_REGISTRY)
# Each system's state size, known without building it (which loads its XML and puts it on the
# device): a config check needs it. tests/test_systems.py checks it against the built systems.
STATE_DIMS = {"walker2d": 17, "ostrich2d": 21, "pendulum": 2, "pendulum16": 2, "pendulum25": 2,
              "wedges_a": 2, "wedges_b": 2}


@functools.cache
def get(name: str):
  """The system registered as `name`; an unknown name is a UserError listing the known ones."""
  if name not in _REGISTRY:
    raise UserError(f"unknown system {name!r}; known systems: {', '.join(NAMES)}")
  module, cls, kwargs = _REGISTRY[name]
  return getattr(importlib.import_module(f"l2cds_jax.systems.{module}"), cls)(**kwargs)


def state_dim(name: str) -> int:
  """The state size of system `name`, without building it."""
  if name not in _REGISTRY:
    raise UserError(f"unknown system {name!r}; known systems: {', '.join(NAMES)}")
  return STATE_DIMS[name]


def cycle_steps(name: str) -> int:
  """Control steps per cycle of system `name`, without building it."""
  if name not in _REGISTRY:
    raise UserError(f"unknown system {name!r}; known systems: {', '.join(NAMES)}")
  from l2cds_jax.systems.base import CYCLE_STEPS  # after the parsers: base imports JAX
  return int(_REGISTRY[name][2].get("cycle_steps", CYCLE_STEPS))


__all__ = ["NAMES", "STATE_DIMS", "cycle_steps", "get", "state_dim"]
