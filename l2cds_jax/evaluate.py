"""MSNN (paper Eq. 9) for every projection path of a trained run, over its members.

E_MSNN = ½·[mean over real states of the distance to the nearest reconstructed state
           + mean over reconstructed states of the distance to the nearest real state],
Euclidean, in the raw (unscaled) state space of the path's last system. Paths: each system to
itself ("a>a", the paper's WLW), to every other ("a>b", WLO), and round trips ("a>b>a", WLOLW).
"""

import itertools
import json

import jax
import numpy as np

from l2cds_jax import dataset, paths
from l2cds_jax import model as model_lib
from l2cds_jax import train as train_lib
from l2cds_jax.errors import UserError


def _min_dists(a, b, block=1024):
  """For each row of a, the Euclidean distance to its nearest row of b (float64, blockwise)."""
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  b_sq = np.sum(b ** 2, axis=1)
  out = np.empty(len(a))
  for i in range(0, len(a), block):
    ab = a[i:i + block]
    d2 = np.sum(ab ** 2, axis=1, keepdims=True) - 2.0 * ab @ b.T + b_sq[None]
    out[i:i + block] = np.sqrt(np.maximum(d2.min(axis=1), 0.0))
  return out


def msnn(real, recon):
  """Mean symmetric nearest-neighbour distance between two sets of states (paper Eq. 9)."""
  return 0.5 * (_min_dists(real, recon).mean() + _min_dists(recon, real).mean())


def all_paths(systems):
  """Self, cross and round-trip paths, in a fixed order."""
  out = [(a, a) for a in systems]
  out += [(a, b) for a, b in itertools.permutations(systems, 2)]
  out += [(a, b, a) for a, b in itertools.permutations(systems, 2)]
  return out


def path_key(path):
  return ">".join(path)


def subsample(s, n, seed=0):
  """Up to n rows of s: all if there are fewer, else a fixed random subset (seeded)."""
  if len(s) <= n:
    return s
  idx = np.sort(np.random.default_rng(seed).choice(len(s), n, replace=False))
  return s[idx]


def _stats(values):
  v = np.asarray(values, np.float64)
  return {"mean": float(v.mean()), "std": float(v.std()), "n": int(v.size)}


def evaluate(run, tests, n=1000):
  """MSNN per path and member. tests: {system: raw states (N, d)}. Returns a JSON-able dict:
  paths[key] = {mean, std (population, over members), n, members: {name: value}}, and the same
  statistics per member group (e.g. one ablation's seeds) under groups[group][key]."""
  spec = run.spec
  tests = {k: subsample(np.asarray(v, np.float32), n) for k, v in tests.items()}
  fn = jax.jit(lambda params, s, path: model_lib.correspond(spec, params, run.scalers, path, s),
               static_argnums=2)
  per_member = {}
  for path in all_paths(spec.systems):
    vals = {}
    for i, m in enumerate(run.members):
      recon = np.asarray(fn(train_lib.member_params(run, i), tests[path[0]], path))
      vals[m.name] = msnn(tests[path[-1]], recon)
    per_member[path_key(path)] = vals
  out = {"step": run.step, "n": {k: int(len(v)) for k, v in tests.items()}, "paths": {}, "groups": {}}
  for key, vals in per_member.items():
    out["paths"][key] = {**_stats(list(vals.values())), "members": vals}
  for group in dict.fromkeys(m.group for m in run.members):
    names = [m.name for m in run.members if m.group == group]
    out["groups"][group] = {key: _stats([vals[nm] for nm in names]) for key, vals in per_member.items()}
  return out


def load_tests(files, run, flag="--test"):
  """{system: raw states}, each file checked against the run's systems and state sizes."""
  spec = run.spec
  for name in files:
    if name not in spec.systems:
      raise UserError(f"{flag}: system {name!r} is not in this run ({', '.join(spec.systems)})")
  missing = [s for s in spec.systems if s not in files]
  if missing:
    raise UserError(f"{flag}: no test data for system(s) {', '.join(missing)}")
  out = {}
  for name, path in files.items():
    data = dataset.load(path, expect_dim=spec.dim(name))
    declared = data.meta.get("system")
    if declared is not None and declared != name:
      raise UserError(f"{path}: holds system {declared!r}, given as {name!r}")
    out[name] = data.s
  return out


def format_table(result):
  """A plain-text table: one row per path, mean ± std over members."""
  lines = [f"{'path':40s} {'MSNN':>18s}"]
  for key, st in result["paths"].items():
    lines.append(f"{key:40s} {st['mean']:9.4f} ± {st['std']:.4f}")
  return "\n".join(lines)


def add_cli(subparsers):
  p = subparsers.add_parser(
      "evaluate", help="MSNN of every projection path of a trained run",
      description="MSNN (paper Eq. 9) in raw state space for each system to itself, to every "
                  "other, and round trips; mean and std over the run's members.")
  p.add_argument("--workdir", required=True, help="a trained run directory")
  p.add_argument("--test", action="append", default=[], metavar="NAME=FILE.npz",
                 help="test data of one system; once per system")
  p.add_argument("--n", type=int, default=1000, help="test states per system (default 1000)")
  p.add_argument("--out", required=True, help="JSON file to write")
  p.add_argument("--force", action="store_true", help="overwrite --out")
  p.set_defaults(func=run)


def run(args):
  if args.n < 1:
    raise UserError(f"--n must be >= 1, got {args.n}")
  if not str(args.out).endswith(".json"):
    raise UserError(f"--out {args.out}: must end in .json")
  trained = train_lib.load_run(args.workdir)
  tests = load_tests(train_lib.parse_named_files(args.test, "--test"), trained)
  with paths.atomic_path(args.out, force=args.force) as tmp:
    result = evaluate(trained, tests, n=args.n)
    tmp.write_text(json.dumps(result, indent=1))
  print(format_table(result))
  return 0
