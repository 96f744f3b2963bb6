"""Experiment configs: load `experiments/NAME.py`, apply `--config.a.b=v` overrides, validate.

A config file defines `get_config()` returning an ml_collections ConfigDict with

  systems      tuple of system names, in the order the model lists them (>= 2)
  state_dims   {name: state size}; every dataset for `name` must have this many columns
  model        latent_dim, hidden, activation, encoder_out, decoder_out, dynamics_out,
               tempo (each system advances along the shared F at its own learnt rate:
               s'_{t+1} = s'_t + τ_k F(s'_t); false: the paper's, every τ 1)
  loss         weights {ae, nn, fd, pv, speed, match (optional, 0: off)}, noise (σ), nn_block, reduction ("paper":
               sums over coordinates; "original": AE/FD/PV means, as the paper's code),
               dynamics_start / dynamics_ramp (FD and PV weigh 0 before step dynamics_start,
               then ramp linearly to their weights over dynamics_ramp steps),
               speed_with_dynamics (the speed term follows that schedule too), speed_target
               (the mean latent step length ‖F‖ the speed term asks for; the original code's 1),
               nn_trim (in [0, 1): in each direction of the NN term, that fraction of the batch's
               rows farthest from their nearest neighbour is left out of the mean, so states
               with no counterpart in the other system stop pulling the encoders; 0: the paper's),
               nn_trim_factor (0, or >= 1: instead of a fixed fraction, the rows farther from their
               neighbour than this factor x the direction's median distance are left out, as many
               as the batch holds; 0: off), nn_trim_start (the step from which either trim
               applies; the NN term is the plain one before it, so the codes meet first; 0: from
               the start),
               decoder_noise_scale ({system: factor}: that system's decoder sees σ x factor on its
               input, F still σ; {}: every factor 1, the paper's),
               match ("sinkhorn" | "mmd": the divergence of the match term between each pair of
               systems' batches of codes, which weighs where their mass sits, not only that every
               code has a neighbour; not in the paper), match_blur (its length scale in latent
               units: Sinkhorn's ε = blur², MMD's kernels of widths blur x (1/2, 1, 2)),
               match_points (the codes per system it compares, a random subset of the batch;
               0: the whole batch; Sinkhorn's cost grows with its square), match_iterations
               (Sinkhorn's most iterations: its cost per step once the codes spread)
  train        steps, batch_size, lr, lr_schedule ("constant" | "cosine"), lr_final (the
               cosine's final fraction of lr), decoder_lr_scale (the decoders' step size
               relative to lr), log_every, checkpoint_every, holdout_episodes
               (the last episodes of each dataset, not trained on), eval_every (how often the
               held-out latent overlap is logged), members_loop ("vmap": the members batched
               into one program's products; "map": one member after another inside the same
               jitted program; the same numbers either way, whichever is faster on the device)
  seed         the seed of a lone run
  members      [] for one run; or a list of {name, seed, group?, weights?, noise?} trained
               together in one program (train.members_loop; weights/noise default to `loss`)
"""

import ast
import dataclasses
import difflib
import importlib.util
import inspect
import json
import math
import pathlib
import traceback

import ml_collections
from ml_collections.config_flags import config_path

from l2cds_jax import paths, protocol
from l2cds_jax import systems as systems_lib
from l2cds_jax.errors import UserError

