"""`l2cds policy train|evaluate`: train a biped's walking policy with brax PPO, or measure one."""

import argparse
import json
import pathlib
import shlex
import sys
import time

import jax

from l2cds_jax import config as config_lib
from l2cds_jax import paths, protocol
from l2cds_jax.errors import UserError
from l2cds_jax.policies import evaluate

# What `policy train` writes in --out (policies/train.py, policies/checkpoint.py), and the
# evaluations `make policies` writes beside it (stale once the policy is retrained, so --force
# removes them too).
OURS = ("checkpoint", ".checkpoint.tmp", ".checkpoint.old", "config.json", "progress.jsonl",
        "summary.json", "COMMAND.txt", "walk", "evaluation.json", "evaluation_walk.json")


def _ours(path):
  return path.name in OURS or path.name.startswith("events.out.tfevents.")


def validate(cfg):
  """Refuses a PPO config that brax cannot train, in one line naming the key: every value
  typed and in range, and the batch arithmetic brax asserts (checked before any work)."""
  num, choice = config_lib._number, config_lib._choice

  def get(key):
    if key not in cfg:
      raise UserError(f"config {key}: missing")
    return cfg[key]

  ints = ("num_timesteps", "episode_length", "num_envs", "num_eval_envs", "num_evals",
          "unroll_length", "batch_size", "num_minibatches", "num_updates_per_batch")
  for key in ints:
    num(key, get(key), integer=True, lo=1, hi=10 ** 12)
  num("seed", get("seed"), integer=True, lo=config_lib.SEED_RANGE[0], hi=config_lib.SEED_RANGE[1])
  for key in ("learning_rate", "clipping_epsilon", "reward_scaling", "init_noise_std", "action_scale"):
    if not num(key, get(key), lo=0.0) > 0:
      raise UserError(f"config {key}: must be > 0, got {cfg[key]}")
  for key in ("discounting", "gae_lambda"):
    num(key, get(key), lo=0.0, hi=1.0)
  for key in ("entropy_cost", "train_action_noise", "train_push_scale", "eval_action_noise",
              "eval_push_scale"):
    num(key, get(key), lo=0.0)
  for key in ("lag_limit", "reward_velocity", "reward_orientation", "reward_pose", "reward_velocity_width",
              "reward_action_rate", "walk_reward_action_rate"):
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


def _train(args, extra):
  from l2cds_jax.policies import train  # brax: imported when a policy trains, not to build the CLI

  config_path = pathlib.Path(args.config) if args.config else train.default_config_path(args.system)
  cfg = config_lib.apply_overrides(config_lib.load(str(config_path)), extra)
  if cfg.get("system") != args.system:
    raise UserError(f"{config_path} is a config for {cfg.get('system')!r}, not {args.system!r}")
  validate(cfg)
  out = pathlib.Path(args.out)
  # Every check before --out is touched; --force removes only what a policy training wrote.
  paths.remove(paths.claim_dir(out, args.force, _ours, "policy train",
                               hint="it may hold a policy; pass --force to train over it"))
  print(f"training {args.system} -> {out} with {config_path}", flush=True)
  print(cfg, flush=True)
  t0 = time.time()
  summary = train.train_and_save(cfg, out)
  command = "l2cds " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if args.command is None else args.command
  paths.write_text(out / "COMMAND.txt",
      f"{command}\n\n"
      f"env steps: {summary.get('step')}\n"
      f"final eval reward (64 episodes, <=1000 steps, noise + pushes): {summary.get('eval/episode_reward')}\n"
      f"final eval episode length: {summary.get('eval/avg_episode_length')}\n"
      f"wall clock: {time.time() - t0:.0f} s\n")
  print(json.dumps(summary, indent=2))
  return 0


def _evaluate(args):
  result = evaluate.evaluate_cli(args)
  print(json.dumps(result, indent=2))
  return 0


def add_cli(subparsers):
  p = subparsers.add_parser("policy", help="train or evaluate a biped's walking policy (PPO)")
  sub = p.add_subparsers(dest="policy_verb", required=True, parser_class=type(p))

  t = sub.add_parser("train", help="train a walking policy with brax PPO; --config.KEY=VALUE "
                                   "overrides a config value (e.g. --config.num_timesteps=1000000)")
  t.add_argument("--system", required=True, choices=("walker2d", "ostrich2d"))
  t.add_argument("--out", required=True, help="policy directory to write")
  t.add_argument("--config", help="config file with get_config() "
                                  "(default experiments/policies/ppo_<system>.py)")
  t.add_argument("--force", action="store_true", help="train over a policy already in --out")
  t.add_argument("--command", help=argparse.SUPPRESS, default=None)
  t.set_defaults(func=_train, accepts_overrides=True)

  e = sub.add_parser("evaluate", help="fall rate, speed and gait period under noise and pushes")
  e.add_argument("--system", required=True, choices=("walker2d", "ostrich2d"))
  e.add_argument("--policy", help="policy directory (default: the shipped one), or 'reference'")
  e.add_argument("--episodes", type=int, default=64)
  e.add_argument("--steps", type=int, default=1000)
  e.add_argument("--seed", type=int, default=1)
  e.add_argument("--push-every", type=int, default=protocol.PUSH_EVERY,
                 help=f"control steps between pushes (default {protocol.PUSH_EVERY}, the protocol's; 0: none)")
  e.add_argument("--json", help="also write the result to this json file")
  e.add_argument("--png", help="also write a filmstrip PNG of episode 0")
  e.add_argument("--mp4", help="also write an mp4 of episode 0")
  e.add_argument("--force", action="store_true", help="overwrite existing --json/--png/--mp4 files")
  e.set_defaults(func=_evaluate)
