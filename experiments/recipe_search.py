"""The search for training recipes in which the full model works, pair by pair.

Each variant is a set of config overrides of an experiment (`experiments/walker_ostrich.py`
unless the variant names another, and its own systems when it names them), trained on the
experiment's training data and scored on *validation* data (other seeds than the test set the
README reports), so choosing among variants never looks at the reported test set:

  python experiments/recipe_search.py --data DIR VARIANT [VARIANT ...] [--out runs/recipe]

DIR holds {system}_train.npz and the validation sets {system}_val.npz of each system a variant
trains (`--split test` scores on {system}_test.npz instead, once the choice is made). Each
variant's run goes to OUT/VARIANT/ and its scores to OUT/VARIANT/score.json; `--table` prints
a Markdown table per pair of systems of every scored variant
(experiments/results/recipe_search.md holds ours).
"""

import argparse
import json
import pathlib
import sys
import time


from l2cds_jax import analysis, cache, collect, config as config_lib, dataset, evaluate, export
from l2cds_jax import paths, protocol, rundir, systems, train
from l2cds_jax import model as model_lib
from l2cds_jax.policies.resolve import resolve_policy


# The original code's balance, with the reductions written as weights on the paper's sums
# (AE/FD/PV means over 17-21 / 8 / 4 coordinates), and its speed term (weight 1 per system).
ORIGINAL_AS_WEIGHTS = {"ae": 1 / 19, "nn": 1.0, "fd": 125.0, "pv": 250.0, "speed": 1.0}

VARIANTS = {
    # The paper's objective as written (sums, 1/1/1e3/1e3), the CPU default of earlier rounds.
    # (Every variant states its reduction, speed weight and warm-up: the experiment's own
    # defaults are the recipe this search chose, original_warmup_noise0.02 at twice the steps.)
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
    # Round 8, on the retrained policies' data: the walker <-> pendulum pair is far better at
    # σ 0.1 than at 0.02 (walker -> pendulum 1.95x against 3.96x its floor): the main pair's σ
    # (5e-3) may be what keeps its codes apart (5-NN 0.87).
    "original_warmup_noise0.02": {"loss.reduction": "original", "loss.weights.speed": 1.0,
                                  "loss.dynamics_start": 4000, "loss.noise": 0.02},
}
# Round 9: the per-system tempo (model.tempo) at equal tempo (both bipeds step a 20-step cycle)
# must leave the chosen recipe's figures within their seed spread: the recipe with the option
# on, and the recipe at two more seeds for the spread.
VARIANTS["original_warmup_noise0.02_tempo"] = {**VARIANTS["original_warmup_noise0.02"], "model.tempo": True}
for _seed in (1, 2):
  VARIANTS[f"original_warmup_noise0.02_seed{_seed}"] = {**VARIANTS["original_warmup_noise0.02"], "seed": _seed}

# The main pair's variants ran at the paper's σ 5e-3, the experiment's default until round 8
# chose 0.02 (original_warmup_noise0.02): those that name no σ keep the one they ran at.
_PAPER_NOISE = config_lib.load_module("walker_ostrich").PAPER_NOISE
for _overrides in VARIANTS.values():
  _overrides.setdefault("loss.noise", _PAPER_NOISE)

