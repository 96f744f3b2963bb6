"""Registry of systems by name. Systems are built on first use (an XML load, an MJX put)."""

import functools

from l2cds_jax.errors import UserError
from l2cds_jax.systems.base import CONTROL_DT, CYCLE_STEPS, State, System


def _builders():
  from l2cds_jax.systems import ostrich2d, pendulum, walker2d, wedges

  return {
      "walker2d": walker2d.Walker2d,
      "ostrich2d": ostrich2d.Ostrich2d,
      "pendulum": pendulum.Pendulum,
      "wedges_a": functools.partial(wedges.Wedges, mirrored=False),
      "wedges_b": functools.partial(wedges.Wedges, mirrored=True),
  }


NAMES = ("walker2d", "ostrich2d", "pendulum", "wedges_a", "wedges_b")


@functools.cache
def get(name: str) -> System:
  """The system registered as `name`; an unknown name is a UserError listing the known ones."""
  if name not in NAMES:
    raise UserError(f"unknown system {name!r}; known systems: {', '.join(NAMES)}")
  return _builders()[name]()


__all__ = ["CONTROL_DT", "CYCLE_STEPS", "NAMES", "State", "System", "get"]
