"""`l2cds policy train|evaluate`: train a biped's walking policy with brax PPO, or measure one."""

import argparse
import json
import pathlib
import shlex
import sys
import time

from l2cds_jax import errors
from l2cds_jax.errors import UserError
from l2cds_jax.io import writing
from l2cds_jax.runtime import memory
from l2cds_jax.data import protocol
from l2cds_jax.cli import args as args_lib

# What `policy train` writes in --out (policies/ppo.py, policies/checkpoint.py), and the
# evaluations `make policies` writes beside it (stale once the policy is retrained, so --force
# removes them too).
OURS = ("checkpoint", ".checkpoint.tmp", ".checkpoint.old", "checksums.json", "config.json",
        "progress.jsonl", "summary.json", "COMMAND.txt", "walk", "evaluation.json", "evaluation_walk.json",
        "reference.npz")  # the last: the copy of --reference (systems/reference.py POLICY_COPY)


def _ours(relative):
  """Whether policy train writes the file at `relative` (inside its --out): its own files, the
  checkpoint's content, and the same one level down in walk/ (the walking stage's policy)."""
  parts = pathlib.PurePath(relative).parts
  if parts[0] == "walk" and len(parts) > 1:
    parts = parts[1:]
  if parts[0] in ("checkpoint", ".checkpoint.tmp", ".checkpoint.old"):
    return True
  return len(parts) == 1 and (parts[0] in OURS or parts[0].startswith("events.out.tfevents."))


def _train(args, extra):
  from l2cds_jax.config import loader as config_lib  # JAX, brax: after the parse
  from l2cds_jax.policies import ppo

  config_path = pathlib.Path(args.config) if args.config else ppo.default_config_path(args.system)
  cfg = config_lib.apply_overrides(config_lib.from_file(str(config_path)), extra)
  if cfg.get("system") != args.system:
    raise UserError(f"{config_path} is a config for {cfg.get('system')!r}, not {args.system!r}")
  out = pathlib.Path(args.out)
  if args.reference:  # the policy tracks this cycle instead of the built reference
    cfg.reference = str(pathlib.Path(args.reference).resolve())
    if out.resolve() in pathlib.Path(cfg.reference).parents:
      raise UserError(f"--reference {args.reference}: lies in --out {out}, which policy train clears; "
                      "copy it elsewhere first")
  ppo.validate(cfg)
  # Every check before --out is touched; --force removes only what a policy training wrote.
  writing.remove(writing.claim_dir(out, args.force, _ours, "policy train",
                               hint="it may hold a policy; pass --force to train over it"))
  print(f"training {args.system} -> {out} with {config_path}", flush=True)
  print(cfg, flush=True)
  t0 = time.time()
  summary = ppo.train_and_save(cfg, out)
  command = "l2cds " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if args.command is None else args.command
  writing.write_text(out / "COMMAND.txt",
      f"{command}\n\n"
      f"env steps: {summary.get('step')}\n"
      f"final eval reward (64 episodes, <=1000 steps, noise + pushes): {summary.get('eval/episode_reward')}\n"
      f"final eval episode length: {summary.get('eval/avg_episode_length')}\n"
      f"wall clock: {time.time() - t0:.0f} s\n")
  print(json.dumps(summary, indent=2))
  return 0


