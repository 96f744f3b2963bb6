"""`l2cds correspond`: map states of one system to another's, optionally scoring or dropping
those without a counterpart (correspond.py, outliers.py)."""

import json
import sys

import numpy as np

from l2cds_jax import errors
from l2cds_jax.errors import UserError
from l2cds_jax.io import writing
from l2cds_jax.runtime import memory
from l2cds_jax.core import outlier_defaults
from l2cds_jax.cli import args as args_lib


def add_cli(subparsers):
  p = args_lib.run_reader(subparsers, "correspond", "map states of one system to another's",
                          "Map the `s` array of a file of SOURCE states to TARGET states (key `s`, "
                          "same order) through the learned latent space.")
  p.add_argument("--source", required=True, help="system of the input states")
  p.add_argument("--target", required=True, help="system to map them to")
  p.add_argument("--in", dest="inp", required=True, metavar="FILE.npz",
                 help="npz with key `s` (a dataset, or a bare file; with `s_next` too, each state's successor, "
                      "the default outlier flags have their dynamics part)")
  args_lib.output(p, ".npz", "npz to write (key `s`)")
  args_lib.member(p)
  p.add_argument("--outliers", choices=("report", "drop"),
                 help="score each state by how far its code lies from TARGET's training codes "
                      "(above 1: no counterpart); report: write the scores (keys outlier_score, "
                      "outlier); drop: leave out states scoring above 1 (default: neither)")
  p.add_argument("--outlier-calibration", choices=outlier_defaults.CALIBRATIONS,
                 help="what scores 1: combined (the default), the largest of SOURCE's novelty (a quantile "
                      "of SOURCE's own spread), the neighbour score (of the median over SOURCE's "
                      f"{outlier_defaults.NEIGHBOUR_K} training states nearest), the reconstruction score and, "
                      "where --in holds s_next, the dynamics score (a transition's one-step residual over the "
                      "largest of SOURCE's clean calibration transitions'); "
                      "reconstruction, a state's error through SOURCE's own encoder and decoder over a "
                      "quantile of SOURCE's held-out states' errors; target, a quantile of TARGET's own "
                      "spread; pair, a quantile of SOURCE's training states' distances to TARGET's codes (for "
                      "codes close to fused); neighbour, a state scores what SOURCE's training state nearest "
                      "to it scores under pair (outliers.py)")
  p.add_argument("--outlier-quantile", type=float, metavar="Q",
                 help=f"that quantile (default: {outlier_defaults.QUANTILE}; combined, of its novelty part: "
                      f"{outlier_defaults.NOVELTY_QUANTILE:g}; reconstruction: {outlier_defaults.RECONSTRUCTION_QUANTILE:g}; "
                      "with pair, 1 - the run's "
                      "loss.nn_trim when it trimmed; a run trained with loss.nn_trim_factor C "
                      "scores 1 at C x the median of those distances unless Q is given)")
  p.add_argument("--outlier-factor", type=float, metavar="C",
                 help="with pair, neighbour or combined: score 1 at C x the median of SOURCE's training "
                      "states' distances to TARGET's codes, instead of a quantile (combined: its neighbour "
                      f"part, default {outlier_defaults.NEIGHBOUR_FACTOR:g})")
  p.set_defaults(func=run)


