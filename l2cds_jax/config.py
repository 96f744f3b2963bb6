"""Experiment configs: load `experiments/NAME.py`, apply `--config.a.b=v` overrides, validate.

A config file defines `get_config()` returning an ml_collections ConfigDict with

  systems      tuple of system names, in the order the model lists them (>= 2)
  state_dims   {name: state size}; every dataset for `name` must have this many columns
  model        latent_dim, hidden, activation, encoder_out, decoder_out, dynamics_out
  loss         weights {ae, nn, fd, pv, speed}, noise (σ), nn_block, reduction ("paper":
               sums over coordinates; "original": AE/FD/PV means, as the paper's code),
               dynamics_start / dynamics_ramp (FD and PV weigh 0 before step dynamics_start,
               then ramp linearly to their weights over dynamics_ramp steps)
  train        steps, batch_size, lr, lr_schedule ("constant" | "cosine"), lr_final (the
               cosine's final fraction of lr), log_every, checkpoint_every, holdout_episodes
               (the last episodes of each dataset, not trained on), eval_every (how often the
               held-out latent overlap is logged)
  seed         the seed of a lone run
  members      [] for one run; or a list of {name, seed, group?, weights?, noise?} trained
               together in one vmapped program (weights/noise default to `loss`)
"""

import ast
import dataclasses
import importlib.util
import json
import pathlib

import ml_collections

from l2cds_jax import paths
from l2cds_jax.errors import UserError

LOSS_TERMS = ("ae", "nn", "fd", "pv", "speed")
ACTIVATIONS = ("relu", "leaky_relu", "tanh", "elu", "gelu", "silu")
SQUASHES = ("tanh", "none")
LR_SCHEDULES = ("constant", "cosine")
REDUCTIONS = ("paper", "original")  # how losses reduce over coordinates (losses.py)
KNOWN_SYSTEMS = ("walker2d", "ostrich2d", "pendulum", "wedges_a", "wedges_b")


def base_config() -> ml_collections.ConfigDict:
  """Defaults shared by every experiment (the paper's model and optimiser)."""
  c = ml_collections.ConfigDict()
  c.systems = ("wedges_a", "wedges_b")
  c.state_dims = {"wedges_a": 2, "wedges_b": 2}
  c.seed = 0
  c.model = ml_collections.ConfigDict(dict(
      latent_dim=2, hidden=(256, 256), activation="relu",
      # Tanh on the encoder bounds the shared latent (the paper's "Tanh at the output");
      # the decoder emits standard-scaled states, which leave (-1, 1) routinely, so linear.
      encoder_out="tanh", decoder_out="none", dynamics_out="tanh"))
  c.loss = ml_collections.ConfigDict(dict(
      weights=dict(ae=1.0, nn=1.0, fd=1.0, pv=1.0, speed=0.0), noise=0.0, nn_block=256,
      reduction="paper", dynamics_start=0, dynamics_ramp=0))
  c.train = ml_collections.ConfigDict(dict(
      steps=10_000, batch_size=4096, lr=3e-4, lr_schedule="constant", lr_final=0.1,
      log_every=100, checkpoint_every=1000, holdout_episodes=5, eval_every=500))
  c.members = []
  # What the experiment pipeline collects (l2cds_jax/pipeline.py; `l2cds train` ignores it):
  # the protocol of collect.py; system i collects with seed + i * seed_stride.
  c.data = ml_collections.ConfigDict(dict(
      train_episodes=500, horizon=200, burn_in=40, push_every=61, test_episodes=5,
      train_seed=0, test_seed=1000, seed_stride=0))
  # What the pipeline reports beyond MSNN: figures and videos, the ablation table, the
  # wedges' mirror score.
  c.outputs = ml_collections.ConfigDict(dict(figures=True, ablation_table=False, mirror=False))
  c.scale = "full"
  return c


SCALES = ("full", "cpu", "smoke")
# A few steps of everything, for the pipeline's own test: not a result.
SMOKE = {"train.steps": 2, "train.batch_size": 64, "train.checkpoint_every": 1,
         "train.log_every": 1, "train.eval_every": 1, "train.holdout_episodes": 0,
         "model.hidden": (32, 32), "data.train_episodes": 2, "data.test_episodes": 1,
         "data.horizon": 40, "data.burn_in": 5}