def _evaluate(args):
  import jax  # JAX, MJX and MuJoCo's renderer: after the parse
  import numpy as np

  from l2cds_jax.io import render
  from l2cds_jax.policies import walk_eval
  from l2cds_jax.policies.resolve import resolve_policy, system_for

  force = args.force
  for flag, value, suffixes in (("--json", args.json, (".json",)), ("--png", args.png, (".png",)),
                                ("--mp4", args.mp4, (".mp4", ".gif"))):
    if value:
      args_lib.check_suffix(flag, value, suffixes)
  for flag_name in ("--json", "--png", "--mp4"):
    args_lib.not_an_input(flag_name, getattr(args, flag_name[2:]), args)
  writing.refuse_existing([args.json, args.png, args.mp4], force)  # before minutes of rollouts
  system = system_for(args.system, args.policy, args.reference)
  # What run_episodes holds: qpos, qvel, falls and offsets of every step, on the device and the host.
  floats = args.episodes * (args.steps + 1) * (system.nq + system.nv + 1 + system.action_dim)
  memory.check(2 * 4 * floats, f"policy evaluate --episodes {args.episodes} --steps {args.steps}",
                  "ask for fewer --episodes or --steps")
  policy, name = resolve_policy(system, args.policy)
  args_lib.status(args, f"policy evaluate: {args.episodes} episodes x {args.steps} steps of {args.system} "
                        "(compiling the rollout first: a minute or two on a CPU)")
  qp, qv, fl, off = errors.interruptible(walk_eval.run_episodes, system, policy, jax.random.PRNGKey(args.seed),
                                         args.episodes, args.steps, push_every=args.push_every)
  plan = protocol.Protocol().resolved(system)  # the protocol's noise and push of the system
  result = {"schema": walk_eval.SCHEMA, "system": args.system, "policy": name,
            "reference": system.reference_path or "built", "seed": args.seed,
            "action_noise": plan.action_noise, "push_scale": plan.push_scale,
            "push_period": args.push_every,
            **walk_eval.metrics(system, qp, qv, fl, off, getattr(policy, "action_scale", None))}
  text = json.dumps(result, indent=2, allow_nan=False)  # strict JSON: metrics says null, never NaN
  if args.json:
    with writing.atomic_path(args.json, force=force) as tmp:
      pathlib.Path(tmp).write_text(text + "\n")
  if args.png or args.mp4:
    ep = int(np.argmin(fl.any(1)))  # first episode that never falls, else episode 0
    if args.png:  # 10 snapshots 2 control steps apart (one cycle), after the burn-in
      shown = protocol.BURN_IN + 2 * np.arange(10)
      render.save_filmstrip(render.render_qpos(system, qp[ep, shown], 240, 320), args.png,
                            labels=[f"t={t}" for t in shown], force=force)
    if args.mp4:  # 15 s in real time (20 control steps per second)
      frames = render.render_qpos(system, qp[ep, : min(len(qp[ep]), 301)])
      pushes = f"pushes every {args.push_every} steps" if args.push_every else "no pushes"
      render.save_video(render.caption(frames, f"{args.system}, policy {name}: action noise, {pushes}"),
                        args.mp4, force=force)
  print(text)
  for path in (args.json, args.png, args.mp4):  # stderr: stdout holds the JSON alone
    if path:
      sys.stderr.write(f"wrote {path}\n")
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
  t.add_argument("--reference", metavar="GAIT.npz", help="track this reference cycle (`l2cds retarget`) "
                                                        "instead of the built reference; its servo feedforward "
                                                        "is fitted for it and --out keeps a copy")
  t.add_argument("--force", action="store_true", help="train over a policy already in --out")
  args_lib.progress(t)
  t.add_argument("--command", help=argparse.SUPPRESS, default=None)
  t.set_defaults(func=_train, accepts_overrides=True)

  e = sub.add_parser("evaluate", help="fall rate, speed and gait period under noise and pushes")
  e.add_argument("--system", required=True, choices=("walker2d", "ostrich2d"))
  e.add_argument("--policy", help="policy directory (default: the shipped one), or 'reference'")
  e.add_argument("--reference", metavar="GAIT.npz", help="the reference cycle the biped tracks (default: the one "
                                                        "--policy was trained on, else the built reference)")
  e.add_argument("--episodes", type=args_lib.at_least(1), default=64, help="episodes, each from a reset")
  e.add_argument("--steps", type=args_lib.at_least(2 * protocol.BURN_IN + 1), default=1000,
                 help="control steps per episode (0.05 s each)")
  args_lib.seed(e, 1, "PRNG seed of the resets, noise and pushes")
  e.add_argument("--push-every", type=args_lib.at_least(0), default=protocol.PUSH_EVERY,
                 help=f"control steps between pushes (default {protocol.PUSH_EVERY}, the protocol's; 0: none)")
  e.add_argument("--json", help="also write the result to this .json file")
  e.add_argument("--png", help="also write a filmstrip .png of episode 0")
  e.add_argument("--mp4", help="also write a video of episode 0 (.mp4, or .gif)")
  e.add_argument("--force", action="store_true", help="overwrite existing --json/--png/--mp4 files")
  args_lib.progress(e)
  e.set_defaults(func=_evaluate)