LOSS_TERMS = ("ae", "nn", "fd", "pv", "speed", "match")
OPTIONAL_TERMS = ("match",)  # a full weights dict may leave these out: they weigh 0
MATCHES = ("sinkhorn", "mmd")  # the match term's divergences (losses.match_loss)
ACTIVATIONS = ("relu", "leaky_relu", "tanh", "elu", "gelu", "silu")
SQUASHES = ("tanh", "none")
LR_SCHEDULES = ("constant", "cosine")
MEMBERS_LOOPS = ("vmap", "map")  # how a step runs its members (train_step.batched_step)
REDUCTIONS = ("paper", "original")  # how losses reduce over coordinates (losses.py)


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
      encoder_out="tanh", decoder_out="none", dynamics_out="tanh", tempo=False))
  c.loss = ml_collections.ConfigDict(dict(
      weights=dict(ae=1.0, nn=1.0, fd=1.0, pv=1.0, speed=0.0, match=0.0), noise=0.0, nn_block=256,
      reduction="paper", dynamics_start=0, dynamics_ramp=0, speed_with_dynamics=False,
      speed_target=1.0, nn_trim=0.0, nn_trim_factor=0.0, nn_trim_start=0,
      decoder_noise_scale={}, match="sinkhorn", match_blur=0.3, match_points=512,
      match_iterations=500))
  c.train = ml_collections.ConfigDict(dict(
      steps=10_000, batch_size=4096, lr=3e-4, lr_schedule="constant", lr_final=0.1, decoder_lr_scale=1.0,
      log_every=100, checkpoint_every=1000, holdout_episodes=5, eval_every=500, members_loop="vmap"))
  c.members = []
  # What the experiment pipeline collects (l2cds_jax/pipeline.py; `l2cds train` ignores it):
  # the protocol of protocol.py; system i collects with seed + i * seed_stride.
  c.data = ml_collections.ConfigDict(protocol.data_config())
  # What the pipeline reports beyond MSNN: figures and videos, the ablation table, the
  # wedges' mirror score.
  # video_frames: the most frames a video of the figures stage shows (rendering is the stage's cost)
  c.outputs = ml_collections.ConfigDict(dict(figures=True, ablation_table=False, mirror=False,
                                             video_frames=200))
  c.scale = "full"
  return c


SCALES = ("full", "cpu", "smoke")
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
  if scale not in SCALES:
    raise UserError(f"scale {scale!r}: not one of {', '.join(SCALES)}")
  for key, value in {"full": {}, "cpu": cpu, "smoke": {**cpu, **SMOKE}}[scale].items():
    set_path(config, key, value)
  config.scale = scale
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


def load(spec: str, scale: str = "full") -> ml_collections.ConfigDict:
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
  return config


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


@dataclasses.dataclass(frozen=True)
class Member:
  """One run among those trained together: its seed and loss configuration."""
  name: str
  group: str
  seed: int
  weights: dict
  noise: float


SEED_RANGE = (0, 2 ** 32 - 1)  # jax.random.PRNGKey keeps 32 bits: 2^32 would act as 0


def check_number(key, value, *, integer=False, lo=None, hi=None):
  """value as an int/float, checked: the right type, finite, within [lo, hi]."""
  ok = isinstance(value, (int, float)) and not isinstance(value, bool)
  if integer:
    ok = ok and float(value).is_integer()
  if not ok or (isinstance(value, float) and not math.isfinite(value)):
    raise UserError(f"config {key}: expected {'an integer' if integer else 'a finite number'}, got {value!r}")
  value = int(value) if integer else float(value)
  if (lo is not None and value < lo) or (hi is not None and value > hi):
    bounds = f"[{lo}, {hi}]" if hi is not None else f">= {lo}"
    raise UserError(f"config {key}: must be {bounds}, got {value}")
  return value


def check_choice(key, value, choices):
  if not isinstance(value, str) or value not in choices:
    raise UserError(f"config {key}: {value!r} is not one of {', '.join(choices)}")
  return value


def _mapping(key, value):
  if not isinstance(value, (dict, ml_collections.ConfigDict)):
    raise UserError(f"config {key}: expected a dict, got {value!r}")
  return dict(value)


