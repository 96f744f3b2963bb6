"""A run's orbax checkpoints and their digests: saving one (refused when the disk has no room,
orbax's threads kept quiet), the checksums of its files by which readers tell an intact
checkpoint from a damaged one, the steps there, restoring the newest intact one, setting damaged
newer ones aside. They live in the run directory's checkpoints/ (rundir.py)."""

import contextlib
import json
import logging
import pathlib
import shutil
import sys
import time

import jax
import numpy as np
from flax import serialization

from l2cds_jax.errors import UserError
from l2cds_jax.io import writing

CHECKPOINT_DIR = "checkpoints"
CHECKSUMS = "checksums"  # inside CHECKPOINT_DIR: one JSON of file hashes per step
DAMAGED_DIR = "damaged_checkpoints"  # checkpoints a resume set aside


def checkpointer(workdir):
  # orbax here, not at the top: ~0.3 s of import that every `l2cds` command line would pay
  import orbax.checkpoint as ocp
  return ocp.CheckpointManager(
      (pathlib.Path(workdir) / CHECKPOINT_DIR).absolute(),
      options=ocp.CheckpointManagerOptions(max_to_keep=2, create=True, enable_async_checkpointing=False))


def save(mngr, state, step):
  """Saves a stacked TrainState at its step (synchronously), then the checksums of its files
  (checkpoints/checksums/<step>.json), by which readers tell an intact checkpoint from a
  damaged one without asking orbax to read a broken file. A disk without room for it is
  refused before orbax starts (a write that fails half-way leaves orbax's threads printing
  tracebacks); one that fills during the save is the same one line."""
  import orbax.checkpoint as ocp  # import time, as in checkpointer
  root = pathlib.Path(mngr.directory)
  tree = serialization.to_state_dict(state)
  _check_room(root, tree, step)
  try:
    with _quiet_threads():
      mngr.save(step, args=ocp.args.StandardSave(tree), force=True)
      mngr.wait_until_finished()
    if jax.process_index() != 0:  # every process saves its shards; process 0 the checksums
      return
    record_checksums(root, step)
    for old in (root / CHECKSUMS).glob("*.json"):  # orbax keeps the newest two steps
      if not (root / old.stem).is_dir():
        old.unlink()
  except (OSError, ValueError, RuntimeError) as e:  # orbax reports a full disk as a ValueError
    raise UserError(f"{root}: cannot write checkpoint step {step} ({_reason(e)}); free disk space "
                    "(then --resume) or choose another --workdir") from None


def _check_room(root, tree, step):
  """Refuses a checkpoint the disk has no room for: about the size of the newest one there (the
  oldest is removed only after the new one is whole), else of the arrays and orbax's files."""
  try:
    free = shutil.disk_usage(root).free
  except OSError:
    return
  steps = [s for s in checkpoint_steps(root.parent) if s != step]
  if steps:
    need = sum(f.stat().st_size for f in (root / str(steps[0])).rglob("*") if f.is_file())
  else:
    leaves = jax.tree_util.tree_leaves(tree)
    need = sum(int(np.prod(np.shape(x))) * np.dtype(getattr(x, "dtype", np.float32)).itemsize
               for x in leaves) + 1536 * len(leaves)  # orbax's metadata: about 1.4 KiB a leaf
  need = int(1.1 * need) + (32 << 10)
  if free < need:
    raise UserError(f"{root}: no room for checkpoint step {step} (about {need >> 10} KiB needed, "
                    f"{free >> 10} KiB free); free disk space (then --resume) or choose another --workdir")


def _reason(e):
  """The cause of a failed save in a few words: the OS's reason when one lies in the chain of
  exceptions (orbax wraps them), else the first line of the message."""
  seen = e
  while seen is not None:
    if isinstance(seen, OSError) and seen.strerror:
      return seen.strerror
    seen = seen.__cause__ or seen.__context__
  text = str(e)
  for errno_text in ("No space left on device", "Disk quota exceeded", "Read-only file system",
                     "Permission denied"):
    if errno_text in text:
      return errno_text
  first = (text.splitlines() or [type(e).__name__])[0]
  return first if len(first) <= 160 else first[:157] + "..."


@contextlib.contextmanager
def _quiet_threads():
  """While orbax saves: its threads' failures reach the caller as the exception save() raises,
  not as tracebacks and log lines on stderr. After a failure its threads and futures keep
  reporting for a while (from C++ callbacks, when they are collected): they stay quiet for the
  rest of the process, which ends with the one line of that exception."""
  import threading
  saved = [(name, logging.getLogger(name).level) for name in ("absl", "asyncio")]
  hooks = threading.excepthook, sys.excepthook, sys.unraisablehook
  quiet = lambda *args: None
  for name, _ in saved:
    logging.getLogger(name).setLevel(logging.CRITICAL)
  # sys.excepthook: where a callback into Python from a C++ thread reports its exception.
  threading.excepthook = sys.excepthook = sys.unraisablehook = quiet
  yield
  for name, level in saved:  # only on success
    logging.getLogger(name).setLevel(level)
  threading.excepthook, sys.excepthook, sys.unraisablehook = hooks


