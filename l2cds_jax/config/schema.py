"""The run config, typed: frozen dataclasses whose fields hold each setting's default, its meaning
and its check side by side.

An experiment's ml_collections ConfigDict (loader.py loads it and applies `--config.a.b=v`
overrides) becomes a `Config` once, at the edge (`from_dict`, which checks every value and
names the key of the first bad one); everything after reads typed fields, and the loss takes
its `LossConfig` whole. `to_dict` gives the config back as plain data, defaults filled in:
config.json records it (`to_json`, read back by `from_json`) and the pipeline fingerprints it. Adding a setting: a field here (its
default, doc and check), its use, its test. The dicts inside are read-only mappings, so a
Config is neither hashable nor picklable: hand it to jax inside a closure (functools.partial),
not as a static argument.
"""

import dataclasses
import difflib
import json
import math
import types

from l2cds_jax import systems as systems_lib
from l2cds_jax.errors import UserError
from l2cds_jax.data import protocol

LOSS_TERMS = ("ae", "nn", "fd", "pv", "speed", "match")
OPTIONAL_TERMS = ("match",)  # a full weights dict may leave these out: they weigh 0
MATCHES = ("sinkhorn", "mmd")  # the match term's divergences (losses.match_loss)
ACTIVATIONS = ("relu", "leaky_relu", "tanh", "elu", "gelu", "silu")
SQUASHES = ("tanh", "none")
TEMPO_INITS = ("equal", "data")  # where model.tempo's rates start (train.initial_tempo)
LR_SCHEDULES = ("constant", "cosine")
MEMBERS_LOOPS = ("vmap", "map")  # how a step runs its members (train_step.batched_step)
REDUCTIONS = ("paper", "original")  # how losses reduce over coordinates (losses.py)
SCALES = ("full", "cpu", "smoke")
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


def check_flag(key, value):
  if not isinstance(value, bool):
    raise UserError(f"config {key}: expected true/false, got {value!r}")
  return value


def check_mapping(key, value):
  """A read-only copy of the mapping `value`, mappings inside it too (a frozen config holds no
  dict one could change, nor one it shares with the ConfigDict it came from)."""
  if not _is_mapping(value):
    raise UserError(f"config {key}: expected a dict, got {value!r}")
  return _frozen(value)


def _is_mapping(value):
  return hasattr(value, "keys") and hasattr(value, "items")


def _frozen(value):
  if _is_mapping(value):
    return types.MappingProxyType({k: _frozen(v) for k, v in value.items()})
  if isinstance(value, (tuple, list)):
    return type(value)(_frozen(v) for v in value)
  return value


def check_weights(key, value, base=None):
  """A {term: weight >= 0} dict over LOSS_TERMS; with `base`, a partial dict over it."""
  value = check_mapping(key, value)
  unknown = sorted(set(value) - set(LOSS_TERMS))
  if unknown:
    raise UserError(f"config {key}: unknown term {unknown[0]!r} (terms: {', '.join(LOSS_TERMS)})")
  required = [k for k in LOSS_TERMS if k not in OPTIONAL_TERMS]
  if base is None and not set(required) <= set(value):
    raise UserError(f"config {key}: needs a weight for each of {', '.join(required)}")
  out = dict(base or {k: 0.0 for k in OPTIONAL_TERMS})
  for k, v in value.items():
    out[k] = check_number(f"{key}.{k}", v, lo=0.0)
  return types.MappingProxyType(out)


def _check_hidden(key, value):
  if not isinstance(value, (tuple, list)) or not value:
    raise UserError(f"config {key}: expected a tuple of layer widths, got {value!r}")
  return tuple(check_number(f"{key}[{i}]", h, integer=True, lo=1, hi=65_536) for i, h in enumerate(value))


def setting(default, doc, check=None, *, later=False):
  """A field: its default, what it means, and `check(key, value)` -> the value to keep. `later`:
  added after workdirs were first fingerprinted, so at its default it stays out of the
  fingerprint (stage_cache.fingerprint) and a workdir made before it existed is still its own."""
  kind = {"default_factory": lambda: dict(default)} if isinstance(default, dict) else {"default": default}
  return dataclasses.field(**kind, metadata={"doc": doc, "check": check, "later": later})


