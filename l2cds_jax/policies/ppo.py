"""PPO (brax) on a biped env: `train_and_save(cfg, out_dir)`.

The config (experiments/policies/ppo_<system>.py) holds every hyperparameter; it is written
beside the checkpoint. The latest parameters are saved at every evaluation, so a run stopped
early still leaves a usable policy.

Walking first, pushes after: with `walk_timesteps` > 0 a first stage trains without pushes
(in training and in its evaluations) and its policy is written to `<out>/walk/`; the second
stage starts from it (normaliser, policy and value) with the config's pushes and trains for
`num_timesteps` more. Calm walking is quick to learn; recovering from pushes is the hard part,
and learning it from a policy that already walks costs far fewer steps than from scratch.

A reference file (`reference` in the config, `policy train --reference`: systems/reference.py)
replaces the biped's built reference: its digest goes into the config as `reference_sha256`,
and every stage's directory keeps a copy (reference.POLICY_COPY) that its envs train on and that
evaluation and collection read back (policies/resolve.py), so a policy always runs on the cycle
it learned. `target_speed` (m/s, optional) replaces the reference's own root speed in the reward.
"""

import json
import pathlib
import time

import jax
from brax.training.agents.ppo import train as brax_ppo

from l2cds_jax.errors import UserError
from l2cds_jax.io import tensorboard, paths, writing
from l2cds_jax.config import schema
from l2cds_jax.policies import checkpoint
from l2cds_jax.policies import reward as reward_lib
from l2cds_jax.policies.env import BipedEnv
from l2cds_jax.systems import reference as reference_lib

BIPEDS = ("walker2d", "ostrich2d")


def default_config_path(system: str) -> pathlib.Path:
  return paths.EXPERIMENTS_DIR / "policies" / f"ppo_{system}.py"


def reward_weights(cfg):
  """The original's weights, with any of velocity/orientation/pose replaced by the config's."""
  w = reward_lib.WEIGHTS[cfg.system]
  return w.replace(**{k: float(cfg[f"reward_{k}"]) for k in ("velocity", "orientation", "pose", "velocity_width")
                      if f"reward_{k}" in cfg})


def make_envs(cfg, reference=None):
  """(training env, evaluation env) of `cfg`, on the reference file `reference` (None: the
  biped's built reference)."""
  w = reward_weights(cfg)
  lag = float(cfg.get("lag_limit", 0.0))
  common = dict(action_scale=cfg.action_scale, lag_limit=lag, weights=w,
                action_rate=float(cfg.get("reward_action_rate", 0.0)),
                backend=cfg.get("backend", "mjx"), mirror=bool(cfg.get("mirror", False)),
                reference=reference, target_speed=float(cfg.get("target_speed", 0.0)) or None)
  kw = dict(common, action_noise=cfg.train_action_noise, push_scale=cfg.train_push_scale)
  # Evaluation runs the perturbations the stage aims at, so its reward tracks that bar.
  eval_kw = dict(common, action_noise=cfg.eval_action_noise, push_scale=cfg.eval_push_scale)
  return BipedEnv(cfg.system, **kw), BipedEnv(cfg.system, **eval_kw)


WALK_STAGE = "walk"  # subdirectory of the first, push-free stage


def stages(cfg, out_dir):
  """[(config, directory)] of the PPO stages of `cfg`: one, or walking then pushes."""
  out_dir = pathlib.Path(out_dir)
  if int(cfg.get("walk_timesteps", 0)) <= 0:
    return [(cfg, out_dir)]
  walk, push = cfg.copy_and_resolve_references(), cfg.copy_and_resolve_references()
  walk.num_timesteps, walk.num_evals = int(cfg.walk_timesteps), int(cfg.walk_num_evals)
  walk.train_push_scale = walk.eval_push_scale = 0.0
  # The walking stage's own action-rate weight (default: the config's): a penalty from step 0
  # taxes the exploration noise of fresh networks, so the shipped configs smooth the gait in
  # the pushed stage only.
  walk.reward_action_rate = float(cfg.get("walk_reward_action_rate", cfg.get("reward_action_rate", 0.0)))
  walk.walk_timesteps = 0
  push.walk_timesteps = 0
  push.restore_from = str(out_dir / WALK_STAGE)
  return [(walk, out_dir / WALK_STAGE), (push, out_dir)]


