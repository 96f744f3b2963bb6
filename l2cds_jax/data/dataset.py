"""The transition dataset format shared by collection and training.

An npz file with
  s        (N, d) float32   state at t
  s_next   (N, d) float32   state at t + 1 (never across a reset; where a push comes between
                            two steps, s_next is the state before it and the next row's s after)
  phase    (N,)   int32     phase clock of `s`, in [0, cycle_steps) (meta; CYCLE_STEPS if absent)
  episode  (N,)   int32     episode index of the pair
  state_names (d,) str
  meta     ()     str       JSON: system, dt, cycle_steps, seed, episodes, horizon, ...
"""

import dataclasses
import hashlib
import json
import pathlib

import numpy as np

from l2cds_jax.errors import UserError
from l2cds_jax.io import writing
from l2cds_jax.systems.base import CYCLE_STEPS

KEYS = ("s", "s_next", "phase", "episode", "state_names", "meta")


@dataclasses.dataclass(frozen=True)
class Dataset:
  s: np.ndarray
  s_next: np.ndarray
  phase: np.ndarray
  episode: np.ndarray
  state_names: tuple[str, ...]
  meta: dict

  @property
  def system(self) -> str:
    return self.meta.get("system", "?")

  def __len__(self):
    return self.s.shape[0]


def save(path, data: Dataset, force=False):
  """Writes `data` to `path` atomically; refuses an existing file unless `force`."""
  path = pathlib.Path(path)
  if path.suffix != ".npz":
    raise UserError(f"{path}: a dataset file must end in .npz")
  with writing.atomic_path(path, force=force) as tmp:
    with open(tmp, "wb") as f:
      np.savez(
          f,
          s=np.asarray(data.s, np.float32),
          s_next=np.asarray(data.s_next, np.float32),
          phase=np.asarray(data.phase, np.int32),
          episode=np.asarray(data.episode, np.int32),
          state_names=np.asarray(data.state_names, dtype=str),
          meta=np.asarray(json.dumps(data.meta, sort_keys=True)),
      )


def fingerprint(data):
  """A hash of a dataset's transitions (s, s_next): what a run records of the data it trained on."""
  h = hashlib.sha1()
  h.update(np.ascontiguousarray(data.s).tobytes())
  h.update(np.ascontiguousarray(data.s_next).tobytes())
  return h.hexdigest()


def _refuse_raw_members(path, arrays):
  """np.load hands back the raw bytes of an npz member that is not an npy array."""
  raw = [k for k, v in arrays.items() if not isinstance(v, np.ndarray)]
  if raw:
    raise UserError(f"{path}: key(s) {', '.join(raw)} are not npy arrays (a zip of other files?)")


def load(path, expect_dim=None, require_finite=True, expect_system=None, min_rows=1) -> Dataset:
  """Reads and validates a dataset; every problem is a UserError naming file and key.

  expect_system: the system the file must say it holds (meta "system"); min_rows: the fewest
  transitions that are of use to the caller (training needs two to fit a scaler)."""
  path = pathlib.Path(path)
  arrays = _read_arrays(path)
  _check_dtypes(path, arrays)
  names = _check_shapes(path, arrays, expect_dim, min_rows)
  with np.errstate(over="ignore"):
    s, s_next = arrays["s"].astype(np.float32), arrays["s_next"].astype(np.float32)
  if require_finite:
    _refuse_non_finite(path, s, s_next)
  meta = _read_meta(path, arrays["meta"])
  _check_phase(path, arrays["phase"], meta)
  if expect_system is not None:
    _check_system(path, meta, expect_system)
  return Dataset(
      s=s, s_next=s_next,
      phase=arrays["phase"].astype(np.int32), episode=arrays["episode"].astype(np.int32),
      state_names=names, meta=meta)


def _read_arrays(path):
  """{key: array} of every key of the format, or a UserError saying why the file is not one."""
  if not path.is_file():
    kind = ("a directory, not a" if path.is_dir() else
            "a broken or looping symbolic link, not a" if path.is_symlink() else "no such")
    raise UserError(f"{path}: {kind} dataset file")
  try:
    with np.load(path, allow_pickle=False) as z:
      missing = [k for k in KEYS if k not in z.files]
      if missing:
        raise UserError(f"{path}: missing key(s) {', '.join(missing)} (expected {', '.join(KEYS)})")
      arrays = {k: z[k] for k in KEYS}
    _refuse_raw_members(path, arrays)
  except UserError:
    raise
  except Exception as e:  # a truncated or foreign file
    raise UserError(f"{path}: not a readable npz file ({type(e).__name__}: {e})") from None
  return arrays