def number(default, doc, *, integer=False, lo=None, hi=None, later=False):
  return setting(default, doc, lambda key, v: check_number(key, v, integer=integer, lo=lo, hi=hi), later=later)


def choice(default, choices, doc, *, later=False):
  return setting(default, doc, lambda key, v: check_choice(key, v, choices), later=later)


def flag(default, doc, *, later=False):
  return setting(default, doc, check_flag, later=later)


class Section:
  """A config section: every field checked as it is set (so a section built by hand is checked
  too), its errors naming `PREFIX.field`; then `check()`, for rules between fields."""
  PREFIX = ""

  def __post_init__(self):
    for f in dataclasses.fields(self):
      check = f.metadata.get("check")
      if f.init and check is not None:
        object.__setattr__(self, f.name, check(self.key(f.name), getattr(self, f.name)))
    self.check()

  def key(self, name):
    return f"{self.PREFIX}.{name}" if self.PREFIX else name

  def check(self):
    """Rules that tie fields together (none by default)."""


@dataclasses.dataclass(frozen=True)
class ModelConfig(Section):
  """The networks: per-system encoders and decoders around one shared latent dynamics F."""
  PREFIX = "model"
  latent_dim: int = number(2, "the shared latent's size", integer=True, lo=1, hi=4096)
  hidden: tuple = setting((256, 256), "the hidden layers' widths of every network", _check_hidden)
  activation: str = choice("relu", ACTIVATIONS, "the hidden layers' activation")
  # Tanh on the encoder bounds the shared latent (the paper's "Tanh at the output"); the decoder
  # emits standard-scaled states, which leave (-1, 1) routinely, so linear.
  encoder_out: str = choice("tanh", SQUASHES, "the encoders' output squash")
  decoder_out: str = choice("none", SQUASHES, "the decoders' output squash")
  dynamics_out: str = choice("tanh", SQUASHES, "F's output squash")
  tempo: bool = flag(False, "each system advances along the shared F at its own learnt rate: "
                     "s'_{t+1} = s'_t + τ_k F(s'_t) (false: the paper's, every τ 1)", later=True)
  tempo_init: str = choice("equal", TEMPO_INITS, "where the learnt rates start: 'equal' (every τ 1) or "
                           "'data' (τ_k = T_1 / T_k, each system's cycle of T_k steps measured from its "
                           "training states' autocorrelation)", later=True)

  def check(self):
    if self.tempo_init != "equal" and not self.tempo:
      raise UserError(f"config model.tempo_init: {self.tempo_init!r} starts the learnt rates, which "
                      "model.tempo turns on; set model.tempo=True or leave tempo_init 'equal'")