def _weights(key, value, base=None):
  """A {term: weight >= 0} dict; with `base`, a partial dict over it."""
  value = _mapping(key, value)
  unknown = sorted(set(value) - set(LOSS_TERMS))
  if unknown:
    raise UserError(f"config {key}: unknown term {unknown[0]!r} (terms: {', '.join(LOSS_TERMS)})")
  required = [k for k in LOSS_TERMS if k not in OPTIONAL_TERMS]
  if base is None and not set(required) <= set(value):
    raise UserError(f"config {key}: needs a weight for each of {', '.join(required)}")
  out = dict(base or {k: 0.0 for k in OPTIONAL_TERMS})
  for k, v in value.items():
    out[k] = check_number(f"{key}.{k}", v, lo=0.0)
  return out


def decoder_noise_scale(config):
  """loss.decoder_noise_scale as a tuple in config.systems' order (None when every factor is 1,
  so the loss is the paper's as written)."""
  scales = dict(config.loss.get("decoder_noise_scale", {}))
  factors = tuple(float(scales.get(n, 1.0)) for n in config.systems)
  return None if all(f == 1.0 for f in factors) else factors


def members(config) -> list[Member]:
  """The runs a config asks for; one named "run" when `config.members` is empty."""
  base_w = _weights("loss.weights", config.loss.weights)
  base_noise = check_number("loss.noise", config.loss.noise, lo=0.0)
  seed = check_number("seed", config.seed, integer=True, lo=SEED_RANGE[0], hi=SEED_RANGE[1])
  raw = config.members
  if not isinstance(raw, (list, tuple)):
    raise UserError(f"config members: expected a list of dicts, got {raw!r}")
  raw = list(raw) or [dict(name="run", seed=seed)]
  out = []
  for i, m in enumerate(raw):
    m = _mapping(f"members[{i}]", m)
    unknown = set(m) - {"name", "group", "seed", "weights", "noise"}
    if unknown:
      raise UserError(f"config members[{i}]: unknown key(s) {', '.join(sorted(unknown))}")
    for k in ("name", "group"):
      if k in m and (not isinstance(m[k], str) or not m[k]):
        raise UserError(f"config members[{i}].{k}: expected a non-empty string, got {m[k]!r}")
    name = m.get("name", f"member{i}")
    out.append(Member(
        name=name, group=m.get("group", name),
        seed=check_number(f"members[{i}].seed", m.get("seed", seed), integer=True, lo=SEED_RANGE[0], hi=SEED_RANGE[1]),
        weights=_weights(f"members[{i}].weights", m.get("weights", {}), base=base_w),
        noise=check_number(f"members[{i}].noise", m.get("noise", base_noise), lo=0.0)))
  names = [m.name for m in out]
  if len(set(names)) != len(names):
    raise UserError(f"config members: names must be unique, got {names}")
  return out


FREE_KEYS = ("state_dims", "loss.weights", "loss.decoder_noise_scale")  # keyed by systems or loss terms


def _missing(config, reference, prefix=""):
  """The first key of `reference` (a ConfigDict) that `config` lacks, dotted; None if none."""
  for key, value in reference.items():
    if not isinstance(config, (dict, ml_collections.ConfigDict)) or key not in config:
      return prefix + key
    if isinstance(value, ml_collections.ConfigDict) and prefix + key not in FREE_KEYS:
      found = _missing(config[key], value, f"{prefix}{key}.")
      if found:
        return found
  return None


