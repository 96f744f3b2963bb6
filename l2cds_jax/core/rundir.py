"""A run directory: what `l2cds train` writes, and how every reader gets a trained run back.

  config.json      the config after overrides
  model.json       the model's spec, members, per-system scalers, state names, data fingerprints
  metrics.jsonl    one JSON line per train.log_every steps (a torn last line, left by a kill
                   during the append, is skipped on reading and dropped on resume)
  events.*         the same curves for TensorBoard (`tensorboard --logdir runs/`)
  checkpoints/     orbax checkpoints (the newest two) and their checksums; readers fall back to
                   the newest intact one (checkpoint.py)
  reference.npz    per member and system, codes of training states and their spread, written
                   when training ends (outliers.py: the outlier scores of `l2cds correspond`)

The read side (evaluate, correspond, export, analysis, figures) needs only this module; the
write side is here too (model.json, metrics), the checkpoints in checkpoint.py, TensorBoard
curves in io/tensorboard.py.
"""

import dataclasses
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from l2cds_jax.errors import UserError
from l2cds_jax.io import writing
from l2cds_jax.config import schema
from l2cds_jax.core import checkpoint, restarts
from l2cds_jax.core import model as model_lib
from l2cds_jax.core.checkpoint import CHECKPOINT_DIR, CHECKSUMS, DAMAGED_DIR

METRICS = "metrics.jsonl"
EVENTS_PREFIX = "events.out.tfevents."
REFERENCE = "reference.npz"
OUR_FILES = ("config.json", "model.json", METRICS, CHECKPOINT_DIR, DAMAGED_DIR, REFERENCE,
             restarts.DIR, restarts.CHOICE)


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
  if parts[0] == restarts.DIR:  # the candidates' run directory: a run's own layout, one level down
    return parts[1] == restarts.MEMBERS or writes(pathlib.PurePath(*parts[1:]))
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
  restored, step = checkpoint.restore_intact(workdir)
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