@dataclasses.dataclass(frozen=True)
class LossConfig(Section):
  """The objective: the four L2CDS terms, their schedule and the options beyond the paper."""
  PREFIX = "loss"
  weights: dict = setting(dict(ae=1.0, nn=1.0, fd=1.0, pv=1.0, speed=0.0, match=0.0),
                          "{term: weight} over LOSS_TERMS (match may be left out: 0, off)", check_weights)
  noise: float = number(0.0, "σ of the Gaussian noise on the decoders' and F's inputs", lo=0.0)
  nn_block: int = number(256, "rows of the NN search's distance blocks (its memory)", integer=True, lo=1, hi=2 ** 20)
  reduction: str = choice("paper", REDUCTIONS, "'paper': sums over coordinates; 'original': AE/FD/PV "
                          "means, as the paper's code")
  dynamics_start: int = number(0, "FD and PV weigh 0 before this step", integer=True, lo=0, hi=10 ** 9)
  dynamics_ramp: int = number(0, "then ramp linearly to their weights over this many steps",
                              integer=True, lo=0, hi=10 ** 9)
  speed_with_dynamics: bool = flag(False, "the speed term follows that schedule too", later=True)
  speed_target: float = number(1.0, "the mean latent step length ‖F‖ the speed term asks for (the "
                               "original code's 1)", lo=0.0, later=True)
  nn_trim: float = number(0.0, "in [0, 1): in each direction of the NN term, that fraction of the "
                          "batch's rows farthest from their nearest neighbour is left out of the mean, "
                          "so states with no counterpart stop pulling the encoders (0: the paper's)", later=True)
  nn_trim_factor: float = number(0.0, "0, or >= 1: instead of a fraction, the rows farther from their "
                                 "neighbour than this factor x the direction's median distance are left "
                                 "out (0: off)", lo=0.0, later=True)
  nn_trim_start: int = number(0, "the step from which either trim applies; the NN term is the plain one "
                              "before it, so the codes meet first", integer=True, lo=0, hi=10 ** 9, later=True)
  decoder_noise_scale: dict = setting({}, "{system: factor}: that system's decoder sees σ x factor on its "
                                      "input, F still σ ({}: every factor 1, the paper's)",
                                      check_mapping, later=True)
  match: str = choice("sinkhorn", MATCHES, "the match term's divergence between each pair of systems' "
                      "batches of codes, which weighs where their mass sits (not in the paper)", later=True)
  match_blur: float = number(0.3, "its length scale in latent units: Sinkhorn's ε = blur², MMD's kernels "
                             "of widths blur x (1/2, 1, 2)", lo=1e-3, hi=1e3, later=True)
  match_blur_start: float = number(0.0, "0 (off), or the blur the match term starts from, annealed "
                                   "geometrically to match_blur over match_anneal_steps: coarse to fine, so "
                                   "the clouds meet as wholes before their details do", lo=0.0, hi=1e3, later=True)
  match_anneal_steps: int = number(0, "the steps of that annealing", integer=True, lo=0, hi=10 ** 9, later=True)
  match_points: int = number(512, "the codes per system it compares, a random subset of the batch (0: the "
                             "whole batch; Sinkhorn's cost grows with its square)", integer=True, lo=0,
                             hi=2 ** 20, later=True)
  match_iterations: int = number(500, "about the most iterations each of Sinkhorn's three solves takes (it stops "
                                 "sooner once converged)",
                                 integer=True, lo=1, hi=10 ** 6, later=True)

  def check(self):
    if self.match_blur_start and not self.match_anneal_steps:
      raise UserError(f"config loss.match_blur_start: {self.match_blur_start} anneals the blur over "
                      "loss.match_anneal_steps, which is 0; set it, or match_blur_start 0 (off)")
    if not 0.0 <= self.nn_trim < 1.0:
      raise UserError(f"config loss.nn_trim: must be in [0, 1), got {self.nn_trim}")
    if 0.0 < self.nn_trim_factor < 1.0:
      raise UserError(f"config loss.nn_trim_factor: must be 0 (off) or >= 1 (a factor on the median "
                      f"distance), got {self.nn_trim_factor}")
    if self.nn_trim_start and not (self.nn_trim_factor or self.nn_trim):
      raise UserError(f"config loss.nn_trim_start ({self.nn_trim_start}): it starts a trim, but neither "
                      "loss.nn_trim nor loss.nn_trim_factor is set")
    if self.nn_trim_factor > 0 and self.nn_trim > 0:
      raise UserError(f"config loss: nn_trim ({self.nn_trim}) and nn_trim_factor ({self.nn_trim_factor}) "
                      "are two ways to leave rows out of the NN term; set one")
    for name, factor in self.decoder_noise_scale.items():
      check_number(f"loss.decoder_noise_scale.{name}", factor, lo=0.0, hi=1e3)

  def decoder_noise_factors(self, systems):
    """decoder_noise_scale as a tuple in `systems`' order (None when every factor is 1, so the
    loss is the paper's as written)."""
    factors = tuple(float(self.decoder_noise_scale.get(n, 1.0)) for n in systems)
    return None if all(f == 1.0 for f in factors) else factors


