"""The search for a walker2d <-> ostrich2d training recipe in which the full model works.

Each variant is a set of config overrides of `experiments/walker_ostrich.py`, trained on the
main job's training data and scored on *validation* data (other seeds than the test set the
README reports), so choosing among variants never looks at the reported test set:

  python experiments/recipe_search.py --data DIR VARIANT [VARIANT ...] [--out runs/recipe]

DIR holds {walker2d,ostrich2d}_train.npz and the validation sets {system}_val.npz. Each
variant's run goes to OUT/VARIANT/ and its scores to OUT/VARIANT/score.json; `--table` prints
the Markdown table of every scored variant (experiments/results/recipe_search.md holds ours).
"""

import argparse
import json
import pathlib
import sys
import time


from l2cds_jax import analysis, cache, config as config_lib, dataset, evaluate, export, rundir, systems, train

SYSTEMS = ("walker2d", "ostrich2d")

# The original code's balance, with the reductions written as weights on the paper's sums
# (AE/FD/PV means over 17-21 / 8 / 4 coordinates), and its speed term (weight 1 per system).
ORIGINAL_AS_WEIGHTS = {"ae": 1 / 19, "nn": 1.0, "fd": 125.0, "pv": 250.0, "speed": 1.0}

VARIANTS = {
    # The paper's objective as written (sums, 1/1/1e3/1e3), the CPU default of earlier rounds.
    # (Every variant states its reduction, speed weight and warm-up: the experiment's own
    # defaults are the recipe this search chose, original_warmup at twice the steps.)
    "paper": {"loss.reduction": "paper", "loss.weights.speed": 0.0, "loss.dynamics_start": 0},
    # The original code's reductions and speed term, weights as in the paper.
    "original": {"loss.reduction": "original", "loss.weights.speed": 1.0,
                 "loss.dynamics_start": 0},
    # ... with FD and PV off for the first half (the warm-up probe).
    "original_warmup": {"loss.reduction": "original", "loss.weights.speed": 1.0,
                        "loss.dynamics_start": 4000},
    "original_warmup_cos": {"loss.reduction": "original", "loss.weights.speed": 1.0,
                            "loss.dynamics_start": 4000, "train.lr_schedule": "cosine"},
    "paper_warmup": {"loss.reduction": "paper", "loss.weights.speed": 0.0,
                     "loss.dynamics_start": 4000},
    "original_warmup_ae5": {"loss.reduction": "original", "loss.weights.speed": 1.0,
                            "loss.dynamics_start": 4000, "loss.weights.ae": 5.0},
    "original_warmup_cos_lr1e-3": {"loss.reduction": "original", "loss.weights.speed": 1.0,
                                   "loss.dynamics_start": 4000, "train.lr_schedule": "cosine",
                                   "train.lr": 1e-3},
    # Round 2: the NN term is the smallest in the loss (0.01 of 1.3 at step 8000) and the
    # codes stay separable (5-NN 0.90): weigh it more; ramp the dynamics in instead of a switch.
    "original_warmup_nn10": {"loss.reduction": "original", "loss.weights.speed": 1.0,
                             "loss.dynamics_start": 4000, "loss.weights.nn": 10.0},
    "original_ramp": {"loss.reduction": "original", "loss.weights.speed": 1.0,
                      "loss.dynamics_start": 2000, "loss.dynamics_ramp": 4000},
    "original_warmup_speed0.25": {"loss.reduction": "original", "loss.weights.speed": 0.25,
                                  "loss.dynamics_start": 4000},
    # The self paths are far from the paper's (1.2 / 1.7 against 0.89 / 0.78): the state's
    # unpredictable part (action noise) costs FD what it gains AE, so weigh FD/PV less or AE more.
    "original_warmup_fdpv100": {"loss.reduction": "original", "loss.weights.speed": 1.0,
                                "loss.dynamics_start": 4000, "loss.weights.fd": 100.0,
                                "loss.weights.pv": 100.0},
    "original_warmup_ae19": {"loss.reduction": "original", "loss.weights.speed": 1.0,
                             "loss.dynamics_start": 4000, "loss.weights.ae": 19.0},
    # Round 3: 99% of the self paths' raw error is joint velocity (feet, toes, shins): the
    # action noise's part of the state, which F cannot predict. Kept at a small latent
    # amplitude it would cost FD little, but the decoder's input noise (σ 5e-3) masks it.
    "original_warmup_noise0": {"loss.reduction": "original", "loss.weights.speed": 1.0,
                               "loss.dynamics_start": 4000, "loss.noise": 0.0},
    "original_warmup_nn3_noise0": {"loss.reduction": "original", "loss.weights.speed": 1.0,
                                   "loss.dynamics_start": 4000, "loss.noise": 0.0,
                                   "loss.weights.nn": 3.0},
    "original_warmup_b1024_16k": {"loss.reduction": "original", "loss.weights.speed": 1.0,
                                  "loss.dynamics_start": 8000, "train.batch_size": 1024,
                                  "steps": 16000},
    # The speed term fuses (weight 0.25: 5-NN 0.97; 1: 0.90): it keeps the latent steps, and
    # so the codes' spread, large, which weighs NN (and FD) more against AE.
    "original_warmup_speed3": {"loss.reduction": "original", "loss.weights.speed": 3.0,
                               "loss.dynamics_start": 4000},
    "original_warmup_nn10_noise0": {"loss.reduction": "original", "loss.weights.speed": 1.0,
                                    "loss.dynamics_start": 4000, "loss.weights.nn": 10.0,
                                    "loss.noise": 0.0},
    # Round 4, on the symmetric policies' walking-only data: at the switch to FD/PV the speed
    # term jumped from 2e-5 to 1.35 and the codes split (held-out 5-NN 0.77 -> 0.96): during
    # the warm-up it alone trains F, to steps of norm 1 that the data's latent steps need not
    # have. Schedule it with FD/PV, or ramp the switch.
    "original_warmup_speedsched": {"loss.reduction": "original", "loss.weights.speed": 1.0,
                                   "loss.dynamics_start": 4000, "loss.speed_with_dynamics": True},
    "original_warmup_ramp2k": {"loss.reduction": "original", "loss.weights.speed": 1.0,
                               "loss.dynamics_start": 4000, "loss.dynamics_ramp": 2000},
    # Round 5: the new data's codes after the switch jump between far-apart points from one
    # step to the next (lag-1 correlation 0.3-0.6 in most latent dimensions; a smooth period-20
    # cycle has 0.95): the speed term asks for steps of length 1 in the (-1, 1) box, which a
    # smooth cycle there cannot take. Ask for shorter steps, or for none.
    "original_warmup_speed0": {"loss.reduction": "original", "loss.weights.speed": 0.0,
                               "loss.dynamics_start": 4000},
    "original_warmup_target0.25": {"loss.reduction": "original", "loss.weights.speed": 1.0,
                                   "loss.dynamics_start": 4000, "loss.speed_target": 0.25},
    # Both split as the others did, and without the speed term F's steps grew to 2.3 all the
    # same: the states themselves are rough (lag-1 correlation of the walker's joint velocities
    # -0.2 to 0.5). Noise on the decoders' and F's inputs ten times larger, so that neither can
    # read the fine detail that jitter writes into the codes; and FD/PV from the start.
    "original_warmup_noise0.05": {"loss.reduction": "original", "loss.weights.speed": 1.0,
                                  "loss.dynamics_start": 4000, "loss.noise": 0.05},
}