# walker2d <-> pendulum (experiments/walker_pendulum.py, FD/PV weights 1, σ 0.1; round 7 ran on
# the paper's objective at latent 2, which the experiment held then: every variant states it).
# The main pair's recipe first: the original code's reductions and speed term, FD/PV on halfway.
WP = {"experiment": "walker_pendulum", "model.latent_dim": 2}
WP_RECIPE = {**WP, "loss.reduction": "original", "loss.weights.speed": 1.0, "loss.dynamics_start": 4000}
VARIANTS.update({
    "wp_paper": {**WP, "loss.reduction": "paper", "loss.weights.speed": 0.0, "loss.dynamics_start": 0},
    "wp_original_warmup": WP_RECIPE,
    "wp_original_warmup_latent4": {**WP_RECIPE, "model.latent_dim": 4},
    # The main pair's FD/PV weights (1e3, against the pendulum experiment's 1).
    "wp_original_warmup_fdpv1e3": {**WP_RECIPE, "loss.weights.fd": 1e3, "loss.weights.pv": 1e3},
    # Round 8: at latent 4 walker -> pendulum is bounded by the pendulum's own reconstruction
    # (PLP 1.8x the floor): is σ 0.1 on the decoders' inputs large against a 2-D state's detail?
    "wp_latent4_noise0.02": {**WP_RECIPE, "model.latent_dim": 4, "loss.noise": 0.02},
    # σ 0.02 was far worse (3.96x / 1.41x, R 0.66 / 0.64): the noise is what smooths the
    # pendulum's codes. Larger, or the AE weighed more instead.
    "wp_latent4_noise0.2": {**WP_RECIPE, "model.latent_dim": 4, "loss.noise": 0.2},
    "wp_latent4_ae5": {**WP_RECIPE, "model.latent_dim": 4, "loss.weights.ae": 5.0},
    # σ 0.02 sharpened the pendulum's reconstruction (PLP at its floor) and broke the
    # correspondence: keep σ 0.1 on F's input and the walker's decoder, 0.02 on the pendulum's.
    "wp_latent4_pdec0.2": {**WP_RECIPE, "model.latent_dim": 4, "loss.decoder_noise_scale": {"pendulum": 0.2}},
})
# Systems of another tempo (issue: the paper's first limitation): the walker's 20-step cycle
# against pendulums of 16 and 25 steps per cycle, with and without the per-system tempo
# (model.tempo), on the walker <-> pendulum recipe chosen on validation data (latent 4: the cross
# paths 1.95x / 1.19x their floors, R 0.99 / 0.98, against 3.2x / 1.42x at latent 2).
for _period in (16, 25):
  _pair = {**WP_RECIPE, "model.latent_dim": 4, "systems": ("walker2d", f"pendulum{_period}")}
  VARIANTS[f"tempo{_period}_plain"] = _pair
  VARIANTS[f"tempo{_period}"] = {**_pair, "model.tempo": True}
  # Round 8: the learnt tempo fell below 1 at both periods (0.89, 0.72 against 1.25, 0.80).
  # Measured on those runs' test codes: the pendulum16's latent steps are 1.27x the walker's
  # (0.874 / 0.686; true 1.25), but the speed term holds ‖F‖ near 1 on both systems' codes
  # (0.91, 1.01), above the walker's steps, so FD's residual on the walker is 0.29 and τ
  # comes out as the pendulum's step over ‖F‖ (0.89). Without the speed term F may take the
  # walker's step length, and τ the ratio of the steps.
  VARIANTS[f"tempo{_period}_speed0"] = {**_pair, "model.tempo": True, "loss.weights.speed": 0.0}
  # Round 9: the walker's τ, fixed at 1 until then, pulled F's scale towards the walker's steps
  # against the speed term, which pins ‖F‖ at 1. Every system's τ is learnt since, and the
  # tables report τ over the walker's (the tempo and tempo*_speed0 rows of round 8 ran before).
# Round 10, on the planted-foot walks: the main pair's recipe with the match term beside NN
# (loss.weights.match; Sinkhorn, or MMD, on 512 codes per system), which weighs where each
# system's codes sit and not only that each has a neighbour in the other.
_MAIN = VARIANTS["original_warmup_noise0.02"]
for _kind in ("sinkhorn", "mmd"):
  for _w in (1.0, 10.0):
    VARIANTS[f"match_{_kind}_w{_w:g}"] = {**_MAIN, "loss.match": _kind, "loss.weights.match": _w}
# walker2d <-> pendulum on the planted-foot walks: its experiment as it stands, and with the
# main pair's match term (Sinkhorn, weight 1).
VARIANTS["wp_r10"] = {"experiment": "walker_pendulum", "loss.dynamics_start": 4000}
VARIANTS["wp_r10_match_sinkhorn_w1"] = {**VARIANTS["wp_r10"], "loss.weights.match": 1.0}
# Round 11: the chosen Sinkhorn term on a quarter of its pairwise cost (256 codes per system),
# for the main job's 20 minutes; and the same at three quarters of the length.
VARIANTS["match_sinkhorn_w1_p256"] = {**VARIANTS["match_sinkhorn_w1"], "loss.match_points": 256}
VARIANTS["match_sinkhorn_w1_p256_6k"] = {**VARIANTS["match_sinkhorn_w1_p256"], "steps": 6000,
                                         "loss.dynamics_start": 3000}
# The term's cost late in training is Sinkhorn's iterations (150 at the shipped model's codes,
# 157 of a step's ~220 ms): capped at 50, its value there moves 2 %.
VARIANTS["match_sinkhorn_w1_it50"] = {**VARIANTS["match_sinkhorn_w1"], "loss.match_iterations": 50}
# Keys of a variant that are not config overrides.
SPECIAL = ("experiment", "steps", "systems")


