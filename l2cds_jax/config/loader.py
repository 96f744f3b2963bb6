"""Experiment configs: load `experiments/NAME.py`, apply `--config.a.b=v` overrides, check.

A config file defines `get_config()` (or `get_config(scale)`) returning an ml_collections
ConfigDict, best started from `base_config()`: the settings of schema.py, where each one's
default, meaning and check are written. The ConfigDict is what experiment files and overrides
edit; `validate` turns it into the typed, frozen `run_config.Config` the library reads (which
run_config.to_json / from_json write to and read from config.json).
"""

import ast
import difflib
import importlib.util
import inspect
import pathlib
import traceback

import ml_collections
from ml_collections.config_flags import config_path

from l2cds_jax import systems as systems_lib
from l2cds_jax.errors import UserError
from l2cds_jax.io import paths
from l2cds_jax.config import schema


def base_config() -> ml_collections.ConfigDict:
  """Every setting at its default (the paper's model and optimiser), as a ConfigDict to edit.
  No state sizes: from_file fills in those of the systems the experiment chooses."""
  return ml_collections.ConfigDict({**schema.to_dict(schema.Config()), "state_dims": {}})


# A few steps of everything, for the pipeline's own test: not a result. (As many test episodes
# as training ones: both sets then run one compiled collection program.)
SMOKE = {"train.steps": 2, "train.batch_size": 64, "train.checkpoint_every": 1,
         "train.log_every": 1, "train.eval_every": 1, "train.holdout_episodes": 0,
         "model.hidden": (32, 32), "data.train_episodes": 2, "data.test_episodes": 2,
         "data.horizon": 40, "data.burn_in": 5, "outputs.video_frames": 12,
         "loss.dynamics_start": 1}  # the second step runs every term, FD and PV too


def _walk(config, key, label):
  """(the node holding `key`'s last part, the value at `key`): `key` is an ml_collections config
  path ("a.b", "a.b[0]"), every part of it a key of its mapping or an index of its sequence (not
  any attribute, as ml_collections' own lookup allows); else a UserError starting with `label`
  that names a close key when there is one."""
  try:
    parts = config_path.split(key)
  except ValueError:
    raise UserError(f"{label}: not a config path") from None
  holder, node = None, config
  for part in parts:
    if isinstance(node, (ml_collections.ConfigDict, dict)) and isinstance(part, str) and part in node:
      holder, node = node, node[part]
    elif isinstance(node, (list, tuple)) and isinstance(part, int) and -len(node) <= part < len(node):
      holder, node = node, node[part]
    else:
      near = (difflib.get_close_matches(str(part), [str(k) for k in node], n=1)
              if isinstance(node, (ml_collections.ConfigDict, dict)) else [])
      raise UserError(f"{label}: no such config key" + (f" (did you mean {near[0]!r}?)" if near else ""))
  return holder, node


def _set(config, key, value, label):
  """Sets the value at config path `key` (checked by _walk); an element of a tuple cannot be set
  alone, and a value of the wrong type (ConfigDict's type safety) is refused: UserErrors."""
  holder, _ = _walk(config, key, label)
  if isinstance(holder, tuple):
    raise UserError(f"{label}: cannot be set on its own; set the whole value "
                    f"(--config.{key.rsplit('[', 1)[0]}=...)")
  try:
    config_path.set_value(key, config, value)
  except TypeError as e:
    raise UserError(f"{label}: {e}") from None


def set_path(config, key, value):
  """Sets the value at config path `key` ("a.b"); an unknown key is a UserError."""
  _set(config, key, value, f"config key {key!r}")


def at_scale(config, scale, cpu):
  """The config at `scale`: "full" as it is (the paper's), "cpu" with the experiment's `cpu`
  settings ({dotted key: value}, sized for a 2-core CPU), "smoke" shrunk to test size."""
  if scale not in schema.SCALES:
    raise UserError(f"scale {scale!r}: not one of {', '.join(schema.SCALES)}")
  for key, value in {"full": {}, "cpu": cpu, "smoke": {**cpu, **SMOKE}}[scale].items():
    set_path(config, key, value)
  config.scale = scale
  return config


MAX_SEEDS = 1000  # more members than any machine trains in one program


def with_seeds(config, n):
  """The config with `n` seeds of each of its runs as its members: a config of one run gets
  members s0 ... s{n-1} (seeds config.seed + 0 ... n - 1); a config whose members already come
  in groups over seeds (the ablation's "full/s0", ...) keeps one of each group, its first, at
  seeds 0 ... n - 1 ("full/s0" ... "full/s{n-1}"), so every group has n seeds."""
  n = int(n)
  if not 1 <= n <= MAX_SEEDS:
    raise UserError(f"seeds: must be from 1 to {MAX_SEEDS}, got {n}")
  config = ml_collections.ConfigDict(config.to_dict())
  members = [dict(m) for m in config.members]
  if not members:
    config.members = [dict(name=f"s{i}", seed=int(config.seed) + i) for i in range(n)]
    return config
  firsts = {}
  for m in members:
    firsts.setdefault(m.get("group", m["name"]), m)
  config.members = [{**m, "name": f"{group}/s{i}", "group": group, "seed": i}
                    for group, m in firsts.items() for i in range(n)]
  return config


def experiment_names():
  """The experiments: files of experiments/ that define get_config (not its helper scripts)."""
  return sorted(p.stem for p in paths.EXPERIMENTS_DIR.glob("*.py")
                if "\ndef get_config(" in p.read_text())


