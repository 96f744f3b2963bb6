"""The default outlier flags on kinds of walker outlier that no choice of theirs looked at, each
built from clean held-out walking states, beside the fallen states they were chosen on.

  python experiments/outlier_kinds.py --workdir experiments/models/walker_ostrich --data DIR
      [--split val|test] [--out FILE.json]

DIR holds walker2d_{train,val,test}.npz (the clean splits of variants.SPLITS, collected when
missing; train: the run's training split, for the joints' ranges and, for comparison, a dynamics
threshold at the largest residual of its held-out episodes) and walker2d_fallen_{val,test}.npz (`l2cds collect --policy reference
--record-falls --push-scale 3`, seeds FALLEN_SEEDS, collected when missing). The kinds (KINDS),
each applied to s and to s_next alike so a transition stays one of a kind:
  offset    one leg joint's angle (a random one per state) set beyond the training data's range
            of it by OFFSET_MARGIN of that range, on a random side;
  fast      every velocity × 3 (and the step's change of angle × 3);
  phase_mix the leg joints' angles of a state a quarter cycle (5 steps) away in phase, with this
            state's root and velocities;
  noise     Gaussian noise of NOISE_SCALE × the scaler's std in every coordinate;
  reversed  every velocity negated (and the step's change of angle), a walk run backwards;
  mirror    the left and right legs swapped, angles and velocities (for a symmetric gait a state of
            the other half cycle; this gait is not: half of them leave the training range).
Each kind meets the same clean states it was built from: all of them (1,000 of a split),
beside PER_KIND of the kind's states (--per-kind; a fixed random draw of the kind's, one per
clean state; 0: all of them), and precision and recall count the kind's states as the
positives. The flags are the default's ("combined") with all four parts, the dynamics part
(the residual of outliers.dynamics_residual over the largest of the residuals reference.npz
stores: `l2cds calibrate`'s clean transitions, or the held-out episodes') where the reference
holds it. Per part it also gives the area under the ROC curve of the raw score, and the flags
with the dynamics threshold at the largest residual of the training split's held-out episodes
instead (the first measurement's). The reconstruction part's quantile is chosen on validation, on
the clean and fallen states only (RECONSTRUCTION_GRID, best F1); the kinds choose nothing.
"""

import argparse
import json
import pathlib

import numpy as np

from l2cds_jax import systems
from l2cds_jax.data import collect, dataset, protocol
from l2cds_jax.core import correspond, outlier_defaults, outliers, rundir, train
from l2cds_jax.pipeline import variants

SOURCE, TARGET = "walker2d", "ostrich2d"
FALLEN_SEEDS = {"val": 7100, "test": 7400}
KINDS = ("offset", "fast", "phase_mix", "noise", "reversed", "mirror")
OFFSET_MARGIN = 0.25
NOISE_SCALE = 0.5
RECONSTRUCTION_GRID = (0.99, 0.995, 1.0)
PER_KIND = 200  # outlier states of a kind beside the 1,000 clean ones of a split (the flags' bars are set at that)
LEGS, VELOCITIES = np.arange(2, 8), np.arange(8, 17)  # walker2d: q_thigh_r .. q_foot_l; v_root_x .. v_foot_l
PARTS = ("novelty", "neighbour", "reconstruction", "dynamics")


def fallen_states(seed, episodes=5, horizon=200):
  """The walker tracking its reference open loop under pushes of scale 3, recorded through falls."""
  system = systems.get(SOURCE)
  plan = protocol.Protocol(episodes=episodes, horizon=horizon, seed=seed, reset_on_fall=False, push_scale=3.0)
  return collect.collect(system, system.controller, plan, policy_name="reference")


def make_kind(kind, data, lo, hi, std, seed=0, noise_scale=NOISE_SCALE):
  """(s, s_next) of `kind` (module doc) built from the clean dataset `data`; lo, hi: the
  training data's range per coordinate; std: the scaler's."""
  rng = np.random.default_rng(seed)
  s, nxt = data.s.astype(np.float64).copy(), data.s_next.astype(np.float64).copy()
  step = nxt - s
  n = len(s)
  if kind == "offset":
    j = rng.choice(LEGS, n)
    up = rng.random(n) < 0.5
    margin = OFFSET_MARGIN * (hi[j] - lo[j])
    s[np.arange(n), j] = np.where(up, hi[j] + margin, lo[j] - margin)
    nxt = s + step
  elif kind in ("fast", "reversed"):
    k = 3.0 if kind == "fast" else -1.0
    s[:, VELOCITIES] *= k
    nxt = s + k * step  # the angles move k times as far; the velocities scale with them
    nxt[:, VELOCITIES] = k * data.s_next[:, VELOCITIES]
  elif kind == "phase_mix":
    other = np.empty(n, int)
    for i in range(n):  # a state of the same split a quarter cycle away
      pool = np.flatnonzero(data.phase == (data.phase[i] + 5) % 20)
      other[i] = rng.choice(pool)
    s[:, LEGS], nxt[:, LEGS] = data.s[other][:, LEGS], data.s_next[other][:, LEGS]
  elif kind == "noise":
    eps = noise_scale * std * rng.normal(size=s.shape)
    s, nxt = s + eps, nxt + eps
  elif kind == "mirror":
    for x in (s, nxt):
      for a in (LEGS, VELOCITIES[3:]):
        x[:, a] = np.concatenate([x[:, a[3:]], x[:, a[:3]]], axis=1)
  else:
    raise ValueError(kind)
  return s.astype(np.float32), nxt.astype(np.float32)