@dataclasses.dataclass(frozen=True)
class TrainConfig(Section):
  """The optimiser and the loop."""
  PREFIX = "train"
  steps: int = number(10_000, "optimiser steps", integer=True, lo=1, hi=10 ** 9)
  batch_size: int = number(4096, "states per system per step", integer=True, lo=1, hi=2 ** 20)
  lr: float = number(3e-4, "RAdam's step size", lo=0.0)
  lr_schedule: str = choice("constant", LR_SCHEDULES, "'cosine': a decay from lr to lr x lr_final")
  lr_final: float = number(0.1, "the cosine's final fraction of lr", lo=0.0, hi=1.0)
  decoder_lr_scale: float = number(1.0, "the decoders' step size relative to lr", lo=1e-6, hi=1e3)
  log_every: int = number(100, "steps per logged chunk", integer=True, lo=1, hi=10 ** 9)
  checkpoint_every: int = number(1000, "steps between checkpoints (a multiple of log_every)",
                                 integer=True, lo=1, hi=10 ** 9)
  holdout_episodes: int = number(5, "the last episodes of each dataset, not trained on", integer=True,
                                 lo=0, hi=10 ** 6)
  eval_every: int = number(500, "how often the held-out latent overlap is logged (a multiple of "
                           "log_every)", integer=True, lo=1, hi=10 ** 9)
  candidates: int = number(1, "restarts per member: each trains this many candidates (seeds seed, "
                           "seed + 1000, ...) to train.choose_at and keeps the one of the best held-out "
                           "label-free figures (core/holdout.py)", integer=True, lo=1, hi=64, later=True)
  choose_at: int = number(0, "the step at which the candidates are compared (a multiple of log_every, "
                          "below train.steps; with candidates > 1)", integer=True, lo=0, hi=10 ** 9, later=True)
  members_loop: str = choice("vmap", MEMBERS_LOOPS, "'vmap': the members batched into one program's "
                             "products; 'map': one after another in it (the same numbers, whichever "
                             "is faster on the device)", later=True)

  def check(self):
    for k in ("checkpoint_every", "eval_every"):
      if getattr(self, k) % self.log_every:
        raise UserError(f"config train.{k} ({getattr(self, k)}) must be a positive multiple of "
                        f"train.log_every ({self.log_every})")
    if not self.lr > 0:
      raise UserError(f"config train.lr: must be > 0, got {self.lr}")
    if self.candidates > 1:
      if not 0 < self.choose_at < self.steps or self.choose_at % self.log_every:
        raise UserError(f"config train.choose_at ({self.choose_at}): with train.candidates "
                        f"{self.candidates} it must be a positive multiple of train.log_every "
                        f"({self.log_every}) below train.steps ({self.steps})")
      if self.holdout_episodes < 1:
        raise UserError("config train.candidates: the candidates are compared on held-out episodes; "
                        "train.holdout_episodes must be at least 1")


_DATA = protocol.data_config()  # the protocol's defaults (protocol.py states them)


@dataclasses.dataclass(frozen=True)
class DataConfig(Section):
  """What the experiment pipeline collects (protocol.py); `l2cds train` ignores it. System i of
  an experiment collects with seed + i x seed_stride."""
  PREFIX = "data"
  train_episodes: int = number(_DATA["train_episodes"], "training episodes per system",
                               integer=True, lo=1, hi=10 ** 7)
  horizon: int = number(_DATA["horizon"], "recorded steps per episode", integer=True, lo=1, hi=10 ** 7)
  burn_in: int = number(_DATA["burn_in"], "steps run before recording", integer=True, lo=0, hi=10 ** 7)
  push_every: int = number(_DATA["push_every"], "steps between pushes (0: none)",
                           integer=True, lo=0, hi=10 ** 7)
  test_episodes: int = number(_DATA["test_episodes"], "test episodes per system",
                              integer=True, lo=1, hi=10 ** 7)
  train_seed: int = number(_DATA["train_seed"], "the training split's seed", integer=True, lo=SEED_RANGE[0], hi=SEED_RANGE[1])
  test_seed: int = number(_DATA["test_seed"], "the test split's seed", integer=True, lo=SEED_RANGE[0], hi=SEED_RANGE[1])
  seed_stride: int = number(_DATA["seed_stride"], "seed offset between the systems", integer=True, lo=0, hi=10 ** 7)


@dataclasses.dataclass(frozen=True)
class OutputsConfig(Section):
  """What the pipeline reports beyond MSNN."""
  PREFIX = "outputs"
  figures: bool = flag(True, "figures and videos (and the latents they draw)")
  ablation_table: bool = flag(False, "the ablation table")
  mirror: bool = flag(False, "the wedges' mirror score")
  video_frames: int = number(200, "the most frames a video shows (rendering is the figures' cost)",
                             integer=True, lo=1, hi=10 ** 6, later=True)


@dataclasses.dataclass(frozen=True)
class Member:
  """One run among those trained together: its seed and loss weights and noise."""
  name: str
  group: str
  seed: int
  weights: dict
  noise: float