def validate(config):
  """Refuses a config that cannot train, with one line naming the key and the problem: every
  value is checked for its type and range, nested overrides (members, dicts, tuples) too."""
  if not isinstance(config, ml_collections.ConfigDict):
    raise UserError(f"config: get_config() must return an ml_collections.ConfigDict, got {type(config).__name__}")
  reference = base_config()
  for section in ("data", "outputs", "scale"):  # the pipeline's keys: optional for training
    del reference[section]
  missing = _missing(config, reference)
  if missing:
    raise UserError(f"config {missing}: missing (start from l2cds_jax.config.base_config())")
  systems = config.systems
  if not isinstance(systems, (tuple, list)) or not all(isinstance(s, str) for s in systems):
    raise UserError(f"config systems: expected a tuple of system names, got {systems!r}")
  systems = tuple(systems)
  if len(systems) < 2:
    raise UserError(f"config systems: need at least 2 systems, got {list(systems)}")
  if len(set(systems)) != len(systems):
    raise UserError(f"config systems: repeated name in {list(systems)}")
  state_dims = _mapping("state_dims", config.state_dims)
  for name in systems:
    if name not in systems_lib.NAMES:
      raise UserError(f"config systems: unknown system {name!r}; known systems: {', '.join(systems_lib.NAMES)}")
    if name not in state_dims:
      raise UserError(f"config state_dims: no state size for system {name!r}")
    check_number(f"state_dims.{name}", state_dims[name], integer=True, lo=1, hi=10_000)
  m = config.model
  check_number("model.latent_dim", m.latent_dim, integer=True, lo=1, hi=4096)
  check_choice("model.activation", m.activation, ACTIVATIONS)
  for k in ("encoder_out", "decoder_out", "dynamics_out"):
    check_choice(f"model.{k}", m[k], SQUASHES)
  if not isinstance(m.tempo, bool):
    raise UserError(f"config model.tempo: expected true/false, got {m.tempo!r}")
  if not isinstance(m.hidden, (tuple, list)) or not m.hidden:
    raise UserError(f"config model.hidden: expected a tuple of layer widths, got {m.hidden!r}")
  for i, h in enumerate(m.hidden):
    check_number(f"model.hidden[{i}]", h, integer=True, lo=1, hi=65_536)
  t = config.train
  check_number("train.steps", t.steps, integer=True, lo=1, hi=10 ** 9)
  check_number("train.batch_size", t.batch_size, integer=True, lo=1, hi=2 ** 20)
  check_number("train.log_every", t.log_every, integer=True, lo=1, hi=10 ** 9)
  check_number("train.holdout_episodes", t.holdout_episodes, integer=True, lo=0, hi=10 ** 6)
  for k in ("checkpoint_every", "eval_every"):
    if check_number(f"train.{k}", t[k], integer=True, lo=1, hi=10 ** 9) % t.log_every:
      raise UserError(f"config train.{k} ({t[k]}) must be a positive multiple of "
                      f"train.log_every ({t.log_every})")
  if not check_number("train.lr", t.lr, lo=0.0) > 0:
    raise UserError(f"config train.lr: must be > 0, got {t.lr}")
  check_choice("train.lr_schedule", t.lr_schedule, LR_SCHEDULES)
  check_choice("train.members_loop", t.members_loop, MEMBERS_LOOPS)
  check_number("train.lr_final", t.lr_final, lo=0.0, hi=1.0)
  check_number("train.decoder_lr_scale", t.decoder_lr_scale, lo=1e-6, hi=1e3)
  loss = config.loss
  check_choice("loss.reduction", loss.reduction, REDUCTIONS)
  scales = _mapping("loss.decoder_noise_scale", loss.get("decoder_noise_scale", {}))
  for name, factor in scales.items():
    if name not in systems:
      raise UserError(f"config loss.decoder_noise_scale: {name!r} is not one of the systems ({', '.join(systems)})")
    check_number(f"loss.decoder_noise_scale.{name}", factor, lo=0.0, hi=1e3)
  for k in ("dynamics_start", "dynamics_ramp"):
    check_number(f"loss.{k}", loss[k], integer=True, lo=0, hi=10 ** 9)
  check_number("loss.nn_block", loss.nn_block, integer=True, lo=1, hi=2 ** 20)
  check_number("loss.speed_target", loss.speed_target, lo=0.0)
  if not 0.0 <= check_number("loss.nn_trim", loss.nn_trim) < 1.0:
    raise UserError(f"config loss.nn_trim: must be in [0, 1), got {loss.nn_trim}")
  factor = check_number("loss.nn_trim_factor", loss.nn_trim_factor, lo=0.0)
  if 0.0 < factor < 1.0:
    raise UserError(f"config loss.nn_trim_factor: must be 0 (off) or >= 1 (a factor on the median "
                    f"distance), got {factor}")
  start = check_number("loss.nn_trim_start", loss.nn_trim_start, integer=True, lo=0, hi=10 ** 9)
  if start and not (factor or loss.nn_trim):
    raise UserError(f"config loss.nn_trim_start ({loss.nn_trim_start}): it starts a trim, but neither "
                    "loss.nn_trim nor loss.nn_trim_factor is set")
  if factor > 0 and loss.nn_trim > 0:
    raise UserError(f"config loss: nn_trim ({loss.nn_trim}) and nn_trim_factor ({factor}) are two "
                    "ways to leave rows out of the NN term; set one")
  check_choice("loss.match", loss.match, MATCHES)
  check_number("loss.match_blur", loss.match_blur, lo=1e-3, hi=1e3)
  check_number("loss.match_points", loss.match_points, integer=True, lo=0, hi=2 ** 20)
  check_number("loss.match_iterations", loss.match_iterations, integer=True, lo=1, hi=10 ** 6)
  if not isinstance(loss.speed_with_dynamics, bool):
    raise UserError(f"config loss.speed_with_dynamics: must be true or false, got {loss.speed_with_dynamics!r}")
  if "data" in config:
    d = config.data
    for k in ("train_episodes", "horizon", "test_episodes"):
      check_number(f"data.{k}", d[k], integer=True, lo=1, hi=10 ** 7)
    for k in ("burn_in", "push_every", "seed_stride"):
      check_number(f"data.{k}", d[k], integer=True, lo=0, hi=10 ** 7)
    for k in ("train_seed", "test_seed"):
      check_number(f"data.{k}", d[k], integer=True, lo=SEED_RANGE[0],
              hi=SEED_RANGE[1] - d.seed_stride * len(systems))
  if "outputs" in config and "video_frames" in config.outputs:
    check_number("outputs.video_frames", config.outputs.video_frames, integer=True, lo=1, hi=10 ** 6)
  for mem in members(config):
    if mem.weights["pv"] > 0 and m.latent_dim % 2:
      raise UserError(f"config model.latent_dim={m.latent_dim} is odd, but the PV loss (member "
                      f"{mem.name!r}, weight {mem.weights['pv']}) splits the latent into pose and "
                      f"velocity halves; use an even latent_dim or set loss.weights.pv=0")
  return config


