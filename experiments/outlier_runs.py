"""Matching that tolerates outliers (the paper's second limitation): the main pair trained on a
walker sample of which a known fraction lies outside the walking regime, with the plain and
the trimmed nearest-neighbour terms (loss.nn_trim, loss.nn_trim_factor), and the outlier flags
measured against the known contamination.

  python experiments/outlier_runs.py --data DIR [VARIANT ...] [--out runs/outliers] [--split val|test]

The outside states are the walker's open-loop ones: the reference gait tracked by PD without a
policy, recorded through its falls (`l2cds collect --policy reference --record-falls`), so they
are falling or fallen. A contaminated training set is the clean one (DIR/walker2d_train.npz) with
`--fraction` of its episodes, chosen at random, replaced by outside episodes; its size and the
ostrich's data are unchanged. Every variant trains the recipe of recipe_search's
`original_warmup` (RECIPE: experiments/walker_ostrich.py at --steps, FD/PV from step 4,000) and
is scored on clean `--split` states (the cross paths, their floors and R, by variants.score) and
on a mixed set: those clean walker states plus outside states from another seed, `--fraction`
of the mix. A walker state is flagged when its outlier score in the ostrich is above 1, under
each calibration of l2cds_jax/core/outliers.py ("combined", the default: new to the walker, farther from its
own codes than all of its held-out codes, or "neighbour" at 3 × the median, or reconstructed by the walker's
own encoder and decoder worse than its held-out states; "reconstruction": that part alone, for a run whose
reference holds the errors; "target": farther from the ostrich's codes than 99 % of the
ostrich's own held-out codes; "pair": farther than 1 − nn_trim of the walker's training codes,
99 % untrimmed, or than C × their median for a run trained with nn_trim_factor C; "neighbour":
the walker's training state nearest to it is flagged by "pair"); precision and recall count the
outside states as positives. "pair" and "neighbour" are also scored at other multiples C of the
median (MEDIAN_FACTORS); the table's neighbour column takes the C that the validation flags
choose (chosen_factor), on either split.

Variants: `clean` (clean data, plain NN), `plain` (contaminated, plain NN), `trimT`
(contaminated, the farthest fraction T of each NN direction's rows left out), `median3`
(contaminated, the rows farther than 3 × the direction's median distance left out) and
`median3_late` (median3 from the step FD/PV start, the plain term before it: the codes meet
first). Choose on the validation split, then report on `--split test`.
"""

import argparse
import json
import pathlib
import sys
import time

import numpy as np

from l2cds_jax import systems
from l2cds_jax.io import writing
from l2cds_jax.runtime import compile_cache
from l2cds_jax.data import collect, dataset, protocol
from l2cds_jax.config import loader as config_lib
from l2cds_jax.core import correspond, outlier_defaults, outliers, rundir, train
from l2cds_jax.pipeline import variants

SOURCE, TARGET = "walker2d", "ostrich2d"
# recipe_search's `original_warmup`, as these runs trained it: the original code's reductions
# and speed term, FD/PV from step 4,000, the paper's σ.
RECIPE = {"loss.reduction": "original", "loss.weights.speed": 1.0, "loss.dynamics_start": 4000,
          "loss.noise": config_lib.load_module("walker_ostrich").PAPER_NOISE}
# name: (contaminated, {loss key: value}).
VARIANTS = {"clean": (False, {}), "plain": (True, {}), "trim0.1": (True, {"nn_trim": 0.1}),
            "trim0.2": (True, {"nn_trim": 0.2}), "median3": (True, {"nn_trim_factor": 3.0}),
            "median3_late": (True, {"nn_trim_factor": 3.0, "nn_trim_start": "dynamics"})}


def robust_term(s):
  """The table's words for a scored variant's NN term."""
  if s.get("nn_trim_factor", 0.0) > 0:
    words = f"rows > {s['nn_trim_factor']:g} × median"
  else:
    words = f"farthest {s['nn_trim']:g}" if s["nn_trim"] > 0 else "plain"
  return words + (f", from step {s['nn_trim_start']}" if s.get("nn_trim_start", 0) > 0 else "")

# Seeds of the outside states: training, and the mixed sets' (validation, test); none is a seed
# of the clean splits (variants.SPLITS).
OUTSIDE_SEEDS = {"train": 5000, "val": 5001, "test": 5002}
MEDIAN_FACTORS = (3, 4, 5, 6, 7, 8, 10)  # the pair thresholds at C × the median that flag_scores tries


def outside_states(name, episodes, seed):
  """`episodes` episodes of `name` tracking its reference open loop, recorded through falls."""
  system = systems.get(name)
  plan = protocol.Protocol(episodes=episodes, seed=seed, reset_on_fall=False)
  return collect.collect(system, system.controller, plan, policy_name="reference")