def set_override(config, key, value):
  *parents, leaf = key.split(".")
  node = config
  for part in parents:
    node = node[part]
  if leaf not in node:
    raise KeyError(f"no config key {key}")
  node[leaf] = value


def variant_config(name, steps, batch):
  variant = VARIANTS[name]
  c = config_lib.load(variant.get("experiment", "walker_ostrich"))
  if "systems" in variant:
    c.systems = tuple(variant["systems"])
    c.state_dims = {n: systems.get(n).state_dim for n in c.systems}
  c.train.steps, c.train.batch_size, c.train.checkpoint_every = steps, batch, steps
  c.train.eval_every = 1000 if steps % 1000 == 0 else steps
  for key, value in variant.items():
    if key not in SPECIAL:
      set_override(c, key, value)
  return config_lib.validate(c)


def score(run_dir, data_dir, split="val"):
  """Scores of a trained run on the `split` states: MSNN with floors, latent overlap, phase
  consistency (cycle fractions), within-state perturbation slopes, whether the decoded latent
  rollout walks, and the learnt tempo ratios (model.tempo)."""
  run = rundir.load_run(run_dir)
  names = run.spec.systems
  val = {n: dataset.load(data_dir / f"{n}_{split}.npz") for n in names}
  ref = {n: dataset.load(data_dir / f"{n}_train.npz").s for n in names}
  ev = evaluate.evaluate(run, {n: val[n].s for n in names}, references=ref)
  out = {"split": split, "systems": list(names), "step": run.step,
         "paths": {k: v["mean"] for k, v in ev["paths"].items()},
         "ratio": {k: v["ratio"] for k, v in ev["paths"].items() if "ratio" in v},
         "floors": ev["floors"], "knn": ev["latent_overlap"]["mean"], "R": {}, "slope": {}}
  if run.spec.tempo:
    params = rundir.member_params(run, 0)
    out["tempo"] = {n: float(model_lib.tempo_ratio(run.spec, params, n)) for n in names}
    out["tempo_own"] = {n: float(model_lib.tempo(run.spec, params, n)) for n in names}
    out["true_tempo"] = {n: systems.cycle_steps(names[0]) / systems.cycle_steps(n) for n in names}
  for src, dst in analysis.ordered_pairs(names):
    off = analysis.phase_offsets(run, src, dst, val[src].s, val[src].phase, val[dst].s, val[dst].phase)
    out["R"][f"{src}>{dst}"] = analysis.phase_consistency(off)["R"]
    reg = analysis.perturbation_regression(
        run, src, dst, val[src].s, push_index_source=systems.get(src).push_index,
        push_index_target=systems.get(dst).push_index)
    out["slope"][f"{src}>{dst}"] = {k: reg["within_state"][k] for k in ("beta", "p")}
  lat = export.export(run, {n: val[n].s for n in names}, 200, names[0])
  out["rollout"] = {n: analysis.rollout_gait(lat[f"rollout_{n}"], val[n].state_names, val[n].s,
                                             cycle_steps=systems.cycle_steps(n))
                    for n in names}
  return out


def short(name):
  """W, O, P, P16, ...: a system's letter in the tables, with its cycle when it has its own."""
  return name[0].upper() + name[len(name.rstrip("0123456789")):]