def _check_dtypes(path, arrays):
  """States are real numbers, clocks integers, names and meta strings."""
  for k in ("s", "s_next"):
    if arrays[k].dtype.kind not in "fiu":
      raise UserError(f"{path}: key '{k}' must hold real numbers, got dtype {arrays[k].dtype}")
  for k in ("phase", "episode"):
    if arrays[k].dtype.kind not in "iu":
      raise UserError(f"{path}: key '{k}' must hold integers, got dtype {arrays[k].dtype}")
  if arrays["state_names"].dtype.kind not in "US" or arrays["meta"].dtype.kind not in "US" or arrays["meta"].ndim:
    raise UserError(f"{path}: keys 'state_names' and 'meta' must hold strings (meta: one JSON string)")


def _check_shapes(path, arrays, expect_dim, min_rows):
  """Every key agrees on N and d (and d on `expect_dim`); returns the state names."""
  s, s_next = arrays["s"], arrays["s_next"]
  if s.ndim != 2:
    raise UserError(f"{path}: key 's' must have shape (N, d), got {s.shape}")
  if s_next.shape != s.shape:
    raise UserError(f"{path}: key 's_next' has shape {s_next.shape}, 's' has {s.shape}")
  n, d = s.shape
  for k in ("phase", "episode"):
    if arrays[k].shape != (n,):
      raise UserError(f"{path}: key '{k}' must have shape ({n},), got {arrays[k].shape}")
  if n < min_rows:
    raise UserError(f"{path}: holds {n} transition(s); at least {min_rows} needed")
  names = tuple(str(x) for x in arrays["state_names"])
  if len(names) != d:
    raise UserError(f"{path}: key 'state_names' has {len(names)} names for state size {d}")
  if expect_dim is not None and d != expect_dim:
    raise UserError(f"{path}: state size {d}, expected {expect_dim}")
  return names


def _refuse_non_finite(path, s, s_next):
  """Checked in float32: a value finite in float64 may overflow there."""
  for k, a in (("s", s), ("s_next", s_next)):
    bad = ~np.isfinite(a)
    if bad.any():
      row = int(np.argwhere(bad)[0][0])
      raise UserError(f"{path}: key '{k}' holds {int(bad.sum())} non-finite value(s) (in float32), "
                      f"first in row {row}")


def _read_meta(path, meta_array):
  """The meta JSON object, with a usable cycle_steps if it gives one."""
  try:
    meta = json.loads(str(meta_array))
  except json.JSONDecodeError as e:
    raise UserError(f"{path}: key 'meta' is not a JSON string ({e})") from None
  if not isinstance(meta, dict):
    raise UserError(f"{path}: key 'meta' must be a JSON object, got {type(meta).__name__}")
  cycle = meta.get("cycle_steps", CYCLE_STEPS)
  if isinstance(cycle, bool) or not isinstance(cycle, int) or cycle < 1:
    raise UserError(f"{path}: meta 'cycle_steps' must be a positive integer, got {cycle!r}")
  return meta


def _check_phase(path, phase, meta):
  """The phase clock stays within the cycle the meta declares."""
  cycle = meta.get("cycle_steps", CYCLE_STEPS)
  if len(phase) and (phase.min() < 0 or phase.max() >= cycle):
    raise UserError(f"{path}: key 'phase' must lie in [0, {cycle}) (meta cycle_steps), "
                    f"got [{phase.min()}, {phase.max()}]")


def _check_system(path, meta, expect_system):
  """The file names the system the caller expects: a dataset of another system fits no model."""
  declared = meta.get("system")
  if declared is None:
    raise UserError(f"{path}: meta names no system; it cannot be checked to hold {expect_system!r} "
                    "(datasets written by `l2cds collect` name theirs)")
  if declared != expect_system:
    raise UserError(f"{path}: holds system {declared!r}, given as {expect_system!r}")


def parse_named_files(items, flag):
  """["name=file", ...] -> {name: path}; a malformed or repeated name is a UserError."""
  out = {}
  for item in items or []:
    if "=" not in item or not item.split("=", 1)[1]:
      raise UserError(f"{flag} {item!r}: expected NAME=PATH")
    name, path = item.split("=", 1)
    if name in out:
      raise UserError(f"{flag}: system {name!r} given twice")
    out[name] = pathlib.Path(path)
  return out