def contaminate(clean, outside, fraction, seed=0):
  """`clean` with round(fraction · episodes) of its episodes, chosen with `seed`, replaced by
  the first episodes of `outside` (the same horizon). Returns (dataset, outside-row mask)."""
  ids = np.unique(clean.episode)
  horizon = len(clean) // len(ids)
  n = int(round(fraction * len(ids)))
  out_ids = np.unique(outside.episode)
  if n > len(out_ids) or len(outside) // len(out_ids) != horizon:
    raise ValueError(f"need {n} outside episodes of {horizon} steps, have {len(out_ids)} of "
                     f"{len(outside) // max(len(out_ids), 1)}")
  chosen = np.random.default_rng(seed).choice(ids, n, replace=False)
  s, s_next, phase = clean.s.copy(), clean.s_next.copy(), clean.phase.copy()
  mask = np.isin(clean.episode, chosen)
  take = np.isin(outside.episode, out_ids[:n])
  # Row order within each replaced episode is kept, so every pair stays one step of dynamics.
  s[mask], s_next[mask], phase[mask] = outside.s[take], outside.s_next[take], outside.phase[take]
  meta = dict(clean.meta, contamination={"fraction": fraction, "episodes": sorted(int(e) for e in chosen),
                                         "outside_policy": outside.meta["policy"]})
  return dataset.Dataset(s=s, s_next=s_next, phase=phase, episode=clean.episode,
                         state_names=clean.state_names, meta=meta), mask


def flag_counts(clean, far, above=1.0):
  """Precision and recall of flagging scores above `above`, the `far` states the positives."""
  tp, fp = int(np.sum(far > above)), int(np.sum(clean > above))
  return {"precision": tp / max(tp + fp, 1), "recall": tp / len(far), "flagged_clean": fp}


def flag_scores(run_dir, clean_states, outside):
  """Per calibration (outlier_defaults.CALIBRATIONS), the precision and recall of the outlier flags
  (score in TARGET > 1) on clean + outside states, the outside states the positives; and those
  of "pair" and "neighbour" at each multiple C of MEDIAN_FACTORS."""
  run = rundir.load_run(run_dir)
  reference = outliers.read(run)
  sets = (clean_states, outside)
  codes = [correspond.encode(run, SOURCE, s) for s in sets]  # once, for every score
  # The reconstruction errors, where the reference holds the walker's (a run stored before it: none).
  errors = ([correspond.reconstruction_errors(run, SOURCE, s) for s in sets] if SOURCE in reference.reconstruction
            else [None, None])

  def scores(calibration, factor=None):
    return [reference.scores(TARGET, z, calibration=calibration, source=SOURCE, factor=factor, errors=e)
            for z, e in zip(codes, errors)]

  out = {}
  for calibration in outlier_defaults.CALIBRATIONS:
    if calibration == "reconstruction" and errors[0] is None:
      continue
    clean, far = scores(calibration)
    out[calibration] = {**flag_counts(clean, far), "clean": len(clean), "outside": len(far),
                        "median_score": {"clean": float(np.median(clean)), "outside": float(np.median(far))}}
  # The thresholds at other multiples C of the median distance: which C flags best, when the
  # training rule's own C is not it. At factor 1 a score is a distance / the median.
  for calibration in ("pair", "neighbour"):
    clean, far = scores(calibration, factor=1.0)
    out[f"{calibration}_median_factors"] = {str(c): flag_counts(clean, far, c) for c in MEDIAN_FACTORS}
  return out