def raw_scores(run, reference, s, s_next):
  """{name: per-state value}: the default's parts (scores; its dynamics part where the reference
  holds it), the raw reconstruction error and the raw dynamics residual."""
  errors = correspond.reconstruction_errors(run, SOURCE, s)
  residuals = correspond.dynamics_residuals(run, SOURCE, s, s_next)
  z = correspond.encode(run, SOURCE, s)
  parts = reference.parts(TARGET, z, calibration="combined", source=SOURCE, errors=errors, residuals=residuals)
  return {**parts, "error": errors, "residual": residuals}


def auc(clean, far):
  """The area under the ROC curve of telling `far` from `clean` by a larger value (ties half)."""
  values = np.concatenate([clean, far])
  ranks = np.argsort(np.argsort(values, kind="stable"), kind="stable").astype(float) + 1
  for v in np.unique(values):  # midranks for ties
    tie = values == v
    ranks[tie] = ranks[tie].mean()
  return float((ranks[len(clean):].sum() - len(far) * (len(far) + 1) / 2) / (len(clean) * len(far)))


def flags(scores, recon_threshold, base_threshold, dynamics=None):
  """The default's flags, every part it has, with its reconstruction part over `recon_threshold`
  instead of the reference's own (base_threshold: the one the part's scores were divided by);
  `dynamics`: the dynamics part's threshold on the raw residual instead of the reference's (inf:
  without the part)."""
  parts = {k: scores[k] for k in PARTS if k in scores}
  parts["reconstruction"] = scores["reconstruction"] * base_threshold / recon_threshold
  if dynamics is not None:
    parts["dynamics"] = scores["residual"] / dynamics
  return np.max(np.stack(list(parts.values())), axis=0) > 1.0


def counts(clean_flags, far_flags):
  tp, fp = int(far_flags.sum()), int(clean_flags.sum())
  return {"precision": tp / max(tp + fp, 1), "recall": tp / len(far_flags), "flagged": tp, "of": len(far_flags)}


