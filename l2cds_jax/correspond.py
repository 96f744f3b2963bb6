"""`l2cds correspond`: map states of one system to the corresponding states of another.

s_B = unscale_B(D_B(E_A(scale_A(s_A)))): any file holding A's states under key `s` (a dataset,
or a bare npz with just `s`), in the same order, including states the model never saw.

With --outliers, each state also gets an outlier score (outliers.py): the distance of its code
E_A(s_A) to the nearest of B's training codes, over B's own spread (the "target" calibration;
"pair": over A's own training states' typical distance to them). Above 1, B has no counterpart
for it. "report" writes the scores beside every mapped state (keys `outlier_score`
and `outlier`, score > 1); "drop" leaves those states out of `s` and writes the kept ones'
rows of the input under `index` (and their scores).
"""

import json

import jax
import numpy as np

from l2cds_jax import cli_args, dataset, outliers, paths, rundir
from l2cds_jax import model as model_lib
from l2cds_jax.errors import UserError


def correspond(run, source, target, s, member=0):
  params = rundir.member_params(run, member)
  fn = jax.jit(lambda p, x: model_lib.correspond(run.spec, p, run.scalers, (source, target), x))
  return np.asarray(fn(params, s))


def outlier_scores(run, source, target, s, member=0, quantile=None, reference=None,
                   calibration="target"):
  """Per raw `source` state of s (N, d): its code's distance to the nearest reference code of
  `target`, over the threshold of `calibration` at `quantile` (outliers.py: "target", of
  target's own spread; "pair", of source's training states' distances to target; None: each
  one's default; reference: outliers.read(run), read here when None). Above 1: no
  counterpart in `target`."""
  reference = outliers.read(run) if reference is None else reference
  params = rundir.member_params(run, member)
  fn = jax.jit(lambda p, x: model_lib.encode(run.spec, p, source, run.scalers[source].scale(x)))
  return reference.scores(target, np.asarray(fn(params, s)), member=member, quantile=quantile,
                          calibration=calibration, source=source)


def add_cli(subparsers):
  p = cli_args.run_reader(subparsers, "correspond", "map states of one system to another's",
                          "Map the `s` array of a file of SOURCE states to TARGET states (key `s`, "
                          "same order) through the learned latent space.")
  p.add_argument("--source", required=True, help="system of the input states")
  p.add_argument("--target", required=True, help="system to map them to")
  p.add_argument("--in", dest="inp", required=True, metavar="FILE.npz", help="npz with key `s`")
  cli_args.output(p, ".npz", "npz to write (key `s`)")
  cli_args.member(p)
  p.add_argument("--outliers", choices=("report", "drop"),
                 help="score each state by how far its code lies from TARGET's training codes "
                      "(above 1: no counterpart); report: write the scores (keys outlier_score, "
                      "outlier); drop: leave out states scoring above 1 (default: neither)")
  p.add_argument("--outlier-calibration", choices=outliers.CALIBRATIONS,
                 help="what scores 1: target (the default), a quantile of TARGET's own spread; pair, "
                      "a quantile of SOURCE's training states' distances to TARGET's codes (for codes "
                      "close to fused; outliers.py)")
  p.add_argument("--outlier-quantile", type=float, metavar="Q",
                 help=f"that quantile (default: {outliers.QUANTILE}; with pair, 1 - the run's "
                      "loss.nn_trim when it trimmed)")
  p.set_defaults(func=run)


def run(args):
  trained = cli_args.open_run(args, ".npz")
  for flag, name in (("--source", args.source), ("--target", args.target)):
    if name not in trained.spec.systems:
      raise UserError(f"{flag} {name!r}: not in this run ({', '.join(trained.spec.systems)})")
  if args.outliers is None and (args.outlier_quantile is not None or args.outlier_calibration is not None):
    raise UserError("--outlier-quantile and --outlier-calibration need --outliers report or --outliers drop")
  calibration = args.outlier_calibration or "target"
  q = args.outlier_quantile
  if q is not None and not 0.0 < q <= 1.0:  # NaN fails too
    raise UserError(f"--outlier-quantile {q}: must be in (0, 1]")
  index = rundir.member_index(trained, args.member)
  s = dataset.load_named({args.source: args.inp}, trained.spec.dims, "--in", require_all=False, min_rows=1,
                         states=True, bare=True)[args.source]
  # The reference is read before --out is touched: a run without one writes nothing.
  reference = outliers.read(trained) if args.outliers else None
  with paths.atomic_path(args.out, force=args.force) as tmp:
    out = correspond(trained, args.source, args.target, s, member=index)
    meta = {"source": args.source, "target": args.target, "member": trained.members[index].name,
            "step": trained.step, "input": str(args.inp)}
    extra, dropped = {}, 0
    if reference is not None:
      score = outlier_scores(trained, args.source, args.target, s, member=index, quantile=q,
                             reference=reference, calibration=calibration)
      q, threshold = reference.calibrated(args.target, index, q, calibration, args.source)
      meta["outliers"] = {"mode": args.outliers, "calibration": calibration, "quantile": q,
                          "threshold": threshold}
      if args.outliers == "drop":
        keep = np.flatnonzero(score <= 1.0)
        dropped = len(s) - len(keep)
        out, extra = out[keep], {"index": keep, "outlier_score": score[keep]}
      else:
        extra = {"outlier_score": score, "outlier": score > 1.0}
    names = trained.state_names.get(args.target, [])
    with open(tmp, "wb") as f:
      np.savez(f, s=out, state_names=np.asarray(names, dtype=str), meta=np.asarray(json.dumps(meta)), **extra)
  if args.outliers == "drop":
    print(f"left out {dropped} of {len(s)} {args.source} state(s) with an outlier score above 1 "
          f"(no counterpart in {args.target})")
  elif args.outliers == "report":
    print(f"{int(np.sum(extra['outlier']))} of {len(s)} {args.source} state(s) score above 1 "
          f"(no counterpart in {args.target})")
  print(f"mapped {len(s) - dropped} {args.source} state(s) to {args.target}: {args.out}")
  return 0
