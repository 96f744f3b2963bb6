"""The environment's JAX and XLA settings (JAX_PLATFORMS, XLA_FLAGS), checked before the backend
starts: a setting it cannot start with is refused in one line naming the variable, by a probe
in a forked child (so that this process starts no backend before jax.distributed joins)."""

import os
import select
import signal
import time

import jax

from l2cds_jax.errors import UserError


BACKEND_SETTINGS = ("JAX_PLATFORMS", "JAX_PLATFORM_NAME", "XLA_FLAGS")
PROBE_TIMEOUT_S = 120
_PYTHON_ERROR = "l2cds-probe-error: "


def check_backend():
  """Refuses, in one line naming the variable, a setting of the environment that JAX's backend
  cannot start with: JAX_PLATFORMS naming platforms this machine lacks (cuda without a GPU
  leaves jax with no backend, an AssertionError), an XLA_FLAGS flag that XLA does not know or
  whose value it cannot parse (XLA ends the process from C++, no Python error to catch). The
  backend is started in a forked child, so that this process starts none yet (jax.distributed
  must come first). Only when one of BACKEND_SETTINGS is set and no backend runs yet."""
  if not any(os.environ.get(k) for k in BACKEND_SETTINGS):
    return
  from jax._src import xla_bridge
  if xla_bridge.backends_are_initialized():
    return
  problem = _probe_backend()
  if problem is not None:
    raise UserError(problem)


def _probe_backend():
  """None if a child process starts the backend, else what went wrong, in one line."""
  read_end, write_end = os.pipe()
  pid = os.fork()
  if pid == 0:  # the child: start the backend, report on the pipe, never return
    code = 0
    try:
      os.close(read_end)
      os.dup2(write_end, 2)  # XLA's fatal lines go to fd 2
      os.environ["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"  # a GPU's memory is not taken
      jax.devices()
    except Exception as e:
      os.write(2, f"\n{_PYTHON_ERROR}{type(e).__name__}: {e}".encode(errors="replace"))
      code = 3
    except BaseException:
      code = 4
    os._exit(code)
  os.close(write_end)
  text, deadline = b"", time.monotonic() + PROBE_TIMEOUT_S
  try:
    while time.monotonic() < deadline:
      ready, _, _ = select.select([read_end], [], [], 0.5)
      if ready:
        chunk = os.read(read_end, 1 << 16)
        if not chunk:
          break
        text += chunk
    else:  # a backend that takes this long to start is left to the real start
      os.kill(pid, signal.SIGKILL)
  finally:
    os.close(read_end)
    _, status = os.waitpid(pid, 0)
  if os.waitstatus_to_exitcode(status) in (0, 4, -signal.SIGKILL):
    return None
  return _backend_problem(text.decode(errors="replace"))


def _backend_problem(text):
  """One line for what the child that started the backend said before it failed."""
  shown = {k: os.environ[k] for k in BACKEND_SETTINGS if os.environ.get(k)}
  if _PYTHON_ERROR in text:
    error = text.split(_PYTHON_ERROR, 1)[1].strip().splitlines()
    first = (error[0] if error else "").split(" (set JAX_PLATFORMS=")[0]  # jax's own advice: ours follows
    platforms = shown.get("JAX_PLATFORMS", shown.get("JAX_PLATFORM_NAME", ""))
    if first.startswith("AssertionError"):  # jax skips cuda without a GPU, and is left with none
      first = "none of the platforms it names can start here (cuda needs a visible NVIDIA GPU)"
    return (f"JAX could not start the backend asked for (JAX_PLATFORMS={platforms!r}): {first}; "
            "set JAX_PLATFORMS=cpu, or leave it unset to use what this machine has")
  flags = shown.get("XLA_FLAGS", "")
  lines = [l.strip() for l in text.splitlines() if l.strip()]
  fatal = next((l.split("] ", 1)[1] for l in lines if l[:1] == "F" and "] " in l), None)
  if fatal is not None and "Flag parsing failed" in fatal:
    fatal = _bad_flag_value(flags, text) or "a flag's value is not of the flag's type"
  reason = fatal or (lines[-1] if lines else "the backend's start ended the process")
  return f"XLA_FLAGS={flags!r}: XLA refused it ({reason}); correct it or leave XLA_FLAGS unset"


def _bad_flag_value(flags, dump):
  """The first --name=value of `flags` whose value does not parse as its flag's type, by the
  list of flags XLA prints when its parsing fails ("\t--name=default\ttype\t...")."""
  types = {}
  for line in dump.splitlines():
    parts = line.strip().split("\t")
    if len(parts) >= 2 and parts[0].startswith("--") and "=" in parts[0]:
      types[parts[0][2:].split("=", 1)[0]] = parts[1].strip()
  readers = {"bool": lambda v: v.lower() in ("true", "false", "1", "0") or int("x"),
             "int32": int, "int64": int, "float": float}
  for token in flags.split():
    name, _, value = token.lstrip("-").partition("=")
    kind = types.get(name)
    if kind in readers:
      try:
        readers[kind](value)
      except ValueError:
        return f"--{name}={value}: not a valid {kind} value"
  return None