def record_checksums(root, step):
  """Writes the checksums of checkpoint `step` under the checkpoints directory `root`."""
  writing.write_text(pathlib.Path(root) / CHECKSUMS / f"{step}.json", json.dumps(writing.file_digests(pathlib.Path(root) / str(step))))


def checkpoint_steps(workdir):
  """The steps with a checkpoint directory, newest first."""
  root = pathlib.Path(workdir) / CHECKPOINT_DIR
  if not root.is_dir():
    return []
  return sorted((int(p.name) for p in root.iterdir() if p.is_dir() and p.name.isdigit()), reverse=True)


def _check_intact(root, step):
  """None if checkpoint `step` matches its checksums (or predates them), else the problem."""
  sums = root / CHECKSUMS / f"{step}.json"
  if not sums.is_file():
    return None
  try:
    want = json.loads(sums.read_text())
  except (json.JSONDecodeError, OSError):
    return "its checksum file is damaged"
  have = writing.file_digests(root / str(step))
  missing = sorted(set(want) - set(have))
  if missing:
    return f"{missing[0]} is missing"
  changed = sorted(k for k in want if have[k] != want[k])
  if changed:
    return f"{changed[0]} is damaged"
  return None


def restore_intact(workdir, abstract=None):
  """(restored state dict, step) of the newest checkpoint that reads back whole. A damaged
  newer one (a truncated or missing file) is skipped with a line on stderr naming both steps.
  `abstract`: the pytree of ShapeDtypeStructs to restore into (None: as saved)."""
  import orbax.checkpoint as ocp  # import time, as in checkpointer
  root = (pathlib.Path(workdir) / CHECKPOINT_DIR).absolute()
  steps = checkpoint_steps(workdir)
  if not steps:
    raise UserError(f"{workdir}: no checkpoint yet (a run stopped before its first one: train again with "
                    "--force, or --resume to start it over from step 0)")
  problems, misfits = [], 0
  for step in steps:
    problem = _check_intact(root, step)
    if problem is None:
      try:
        restored = _restore(ocp.StandardCheckpointer(), root / str(step) / "default", abstract)
      except Exception as e:  # orbax raises many types for a damaged checkpoint
        # Its files match their checksums (or predate them): it may be whole but not fit `abstract`.
        misfits += (root / CHECKSUMS / f"{step}.json").is_file()
        problem = f"unreadable ({type(e).__name__}: {str(e).splitlines()[0][:100] if str(e) else ''})"
    if problem is not None:
      problems.append(f"step {step}: {problem}")
      continue
    if problems:
      sys.stderr.write(f"{workdir}: checkpoint {'; '.join(problems)}; using step {step}\n")
    return restored, step
  if misfits == len(steps):
    raise UserError(f"{workdir}: no checkpoint restores into this run's state, though their files "
                    f"are intact (the model or optimiser differs from the saved one?): {problems[0]}")
  raise UserError(f"{workdir}: every checkpoint is damaged ({'; '.join(problems)})")


def _restore(checkpointer, path, abstract):
  if abstract is None:
    # As saved, but onto this process's first device: a checkpoint written by a sharded or
    # multi-process run is read back on any topology.
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    absl_log = logging.getLogger("absl")
    level = absl_log.level
    absl_log.setLevel(logging.ERROR)  # orbax warns that a step-level metadata file is absent
    try:
      metadata = checkpointer.metadata(path).item_metadata.tree
    finally:
      absl_log.setLevel(level)
    abstract = jax.tree_util.tree_map(
        lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=device), metadata)
  return checkpointer.restore(path, abstract)


def set_aside_newer(workdir, step):
  """Moves checkpoints newer than `step` (damaged ones a resume skipped) to
  damaged_checkpoints/, so the resumed run can write its own and nothing is deleted."""
  root = pathlib.Path(workdir) / CHECKPOINT_DIR
  for newer in [s for s in checkpoint_steps(workdir) if s > step]:
    target = pathlib.Path(workdir) / DAMAGED_DIR / f"{newer}-{int(time.time())}"
    target.parent.mkdir(exist_ok=True)
    shutil.move(str(root / str(newer)), str(target))
    (root / CHECKSUMS / f"{newer}.json").unlink(missing_ok=True)
    sys.stderr.write(f"{workdir}: moved the damaged checkpoint step {newer} to {target}\n")


def abstract_of(tree):
  # Shape and dtype only: a global array of a multi-process run is not copied to the host.
  return jax.tree_util.tree_map(
      lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype), tree)
