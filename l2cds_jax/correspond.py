"""`l2cds correspond`: map states of one system to the corresponding states of another.

s_B = unscale_B(D_B(E_A(scale_A(s_A)))): any file holding A's states under key `s` (a dataset,
or a bare npz with just `s`), in the same order, including states the model never saw.
"""

import json

import jax
import numpy as np

from l2cds_jax import dataset, paths, rundir
from l2cds_jax import model as model_lib
from l2cds_jax.errors import UserError


def correspond(run, source, target, s, member=0):
  params = rundir.member_params(run, member)
  fn = jax.jit(lambda p, x: model_lib.correspond(run.spec, p, run.scalers, (source, target), x))
  return np.asarray(fn(params, s))


def add_cli(subparsers):
  p = subparsers.add_parser(
      "correspond", help="map states of one system to another's",
      description="Map the `s` array of a file of SOURCE states to TARGET states (key `s`, "
                  "same order) through the learned latent space.")
  p.add_argument("--workdir", required=True, help="a trained run directory")
  p.add_argument("--source", required=True, help="system of the input states")
  p.add_argument("--target", required=True, help="system to map them to")
  p.add_argument("--in", dest="inp", required=True, metavar="FILE.npz", help="npz with key `s`")
  p.add_argument("--out", required=True, metavar="FILE.npz", help="npz to write (key `s`)")
  p.add_argument("--member", help="which member of a batched run (default: the first)")
  p.add_argument("--force", action="store_true", help="overwrite --out")
  p.set_defaults(func=run)


def run(args):
  if not str(args.out).endswith(".npz"):
    raise UserError(f"--out {args.out}: must end in .npz")
  trained = rundir.load_run(args.workdir)
  for flag, name in (("--source", args.source), ("--target", args.target)):
    if name not in trained.spec.systems:
      raise UserError(f"{flag} {name!r}: not in this run ({', '.join(trained.spec.systems)})")
  index = rundir.member_index(trained, args.member)
  s = dataset.load_named({args.source: args.inp}, trained.spec.dims, "--in", require_all=False, min_rows=1,
                         states=True, bare=True)[args.source]
  with paths.atomic_path(args.out, force=args.force) as tmp:
    out = correspond(trained, args.source, args.target, s, member=index)
    meta = {"source": args.source, "target": args.target, "member": trained.members[index].name,
            "step": trained.step, "input": str(args.inp)}
    names = trained.state_names.get(args.target, [])
    with open(tmp, "wb") as f:
      np.savez(f, s=out, state_names=np.asarray(names, dtype=str), meta=np.asarray(json.dumps(meta)))
  print(f"mapped {len(s)} {args.source} state(s) to {args.target}: {args.out}")
  return 0