def set_path(config, key, value):
  """config["a"]["b"] = value for key "a.b"; an unknown key is a UserError."""
  *parents, leaf = key.split(".")
  node = config
  for part in parents:
    if not isinstance(node, (ml_collections.ConfigDict, dict)) or part not in node:
      raise UserError(f"config key {key!r}: no such key")
    node = node[part]
  if not isinstance(node, (ml_collections.ConfigDict, dict)) or leaf not in node:
    raise UserError(f"config key {key!r}: no such key")
  node[leaf] = value


def at_scale(config, scale, cpu):
  """The config at `scale`: "full" as it is (the paper's), "cpu" with the experiment's `cpu`
  settings ({dotted key: value}, sized for a 2-core CPU), "smoke" shrunk to test size."""
  if scale not in SCALES:
    raise UserError(f"scale {scale!r}: not one of {', '.join(SCALES)}")
  for key, value in {"full": {}, "cpu": cpu, "smoke": {**cpu, **SMOKE}}[scale].items():
    set_path(config, key, value)
  config.scale = scale
  return config


def load_module(spec: str):
  """The config module of a file path, or of the name of a file in experiments/ ("wedges")."""
  path = pathlib.Path(spec)
  if not path.is_file():
    named = paths.EXPERIMENTS_DIR / f"{spec}.py"
    if not named.is_file():
      raise UserError(f"config {spec!r}: no such file (nor experiments/{spec}.py)")
    path = named
  module_spec = importlib.util.spec_from_file_location(f"_l2cds_config_{path.stem}", path)
  module = importlib.util.module_from_spec(module_spec)
  try:
    module_spec.loader.exec_module(module)
  except UserError:
    raise
  except Exception as e:
    raise UserError(f"config {path}: failed to load ({type(e).__name__}: {e})") from None
  if not hasattr(module, "get_config"):
    raise UserError(f"config {path}: defines no get_config()")
  module.path = path
  return module


def load(spec: str, scale: str = "full") -> ml_collections.ConfigDict:
  """A config from a file path, or from the name of a file in experiments/ ("wedges"), at
  `scale` (a config file's get_config(scale); one without the argument has only "full")."""
  import inspect

  module = load_module(spec)
  if "scale" in inspect.signature(module.get_config).parameters:
    return module.get_config(scale=scale)
  if scale != "full":
    raise UserError(f"config {module.path}: get_config() takes no scale, so only scale 'full' exists")
  return module.get_config()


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
    return value
  raise UserError(f"--config.{key}: expected a value like {old!r}, got {text!r}")


def apply_overrides(config, extras):
  """Applies `--config.a.b=v` arguments (each the type of the value it replaces)."""
  config = ml_collections.ConfigDict(config.to_dict())
  for arg in extras:
    if not arg.startswith("--config.") or "=" not in arg:
      raise UserError(f"unrecognized argument {arg!r} (overrides look like --config.train.steps=300)")
    key, text = arg[len("--config."):].split("=", 1)
    *parents, leaf = key.split(".")
    node = config
    for part in parents:
      if not isinstance(node, (ml_collections.ConfigDict, dict)) or part not in node:
        raise UserError(f"--config.{key}: no such config key")
      node = node[part]
    if not isinstance(node, (ml_collections.ConfigDict, dict)) or leaf not in node:
      raise UserError(f"--config.{key}: no such config key")
    node[leaf] = _coerce(key, node[leaf], text)
  return config


@dataclasses.dataclass(frozen=True)
class Member:
  """One run among those trained together: its seed and loss configuration."""
  name: str
  group: str
  seed: int
  weights: dict
  noise: float


def members(config) -> list[Member]:
  """The runs a config asks for; one named "run" when `config.members` is empty."""
  base_w = {k: float(config.loss.weights[k]) for k in LOSS_TERMS}
  raw = list(config.members) or [dict(name="run", seed=int(config.seed))]
  out = []
  for i, m in enumerate(raw):
    m = dict(m)
    unknown = set(m) - {"name", "group", "seed", "weights", "noise"}
    if unknown:
      raise UserError(f"config members[{i}]: unknown key(s) {', '.join(sorted(unknown))}")
    weights = dict(base_w)
    for k, v in dict(m.get("weights", {})).items():
      if k not in LOSS_TERMS:
        raise UserError(f"config members[{i}].weights: unknown term {k!r} (terms: {', '.join(LOSS_TERMS)})")
      weights[k] = float(v)
    name = str(m.get("name", f"member{i}"))
    out.append(Member(name=name, group=str(m.get("group", name)), seed=int(m.get("seed", config.seed)),
                      weights=weights, noise=float(m.get("noise", config.loss.noise))))
  names = [m.name for m in out]
  if len(set(names)) != len(names):
    raise UserError(f"config members: names must be unique, got {names}")
  return out


