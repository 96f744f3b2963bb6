"""Training and collection across devices and hosts, on jax.sharding.

One 2-D device mesh, axes ("members", "data"):

* **members**: the vmapped members of a batch experiment (the ablation's 30) are split over
  this axis; each device trains its share inside the same jitted program (`jax.vmap`'s
  `spmd_axis_name`). Nothing is communicated between member groups but the logged metrics.
* **data**: within a member, each device draws and encodes its slice of the batch; the NN
  term needs the whole batch, so XLA gathers the (small: batch x latent) codes for the
  nearest-neighbour search, and the gradient is reduced over the axis, so it equals the
  one-device gradient (to float reassociation).

The mesh uses every device it is given: as many member groups as divide the member count,
and the rest for data (the batch must divide by it). Collection shards episodes over all
devices. With several processes (`jax.distributed`, `initialize` below), the devices of all
hosts form the mesh and every process runs the same program; process 0 writes the outputs.
"""

import os
import select
import signal
import socket
import sys
import threading
import time

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from l2cds_jax.errors import UserError


JOIN_TIMEOUT_S = 120  # how long a process waits for its peers to join (jax's default: 300)
_JOIN_SIGNALS = {signal.SIGINT, signal.SIGTERM, signal.SIGHUP}


def _join_watched(join, what):
  """Runs join(), jax's rendezvous, which blocks in C++ (where Python's signal handlers never
  run) and aborts the process with a stack dump when its peers do not come. A watcher thread
  ends the process instead with one line: exit 128 + the signal's number on SIGINT, SIGTERM or
  SIGHUP (Python's C-level handler writes each signal's number to a wakeup pipe, from whatever
  thread takes it), exit 2 after JOIN_TIMEOUT_S. Nothing is written before the join."""
  read_end, write_end = os.pipe()
  os.set_blocking(write_end, False)
  try:
    previous = signal.set_wakeup_fd(write_end)
  except ValueError:  # not the main thread
    os.close(read_end), os.close(write_end)
    return join()
  done = threading.Event()
  deadline = time.monotonic() + JOIN_TIMEOUT_S

  def watch():
    while not done.is_set():
      ready, _, _ = select.select([read_end], [], [], 0.5)
      came = [s for s in os.read(read_end, 64) if s in _JOIN_SIGNALS] if ready else []
      if came and not done.is_set():
        sys.stderr.write(f"l2cds: interrupted while waiting for {what}\n")
        os._exit(128 + came[0])
      if time.monotonic() > deadline and not done.is_set():
        sys.stderr.write(f"l2cds: error: {what}: not every process joined within {JOIN_TIMEOUT_S} s "
                         "(start the same command with each --process-id)\n")
        os._exit(2)

  watcher = threading.Thread(target=watch, daemon=True)
  watcher.start()
  try:
    return join()
  finally:
    done.set()
    watcher.join()
    signal.set_wakeup_fd(previous)
    os.close(read_end), os.close(write_end)


def check_processes(coordinator, num_processes, process_id, names=("coordinator", "num_processes", "process_id")):
  """Refuses a multi-process run's address, size or index that cannot work; `names` are what
  the caller calls the three (the CLI: its flags)."""
  c, n, i = names
  if None in (coordinator, num_processes, process_id):
    raise UserError(f"{c}, {n} and {i} go together")
  host, _, port = str(coordinator).rpartition(":")
  if not host or not port.isdigit():
    raise UserError(f"{c} {coordinator}: expected HOST:PORT (e.g. localhost:1234)")
  if num_processes < 1:
    raise UserError(f"{n} {num_processes}: must be at least 1")
  if not 0 <= process_id < num_processes:
    raise UserError(f"{i} {process_id}: must lie in [0, {n}={num_processes})")
  _check_resolves(host.strip("[]"), port, f"{c} {coordinator}")


RESOLVE_TIMEOUT_S = 10


def _check_resolves(host, port, what):
  """A coordinator's host that does not resolve is refused at once (the join would wait its
  whole timeout, then blame the peers); a resolver that does not answer in RESOLVE_TIMEOUT_S is
  left to the join."""
  answer = {}

  def look_up():
    try:
      socket.getaddrinfo(host, int(port), type=socket.SOCK_STREAM)
    except (OSError, UnicodeError) as e:
      answer["error"] = e
  worker = threading.Thread(target=look_up, daemon=True)
  worker.start()
  worker.join(RESOLVE_TIMEOUT_S)
  if "error" in answer:
    e = answer["error"]
    raise UserError(f"{what}: host {host!r} does not resolve ({getattr(e, 'strerror', None) or e}); "
                    "give a name or address of process 0's host that every process can reach")


