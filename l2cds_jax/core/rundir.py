"""A run directory: what `l2cds train` writes, and how every reader gets a trained run back.

  config.json      the config after overrides
  model.json       the model's spec, members, per-system scalers, state names, data fingerprints
  metrics.jsonl    one JSON line per train.log_every steps (a torn last line, left by a kill
                   during the append, is skipped on reading and dropped on resume)
  events.*         the same curves for TensorBoard (`tensorboard --logdir runs/`)
  checkpoints/     orbax checkpoints (the newest two); readers fall back to the newest intact one
  reference.npz    per member and system, codes of training states and their spread, written
                   when training ends (outliers.py: the outlier scores of `l2cds correspond`)

The read side (evaluate, correspond, export, analysis, figures) needs only this module; the
write side is here too (model.json, metrics, checkpoints), TensorBoard curves in io/tensorboard.py.
"""

import contextlib
import dataclasses
import json
import logging
import pathlib
import shutil
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from l2cds_jax.errors import UserError
from l2cds_jax.io import writing
from l2cds_jax.config import schema
from l2cds_jax.core import model as model_lib

CHECKPOINT_DIR = "checkpoints"
CHECKSUMS = "checksums"  # inside CHECKPOINT_DIR: one JSON of file hashes per step
METRICS = "metrics.jsonl"
EVENTS_PREFIX = "events.out.tfevents."
DAMAGED_DIR = "damaged_checkpoints"  # checkpoints a resume set aside
REFERENCE = "reference.npz"
OUR_FILES = ("config.json", "model.json", METRICS, CHECKPOINT_DIR, DAMAGED_DIR, REFERENCE)