def run(args):
  from l2cds_jax.core import correspond as correspond_lib  # JAX: after the parse
  from l2cds_jax.data import dataset
  from l2cds_jax.core import outliers, rundir

  trained = args_lib.open_run(args, ".npz")
  for flag, name in (("--source", args.source), ("--target", args.target)):
    if name not in trained.spec.systems:
      raise UserError(f"{flag} {name!r}: not in this run ({', '.join(trained.spec.systems)})")
  calibration, q, factor = _outlier_options(args)
  index = rundir.member_index(trained, args.member, "--member")
  s, s_next = dataset.load_named({args.source: args.inp}, trained.spec.dims, "--in", require_all=False, min_rows=1,
                                 states=True, bare=True, names=trained.state_names, successors=True)[args.source]
  # The reference is read before --out is touched: a run without one writes nothing.
  reference = outliers.read(trained) if args.outliers else None
  if reference is not None and args.source not in reference.reconstruction:  # stored before the errors
    if calibration == "reconstruction":
      reference.reconstruction_threshold(args.source, index)  # refused, with how to store them
    if calibration == "combined":
      sys.stderr.write(f"{trained.workdir / outliers.REFERENCE}: stored before the reconstruction errors, so "
                       "the flags leave out the reconstruction score; `l2cds train --workdir ... --data ... "
                       "--resume` with the run's data stores them without training further\n")
  if reference is not None and calibration == "combined":
    _note_dynamics(args, trained, reference, s_next)
  memory.check(correspond_lib.memory_bytes(trained.spec, args.source, args.target, len(s), reference is not None),
                  f"correspond of {len(s)} state(s)", "map fewer states at a time (split --in)")
  args_lib.status(args, f"correspond: {len(s)} {args.source} state(s) to {args.target}"
                        + (", with outlier scores" if reference is not None else "") + " (compiling first)")
  # The work before the output's temporary exists: a kill leaves nothing behind, and a signal
  # stops it within moments (errors.interruptible).
  out = errors.interruptible(correspond_lib.correspond, trained, args.source, args.target, s, member=index)
  lost = np.flatnonzero(~np.isfinite(out).all(axis=1))
  if len(lost) and reference is None:  # with --outliers, such states score inf and are flagged
    raise UserError(f"{len(lost)} of {len(s)} {args.source} state(s) map to non-finite values (first: row "
                    f"{lost[0]} of --in): they lie far outside the data the model was trained on; "
                    "--outliers report or drop marks them")
  meta = {"source": args.source, "target": args.target, "member": trained.members[index].name,
          "step": trained.step, "input": str(args.inp)}
  extra, dropped = {}, 0
  if reference is not None:
    out, extra, dropped, meta["outliers"] = errors.interruptible(
        _score_outliers, args, trained, index, s, out, reference, calibration, q, factor, s_next)
  names = trained.state_names.get(args.target, [])
  with writing.atomic_path(args.out, force=args.force) as tmp:
    with open(tmp, "wb") as f:
      np.savez(f, s=out, state_names=np.asarray(names, dtype=str), meta=np.asarray(json.dumps(meta)), **extra)
  _report(args, len(s), dropped, extra)
  return 0


def _outlier_options(args):
  """(calibration, quantile, factor) of the --outlier-* flags, each checked, and checked to go
  with --outliers and with each other."""
  if args.outliers is None and any(x is not None for x in (args.outlier_quantile, args.outlier_calibration,
                                                            args.outlier_factor)):
    raise UserError("--outlier-quantile, --outlier-factor and --outlier-calibration need --outliers report "
                    "or --outliers drop")
  calibration = args.outlier_calibration or outlier_defaults.DEFAULT_CALIBRATION
  q, factor = args.outlier_quantile, args.outlier_factor
  if q is not None and not 0.0 < q <= 1.0:  # NaN fails too
    raise UserError(f"--outlier-quantile {q}: must be in (0, 1]")
  if factor is not None:
    if calibration in ("target", "reconstruction"):
      raise UserError(f"--outlier-factor: for --outlier-calibration pair, neighbour or combined ({calibration} "
                      "takes a quantile)")
    if q is not None and calibration != "combined":  # combined: the quantile is its novelty part's
      raise UserError("--outlier-factor and --outlier-quantile: give one of them")
    if not 0.0 < factor < float("inf"):  # NaN fails too
      raise UserError(f"--outlier-factor {factor}: must be a positive number")
  return calibration, q, factor


def _note_dynamics(args, trained, reference, s_next):
  """One line on stderr where the default's dynamics part does not apply: a reference stored
  before the residuals, or an input without s_next."""
  from l2cds_jax.core import outliers

  if args.source not in reference.dynamics:
    sys.stderr.write(f"{trained.workdir / outliers.REFERENCE}: holds no dynamics residuals of {args.source} "
                     f"(stored before them), so the flags leave out the dynamics score; `l2cds calibrate --workdir "
                     f"{args.workdir} --system {args.source} --in CLEAN.npz` stores them from clean transitions\n")
  elif s_next is None:
    sys.stderr.write(f"--in {args.inp}: holds no s_next, so the flags leave out the dynamics score (it needs "
                     "each state's successor: a dataset, or an npz with s and s_next)\n")