def train_and_save(cfg, out_dir, log=print):
  """Trains every stage of `cfg` (checked by `validate`) into `out_dir`; returns the
  last stage's summary, with the summed wall time and env steps of all stages."""
  if cfg.system not in BIPEDS:
    raise UserError(f"policy training is for the bipeds {BIPEDS}, not {cfg.system!r}")
  if cfg.get("reference"):  # every stage's config records which file it trains on
    cfg = cfg.copy_and_resolve_references()
    cfg.reference_sha256 = reference_lib.read(cfg.reference)[1]
  plan = stages(cfg, out_dir)
  total_s, total_steps, summary = 0.0, 0, {}
  for i, (stage_cfg, stage_dir) in enumerate(plan):
    if len(plan) > 1:
      log(f"stage {i + 1}/{len(plan)}: {stage_cfg.num_timesteps:,d} env steps, "
          f"pushes {stage_cfg.train_push_scale} -> {stage_dir}", flush=True)
    summary = train_stage(stage_cfg, stage_dir, log)
    total_s += summary["wall_s"]
    total_steps += summary.get("step", 0)
  summary.update(total_wall_s=round(total_s, 1), total_steps=total_steps, stages=len(plan))
  writing.write_text(pathlib.Path(out_dir) / "summary.json", json.dumps(summary, indent=2) + "\n")
  return summary