def read_json(path, what):
  """A JSON file of the run directory; a missing or damaged one is a UserError naming it."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise UserError(f"{path}: missing ({what})")
  try:
    return json.loads(path.read_text())
  except (json.JSONDecodeError, UnicodeDecodeError, OSError) as e:
    raise UserError(f"{path}: unreadable {what} ({type(e).__name__}: {e})") from None


def is_ours(path):
  """Whether `path`, an entry of a run directory, is one a run writes."""
  return path.name in OUR_FILES or path.name.startswith(EVENTS_PREFIX)


def prepare(workdir, force, resume):
  """The run directory, checked before anything is written: --resume needs a run there (its
  config.json, written first; a run stopped before its first checkpoint resumes from step 0);
  a non-empty directory needs --force, which may remove only what a run writes (a directory
  holding anything else is refused). Returns (workdir, what is to be removed once the run
  holds the directory's lock: what --force removes, and the temporaries a kill -9 left)."""
  workdir = pathlib.Path(workdir)
  if resume:
    if not (workdir / "config.json").is_file() and not (workdir / "model.json").is_file():
      raise UserError(f"{workdir}: no run to resume (no config.json or model.json); train it "
                      "without --resume")
    return workdir, leftovers(workdir)
  return workdir, writing.claim_dir(workdir, force, writes, "l2cds train",
                                  hint="pass --force to start over or --resume to continue")


def writes(relative):
  """Whether a run writes the file at `relative` (a path inside its directory): its own files
  at the top; under checkpoints/, orbax's step directories (and their unfinished temporaries)
  and checksums/STEP.json; whatever it set aside in damaged_checkpoints/. What else a user put
  there (checkpoints/NOTES.txt, a copied checkpoints/best_backup/) is not the run's."""
  parts = pathlib.PurePath(relative).parts
  if len(parts) == 1:
    return is_ours(pathlib.Path(parts[0]))
  if parts[0] == DAMAGED_DIR:
    return True
  if parts[0] != CHECKPOINT_DIR:
    return False
  if parts[1].isdigit() or ".orbax-checkpoint-tmp" in parts[1]:
    return True
  return parts[1] == CHECKSUMS and len(parts) == 3 and parts[2].endswith(".json") and parts[2][:-5].isdigit()


def leftovers(workdir):
  """What a killed run left that no reader uses: our temporaries in the run directory and its
  checksums, orbax's unfinished checkpoint directories."""
  root = pathlib.Path(workdir) / CHECKPOINT_DIR
  unfinished = sorted(p for p in root.iterdir() if ".orbax-checkpoint-tmp" in p.name) if root.is_dir() else []
  return [*writing.temporaries(workdir), *writing.temporaries(root / CHECKSUMS), *unfinished]


# ---------------------------------------------------------------------------------------------
# metrics.jsonl


def read_metrics(workdir):
  """The logged lines; a last line cut short by a kill is skipped (any other bad line is an
  error: the file was edited or damaged otherwise)."""
  path = pathlib.Path(workdir) / METRICS
  if not path.exists():
    return []
  try:
    lines = path.read_text(encoding="utf-8").splitlines()
  except UnicodeDecodeError as e:
    raise UserError(f"{path}: not UTF-8 text (byte {e.start}); the file was damaged") from None
  out = []
  for i, line in enumerate(lines):
    if not line.strip():
      continue
    try:
      entry = json.loads(line)
    except json.JSONDecodeError:
      if i == len(lines) - 1:
        break
      raise UserError(f"{path}: line {i + 1} is not JSON") from None
    if not isinstance(entry, dict) or not isinstance(entry.get("step"), int) or isinstance(entry["step"], bool):
      raise UserError(f"{path}: line {i + 1} has no integer \"step\" (the file was edited or damaged)")
    out.append(entry)
  return out


def append_metrics(workdir, line):
  writing.append_text(pathlib.Path(workdir) / METRICS, json.dumps(line) + "\n")


def truncate_metrics(workdir, step):
  """Keeps the lines up to `step` (and drops a torn one), so a resumed log ends as an
  unbroken run's does."""
  kept = [l for l in read_metrics(workdir) if l["step"] <= step]
  writing.write_text(pathlib.Path(workdir) / METRICS, "".join(json.dumps(l) + "\n" for l in kept))


# ---------------------------------------------------------------------------------------------
# Checkpoints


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


# ---------------------------------------------------------------------------------------------
# Reading a trained run back


@dataclasses.dataclass(frozen=True)
class Run:
  spec: model_lib.Spec
  scalers: dict
  members: list
  params: dict          # stacked over members
  step: int
  state_names: dict
  workdir: pathlib.Path | None = None  # where it was read from (outliers.read looks there)


def write_model_json(workdir, spec, members, scalers, state_names, data_prints, holdout_states):
  """model.json: the spec, the members, each system's scaler and state names, the fingerprints
  of the datasets trained on and the count of held-out states (read_model_json reads it)."""
  writing.write_text(pathlib.Path(workdir) / "model.json", json.dumps({
      "spec": dataclasses.asdict(spec),
      "members": [dataclasses.asdict(m) for m in members],
      "scalers": {n: scalers[n].to_dict() for n in spec.systems},
      "state_names": {n: list(state_names[n]) for n in spec.systems},
      "data": data_prints,
      "holdout_states": holdout_states}, indent=1))


def state_names(workdir):
  """{system: state names} that model.json records ({} when it is missing or damaged: its
  readers say so)."""
  try:
    names = read_json(pathlib.Path(workdir) / "model.json", "the run's model description").get("state_names")
  except (UserError, AttributeError):
    return {}
  return names if isinstance(names, dict) else {}


def read_model_json(workdir):
  """(spec, members, scalers, saved dict) from model.json, every key checked."""
  workdir = pathlib.Path(workdir)
  if not (workdir / "model.json").is_file():
    raise UserError(f"{workdir}: no trained run here (model.json missing)")
  saved = read_json(workdir / "model.json", "the run's model description")
  try:
    sd = saved["spec"]
    spec = model_lib.Spec(**{**sd, "systems": tuple(sd["systems"]), "state_dims": tuple(sd["state_dims"]),
                             "hidden": tuple(sd["hidden"])})
    members = [schema.Member(**m) for m in saved["members"]]
    scalers = {n: model_lib.Scaler.from_dict(saved["scalers"][n]) for n in spec.systems}
    for n in spec.systems:
      if scalers[n].mean.shape != (spec.dim(n),) or scalers[n].std.shape != (spec.dim(n),):
        raise ValueError(f"scaler of {n} has the wrong size")
      if not (np.isfinite(scalers[n].mean).all() and np.isfinite(scalers[n].std).all()
              and (scalers[n].std > 0).all()):
        raise ValueError(f"scaler of {n} holds a std that is not a positive number or a mean that is not finite")
  except (KeyError, TypeError, ValueError) as e:
    raise UserError(f"{workdir / 'model.json'}: damaged or from another version "
                    f"({type(e).__name__}: {e})") from None
  if not members:
    raise UserError(f"{workdir / 'model.json'}: lists no members")
  return spec, members, scalers, saved


def _check_against_config(workdir, spec):
  """Refuses a model.json whose spec is not the one config.json gives (`train --resume` checks the
  same): an edited activation or output layer would map with the checkpoint's weights through
  other functions and no error. A run without config.json (written before it) is not checked."""
  if not (workdir / "config.json").is_file():
    return
  try:
    want = model_lib.Spec.from_config(schema.from_json(json.dumps(read_json(workdir / "config.json",
                                                                                "the run's config"))))
  except (AttributeError, KeyError, TypeError, ValueError) as e:
    raise UserError(f"{workdir / 'config.json'}: damaged or from another version ({type(e).__name__}: {e})") from None
  differ = [f.name for f in dataclasses.fields(spec) if getattr(spec, f.name) != getattr(want, f.name)]
  if differ:
    raise UserError(f"{workdir / 'model.json'}: its spec differs from config.json's in "
                    + ", ".join(f"{k} ({getattr(spec, k)!r} against {getattr(want, k)!r})" for k in differ)
                    + "; the two were edited apart: restore model.json, or retrain")


def load_run(workdir) -> Run:
  """The spec, scalers and parameters of the newest intact checkpoint of a run in `workdir`,
  its model.json checked against its config.json."""
  workdir = pathlib.Path(workdir)
  spec, members, scalers, saved = read_model_json(workdir)
  _check_against_config(workdir, spec)
  target = jax.tree_util.tree_map(
      lambda *xs: np.stack(xs), *[model_lib.init(spec, jax.random.PRNGKey(0)) for _ in members])
  restored, step = restore_intact(workdir)
  try:
    params = serialization.from_state_dict(target, restored["params"])
    if jax.tree_util.tree_structure(params) != jax.tree_util.tree_structure(target) or any(
        np.shape(a) != np.shape(b) for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(target))):
      raise ValueError("parameter shapes differ from model.json's spec")
  except (KeyError, TypeError, ValueError) as e:
    raise UserError(f"{workdir}: checkpoint step {step} does not fit model.json ({e})") from None
  return Run(spec=spec, scalers=scalers, members=members,
             params=jax.tree_util.tree_map(jnp.asarray, params), step=step,
             state_names=saved.get("state_names", {}), workdir=workdir)


def member_params(run, index):
  return jax.tree_util.tree_map(lambda x: x[index], run.params)


def member_index(run, name, label="member"):
  """Index of the member called `name` (None: the first); an unknown one is refused with the
  name as `label` (the CLI: its flag)."""
  if name is None:
    return 0
  names = [m.name for m in run.members]
  if name not in names:
    raise UserError(f"{label} {name!r}: not in this run (members: {', '.join(names)})")
  return names.index(name)