def validate(config):
  """Refuses a config that cannot train, with one line naming the key."""
  systems = tuple(config.systems)
  if len(systems) < 2:
    raise UserError(f"config systems: need at least 2 systems, got {list(systems)}")
  if len(set(systems)) != len(systems):
    raise UserError(f"config systems: repeated name in {list(systems)}")
  for name in systems:
    if name not in KNOWN_SYSTEMS:
      raise UserError(f"config systems: unknown system {name!r}; known systems: {', '.join(KNOWN_SYSTEMS)}")
    if name not in config.state_dims:
      raise UserError(f"config state_dims: no state size for system {name!r}")
    if int(config.state_dims[name]) < 1:
      raise UserError(f"config state_dims.{name}: must be >= 1")
  m = config.model
  if m.latent_dim < 1:
    raise UserError(f"config model.latent_dim: must be >= 1, got {m.latent_dim}")
  if m.activation not in ACTIVATIONS:
    raise UserError(f"config model.activation: {m.activation!r} is not one of {', '.join(ACTIVATIONS)}")
  for k in ("encoder_out", "decoder_out", "dynamics_out"):
    if m[k] not in SQUASHES:
      raise UserError(f"config model.{k}: {m[k]!r} is not one of {', '.join(SQUASHES)}")
  if not m.hidden or any(int(h) < 1 for h in m.hidden):
    raise UserError(f"config model.hidden: need positive layer widths, got {m.hidden}")
  t = config.train
  for k in ("steps", "batch_size", "log_every", "checkpoint_every"):
    if int(t[k]) < 1:
      raise UserError(f"config train.{k}: must be >= 1, got {t[k]}")
  if int(t.holdout_episodes) < 0:
    raise UserError(f"config train.holdout_episodes: must be >= 0, got {t.holdout_episodes}")
  for k in ("checkpoint_every", "eval_every"):
    if int(t[k]) < 1 or t[k] % t.log_every:
      raise UserError(f"config train.{k} ({t[k]}) must be a positive multiple of "
                      f"train.log_every ({t.log_every})")
  if not t.lr > 0:
    raise UserError(f"config train.lr: must be > 0, got {t.lr}")
  if t.lr_schedule not in LR_SCHEDULES:
    raise UserError(f"config train.lr_schedule: {t.lr_schedule!r} is not one of {', '.join(LR_SCHEDULES)}")
  if not 0 <= t.lr_final <= 1:
    raise UserError(f"config train.lr_final: must lie in [0, 1], got {t.lr_final}")
  if config.loss.reduction not in REDUCTIONS:
    raise UserError(f"config loss.reduction: {config.loss.reduction!r} is not one of {', '.join(REDUCTIONS)}")
  for k in ("dynamics_start", "dynamics_ramp"):
    if int(config.loss[k]) < 0:
      raise UserError(f"config loss.{k}: must be >= 0, got {config.loss[k]}")
  if config.loss.nn_block < 1:
    raise UserError(f"config loss.nn_block: must be >= 1, got {config.loss.nn_block}")
  for mem in members(config):
    for k, w in mem.weights.items():
      if w < 0:
        raise UserError(f"config member {mem.name!r}: weight {k} must be >= 0, got {w}")
    if mem.noise < 0:
      raise UserError(f"config member {mem.name!r}: noise must be >= 0, got {mem.noise}")
    if mem.weights["pv"] > 0 and m.latent_dim % 2:
      raise UserError(f"config model.latent_dim={m.latent_dim} is odd, but the PV loss (member "
                      f"{mem.name!r}, weight {mem.weights['pv']}) splits the latent into pose and "
                      f"velocity halves; use an even latent_dim or set loss.weights.pv=0")
  return config


def to_json(config) -> str:
  return json.dumps(config.to_dict(), indent=2, sort_keys=True, default=list)


def from_json(text: str) -> ml_collections.ConfigDict:
  d = json.loads(text)
  c = ml_collections.ConfigDict(d)
  c.systems = tuple(c.systems)
  c.model.hidden = tuple(c.model.hidden)
  return c
