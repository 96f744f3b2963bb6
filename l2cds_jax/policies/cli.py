"""`l2cds policy train|evaluate`: train a biped's walking policy with brax PPO, or measure one."""

import json
import pathlib
import shlex
import sys
import time

from l2cds_jax import protocol
from l2cds_jax.errors import UserError


def _train(args, extra):
  from l2cds_jax import config as config_lib
  from l2cds_jax.policies import train

  config_path = pathlib.Path(args.config) if args.config else train.default_config_path(args.system)
  cfg = config_lib.apply_overrides(config_lib.load(str(config_path)), extra)
  if cfg.system != args.system:
    raise UserError(f"{config_path} is a config for {cfg.system!r}, not {args.system!r}")
  out = pathlib.Path(args.out)
  if (out / "checkpoint").exists() and not args.force:
    raise UserError(f"{out} already holds a policy; pass --force to train over it")
  print(f"training {args.system} -> {out} with {config_path}", flush=True)
  print(cfg, flush=True)
  t0 = time.time()
  summary = train.train_and_save(cfg, out)
  command = "l2cds " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if args.command is None else args.command
  (out / "COMMAND.txt").write_text(
      f"{command}\n\n"
      f"env steps: {summary.get('step')}\n"
      f"final eval reward (64 episodes, <=1000 steps, noise + pushes): {summary.get('eval/episode_reward')}\n"
      f"final eval episode length: {summary.get('eval/avg_episode_length')}\n"
      f"wall clock: {time.time() - t0:.0f} s\n")
  print(json.dumps(summary, indent=2))
  return 0


def _evaluate(args):
  from l2cds_jax.policies import evaluate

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
  t.add_argument("--command", help=argparse_suppress(), default=None)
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
  e.set_defaults(func=_evaluate)


def argparse_suppress():
  import argparse
  return argparse.SUPPRESS
