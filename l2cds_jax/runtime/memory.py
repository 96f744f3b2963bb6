"""Refusing requests the machine cannot hold, before the work starts: a rough memory figure for
each large output, checked against the machine's physical memory."""

import os

from l2cds_jax.errors import UserError

SHARE = 0.5  # of physical memory one request may plan to use


def physical_bytes() -> int:
  try:
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
  except (ValueError, OSError, AttributeError):  # not POSIX: assume a small machine
    return 8 << 30


def check(nbytes, what, advice):
  """Raises a UserError when `what` would need more than SHARE of physical memory."""
  total = physical_bytes()
  if nbytes > SHARE * total:
    raise UserError(f"{what} would need about {nbytes / 2 ** 30:.1f} GiB, more than "
                    f"{SHARE:.0%} of this machine's {total / 2 ** 30:.1f} GiB; {advice}")