def _cluster_run():
  """Whether the environment describes a run of several processes that jax.distributed joins by
  itself: JAX_COORDINATOR_ADDRESS, or a whole SLURM or Open MPI job of more than one process, as
  jax's own detection reads them. A lone SLURM_JOB_ID (a shell inside an allocation), or a job of
  one process (OMPI_COMM_WORLD_SIZE=1), is a single process: it joins nothing."""
  if os.environ.get("JAX_COORDINATOR_ADDRESS"):
    return True
  if not any(k in os.environ for k in ("SLURM_JOB_ID", "OMPI_COMM_WORLD_SIZE", "OMPI_MCA_orte_hnp_uri")):
    return False
  from jax._src.clusters import ompi_cluster, slurm_cluster  # what jax.distributed would detect
  for env in (slurm_cluster.SlurmCluster, ompi_cluster.OmpiCluster):
    try:
      if env.is_env_present() and env.get_process_count() > 1:
        return True
    except (KeyError, ValueError):  # a count that is missing or no number: not such a job
      continue
  return False


def initialize(coordinator=None, num_processes=None, process_id=None):
  """Joins a multi-process run (jax.distributed) before any other JAX work. With no
  arguments it does nothing unless a cluster environment of several processes that jax detects
  by itself (SLURM, ...) is there (_cluster_run); on CPUs the collectives go through gloo."""
  explicit = coordinator is not None or num_processes is not None or process_id is not None
  if explicit:
    check_processes(coordinator, num_processes, process_id)
  elif not _cluster_run():
    return
  jax.config.update("jax_cpu_collectives_implementation", "gloo")
  try:
    # jax's own limit lies past the watcher's, which ends the wait with one line first.
    _join_watched(lambda: jax.distributed.initialize(
        coordinator_address=coordinator, num_processes=num_processes, process_id=process_id,
        initialization_timeout=JOIN_TIMEOUT_S + 30), f"the multi-process run at {coordinator}")
  except (RuntimeError, ValueError) as e:
    raise UserError(f"could not join the multi-process run at {coordinator}: {e}") from None


def finish():
  """Leaves a multi-process run in order once this process's work is done: every process waits
  for the others' last writes, then all leave the coordination service together (without it,
  one that reaches the service's shutdown barrier while another still writes ends in an abort).
  A no-op in a single-process run."""
  if jax.process_count() > 1:
    barrier("finished")
    jax.distributed.shutdown()


def is_writer():
  """Whether this process writes the run's outputs (process 0; every process computes)."""
  return jax.process_index() == 0


def mesh_for(n_members, batch_size, devices=None):
  """The ("members", "data") mesh over `devices` (default: all): the largest member-group
  count that divides both the member count and the device count, the remaining factor for
  data, cut to what divides the batch."""
  devices = list(devices if devices is not None else jax.devices())
  n = len(devices)
  members = max(d for d in range(1, n + 1) if n % d == 0 and n_members % d == 0)
  data = n // members
  while batch_size % data:
    data -= 1
  grid = np.asarray(devices[:members * data], dtype=object).reshape(members, data)
  return Mesh(grid, ("members", "data"))


def describe(mesh):
  """What a run records about where it ran."""
  return {"devices": int(mesh.devices.size), "processes": int(jax.process_count()),
          "mesh": {name: int(size) for name, size in mesh.shape.items()},
          "platform": jax.devices()[0].platform}


def member_sharding(mesh):
  """Arrays with a leading member axis: split over "members"."""
  return NamedSharding(mesh, P("members"))


def replicated(mesh):
  return NamedSharding(mesh, P())


def batch_sharding(mesh):
  """A member's (batch, d) arrays: rows split over "data" (None on one data shard)."""
  return NamedSharding(mesh, P("data")) if mesh.shape["data"] > 1 else None


def put(tree, sharding):
  """Places host arrays (the same on every process) as global arrays with `sharding`."""
  def one(x):
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])
  return jax.tree_util.tree_map(one, tree)


def to_host(tree):
  """Global arrays back to NumPy on every process (an all-gather across processes)."""
  if jax.process_count() == 1:
    return jax.device_get(tree)
  return multihost_utils.process_allgather(tree, tiled=True)


def episode_sharding(n_episodes, devices=None):
  """Collection: episodes split over every device (None when there is one, or they do not
  divide)."""
  devices = list(devices if devices is not None else jax.devices())
  if len(devices) == 1 or n_episodes % len(devices):
    return None
  return NamedSharding(Mesh(np.asarray(devices, dtype=object), ("episodes",)), P("episodes"))


def barrier(name):
  """Waits for every process (a no-op in a single-process run)."""
  if jax.process_count() > 1:
    multihost_utils.sync_global_devices(name)


# ---------------------------------------------------------------------------------------------
# The environment's JAX and XLA settings, checked before the backend starts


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
