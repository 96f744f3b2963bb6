"""`l2cds collect`: a transition dataset of one system, by batched rollouts (collect.py)."""

import pathlib
import time

from l2cds_jax import systems
from l2cds_jax.errors import UserError
from l2cds_jax.io import writing
from l2cds_jax.runtime import memory
from l2cds_jax.data import protocol
from l2cds_jax.cli import args as args_lib


def add_cli(subparsers):
  p = subparsers.add_parser("collect", help="collect a transition dataset (npz) by batched rollouts",
                            description="Batched collection of a transition dataset: jax.vmap over the episodes of one loop, "
                            "under the data protocol (noise, pushes, burn-in; reset on a fall).")
  p.add_argument("--system", required=True, help=f"one of {', '.join(systems.NAMES)}")
  p.add_argument("--episodes", type=args_lib.at_least(1), default=protocol.Protocol.episodes,
                 help="episodes R, each from a reset")
  p.add_argument("--horizon", type=args_lib.at_least(1), default=protocol.Protocol.horizon,
                 help="recorded control steps H per episode (0.05 s each; a gait cycle is 20)")
  args_lib.seed(p, protocol.Protocol.seed, "PRNG seed of the resets, noise and pushes (episode e: fold_in(seed, e))")
  p.add_argument("--out", required=True, help="output .npz file")
  p.add_argument("--policy", default=None,
                 help="policy directory, or 'reference' for open-loop PD tracking (default: the shipped policy)")
  p.add_argument("--reference", metavar="GAIT.npz", default=None,
                 help="the reference cycle a biped tracks (`l2cds retarget`; default: the one --policy was "
                      "trained on, else the built reference)")
  p.add_argument("--action-noise", type=float, default=None, help="σ of the Gaussian action noise, in the action's units (rad on a biped's servo targets, N·m on the "
                      "pendulum's torque) (default: the system's own, 0.05 / 10)")
  p.add_argument("--push-every", type=args_lib.at_least(0), default=protocol.Protocol.push_every,
                 help="control steps between pushes, counted from the reset (0: none)")
  p.add_argument("--push-scale", type=float, default=None, help="push scale p, in the pushed velocity's units (m/s of a biped's root, rad/s of the pendulum's "
                      "θ̇) (default: the system's own, 1 / 4)")
  p.add_argument("--burn-in", type=args_lib.at_least(0), default=protocol.Protocol.burn_in,
                 help="control steps run but not recorded after each reset")
  p.add_argument("--noise-shape", choices=protocol.NOISE_SHAPES, default=protocol.Protocol.noise_shape,
                 help="action noise: an independent draw per joint, or one scalar for all (the original's)")
  p.add_argument("--record-falls", action="store_true",
                 help="record through falls instead of resetting the episode (the data then hold fallen states)")
  p.add_argument("--chunk", type=args_lib.at_least(1), default=protocol.CHUNK, help="episodes per compiled batch")
  p.add_argument("--force", action="store_true", help="overwrite an existing --out")
  args_lib.progress(p)
  args_lib.several_processes(p)
  p.set_defaults(func=run)


def run(args):
  from l2cds_jax.data import collect as collect_lib  # JAX and MJX: after the parse
  from l2cds_jax.data import dataset
  from l2cds_jax.runtime import hosts
  from l2cds_jax.policies.resolve import resolve_policy, system_for

  out = pathlib.Path(args.out)
  if out.suffix != ".npz":
    raise UserError(f"--out {out}: a dataset file must end in .npz")
  args_lib.not_an_input("--out", out, args)
  writing.refuse_existing([out], args.force)  # a link too: with --force, written where it points
  args_lib.join_processes(args)
  system = system_for(args.system, args.policy, args.reference)
  plan = protocol.Protocol(episodes=args.episodes, horizon=args.horizon, burn_in=args.burn_in,
                  action_noise=args.action_noise, push_every=args.push_every,
                  push_scale=args.push_scale, seed=args.seed, noise_shape=args.noise_shape,
                  reset_on_fall=not args.record_falls).resolved(system, name=args_lib.flag)
  # The recorded rows: the burn-in is run, not kept, so it costs time and no memory.
  chunk = min(args.chunk, plan.episodes)
  floats = 2 * system.state_dim + 2
  memory.check(4 * floats * (plan.episodes * plan.horizon * 2 + chunk * plan.horizon * 3),
                  f"collect --episodes {plan.episodes} --horizon {plan.horizon}",
                  "ask for fewer episodes or a shorter horizon (or a smaller --chunk)")
  policy, name = resolve_policy(system, args.policy)
  start = time.time()
  # The first chunk compiles the rollout first: a minute or two for a biped on a CPU.
  args_lib.status(args, f"collect: {plan.episodes} episodes x {plan.burn_in} + {plan.horizon} steps of "
                  f"{system.name} (compiling the rollout first)")
  data = collect_lib.collect(system, policy, plan, chunk=args.chunk, policy_name=name,
                             progress=args_lib.show_progress(args))
  if not hosts.is_writer():  # every process collected its share; process 0 writes
    return 0
  if getattr(system, "reference_path", None):  # which cycle the biped tracked
    data.meta["reference"] = system.reference_path
  dataset.save(out, data, force=args.force)
  fell, falls = data.meta["fallen_episodes"], data.meta["fall_resets"]
  # Recorded through falls, an episode is never reset, so falls are not counted.
  falls_said = ("recorded through falls (not counted)" if args.record_falls
                else f"{fell} fell ({falls} reset(s) after a fall)")
  print(f"wrote {out}: {len(data)} transitions of {system.name} (state size {system.state_dim}), "
        f"{plan.episodes} episodes, {falls_said}, {time.time() - start:.1f} s")
  return 0
