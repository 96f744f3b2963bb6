"""`l2cds export`: latent codes of every system, and a latent rollout decoded into every system.

Keys of the output npz (one member; --member picks which):
  z_<system>         (N, latent)     codes of the given states
  rollout_z          (T + 1, latent) s'_{t+1} = s'_t + F(s'_t) from the encoded start state
  rollout_<system>   (T + 1, d)      that rollout decoded into each system (raw state space);
                                     with the per-system tempo (model.tempo), each system's
                                     rollout runs at its own rate, s'_{t+1} = s'_t + τ F(s'_t)
  meta               JSON: member, step, start system and index, steps
"""

import json

import jax
import jax.numpy as jnp
import numpy as np

from l2cds_jax import cli_args, dataset, paths, resources, rundir
from l2cds_jax import model as model_lib
from l2cds_jax.errors import UserError


def export(run, states, steps, start_system, start_index=0, member=0):
  """{key: array} as described in the module docstring. states: {system: raw (N, d)}."""
  spec, params = run.spec, rundir.member_params(run, member)
  out = {}
  for name, s in states.items():
    out[f"z_{name}"] = np.asarray(model_lib.encode(spec, params, name, run.scalers[name].scale(jnp.asarray(s))))
  z0 = jnp.asarray(out[f"z_{start_system}"][start_index])
  rollout = jax.jit(lambda p, z, name: model_lib.latent_rollout(spec, p, z, steps, name),
                    static_argnums=2)
  # One rollout per tempo: without model.tempo every system decodes the first system's.
  rollouts = {n: np.asarray(rollout(params, z0, n)) for n in (spec.systems if spec.tempo else spec.systems[:1])}
  out["rollout_z"] = rollouts[spec.systems[0]]
  for name in spec.systems:
    zs = rollouts.get(name, out["rollout_z"])
    out[f"rollout_{name}"] = np.asarray(run.scalers[name].unscale(model_lib.decode(spec, params, name, zs)))
  return out


def add_cli(subparsers):
  p = cli_args.run_reader(subparsers, "export", "latent codes and a decoded latent rollout, to npz",
                          "Encode each --data file's states, and simulate the latent dynamics from "
                          "one encoded start state, decoded into every system.")
  cli_args.named_files(p, "--data", "states of one system to encode (any subset of the run's systems)")
  p.add_argument("--steps", type=cli_args.at_least(0), required=True, help="latent rollout length T")
  p.add_argument("--start", metavar="NAME[:INDEX]",
                 help="start state of the rollout (default: the first --data system, row 0)")
  cli_args.member(p)
  cli_args.output(p, ".npz", "npz to write")
  p.set_defaults(func=run)


def run(args):
  trained = cli_args.open_run(args, ".npz")
  files = dataset.parse_named_files(args.data, "--data")
  if not files:
    raise UserError("--data: give at least one NAME=FILE.npz")
  states = dataset.load_named(files, trained.spec.dims, "--data", require_all=False, min_rows=1,
                              states=True, bare=True)
  start, index = (args.start or next(iter(files))), 0
  if ":" in start:
    start, idx = start.split(":", 1)
    try:
      index = int(idx)
    except ValueError:
      raise UserError(f"--start {args.start!r}: INDEX must be an integer") from None
  if start not in states:
    raise UserError(f"--start {start!r}: no --data given for that system")
  if not 0 <= index < len(states[start]):
    raise UserError(f"--start {args.start!r}: index out of range (0..{len(states[start]) - 1})")
  member = rundir.member_index(trained, args.member)
  spec = trained.spec
  per_step = 4 * (spec.latent_dim + sum(spec.state_dims)) * 3  # rollout, decoded, and copies
  resources.check((args.steps + 1) * per_step + sum(s.nbytes for s in states.values()),
                  f"export --steps {args.steps}", "ask for fewer --steps")
  with paths.atomic_path(args.out, force=args.force) as tmp:
    out = export(trained, states, args.steps, start, index, member=member)
    meta = {"member": trained.members[member].name, "step": trained.step, "start": start,
            "start_index": index, "steps": args.steps, "systems": list(trained.spec.systems)}
    with open(tmp, "wb") as f:
      np.savez(f, **out, meta=np.asarray(json.dumps(meta)))
  print(f"wrote {', '.join(sorted(out))} to {args.out}")
  return 0