def chosen_factor(flags_val, calibration):
  """The multiple of the median that validation chooses for `calibration`: of the factors with
  the best F1 on the validation flags, the middle one (the lower of two middles), or None when
  the grid was not scored."""
  grid = flags_val.get(f"{calibration}_median_factors")
  if not grid:
    return None
  f1 = {float(c): 2 * g["precision"] * g["recall"] / max(g["precision"] + g["recall"], 1e-12)
        for c, g in grid.items()}
  best = sorted(c for c, v in f1.items() if v == max(f1.values()))
  return best[(len(best) - 1) // 2]


def table(out_dir, split):
  rows = ["| variant | data | NN rows left out | WLO / floor | OLW / floor | R W→O | R O→W | 5-NN "
          "| flags (combined, the default): precision / recall "
          "| flags (target): precision / recall | flags (pair): precision / recall "
          "| median pair score clean / outside | flags (pair), C chosen on validation: C, precision / recall "
          "| flags (neighbour), C chosen on validation |", "|---|" + "---|" * 13]
  for name in VARIANTS:
    f = pathlib.Path(out_dir) / name / f"score_{split}.json"
    if not f.exists():
      continue
    flags = f.parent / f"flags_{split}.json"
    if not flags.exists():  # scored before the flags had their own file: call again with it
      continue
    s, fl = json.loads(f.read_text()), json.loads(flags.read_text())
    r, t, p = s["ratio"], fl["target"], fl["pair"]
    combined = (f"{fl['combined']['precision']:.2f} / {fl['combined']['recall']:.2f}" if "combined" in fl
                else "not scored")
    val = f.parent / "flags_val.json"
    val = json.loads(val.read_text()) if val.exists() else {}
    at_chosen = []
    for calibration in ("pair", "neighbour"):
      c, grid = chosen_factor(val, calibration), fl.get(f"{calibration}_median_factors", {})
      at_chosen.append(f"{c:g}: {grid[f'{c:g}']['precision']:.2f} / {grid[f'{c:g}']['recall']:.2f}"
                       if c is not None and f"{c:g}" in grid else "not scored")
    rows.append(f"| {name} | {'contaminated' if s['contaminated'] else 'clean'} | {robust_term(s)} "
                f"| {r['walker2d>ostrich2d']:.2f} | {r['ostrich2d>walker2d']:.2f} "
                f"| {s['R']['walker2d>ostrich2d']:.2f} | {s['R']['ostrich2d>walker2d']:.2f} | {s['knn']:.2f} "
                f"| {combined} | {t['precision']:.2f} / {t['recall']:.2f} | {p['precision']:.2f} / {p['recall']:.2f} "
                f"| {p['median_score']['clean']:.2f} / {p['median_score']['outside']:.2f} "
                f"| {at_chosen[0]} | {at_chosen[1]} |")
  return "\n".join(rows)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("variants", nargs="*", default=list(VARIANTS), help=", ".join(VARIANTS))
  p.add_argument("--data", type=pathlib.Path, required=True,
                 help="clean splits {system}_{train,val,test}.npz (collected when missing)")
  p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/outliers"))
  p.add_argument("--fraction", type=float, default=0.1, help="fraction of contaminated episodes")
  p.add_argument("--steps", type=int, default=8000)
  p.add_argument("--batch", type=int, default=2048)
  p.add_argument("--split", choices=("val", "test"), default="val")
  p.add_argument("--table-out", type=pathlib.Path, help="write the table to this file too")
  args = p.parse_args(argv)
  for name in args.variants:
    if name not in VARIANTS:
      p.error(f"unknown variant {name!r}; known: {', '.join(VARIANTS)}")
  if not 0 < args.fraction < 1:
    p.error(f"--fraction must lie in (0, 1), got {args.fraction}")
  compile_cache.enable()
  variants.collect_missing(args.data, (SOURCE, TARGET))
  clean = {n: dataset.load(args.data / f"{n}_train.npz", expect_system=n) for n in (SOURCE, TARGET)}
  outside = {}
  for split, seed in OUTSIDE_SEEDS.items():
    path = args.out / "data" / f"{SOURCE}_outside_{split}.npz"
    if not path.exists():
      # Training: the episodes to replace, and some spare (collection drops an episode that
      # diverges); the mixed sets: as many episodes as a clean split has.
      episodes = (int(round(args.fraction * len(np.unique(clean[SOURCE].episode)))) + 10 if split == "train"
                  else variants.SPLITS[split].episodes)
      path.parent.mkdir(parents=True, exist_ok=True)
      dataset.save(path, outside_states(SOURCE, episodes, seed))
    outside[split] = dataset.load(path, expect_system=SOURCE)
  dirty, mask = contaminate(clean[SOURCE], outside["train"], args.fraction)
  print(f"contaminated {SOURCE}: {int(mask.sum())} of {len(mask)} training rows replaced", flush=True)
  # The mixed set: clean states plus outside ones, `fraction` of the mix.
  test_clean = dataset.load(args.data / f"{SOURCE}_{args.split}.npz").s
  n_out = int(round(args.fraction / (1 - args.fraction) * len(test_clean)))
  test_outside = outside[args.split].s[:n_out]
  for name in args.variants:
    contaminated, robust = VARIANTS[name]
    loss = {"nn_trim": 0.0, "nn_trim_factor": 0.0, "nn_trim_start": 0, **robust}
    if loss["nn_trim_start"] == "dynamics":  # with the recipe's FD/PV, once the codes have met
      loss["nn_trim_start"] = RECIPE["loss.dynamics_start"]
    config = variants.variant_config({**RECIPE, **{f"loss.{k}": v for k, v in loss.items()}},
                                     args.steps, args.batch)
    run_dir = args.out / name
    done = run_dir / f"score_{args.split}.json"
    if done.exists():
      print(f"{name}: scored already on {args.split}", flush=True)
    elif not (run_dir / "trained.txt").exists():
      data = {SOURCE: dirty if contaminated else clean[SOURCE], TARGET: clean[TARGET]}
      start = time.time()
      train.train(config, run_dir, data, force=True, progress=False)
      writing.write_text(run_dir / "trained.txt", f"{(time.time() - start) / 60:.2f} min\n")
    if not done.exists():
      result = {"variant": name, "contaminated": contaminated, **loss, "fraction": args.fraction,
                **variants.score(run_dir, args.data, args.split)}
      writing.write_text(done, json.dumps(result, indent=1))
      print(f"{name}: {json.dumps({k: result[k] for k in ('ratio', 'R', 'knn')})}", flush=True)
    # The flags are cheap (1,111 codes): scored again on every call, both calibrations.
    flags = flag_scores(run_dir, test_clean, test_outside)
    writing.write_text(run_dir / f"flags_{args.split}.json", json.dumps(flags, indent=1))
    print(f"{name} flags: {json.dumps(flags)}", flush=True)
  variants.emit_table(table(args.out, args.split), args.table_out)
  return 0


if __name__ == "__main__":
  sys.exit(main())