def set_override(config, key, value):
  *parents, leaf = key.split(".")
  node = config
  for part in parents:
    node = node[part]
  if leaf not in node:
    raise KeyError(f"no config key {key}")
  node[leaf] = value


def variant_config(name, steps, batch):
  c = config_lib.load("walker_ostrich")
  c.train.steps, c.train.batch_size, c.train.checkpoint_every = steps, batch, steps
  c.train.eval_every = 1000 if steps % 1000 == 0 else steps
  for key, value in VARIANTS[name].items():
    if key == "steps":
      continue
    set_override(c, key, value)
  return config_lib.validate(c)


def score(run_dir, data_dir):
  """Validation scores of a trained run: MSNN with floors, latent overlap, phase consistency,
  within-state perturbation slopes, and whether the decoded latent rollout walks."""
  run = rundir.load_run(run_dir)
  val = {n: dataset.load(data_dir / f"{n}_val.npz") for n in SYSTEMS}
  ref = {n: dataset.load(data_dir / f"{n}_train.npz").s for n in SYSTEMS}
  ev = evaluate.evaluate(run, {n: val[n].s for n in SYSTEMS}, references=ref)
  out = {"step": run.step, "paths": {k: v["mean"] for k, v in ev["paths"].items()},
         "ratio": {k: v["ratio"] for k, v in ev["paths"].items() if "ratio" in v},
         "floors": ev["floors"], "knn": ev["latent_overlap"]["mean"], "R": {}, "slope": {}}
  for src, dst in (SYSTEMS, SYSTEMS[::-1]):
    off = analysis.phase_offsets(run, src, dst, val[src].s, val[src].phase, val[dst].s, val[dst].phase)
    out["R"][f"{src}>{dst}"] = analysis.phase_consistency(off)["R"]
    reg = analysis.perturbation_regression(
        run, src, dst, val[src].s, push_index_source=systems.get(src).push_index,
        push_index_target=systems.get(dst).push_index)
    out["slope"][f"{src}>{dst}"] = {k: reg["within_state"][k] for k in ("beta", "p")}
  lat = export.export(run, {n: val[n].s for n in SYSTEMS}, 200, SYSTEMS[0])
  out["rollout"] = {n: analysis.rollout_gait(lat[f"rollout_{n}"], val[n].state_names, val[n].s)
                    for n in SYSTEMS}
  return out