def train_stage(cfg, out_dir, log=print):
  """Trains one stage into `out_dir`: its checkpoint, progress.jsonl, curves and summary.json."""
  out_dir = pathlib.Path(out_dir)
  out_dir.mkdir(parents=True, exist_ok=True)
  env, eval_env = make_envs(cfg, keep_reference(cfg, out_dir))
  progress_path = out_dir / "progress.jsonl"
  progress_path.write_text("")
  board = tensorboard.Curves(out_dir)  # TensorBoard events beside progress.jsonl
  t0 = time.time()
  last = {}
  progress = _progress_writer(progress_path, board, t0, last, log)

  def save_params(step, make_policy, params):
    del make_policy
    checkpoint.save(out_dir, params, int(step), env.observation_size, env.action_size, cfg)

  make_policy, params, _ = brax_ppo.train(
      restore_params=_warm_start(cfg, log), environment=env, eval_env=eval_env,
      **{key: getattr(cfg, key) for key in PPO_ARGUMENTS}, deterministic_eval=True,
      network_factory=checkpoint.network_factory(cfg), progress_fn=progress, policy_params_fn=save_params)
  del make_policy
  board.close()
  step = int(last.get("step", cfg.num_timesteps))
  checkpoint.save(out_dir, params, step, env.observation_size, env.action_size, cfg)
  summary = dict(last, wall_s=round(time.time() - t0, 1))
  writing.write_text(out_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
  return summary


def keep_reference(cfg, out_dir):
  """The copy of cfg.reference kept in `out_dir` (reference.POLICY_COPY), written there after
  its digest is checked against cfg.reference_sha256; None for the built reference."""
  if not cfg.get("reference"):
    return None
  data, sha, _ = reference_lib.read(cfg.reference)
  if sha != cfg.get("reference_sha256", sha):
    raise UserError(f"{cfg.reference}: changed since the training started (sha256 {sha[:12]}, "
                    f"was {str(cfg.get('reference_sha256'))[:12]}); retrain")
  copy = pathlib.Path(out_dir) / reference_lib.POLICY_COPY
  with writing.atomic_path(copy, force=True) as tmp:
    tmp.write_bytes(data)
  return copy


# The config keys handed to brax's ppo.train under their own names.
PPO_ARGUMENTS = ("num_timesteps", "episode_length", "num_envs", "num_eval_envs", "num_evals",
                 "unroll_length", "batch_size", "num_minibatches", "num_updates_per_batch",
                 "learning_rate", "entropy_cost", "discounting", "gae_lambda", "clipping_epsilon",
                 "max_grad_norm", "reward_scaling", "normalize_observations", "seed")


def _warm_start(cfg, log):
  """The parameters of `restore_from` (normaliser, policy and value), or None: a second stage
  with other reward weights starts from the first's networks."""
  if not cfg.get("restore_from"):
    return None
  restore = jax.tree.map(jax.numpy.asarray, checkpoint.restore(cfg.restore_from)[0])
  log(f"warm start from {cfg.restore_from}", flush=True)
  return restore


def _progress_writer(progress_path, board, t0, last, log):
  """brax's progress_fn: each evaluation's scalars as a line of `progress_path`, TensorBoard
  curves and one log line; `last` keeps the latest row for the stage's summary."""

  def progress(step, metrics):
    row = {"step": int(step), "time_s": round(time.time() - t0, 1)}
    row.update({k: float(v) for k, v in metrics.items()
                if k.startswith("eval/") and "std" not in k and jax.numpy.ndim(v) == 0})
    last.update(row)
    with open(progress_path, "a") as f:
      f.write(json.dumps(row) + "\n")
    board.write(row["step"], {"ppo": {k: v for k, v in row.items() if k != "step"}})
    log(f"step {row['step']:>10,d}  t {row['time_s']:7.1f}s  "
        f"reward {row.get('eval/episode_reward', float('nan')):8.2f}  "
        f"len {row.get('eval/avg_episode_length', float('nan')):6.1f}  "
        f"pose {row.get('eval/episode_r_pose', float('nan')):7.1f}  "
        f"v_x/step {row.get('eval/episode_v_x', float('nan')) / max(row.get('eval/avg_episode_length', 1.0), 1.0):5.2f}",
        flush=True)

  return progress


def validate(cfg):
  """Refuses a PPO config that brax cannot train, in one line naming the key: every value
  typed and in range, and the batch arithmetic brax asserts (checked before any work)."""
  num, choice = schema.check_number, schema.check_choice

  def get(key):
    if key not in cfg:
      raise UserError(f"config {key}: missing")
    return cfg[key]

  ints = ("num_timesteps", "episode_length", "num_envs", "num_eval_envs", "num_evals",
          "unroll_length", "batch_size", "num_minibatches", "num_updates_per_batch")
  for key in ints:
    num(key, get(key), integer=True, lo=1, hi=10 ** 12)
  num("seed", get("seed"), integer=True, lo=schema.SEED_RANGE[0], hi=schema.SEED_RANGE[1])
  for key in ("learning_rate", "clipping_epsilon", "reward_scaling", "init_noise_std", "action_scale"):
    if not num(key, get(key), lo=0.0) > 0:
      raise UserError(f"config {key}: must be > 0, got {cfg[key]}")
  for key in ("discounting", "gae_lambda"):
    num(key, get(key), lo=0.0, hi=1.0)
  for key in ("entropy_cost", "train_action_noise", "train_push_scale", "eval_action_noise",
              "eval_push_scale"):
    num(key, get(key), lo=0.0)
  for key in ("lag_limit", "reward_velocity", "reward_orientation", "reward_pose", "reward_velocity_width",
              "reward_action_rate", "walk_reward_action_rate", "target_speed"):
    if key in cfg:
      num(key, cfg[key], lo=0.0)
  if get("max_grad_norm") is not None and not num("max_grad_norm", cfg.max_grad_norm, lo=0.0) > 0:
    raise UserError(f"config max_grad_norm: must be > 0 (or None), got {cfg.max_grad_norm}")
  choice("backend", cfg.get("backend", "mjx"), ("native", "mjx"))
  for key in ("normalize_observations", "mirror"):
    if not isinstance(cfg.get(key, False), bool):
      raise UserError(f"config {key}: expected true/false, got {cfg[key]!r}")
  for key in ("policy_hidden", "value_hidden"):
    layers = get(key)
    if not isinstance(layers, (tuple, list)) or not layers:
      raise UserError(f"config {key}: expected a tuple of layer widths, got {layers!r}")
    for i, h in enumerate(layers):
      num(f"{key}[{i}]", h, integer=True, lo=1, hi=65_536)
  walk = num("walk_timesteps", cfg.get("walk_timesteps", 0), integer=True, lo=0, hi=10 ** 12)
  if walk:
    num("walk_num_evals", get("walk_num_evals"), integer=True, lo=1, hi=10 ** 6)
  ref = cfg.get("reference", "")
  if not isinstance(ref, str):
    raise UserError(f"config reference: expected a reference cycle file, got {ref!r}")
  if ref:
    reference_lib.load(ref, cfg.system)  # refused here, before any output is touched
  restore = cfg.get("restore_from", "")
  if not isinstance(restore, str) or (restore and not (pathlib.Path(restore) / "checkpoint").is_dir()):
    raise UserError(f"config restore_from: {restore!r} is no policy directory (no checkpoint/ in it)")
  if restore and walk:
    raise UserError("config restore_from and walk_timesteps exclude each other: the walking "
                    "stage starts from fresh networks")
  # brax's own asserts, said in the config's terms.
  if (cfg.batch_size * cfg.num_minibatches) % cfg.num_envs:
    raise UserError(f"config batch_size x num_minibatches ({cfg.batch_size} x {cfg.num_minibatches}) "
                    f"must be a multiple of num_envs ({cfg.num_envs})")
  devices = jax.device_count()
  for key in ("num_envs", "num_eval_envs"):
    if cfg[key] % devices:
      raise UserError(f"config {key} ({cfg[key]}) must be a multiple of the device count ({devices})")