def _score_outliers(args, trained, index, s, out, reference, calibration, q, factor, s_next=None):
  """(the mapped states kept, the npz's extra keys, how many were dropped, the meta's "outliers")
  for --outliers report or drop. Beside the score, each part's (outlier_score_<part>)."""
  from l2cds_jax.core import correspond as correspond_lib

  parts = correspond_lib.outlier_parts(trained, args.source, args.target, s, member=index, quantile=q,
                                       reference=reference, calibration=calibration, factor=factor, s_next=s_next)
  score = np.max(np.stack(list(parts.values())), axis=0)
  q, threshold = reference.calibrated(args.target, index, q, calibration, args.source, factor)
  if calibration == "combined":  # the parts that applied (no dynamics part without s_next)
    threshold = {k: v for k, v in threshold.items() if k in parts}
  meta = {"mode": args.outliers, "calibration": calibration, "quantile": q, "threshold": threshold,
          "parts": list(parts)}
  if calibration == "combined" and "neighbour" in threshold:  # threshold: its parts' dict
    meta["median_factor"] = outlier_defaults.NEIGHBOUR_FACTOR if factor is None else factor
    meta["neighbours"] = outlier_defaults.NEIGHBOUR_K
  if calibration == "combined" and "reconstruction" in threshold:
    meta["reconstruction_quantile"] = outlier_defaults.RECONSTRUCTION_QUANTILE
  if calibration == "combined" and "dynamics" in threshold:
    meta["dynamics_quantile"] = outlier_defaults.DYNAMICS_QUANTILE
    meta["dynamics_from"] = reference.dynamics_meta.get(args.source, {}).get("from")
  elif calibration not in ("combined", "reconstruction") and q is None:  # --outlier-factor or the run's nn_trim_factor
    meta["median_factor"] = reference.pair_factor() if factor is None else factor
  rows = np.flatnonzero(score <= 1.0) if args.outliers == "drop" else np.arange(len(s))
  extra = {"outlier_score": score[rows], **{f"outlier_score_{k}": v[rows] for k, v in parts.items()}}
  if args.outliers == "drop":
    return out[rows], {"index": rows, **extra}, len(s) - len(rows), meta
  return out, {**extra, "outlier": score > 1.0}, 0, meta


SHOWN = 10  # flagged states listed one by one; beyond, a count per part and its first rows


def _report(args, n_states, dropped, extra):
  """One line of what was dropped or flagged (with --outliers), then with report which part
  flagged them; one line of what was mapped."""
  if args.outliers == "drop":
    print(f"left out {dropped} of {n_states} {args.source} state(s) with an outlier score above 1 "
          f"(no counterpart in {args.target})")
  elif args.outliers == "report":
    flagged = np.flatnonzero(extra["outlier"])
    print(f"{len(flagged)} of {n_states} {args.source} state(s) score above 1 "
          f"(no counterpart in {args.target})")
    parts = {k[len("outlier_score_"):]: v for k, v in extra.items() if k.startswith("outlier_score_")}
    for line in flag_lines(flagged, parts):
      print(line)
  print(f"mapped {n_states - dropped} {args.source} state(s) to {args.target}: {args.out}")


def flag_lines(flagged, parts, shown=SHOWN):
  """Which parts flagged the rows `flagged` (scores above 1), a line per row, or for more than
  `shown` rows a line per part: its count and first rows."""
  if len(flagged) <= shown:
    return [f"  row {i}: " + ", ".join(f"{k} {v[i]:.3g}" for k, v in parts.items() if v[i] > 1.0)
            for i in flagged]
  lines = []
  for k, v in parts.items():
    rows = np.flatnonzero(v > 1.0)
    first = ", ".join(str(i) for i in rows[:shown])
    more = ", ..." if len(rows) > shown else ""
    lines.append(f"  by {k}: {len(rows)}" + (f" (rows {first}{more})" if len(rows) else ""))
  return lines