def table(out):
  """The figures of `main` as a markdown table, a row per kind."""
  by = out["clean_flagged_by_part"]
  rows = [f"clean {out['split']} states flagged: {100 * out['clean_flagged']:.1f} % (by "
          + " / ".join(f"{k} {100 * by[k]:.1f}" for k in PARTS if k in by)
          + f"; without the dynamics part {100 * out['clean_flagged_without_dynamics']:.1f} %, with it at the "
          f"held-out maximum {100 * out['clean_flagged_holdout_dynamics']:.1f} %)", "",
          "| kind | precision / recall | without the dynamics part | recall by novelty / neighbour / "
          "reconstruction / dynamics | AUC novelty / error / residual | dynamics at the held-out maximum |",
          "|---|---|---|---|---|---|"]
  for kind, r in out["kinds"].items():
    b, a, h, wo = r["by_part"], r["auc"], r["holdout_dynamics"], r["without_dynamics"]
    rows.append(f"| {kind} | {r['precision']:.2f} / {r['recall']:.2f} | {wo['precision']:.2f} / {wo['recall']:.2f} "
                f"| {' / '.join(f'{b[k]:.2f}' if k in b else '-' for k in PARTS)} "
                f"| {a['novelty']:.3f} / {a['error']:.3f} / {a['residual']:.3f} "
                f"| {h['precision']:.2f} / {h['recall']:.2f} |")
  return "\n".join(rows)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--workdir", type=pathlib.Path, default=pathlib.Path("experiments/models/walker_ostrich"))
  p.add_argument("--data", type=pathlib.Path, required=True)
  p.add_argument("--split", choices=("val", "test"), default="val")
  p.add_argument("--out", type=pathlib.Path, help="write the figures to this JSON file too")
  p.add_argument("--noise-scale", type=float, default=NOISE_SCALE, help="the noise kind's, × the scaler's std")
  p.add_argument("--per-kind", type=int, default=PER_KIND,
                 help="states of each kind (and of the fallen ones) beside the clean ones, a fixed random draw; 0: all")
  args = p.parse_args(argv)
  variants.collect_missing(args.data, (SOURCE,))
  for split, seed in FALLEN_SEEDS.items():
    path = args.data / f"{SOURCE}_fallen_{split}.npz"
    if not path.exists():
      print(f"collecting fallen {SOURCE} states (seed {seed}) -> {path}", flush=True)
      dataset.save(path, fallen_states(seed))
  run = rundir.load_run(args.workdir)
  reference = outliers.read(run)
  if SOURCE not in reference.dynamics:
    print(f"{args.workdir}/{outliers.REFERENCE} holds no dynamics residuals: the flags have three parts "
          f"(`l2cds calibrate --workdir {args.workdir} --system {SOURCE} --in CLEAN.npz` stores them)", flush=True)
  training = dataset.load(args.data / f"{SOURCE}_train.npz", expect_system=SOURCE)
  lo, hi, std = training.s.min(0), training.s.max(0), np.asarray(run.scalers[SOURCE].std)
  clean = dataset.load(args.data / f"{SOURCE}_{args.split}.npz", expect_system=SOURCE)
  fallen = dataset.load(args.data / f"{SOURCE}_fallen_{args.split}.npz", expect_system=SOURCE)
  # For comparison, a dynamics threshold at the largest residual of the training split's held-out
  # episodes (today's collection of the training seed; not the run's own held-out data).
  _, held = train.split_holdout(training, int(json.loads((args.workdir / "config.json").read_text())
                                              ["train"]["holdout_episodes"]))
  held_max = float(np.max(correspond.dynamics_residuals(run, SOURCE, held.s, held.s_next)))
  sets = {"clean": (clean.s, clean.s_next), "fallen": (fallen.s, fallen.s_next),
          **{k: make_kind(k, clean, lo, hi, std, seed=i, noise_scale=args.noise_scale) for i, k in enumerate(KINDS)}}
  if args.per_kind:  # the outlier sets only; the clean states stay whole
    draw = np.random.default_rng(len(KINDS))
    sets = {k: v if k == "clean" or len(v[0]) <= args.per_kind else
            tuple(x[np.sort(draw.choice(len(v[0]), args.per_kind, replace=False))] for x in v) for k, v in sets.items()}
  scores = {k: raw_scores(run, reference, *v) for k, v in sets.items()}
  base = reference.reconstruction_threshold(SOURCE)
  dyn = reference.dynamics_threshold(SOURCE) if SOURCE in reference.dynamics else None
  out = {"split": args.split, "workdir": str(args.workdir), "noise_scale": args.noise_scale,
         "clean_states": len(sets["clean"][0]), "per_kind": {k: len(v[0]) for k, v in sets.items() if k != "clean"},
         "reconstruction_threshold": base, "reconstruction_quantile": outlier_defaults.RECONSTRUCTION_QUANTILE,
         "dynamics_threshold": dyn, "dynamics_quantile": outlier_defaults.DYNAMICS_QUANTILE,
         "dynamics_from": reference.dynamics_meta.get(SOURCE), "holdout_dynamics_threshold": held_max,
         "clean_flagged": float(np.mean(flags(scores["clean"], base, base))),
         "clean_flagged_by_part": {part: float(np.mean(scores["clean"][part] > 1.0))
                                   for part in PARTS if part in scores["clean"]},
         "clean_flagged_without_dynamics": float(np.mean(flags(scores["clean"], base, base, np.inf))),
         "clean_flagged_holdout_dynamics": float(np.mean(flags(scores["clean"], base, base, held_max))),
         "kinds": {}, "grid": {}}
  for q in RECONSTRUCTION_GRID:  # the choice: on the clean and fallen states only, as made (three parts)
    t = reference.reconstruction_threshold(SOURCE, quantile=q)
    clean_q, fallen_q = (flags(scores[k], t, base, np.inf) for k in ("clean", "fallen"))
    out["grid"][str(q)] = {"threshold": t, "clean_flagged": float(np.mean(clean_q)), **counts(clean_q, fallen_q)}
  f1 = {q: 2 * g["precision"] * g["recall"] / max(g["precision"] + g["recall"], 1e-12) for q, g in out["grid"].items()}
  out["chosen_quantile"] = max((v, float(q)) for q, v in f1.items())[1]  # best F1; of ties, the highest
  clean_flags = flags(scores["clean"], base, base)
  for kind in ("fallen",) + KINDS:
    sc = scores[kind]
    row = counts(clean_flags, flags(sc, base, base))
    row["without_dynamics"] = counts(flags(scores["clean"], base, base, np.inf), flags(sc, base, base, np.inf))
    row["holdout_dynamics"] = counts(flags(scores["clean"], base, base, held_max), flags(sc, base, base, held_max))
    row["by_part"] = {part: float(np.mean(sc[part] > 1.0)) for part in PARTS if part in sc}
    row["auc"] = {part: auc(scores["clean"][part], sc[part]) for part in ("novelty", "neighbour", "error", "residual")}
    out["kinds"][kind] = row
  print(json.dumps({k: v for k, v in out.items() if k != "kinds"}, indent=1))
  print(table(out))
  if args.out:
    args.out.write_text(json.dumps(out, indent=1))
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