def to_json(config, runtime=None) -> str:
  """The config as JSON; `runtime` (where the run ran: devices, processes, mesh) is recorded
  beside it under "runtime", which from_json sets aside."""
  d = config.to_dict()
  if runtime is not None:
    d["runtime"] = runtime
  return dict_to_json(d)


def dict_to_json(d) -> str:
  """A config's dict as to_json writes it (pipeline.py fingerprints this text)."""
  return json.dumps(d, indent=2, sort_keys=True, default=list)


def _fill(config, defaults):
  """Adds the keys of `defaults` that `config` lacks (recursively), in place."""
  for key, value in defaults.items():
    if key not in config:
      config[key] = value
    elif isinstance(value, ml_collections.ConfigDict) and isinstance(config[key], ml_collections.ConfigDict):
      _fill(config[key], value)


def from_json(text: str) -> ml_collections.ConfigDict:
  """A config written by to_json. Keys added since the file was written take their defaults
  (which keep the earlier behaviour: sums over coordinates, no FD/PV warm-up, constant lr)."""
  try:
    d = json.loads(text)
    d.pop("runtime", None)
    c = ml_collections.ConfigDict(d)
    _fill(c, base_config())
    c.systems = tuple(c.systems)
    c.model.hidden = tuple(c.model.hidden)
  except (json.JSONDecodeError, TypeError, ValueError, AttributeError) as e:
    raise UserError(f"config.json: not a config written by l2cds ({type(e).__name__}: {e})") from None
  return c