def table(out_dir):
  """A Markdown table per pair of systems of every scored variant in `out_dir`."""
  groups = {}
  for f in sorted(pathlib.Path(out_dir).glob("*/score.json")):
    s = json.loads(f.read_text())
    groups.setdefault(tuple(s.get("systems", ("walker2d", "ostrich2d"))), []).append((f.parent.name, s))
  out = []
  for (a, b), scored in groups.items():
    A, B = short(a), short(b)
    tempo = any("tempo" in s for _, s in scored)
    rows = [f"| variant | steps | train min | {A}L{A} | {B}L{B} | {A}L{B}L{A} | {B}L{A}L{B} | {A}L{B} / floor "
            f"| {B}L{A} / floor | R {A}→{B} | R {B}→{A} | 5-NN | slope {A}→{B} | slope {B}→{A} "
            f"| rollout period {A} / {B} |" + (f" tempo {B} (true) |" if tempo else ""),
            "|---|" + "---|" * (15 if tempo else 14)]
    for name, s in scored:
      p, r, slope = s["paths"], s["ratio"], s["slope"]
      row = (f"| {name} | {s['step']} | {s.get('train_min', float('nan')):.1f} "
             f"| {p[f'{a}>{a}']:.2f} | {p[f'{b}>{b}']:.2f} | {p[f'{a}>{b}>{a}']:.2f} | {p[f'{b}>{a}>{b}']:.2f} "
             f"| {r[f'{a}>{b}']:.2f} | {r[f'{b}>{a}']:.2f} | {s['R'][f'{a}>{b}']:.2f} | {s['R'][f'{b}>{a}']:.2f} "
             f"| {s['knn']:.2f} | {slope[f'{a}>{b}']['beta']:.3f} | {slope[f'{b}>{a}']['beta']:.3f} "
             f"| {s['rollout'][a]['period']:.1f} / {s['rollout'][b]['period']:.1f} |")
      if tempo:
        row += (f" {s['tempo'][b]:.3f} ({s['true_tempo'][b]:.3f}) |" if "tempo" in s else " 1 (fixed) |")
      rows.append(row)
    out.append("\n".join(rows))
  return "\n\n".join(out)


# The splits of a data folder: training and test as the pipeline collects them (the base
# config's data section), validation as test but from seed 2000.
_DATA = config_lib.base_config().data
SPLITS = {"train": protocol.for_split(_DATA, "train"), "val": protocol.for_split(_DATA, "test", seed=2000),
          "test": protocol.for_split(_DATA, "test")}


def collect_missing(data_dir, names):
  """Collects each split of `names` that `data_dir` lacks, with the shipped policies."""
  for name in names:
    missing = {split: pathlib.Path(data_dir) / f"{name}_{split}.npz" for split in SPLITS}
    missing = {split: path for split, path in missing.items() if not path.exists()}
    if not missing:
      continue
    system = systems.get(name)
    policy, policy_name = resolve_policy(system, None)  # loaded once per system
    for split, path in missing.items():
      plan = SPLITS[split]
      print(f"collecting {name} {split} ({plan.episodes} episodes, seed {plan.seed}) -> {path}", flush=True)
      path.parent.mkdir(parents=True, exist_ok=True)
      data = collect.collect(system, policy, plan, policy_name=policy_name)
      dataset.save(path, data)


def emit_table(text, path=None):
  """Prints a table, and writes it to `path` too when given."""
  print(text)
  if path:
    paths.write_text(path, text + "\n")


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("variants", nargs="*", help=", ".join(VARIANTS))
  p.add_argument("--data", type=pathlib.Path, required=True)
  p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/recipe"))
  p.add_argument("--steps", type=int, default=8000)
  p.add_argument("--batch", type=int, default=2048)
  p.add_argument("--split", choices=("val", "test"), default="val",
                 help="the states scored: validation (choosing), or test (reporting the choice)")
  p.add_argument("--collect", action="store_true",
                 help="collect the splits that --data lacks (shipped policies, the protocol's seeds)")
  p.add_argument("--table", action="store_true", help="print the table of scored variants")
  p.add_argument("--table-out", type=pathlib.Path, help="write that table to this file too")
  args = p.parse_args(argv)
  cache.enable()
  for name in args.variants:
    if name not in VARIANTS:
      p.error(f"unknown variant {name!r}; known: {', '.join(VARIANTS)}")
  for name in args.variants:
    run_dir = args.out / name
    if (run_dir / "score.json").exists():
      print(f"{name}: scored already", flush=True)
      continue
    steps = int(VARIANTS[name].get("steps", args.steps))
    config = variant_config(name, steps, args.batch)
    if args.collect:
      collect_missing(args.data, config.systems)
    datasets = {n: dataset.load(args.data / f"{n}_train.npz", expect_system=n) for n in config.systems}
    start = time.time()
    train.train(config, run_dir, datasets, force=True, progress=False)
    minutes = (time.time() - start) / 60
    result = {"variant": name, "overrides": VARIANTS[name], "train_min": minutes,
              **score(run_dir, args.data, args.split)}
    paths.write_text(run_dir / "score.json", json.dumps(result, indent=1))
    print(f"{name}: {json.dumps({k: result.get(k) for k in ('ratio', 'R', 'knn', 'tempo', 'train_min')})}",
          flush=True)
  if args.table or args.table_out:
    emit_table(table(args.out), args.table_out)
  return 0


if __name__ == "__main__":
  sys.exit(main())