def _check_systems(systems):
  if not isinstance(systems, (tuple, list)) or not all(isinstance(s, str) for s in systems):
    raise UserError(f"config systems: expected a tuple of system names, got {systems!r}")
  systems = tuple(systems)
  if len(systems) < 2:
    raise UserError(f"config systems: need at least 2 systems, got {list(systems)}")
  if len(set(systems)) != len(systems):
    raise UserError(f"config systems: repeated name in {list(systems)}")
  for name in systems:
    if name not in systems_lib.NAMES:
      raise UserError(f"config systems: unknown system {name!r}; known systems: {', '.join(systems_lib.NAMES)}")
  return systems


def _check_members(key, value):
  if not isinstance(value, (list, tuple)):
    raise UserError(f"config {key}: expected a list of dicts, got {value!r}")
  return tuple(check_mapping(f"{key}[{i}]", m) for i, m in enumerate(value))


SECTIONS = {"model": ModelConfig, "loss": LossConfig, "train": TrainConfig, "data": DataConfig,
            "outputs": OutputsConfig}


@dataclasses.dataclass(frozen=True)
class Config(Section):
  """A whole run: the systems, the sections, and the members trained together."""
  systems: tuple = setting(("wedges_a", "wedges_b"), "the systems, in the order the model lists them (>= 2)",
                           lambda key, v: _check_systems(v))
  state_dims: dict = setting({}, "{system: its state size}; a system left out takes its own "
                             "(systems.state_dim)", check_mapping)
  seed: int = number(0, "the seed of a lone run", integer=True, lo=SEED_RANGE[0], hi=SEED_RANGE[1])
  model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
  loss: LossConfig = dataclasses.field(default_factory=LossConfig)
  train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
  members: tuple = setting((), "() for one run; or {name, seed, group?, weights?, noise?} dicts trained "
                           "together in one program (weights/noise default to loss')", _check_members)
  data: DataConfig = dataclasses.field(default_factory=DataConfig)
  outputs: OutputsConfig = dataclasses.field(default_factory=OutputsConfig)
  scale: str = choice("full", SCALES, "the scale the experiment was loaded at (config.at_scale)")
  runs: tuple = dataclasses.field(init=False, repr=False, compare=False)  # members, expanded

  def check(self):
    systems = self.systems
    for name in self.state_dims:
      if name not in systems:
        raise UserError(f"config state_dims: {name!r} is not one of the systems ({', '.join(systems)})")
    dims = {name: check_number(f"state_dims.{name}", self.state_dims[name], integer=True, lo=1, hi=10_000)
            if name in self.state_dims else systems_lib.state_dim(name) for name in systems}
    object.__setattr__(self, "state_dims", types.MappingProxyType(dims))
    for name in self.loss.decoder_noise_scale:
      if name not in systems:
        raise UserError(f"config loss.decoder_noise_scale: {name!r} is not one of the systems "
                        f"({', '.join(systems)})")
    for k in ("train_seed", "test_seed"):
      check_number(f"data.{k}", getattr(self.data, k), integer=True, lo=SEED_RANGE[0],
                   hi=SEED_RANGE[1] - self.data.seed_stride * len(systems))
    object.__setattr__(self, "runs", tuple(_expand_members(self)))
    for run in self.runs:
      if run.weights["pv"] > 0 and self.model.latent_dim % 2:
        raise UserError(f"config model.latent_dim={self.model.latent_dim} is odd, but the PV loss (member "
                        f"{run.name!r}, weight {run.weights['pv']}) splits the latent into pose and "
                        f"velocity halves; use an even latent_dim or set loss.weights.pv=0")

  @property
  def matches(self):
    """Whether any member weighs the match term (only then is it built into the step)."""
    return any(run.weights["match"] > 0 for run in self.runs)


