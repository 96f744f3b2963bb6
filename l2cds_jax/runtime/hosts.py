"""A run of several processes, one per host (jax.distributed): joining it (with a watch on the
wait, so that a signal or absent peers end it in one line), waiting for every process, leaving
it in order, and which process writes the outputs (process 0; every process computes). In a
single-process run each is a no-op or true."""

import os
import select
import signal
import socket
import sys
import threading
import time

import jax
from jax.experimental import multihost_utils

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


def barrier(name):
  """Waits for every process (a no-op in a single-process run)."""
  if jax.process_count() > 1:
    multihost_utils.sync_global_devices(name)
