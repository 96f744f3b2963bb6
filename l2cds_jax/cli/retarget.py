"""`l2cds retarget`: a walking reference for one biped made through a trained correspondence
(core/retarget.py), written as a reference cycle file (systems/reference.py) that `l2cds policy
train|evaluate --reference` and `l2cds collect --reference` read."""

import json
import sys

import numpy as np

from l2cds_jax import errors
from l2cds_jax.errors import UserError
from l2cds_jax.io import paths
from l2cds_jax.runtime import memory
from l2cds_jax.cli import args as args_lib

BIPEDS = ("walker2d", "ostrich2d")  # systems/gaits.py SYSTEMS, named here without importing MuJoCo


def add_cli(subparsers):
  p = args_lib.run_reader(subparsers, "retarget", "make a biped's walking reference through the correspondence",
                          "A reference cycle for TARGET (20 control phases: poses, velocities, root speed), from "
                          "SOURCE states mapped through the model and folded onto one cycle by their phase (--source "
                          "and --in), or from the latent dynamics' limit cycle decoded into TARGET (--rollout). "
                          "Symmetrized, set on the floor and checked to close and to stay in TARGET's joint ranges "
                          "(docs/transfer.md).")
  p.add_argument("--target", required=True, choices=BIPEDS, help="the biped to make the reference for")
  p.add_argument("--source", help="system of the --in states")
  p.add_argument("--in", dest="inp", metavar="STATES.npz",
                 help="SOURCE's states and their phases: a dataset (`l2cds collect`), or an npz with keys s and phase")
  p.add_argument("--rollout", action="store_true",
                 help="decode the latent dynamics' limit cycle into TARGET instead (no --source, --in)")
  args_lib.output(p, ".npz", "reference cycle file to write")
  args_lib.member(p)
  p.set_defaults(func=run)


def run(args):
  from l2cds_jax.core import correspond, retarget, rundir  # JAX, MuJoCo: after the parse
  from l2cds_jax.systems import reference

  if args.rollout and (args.source or args.inp):
    raise UserError("--rollout decodes the latent dynamics' own cycle; it takes no --source or --in")
  if not args.rollout and not (args.source and args.inp):
    raise UserError("give --source SYSTEM and --in STATES.npz (states to map), or --rollout")
  trained = args_lib.open_run(args, ".npz")
  for flag, name in (("--source", args.source), ("--target", args.target)):
    if name is not None and name not in trained.spec.systems:
      raise UserError(f"{flag} {name!r}: not in this run ({', '.join(trained.spec.systems)})")
  index = rundir.member_index(trained, args.member, "--member")
  model = reference.model_of(args.target)
  if args.rollout:
    args_lib.status(args, f"retarget: the latent rollout decoded into {args.target} (compiling first)")
    gait, report = errors.interruptible(retarget.from_rollout, trained, args.target, model, member=index)
  else:
    s, phase = _phased_states(args, trained)
    memory.check(correspond.memory_bytes(trained.spec, args.source, args.target, len(s)),
                 f"retarget of {len(s)} state(s)", "give fewer states in --in")
    args_lib.status(args, f"retarget: {len(s)} {args.source} state(s) mapped to {args.target} (compiling first)")
    gait, report = errors.interruptible(retarget.from_states, trained, args.source, args.target, s, phase,
                                        model, member=index)
  meta = {"made_by": "l2cds retarget", "target": args.target, "workdir": paths.display(args.workdir),
          "member": trained.members[index].name, "step": trained.step,
          "input": paths.display(args.inp) if args.inp else None, **report}
  reference.save(args.out, gait, args.target, meta, force=args.force)
  print(json.dumps(meta, indent=2))
  sys.stderr.write(f"wrote {args.out}: the {args.target} reference cycle, root speed {report['root_speed']:.2f} m/s\n")
  return 0


def _phased_states(args, trained):
  """(states (N, d), phases (N,)) of --in: a dataset's, or a bare npz's `s` and `phase`."""
  from l2cds_jax import systems
  from l2cds_jax.data import dataset
  from l2cds_jax.systems.base import CYCLE_STEPS

  cycle = systems.cycle_steps(args.source)
  if cycle != CYCLE_STEPS:
    raise UserError(f"--source {args.source}: its cycle is {cycle} control steps; a reference cycle has {CYCLE_STEPS}")
  s = dataset.load_named({args.source: args.inp}, trained.spec.dims,
                         "--in", require_all=False, min_rows=CYCLE_STEPS, states=True, bare=True,
                         names=trained.state_names)[args.source]
  try:
    with np.load(args.inp, allow_pickle=False) as z:
      phase = z["phase"] if "phase" in z.files else None
  except Exception as e:  # load_named read it a moment ago: a file that changed since
    raise UserError(f"{args.inp}: not a readable npz file ({type(e).__name__}: {e})") from None
  if phase is None:
    raise UserError(f"--in {args.inp}: no key 'phase' (each state's phase clock in 0..{CYCLE_STEPS - 1}; "
                    "the datasets of `l2cds collect` hold one)")
  if not isinstance(phase, np.ndarray) or phase.dtype.kind not in "iu" or phase.shape != (len(s),):
    raise UserError(f"--in {args.inp}: key 'phase' must hold integers of shape ({len(s)},), got "
                    f"{getattr(phase, 'dtype', type(phase).__name__)} {getattr(phase, 'shape', '')}")
  if phase.min() < 0 or phase.max() >= CYCLE_STEPS:
    raise UserError(f"--in {args.inp}: key 'phase' must lie in [0, {CYCLE_STEPS}), got [{phase.min()}, {phase.max()}]")
  return s, phase.astype(np.int64)