def _expand_members(config):
  """The runs `config.members` asks for; one named "run" (the config's seed) when it is empty."""
  out = []
  for i, m in enumerate(config.members or [dict(name="run", seed=config.seed)]):
    unknown = set(m) - {"name", "group", "seed", "weights", "noise"}
    if unknown:
      raise UserError(f"config members[{i}]: unknown key(s) {', '.join(sorted(unknown))}")
    for k in ("name", "group"):
      if k in m and (not isinstance(m[k], str) or not m[k]):
        raise UserError(f"config members[{i}].{k}: expected a non-empty string, got {m[k]!r}")
    name = m.get("name", f"member{i}")
    out.append(Member(
        name=name, group=m.get("group", name),
        seed=check_number(f"members[{i}].seed", m.get("seed", config.seed), integer=True,
                          lo=SEED_RANGE[0], hi=SEED_RANGE[1]),
        weights=dict(check_weights(f"members[{i}].weights", m.get("weights", {}), base=config.loss.weights)),
        noise=check_number(f"members[{i}].noise", m.get("noise", config.loss.noise), lo=0.0)))
  names = [m.name for m in out]
  if len(set(names)) != len(names):
    raise UserError(f"config members: names must be unique, got {names}")
  return out


def _build(cls, d, prefix=""):
  """cls from the mapping `d`: a key it lacks takes its default; one it does not know is refused,
  naming a close one."""
  d = check_mapping(prefix.rstrip(".") or "config", d)
  names = [f.name for f in dataclasses.fields(cls) if f.init]
  for key in d:
    if key not in names:
      near = difflib.get_close_matches(str(key), names, n=1)
      raise UserError(f"config {prefix}{key}: no such key" + (f" (did you mean {near[0]!r}?)" if near else ""))
  kwargs = {k: (_build(SECTIONS[k], v, f"{k}.") if k in SECTIONS and cls is Config else v) for k, v in d.items()}
  return cls(**kwargs)


def from_dict(d) -> Config:
  """A checked Config from a config's plain dict (ConfigDict.to_dict(), or config.json's)."""
  return _build(Config, d)


def to_dict(config) -> dict:
  """The config as plain data (its expanded runs left out), as config.json holds it: the dict
  it was built from with every default filled in (state sizes for its systems, a member's
  optional terms at 0). A new dict, which the caller may change."""
  out = {f.name: _plain(getattr(config, f.name)) for f in dataclasses.fields(config) if f.init}
  if isinstance(config, Config):
    out["members"] = list(out["members"])
  return out


def _plain(value):
  if isinstance(value, Section):
    return to_dict(value)
  if _is_mapping(value):
    return {k: _plain(v) for k, v in value.items()}
  if isinstance(value, (tuple, list)):
    return type(value)(_plain(v) for v in value)
  return value


def later_keys():
  """{key path: default} of the settings added after workdirs were first fingerprinted (a
  member's optional loss terms too): left out of a fingerprint while at their defaults."""
  out = {("loss", "weights", term): 0.0 for term in OPTIONAL_TERMS}
  for section, cls in SECTIONS.items():
    for f in dataclasses.fields(cls):
      if f.metadata.get("later"):
        out[section, f.name] = f.default_factory() if f.default is dataclasses.MISSING else f.default
  return out


def to_json(config, runtime=None) -> str:
  """The config as JSON; `runtime` (where the run ran: devices, processes, mesh) is recorded
  beside it under "runtime", which from_json sets aside."""
  d = to_dict(config)
  if runtime is not None:
    d["runtime"] = runtime
  return dict_to_json(d)


def dict_to_json(d) -> str:
  """A config's dict as to_json writes it (the pipeline fingerprints this text)."""
  return json.dumps(d, indent=2, sort_keys=True, default=list)


# Settings that runs once recorded and that are gone, with the value that behaves as today.
RETIRED = {("loss", "speed_systems"): "all"}


def from_json(text: str) -> Config:
  """A config written by to_json. Keys added since the file was written take their defaults
  (which keep the earlier behaviour: sums over coordinates, no FD/PV warm-up, constant lr)."""
  try:
    d = json.loads(text)
    d.pop("runtime", None)
    for (section, key), default in RETIRED.items():
      if d.get(section, {}).get(key, default) != default:
        raise UserError(f"{section}.{key}={d[section][key]!r}: a setting l2cds no longer has")
      d.get(section, {}).pop(key, None)
    return from_dict(d)
  except (json.JSONDecodeError, TypeError, ValueError, AttributeError) as e:
    raise UserError(f"config.json: not a config written by l2cds ({type(e).__name__}: {e})") from None
  except UserError as e:
    raise UserError(f"config.json: {e}") from None
