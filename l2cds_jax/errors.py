"""The one error type a user sees: the CLI prints its message on one line and exits 2. And
SIGTERM made into an exception, so that a killed verb cleans up as a Ctrl-C does."""

import contextlib
import os
import signal
import time


class UserError(Exception):
  """Bad input from the user (file, key, shape, value). The message names the problem."""


class Interrupted(KeyboardInterrupt):
  """A SIGTERM or SIGHUP, raised where the program was: every `finally` runs (temporary files
  go). args[0] is the signal's number."""


RAISED_SIGNALS = (signal.SIGTERM, signal.SIGHUP)  # a closed terminal ends a verb as a kill does


def environment_problem(exc):
  """One line for an exception that comes from the machine or the user's paths, not from a bug:
  an OSError naming a file (a name too long, a permission, a full disk), or a JAX backend
  (JAX_PLATFORMS) that this machine lacks. None for anything else."""
  if isinstance(exc, OSError) and exc.filename is not None:
    return f"{exc.filename}: {exc.strerror or exc}"
  if isinstance(exc, RuntimeError) and "Unable to initialize backend" in str(exc):
    return f"JAX could not start the backend asked for (JAX_PLATFORMS={os.environ.get('JAX_PLATFORMS', '')!r}): {exc}"
  return None


def stdout_closed():
  """Whether the reader of standard output has gone (`l2cds ... | head`), so that writing
  there fails with EPIPE."""
  import select
  import sys
  try:
    fd = sys.stdout.fileno()
  except (AttributeError, OSError, ValueError):  # replaced by an object with no file (a test's)
    return False
  poll = select.poll()
  poll.register(fd, select.POLLOUT)
  return any(events & select.POLLERR for _, events in poll.poll(0))


def flush_stdout():
  """Flushes standard output; where its reader has gone, points it at /dev/null instead (the
  interpreter's last flush, at exit, would report the closed pipe as an error) and returns
  False."""
  import sys
  try:
    sys.stdout.flush()
    return True
  except BrokenPipeError:
    pass
  devnull = os.open(os.devnull, os.O_WRONLY)
  os.dup2(devnull, sys.stdout.fileno())
  os.close(devnull)
  return False


def exit_code(interrupt):
  """The shell's code for a process ended by the signal behind `interrupt`."""
  if isinstance(interrupt, Interrupted):
    return 128 + int(interrupt.args[0] if interrupt.args else signal.SIGTERM)
  return 128 + signal.SIGINT


@contextlib.contextmanager
def _handling(signals, handler):
  """While the body runs, `handler` handles `signals`; the previous handlers come back after.
  Yields whether it took them (signals can be set from the main thread only)."""
  try:
    previous = {s: signal.signal(s, handler) for s in signals}
  except ValueError:  # not the main thread: leave signals as they are
    yield False
    return
  try:
    yield True
  finally:
    for s, h in previous.items():
      signal.signal(s, h)


@contextlib.contextmanager
def sigterm_raises():
  """While the body runs, SIGTERM and SIGHUP raise Interrupted (SIGINT raises KeyboardInterrupt
  already)."""
  def handler(signum, frame):
    raise Interrupted(signum)
  with _handling(RAISED_SIGNALS, handler):
    yield


_pending = []  # signals that arrived while deferred_signals held them
_label = ["l2cds"]  # how the line of a second signal begins (run_reporting's label)


def set_label(label):
  _label[0] = label


def _stop_now(signum):
  """Ends the process at once with the signal's code and one line: what a second signal does
  while the first is held. Raising instead unwound through XLA's or orbax's C++ frames, which
  aborted the process (exit 134, `terminate called after throwing ...`). Like a kill -9 it may
  leave temporaries, which the next --resume (or the same pipeline command) removes; finished
  checkpoints are whole (each is written to a temporary directory and renamed)."""
  try:
    os.write(2, f"{_label[0]}: interrupted again: stopped at once (finished checkpoints are kept; "
                "--resume, or the same pipeline command, continues)\n".encode("utf-8", "replace"))
  finally:
    os._exit(128 + int(signum))


@contextlib.contextmanager
def deferred_signals():
  """While the body runs, SIGINT, SIGTERM and SIGHUP only mark that they came: the body calls
  raise_if_signalled() where stopping is safe (between training chunks), so shutdown never runs
  inside a library's thread or queue. A second signal ends the process at once (the user
  insists: _stop_now); one that came during the body is raised when it ends."""
  def handler(signum, frame):
    if _pending:
      _stop_now(signum)
    _pending.append(signum)
  _pending.clear()
  with _handling((signal.SIGINT, *RAISED_SIGNALS), handler):
    yield
  raise_if_signalled()


def raise_if_signalled():
  """Raises the interrupt of a signal that deferred_signals held, if one came."""
  if _pending:
    signum = _pending.pop()
    _pending.clear()
    raise KeyboardInterrupt if signum == signal.SIGINT else Interrupted(signum)


POLL_S = 0.1  # how often a waiting main thread looks for a signal
GRACE_S = 4.0  # how long a held signal lets a running computation finish before it is left


def interruptible(fn, *args, **kwargs):
  """fn(*args, **kwargs), run on a worker thread while the main thread waits where signals
  reach it. XLA runs a long computation (a training chunk, a rollout) inside one C++ call,
  where Python's signal handlers never run: a Ctrl-C or SIGTERM would wait for its end, minutes
  maybe. Here a signal that raises (sigterm_raises, SIGINT) raises at once; one that
  deferred_signals holds lets the computation finish for up to GRACE_S (a chunk that ends in
  time is kept), then raises. A computation left running is abandoned: its thread is a daemon,
  which the process does not wait for when it ends. Off the main thread, fn runs in place."""
  import threading  # here: most verbs never wait on a computation
  if threading.current_thread() is not threading.main_thread():
    return fn(*args, **kwargs)
  result = {}

  def work():
    try:
      result["value"] = fn(*args, **kwargs)
    except BaseException as e:  # handed to the waiting thread
      result["error"] = e
  worker = threading.Thread(target=work, name="l2cds-computation", daemon=True)
  _workers.append(worker)
  worker.start()
  deadline = None
  while worker.is_alive():
    worker.join(POLL_S)
    if _pending and deadline is None:
      deadline = time.monotonic() + GRACE_S
    if deadline is not None and time.monotonic() > deadline and worker.is_alive():
      raise_if_signalled()
  _workers.remove(worker)
  if "error" in result:
    raise result["error"]
  return result["value"]


_workers = []  # interruptible()'s computations, while they run (or were left running)


def end_if_abandoned(code):
  """Ends the process at once with `code` (stdout and stderr flushed) when a computation that
  interruptible() left is still running: every `finally` has run by now, and the interpreter's
  own shutdown would meet that thread inside XLA and abort the process."""
  import sys
  if not any(w.is_alive() for w in _workers):
    return
  for stream in (sys.stdout, sys.stderr):
    try:
      stream.flush()
    except (OSError, ValueError):
      pass
  os._exit(code)
