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


def initialize(coordinator=None, num_processes=None, process_id=None):
  """Joins a multi-process run (jax.distributed) before any other JAX work. With no
  arguments it does nothing unless a cluster environment jax detects by itself (SLURM, ...)
  is there; on CPUs the collectives go through gloo."""
  explicit = coordinator is not None or num_processes is not None or process_id is not None
  if explicit:
    check_processes(coordinator, num_processes, process_id)
  elif not any(k in os.environ for k in ("SLURM_JOB_ID", "OMPI_COMM_WORLD_SIZE", "JAX_COORDINATOR_ADDRESS")):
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
