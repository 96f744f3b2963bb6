"""`l2cds export`: latent codes and a decoded latent rollout of a trained run, to npz (export.py)."""

import json

import numpy as np

from l2cds_jax import errors
from l2cds_jax.errors import UserError
from l2cds_jax.io import writing
from l2cds_jax.runtime import memory
from l2cds_jax.cli import args as args_lib


def add_cli(subparsers):
  p = args_lib.run_reader(subparsers, "export", "latent codes and a decoded latent rollout, to npz",
                          "Encode each --data file's states, and simulate the latent dynamics from "
                          "one encoded start state, decoded into every system.")
  args_lib.named_files(p, "--data", "states of one system to encode (any subset of the run's systems)")
  p.add_argument("--steps", type=args_lib.at_least(0), required=True, help="latent rollout length T")
  p.add_argument("--start", metavar="NAME[:INDEX]",
                 help="start state of the rollout (default: the first --data system, row 0)")
  args_lib.member(p)
  args_lib.output(p, ".npz", "npz to write")
  p.set_defaults(func=run)


def run(args):
  from l2cds_jax.data import dataset  # JAX: after the parse
  from l2cds_jax.core import rundir
  from l2cds_jax.core import export as export_lib

  trained = args_lib.open_run(args, ".npz")
  files = dataset.parse_named_files(args.data, "--data")
  if not files:
    raise UserError("--data: give at least one NAME=FILE.npz")
  states = dataset.load_named(files, trained.spec.dims, "--data", require_all=False, min_rows=1,
                              states=True, bare=True, names=trained.state_names)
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
  member = rundir.member_index(trained, args.member, "--member")
  n_states = sum(len(s) for s in states.values())
  memory.check(export_lib.memory_bytes(trained.spec, n_states, args.steps) + sum(s.nbytes for s in states.values()),
                  f"export of {n_states} state(s) and --steps {args.steps}", "ask for fewer --steps or states")
  args_lib.status(args, f"export: codes of {n_states} state(s) and a {args.steps}-step latent rollout "
                        "(compiling first)")
  # The work before the output's temporary exists: a kill leaves nothing behind, and a signal
  # stops it within moments (errors.interruptible).
  out = errors.interruptible(export_lib.export, trained, states, args.steps, start, index, member=member)
  bad = sorted(k for k, v in out.items() if not np.isfinite(v).all())
  if bad:
    raise UserError(f"export: {', '.join(bad)} hold non-finite values (the --data states, or the "
                    "latent rollout from them, lie far outside what the model was trained on); nothing written")
  meta = {"member": trained.members[member].name, "step": trained.step, "start": start,
          "start_index": index, "steps": args.steps, "systems": list(trained.spec.systems)}
  with writing.atomic_path(args.out, force=args.force) as tmp:
    with open(tmp, "wb") as f:
      np.savez(f, **out, meta=np.asarray(json.dumps(meta)))
  print(f"wrote {', '.join(sorted(out))} to {args.out}")
  return 0
