"""`l2cds calibrate`: the dynamics part of a trained run's outlier flags, recalibrated on clean
transitions of another seed (outliers.write_dynamics)."""

import pathlib

import numpy as np

from l2cds_jax import errors
from l2cds_jax.errors import UserError
from l2cds_jax.io import writing
from l2cds_jax.core import outlier_defaults
from l2cds_jax.cli import args as args_lib


def add_cli(subparsers):
  p = args_lib.run_reader(subparsers, "calibrate", "recalibrate a run's dynamics outlier part on clean transitions",
                          "Store in the run's reference.npz the one-step dynamics residuals of clean SYSTEM "
                          "transitions it did not train on (`l2cds collect` of another seed): the threshold of "
                          "the dynamics part of `correspond --outliers` (combined) is then the largest of them. "
                          "Every other key of reference.npz is kept byte for byte: the other parts' thresholds "
                          "come from the run's held-out episodes, as their constants were chosen.")
  p.add_argument("--system", required=True, help="the system whose dynamics part to recalibrate")
  p.add_argument("--in", dest="inp", required=True, metavar="CLEAN.npz",
                 help=f"a dataset of clean SYSTEM transitions (keys s, s_next, ...; at least "
                      f"{outlier_defaults.MIN_CALIBRATION_TRANSITIONS}), of another seed than the training data's")
  p.set_defaults(func=run)


def run(args):
  from l2cds_jax.data import dataset  # JAX: after the parse
  from l2cds_jax.core import metrics, outliers, rundir

  trained = rundir.load_run(args.workdir)
  if args.system not in trained.spec.systems:
    raise UserError(f"--system {args.system!r}: not in this run ({', '.join(trained.spec.systems)})")
  reference = outliers.read(trained)  # a run without one, or a damaged one, is refused here
  data = _transitions(args, trained, dataset)
  rows, residuals = errors.interruptible(_residuals, args, trained, data, metrics, outliers)
  bad = ~np.isfinite(residuals).all(axis=0)
  if bad.any():
    raise UserError(f"--in {args.inp}: {int(bad.sum())} transition(s) give a non-finite residual (first: row "
                    f"{int(rows[np.flatnonzero(bad)[0]])}); they are not clean {args.system} states")
  info = {"from": "calibrate", "transitions": int(residuals.shape[1]), "input": str(args.inp),
          "fingerprint": dataset.fingerprint(data), "seed": data.meta.get("seed")}
  before = _threshold(reference, args.system)
  with writing.locked(trained.workdir, "l2cds calibrate"):  # not beside a `train --resume` storing it
    outliers.write_dynamics(trained.workdir, reference, args.system, residuals, info)
  after = float(np.quantile(residuals[0], outlier_defaults.DYNAMICS_QUANTILE))
  which = f" of member {trained.members[0].name}, the first of {len(trained.members)}" if len(trained.members) > 1 else ""
  was = "none stored before" if before is None else f"was {before:.4g}"
  print(f"calibrated the dynamics part of {args.system} on {residuals.shape[1]} transitions of {args.inp}: "
        f"threshold {after:.4g}{which} ({was}) -> {pathlib.Path(trained.workdir) / outliers.REFERENCE}")
  return 0


def _transitions(args, trained, dataset):
  """The --in Dataset, refused in one line: a file of states without s_next, of another system or
  state size, too short, or the run's own training data."""
  path = pathlib.Path(args.inp)
  try:
    with np.load(path, allow_pickle=False) as z:
      keys = set(z.files)
  except Exception:  # not a file, not an npz: load says which
    keys = None
  if keys is not None and "s" in keys and "s_next" not in keys:
    raise UserError(f"--in {args.inp}: holds states (s) but no s_next; calibrate needs transitions, a dataset "
                    "as `l2cds collect` writes")
  least = outlier_defaults.MIN_CALIBRATION_TRANSITIONS
  data = dataset.load_named({args.system: path}, trained.spec.dims, "--in", require_all=False, min_rows=least,
                            names=trained.state_names)[args.system]
  trained_on = (_model_json(trained).get("data") or {}).get(args.system)
  if trained_on is not None and dataset.fingerprint(data) == trained_on:
    raise UserError(f"--in {args.inp}: is the run's own {args.system} training data (model.json's fingerprint); "
                    "calibrate on clean transitions it did not train on (`l2cds collect --seed` of another seed)")
  return data


def _model_json(trained):
  from l2cds_jax.core import rundir

  saved = rundir.read_json(pathlib.Path(trained.workdir) / "model.json", "the run's model description")
  return saved if isinstance(saved, dict) else {}


def _residuals(args, trained, data, metrics, outliers):
  """(the rows of data taken, their (members, rows) residuals): up to outliers.REFERENCE_SIZE rows."""
  rows = metrics.subsample(np.arange(len(data)), outliers.REFERENCE_SIZE)
  scaler = trained.scalers[args.system]
  x = np.asarray(scaler.scale(data.s[rows]), np.float32)
  x_next = np.asarray(scaler.scale(data.s_next[rows]), np.float32)
  args_lib.status(args, f"calibrate: dynamics residuals of {len(rows)} {args.system} transition(s) (compiling first)")
  residuals = outliers.member_dynamics(trained.spec, {args.system: (x, x_next)})(trained.params)[args.system]
  return rows, np.asarray(residuals, np.float64)


def _threshold(reference, system):
  """The first member's stored dynamics threshold (None: not stored)."""
  return reference.dynamics_threshold(system) if system in reference.dynamics else None