def resolve(spec: str) -> pathlib.Path:
  """The file of a config: a `.py` path as given, or a name ("wedges") in experiments/. A
  name never resolves to a file of the current folder, so none there can shadow an experiment."""
  spec = str(spec)
  if spec.endswith(".py"):
    path = pathlib.Path(spec)
    if not path.is_file():
      raise UserError(f"config {spec}: no such file")
    return path
  named = paths.EXPERIMENTS_DIR / f"{spec}.py"
  if named.is_file():
    return named
  hint = ("; to continue a run, pass --resume and no --config (the run's config.json is read)"
          if spec.endswith(".json") else "")
  raise UserError(f"config {spec!r}: neither an experiment ({', '.join(experiment_names())}) nor "
                  f"a .py file with get_config(){hint}")


def load_module(spec: str):
  """The config module of a `.py` file, or of the name of a file in experiments/ ("wedges")."""
  path = resolve(spec)
  module_spec = importlib.util.spec_from_file_location(f"_l2cds_config_{path.stem}", path)
  module = importlib.util.module_from_spec(module_spec)
  try:
    module_spec.loader.exec_module(module)
  except UserError:
    raise
  except Exception as e:
    raise UserError(f"config {path}: failed to load ({type(e).__name__}: {e})") from None
  if not callable(getattr(module, "get_config", None)):
    raise UserError(f"config {path}: defines no get_config()")
  module.path = path
  return module


def from_file(spec: str, scale: str = "full") -> ml_collections.ConfigDict:
  """A config from a file path, or from the name of a file in experiments/ ("wedges"), at
  `scale` (a config file's get_config(scale); one without the argument has only "full")."""
  module = load_module(spec)
  takes_scale = "scale" in inspect.signature(module.get_config).parameters
  if not takes_scale and scale != "full":
    raise UserError(f"config {module.path}: get_config() takes no scale, so only scale 'full' exists")
  try:
    config = module.get_config(scale=scale) if takes_scale else module.get_config()
  except UserError:
    raise
  except Exception as e:  # the user's code failed: say where, in its own file
    frames = [f for f in traceback.extract_tb(e.__traceback__)
              if pathlib.Path(f.filename).resolve() == pathlib.Path(module.path).resolve()]
    where = f", line {frames[-1].lineno}" if frames else ""
    raise UserError(f"config {module.path}{where}: get_config() raised {type(e).__name__}: {e}") from None
  if not isinstance(config, ml_collections.ConfigDict):
    raise UserError(f"config {module.path}: get_config() must return an ml_collections.ConfigDict, "
                    f"not {type(config).__name__}")
  _fill_state_dims(config)
  return config


def _fill_state_dims(config):
  """Each of the config's systems gets its own state size unless the file gave one, so that
  `--config.state_dims.NAME=...` finds its key (validate refuses a size of no system)."""
  if "systems" in config and "state_dims" in config and isinstance(config.systems, (tuple, list)):
    for name in config.systems:
      if name in systems_lib.NAMES and name not in config.state_dims:
        config.state_dims[name] = systems_lib.state_dim(name)


def _coerce(key, old, text):
  """Parses override `text` into the type of the value it replaces."""
  if isinstance(old, bool):
    if text.lower() in ("true", "1", "yes"):
      return True
    if text.lower() in ("false", "0", "no"):
      return False
    raise UserError(f"--config.{key}: expected true/false, got {text!r}")
  if isinstance(old, (int, float)) and not isinstance(old, bool):
    try:
      value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
      value = None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
      raise UserError(f"--config.{key}: expected a number, got {text!r}")
    if isinstance(old, int) and not float(value).is_integer():
      raise UserError(f"--config.{key}: expected an integer, got {text!r}")
    return type(old)(value)
  if isinstance(old, str):
    return text
  try:
    value = ast.literal_eval(text)
  except (ValueError, SyntaxError):
    raise UserError(f"--config.{key}: expected a Python literal like {old!r}, got {text!r}") from None
  if isinstance(old, (list, tuple)) and isinstance(value, (list, tuple)):
    return type(old)(value)
  if isinstance(old, (dict, ml_collections.ConfigDict)) and isinstance(value, dict):
    return {**dict(old), **value}  # a dict override changes the keys it names
  raise UserError(f"--config.{key}: expected a value like {old!r}, got {text!r}")


def apply_overrides(config, extras):
  """Applies `--config.a.b=v` arguments (each the type of the value it replaces)."""
  config = ml_collections.ConfigDict(config.to_dict())
  for arg in extras:
    if not arg.startswith("--config.") or "=" not in arg:
      raise UserError(f"unrecognized argument {arg!r} (overrides look like --config.train.steps=300)")
    key, text = arg[len("--config."):].split("=", 1)
    _set(config, key, _coerce(key, _walk(config, key, f"--config.{key}")[1], text), f"--config.{key}")
  return config


def validate(config) -> schema.Config:
  """The typed Config of a ConfigDict (every value checked; the first bad one named in one
  line); a Config is returned as it is."""
  if isinstance(config, schema.Config):
    return config
  if not isinstance(config, ml_collections.ConfigDict):
    raise UserError(f"config: get_config() must return an ml_collections.ConfigDict, got {type(config).__name__}")
  return schema.from_dict(config.to_dict())


def to_configdict(config: schema.Config) -> ml_collections.ConfigDict:
  """A Config as a ConfigDict again, to edit with set_path or overrides."""
  return ml_collections.ConfigDict(schema.to_dict(config))