def table(out_dir):
  rows = ["| variant | steps | train min | WLW | OLO | WLOLW | OLWLO | WLO / floor | OLW / floor "
          "| R W→O | R O→W | 5-NN | slope W→O | slope O→W | rollout period W / O |",
          "|---|" + "---|" * 14]
  for f in sorted(pathlib.Path(out_dir).glob("*/score.json")):
    s = json.loads(f.read_text())
    p, r = s["paths"], s["ratio"]
    w, o = SYSTEMS
    rows.append(
        f"| {f.parent.name} | {s['step']} | {s.get('train_min', float('nan')):.1f} "
        f"| {p[f'{w}>{w}']:.2f} | {p[f'{o}>{o}']:.2f} | {p[f'{w}>{o}>{w}']:.2f} | {p[f'{o}>{w}>{o}']:.2f} "
        f"| {r[f'{w}>{o}']:.2f} | {r[f'{o}>{w}']:.2f} | {s['R'][f'{w}>{o}']:.2f} | {s['R'][f'{o}>{w}']:.2f} "
        f"| {s['knn']:.2f} | {s['slope'][f'{w}>{o}']['beta']:.3f} | {s['slope'][f'{o}>{w}']['beta']:.3f} "
        f"| {s['rollout'][w]['period']:.1f} / {s['rollout'][o]['period']:.1f} |")
  return "\n".join(rows)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("variants", nargs="*", help=", ".join(VARIANTS))
  p.add_argument("--data", type=pathlib.Path, required=True)
  p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/recipe"))
  p.add_argument("--steps", type=int, default=8000)
  p.add_argument("--batch", type=int, default=2048)
  p.add_argument("--table", action="store_true", help="print the table of scored variants")
  args = p.parse_args(argv)
  cache.enable()
  datasets = {n: dataset.load(args.data / f"{n}_train.npz") for n in SYSTEMS}
  for name in args.variants:
    if name not in VARIANTS:
      p.error(f"unknown variant {name!r}; known: {', '.join(VARIANTS)}")
    run_dir = args.out / name
    if (run_dir / "score.json").exists():
      print(f"{name}: scored already", flush=True)
      continue
    steps = int(VARIANTS[name].get("steps", args.steps))
    config = variant_config(name, steps, args.batch)
    start = time.time()
    train.train(config, run_dir, datasets, force=True, progress=False)
    minutes = (time.time() - start) / 60
    result = {"variant": name, "overrides": VARIANTS[name], "train_min": minutes,
              **score(run_dir, args.data)}
    (run_dir / "score.json").write_text(json.dumps(result, indent=1))
    print(f"{name}: {json.dumps({k: result[k] for k in ('ratio', 'R', 'knn', 'train_min')})}", flush=True)
  if args.table:
    print(table(args.out))
  return 0


if __name__ == "__main__":
  sys.exit(main())