def load_named(files, dims, flag, *, what="dataset", require_all=True, min_rows=2, states=False,
               bare=False, names=None, successors=False):
  """The one way the verbs read their state files: {system: Dataset} for `files` ({system:
  path}), in the order given, every problem a UserError naming flag, file, key or shape.

  dims: {system: state size} of the model's systems; each name in `files` must be one of them,
  and with require_all each of them needs a file (`what` says what is missing). Each file is
  checked by `load`: its state size, its own meta's system, at least `min_rows` rows.
  states: each file's `s` array instead of its Dataset. bare (with states): a file holding only
  `s`, states to map rather than a dataset, is taken too. names: {system: state names} of the
  run that reads them (model.json's): a file that names its columns must name them so, in that
  order (a file of reordered or other columns would be mapped as if it were the run's).
  successors (with states): each value is (s, s_next), s_next None for a bare file without
  `s_next` (a bare file's `s_next`, where it has one, gets the checks of its `s`)."""
  systems = tuple(dims)
  unknown = [n for n in files if n not in dims]
  if unknown:
    raise UserError(f"{flag}: system {unknown[0]!r} is not in this model's systems ({', '.join(systems)})")
  missing = [n for n in systems if n not in files]
  if missing and require_all:
    raise UserError(f"{flag}: no {what} for system(s) {', '.join(missing)}")
  if bare and not states:
    raise ValueError("load_named: a bare file holds states only; pass states=True with bare=True")
  if successors and not states:
    raise ValueError("load_named: successors go with states=True")
  out = {}
  for name, path in files.items():
    dim = int(dims[name])
    if bare:
      s, got, s_next = _states_or_dataset(path, dim, name, min_rows, successors)
    else:
      data = load(path, expect_dim=dim, expect_system=name, min_rows=min_rows)
      s, got, s_next = (data.s if states else data), data.state_names, data.s_next
    out[name] = (s, s_next) if successors else s
    expected = tuple((names or {}).get(name) or ())
    if expected and got is not None and tuple(got) != expected:
      raise UserError(f"{path}: state_names ({', '.join(got)}) differ from the run's {name} states "
                      f"({', '.join(expected)}); give states in the run's order of columns")
  return out


def _states_or_dataset(path, dim, system, min_rows, successors=False):
  """(the `s` array, its state names or None, the `s_next` array or None) of an npz of
  `system`'s states: a full dataset is validated by `load` (its meta must name `system`); a bare
  file holding `s` (and maybe `state_names`, as correspond writes) gets the same shape, type
  and finiteness checks here, and with `successors` its `s_next` too, where it holds one."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise UserError(f"{path}: no such file")
  try:
    with np.load(path, allow_pickle=False) as z:
      keys = set(z.files)
      s = z["s"] if "s" in keys else None
      s_next = z["s_next"] if successors and "s_next" in keys else None
      names = z["state_names"] if "state_names" in keys else None
  except Exception as e:
    raise UserError(f"{path}: not a readable npz file ({type(e).__name__}: {e})") from None
  if s is not None:
    _refuse_raw_members(path, {"s": s})
  if set(KEYS) <= keys:
    data = load(path, expect_dim=dim, expect_system=system, min_rows=min_rows)
    return data.s, data.state_names, data.s_next
  if names is not None:
    _refuse_raw_members(path, {"state_names": names})
    if names.dtype.kind not in "US" or names.ndim != 1:
      raise UserError(f"{path}: key 'state_names' must hold strings, one per column")
    names = tuple(str(x) for x in names)
  if s is None:
    raise UserError(f"{path}: missing key 's' (the states to map)")
  if s.dtype.kind not in "fiu":
    raise UserError(f"{path}: key 's' must hold real numbers, got dtype {s.dtype}")
  if s.ndim != 2 or s.shape[1] != dim or len(s) < min_rows:
    raise UserError(f"{path}: key 's' must have shape (N >= {min_rows}, {dim}), got {s.shape}")
  with np.errstate(over="ignore"):
    s = s.astype(np.float32)
  if not np.isfinite(s).all():
    raise UserError(f"{path}: key 's' holds non-finite values (in float32)")
  if names is not None and len(names) != dim:
    raise UserError(f"{path}: key 'state_names' has {len(names)} names for state size {dim}")
  if s_next is not None:  # each state's successor, beside it
    _refuse_raw_members(path, {"s_next": s_next})
    if s_next.dtype.kind not in "fiu" or s_next.shape != s.shape:
      raise UserError(f"{path}: key 's_next' must hold real numbers of the shape of 's' {s.shape}, got "
                      f"{s_next.dtype} {s_next.shape}")
    with np.errstate(over="ignore"):
      s_next = s_next.astype(np.float32)
    if not np.isfinite(s_next).all():
      raise UserError(f"{path}: key 's_next' holds non-finite values (in float32)")
  return s, names, s_next
