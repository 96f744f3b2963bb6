"""The one error type a user sees: the CLI prints its message on one line and exits 2. And
SIGTERM made into an exception, so that a killed verb cleans up as a Ctrl-C does."""

import contextlib
import signal


class UserError(Exception):
  """Bad input from the user (file, key, shape, value). The message names the problem."""


class Interrupted(KeyboardInterrupt):
  """A SIGTERM, raised where the program was: every `finally` runs (temporary files go)."""


def exit_code(interrupt):
  """The shell's code for a process ended by the signal behind `interrupt`."""
  return 128 + (signal.SIGTERM if isinstance(interrupt, Interrupted) else signal.SIGINT)


@contextlib.contextmanager
def sigterm_raises():
  """While the body runs, SIGTERM raises Interrupted (SIGINT raises KeyboardInterrupt already)."""
  def handler(signum, frame):
    raise Interrupted(signum)
  try:
    previous = signal.signal(signal.SIGTERM, handler)
  except ValueError:  # not the main thread: leave signals as they are
    yield
    return
  try:
    yield
  finally:
    signal.signal(signal.SIGTERM, previous)
