"""The search for training recipes in which the full model works, pair by pair.

Each variant is a set of config overrides of an experiment (`experiments/walker_ostrich.py`
unless the variant names another, and its own systems when it names them), trained on the
experiment's training data and scored on *validation* data (other seeds than the test set the
README reports), so choosing among variants never looks at the reported test set:

  python experiments/recipe_search.py --data DIR VARIANT [VARIANT ...] [--out runs/recipe]

DIR holds {system}_train.npz and the validation sets {system}_val.npz of each system a variant
trains (`--split test` scores on {system}_test.npz instead, once the choice is made). Each
variant's run goes to OUT/VARIANT/ and its scores to OUT/VARIANT/score.json; `--table` prints
a Markdown table per pair of systems of every scored variant. Why each variant was tried, and
what it gave, round by round: experiments/results/recipe_search.md.
"""

import argparse
import json
import pathlib
import sys
import time

from l2cds_jax.io import writing
from l2cds_jax.runtime import compile_cache
from l2cds_jax.data import dataset
from l2cds_jax.config import loader as config_lib
from l2cds_jax.core import train
from l2cds_jax.pipeline import variants

# The main pair's variants ran at the paper's σ, the experiment's default until round 8 chose
# 0.02: those that name no σ keep the one they ran at.
PAPER_NOISE = config_lib.load_module("walker_ostrich").PAPER_NOISE
# The paper's objective as written: sums over coordinates, no speed term, FD/PV from step 0.
PAPER = {"loss.reduction": "paper", "loss.weights.speed": 0.0, "loss.dynamics_start": 0}
# The original code's reductions and speed term (weight 1 per system), FD/PV from step 4,000.
WARMUP = {"loss.reduction": "original", "loss.weights.speed": 1.0, "loss.dynamics_start": 4000}
# The main pair's recipe chosen in round 8 (original_warmup_noise0.02), the base of later rounds.
RECIPE = {**WARMUP, "loss.noise": 0.02}
SINKHORN = {**RECIPE, "loss.match": "sinkhorn", "loss.weights.match": 1.0}  # chosen in round 10
# walker2d <-> pendulum's recipe of round 7 (its experiment's default until round 12 chose the
# main pair's objective); WP, the base round 7 searched from, at the latent 2 it then held.
WP_R7 = {"experiment": "walker_pendulum", "model.latent_dim": 4, "loss.weights.fd": 1.0, "loss.weights.pv": 1.0,
         "loss.weights.match": 0.0, "loss.noise": 0.1}
WP = {**WP_R7, "model.latent_dim": 2, **WARMUP}
# The tempo runs: walker2d against pendulums of 16 and 25 steps a cycle, on the pair's recipe.
TEMPO = {**WP, "model.latent_dim": 4}
# ... with the rates learnt and the match term of round 10 on half its points (for time).
TEMPO_MATCH = {"model.tempo": True, "loss.match": "sinkhorn", "loss.weights.match": 1.0, "loss.match_points": 256}
DATAINIT_MATCH = {**TEMPO_MATCH, "model.tempo_init": "data"}  # ... and the rates start at the data's cycles

SEEDS4 = tuple({"name": f"seed{i}", "seed": i} for i in range(4))
# Round 12 (every pair, every seed): the main pair's objective (SINKHORN: latent 8, FD/PV 1e3,
# σ 0.02, the match term) on the pairs with a pendulum, two seeds trained together, and the
# levers tried on it: the blur annealed coarse to fine, the pendulum's decoder noise, shorter
# latent steps (a smooth cycle rather than one jump a phase).
SEEDS2 = SEEDS4[:2]
R12 = {**SINKHORN, "members": SEEDS2}
R12_TEMPO = {**R12, "model.tempo": True, "model.tempo_init": "data"}
ANNEAL = {"loss.match_blur_start": 1.0, "loss.match_anneal_steps": 4000}


def based_on(base, overrides):
  """{name: `base` with that variant's overrides on top}."""
  return {name: {**base, **extra} for name, extra in overrides.items()}


VARIANTS = {
    **based_on({**WARMUP, "loss.noise": PAPER_NOISE}, {
        "paper": PAPER,
        "original": {"loss.dynamics_start": 0},
        "original_warmup": {},
        "original_warmup_cos": {"train.lr_schedule": "cosine"},
        "paper_warmup": {"loss.reduction": "paper", "loss.weights.speed": 0.0},
        "original_warmup_ae5": {"loss.weights.ae": 5.0},
        "original_warmup_cos_lr1e-3": {"train.lr_schedule": "cosine", "train.lr": 1e-3},
        "original_warmup_nn10": {"loss.weights.nn": 10.0},
        "original_ramp": {"loss.dynamics_start": 2000, "loss.dynamics_ramp": 4000},
        "original_warmup_speed0.25": {"loss.weights.speed": 0.25},
        "original_warmup_fdpv100": {"loss.weights.fd": 100.0, "loss.weights.pv": 100.0},
        "original_warmup_ae19": {"loss.weights.ae": 19.0},
        "original_warmup_noise0": {"loss.noise": 0.0},
        "original_warmup_nn3_noise0": {"loss.noise": 0.0, "loss.weights.nn": 3.0},
        "original_warmup_b1024_16k": {"loss.dynamics_start": 8000, "train.batch_size": 1024, "steps": 16000},
        "original_warmup_speed3": {"loss.weights.speed": 3.0},
        "original_warmup_nn10_noise0": {"loss.weights.nn": 10.0, "loss.noise": 0.0},
        "original_warmup_speedsched": {"loss.speed_with_dynamics": True},
        "original_warmup_ramp2k": {"loss.dynamics_ramp": 2000},
        "original_warmup_speed0": {"loss.weights.speed": 0.0},
        "original_warmup_target0.25": {"loss.speed_target": 0.25},
        "original_warmup_noise0.05": {"loss.noise": 0.05},
    }),
    **based_on(RECIPE, {
        "original_warmup_noise0.02": {},
        "original_warmup_noise0.02_tempo": {"model.tempo": True},
        "original_warmup_noise0.02_seed1": {"seed": 1},
        "original_warmup_noise0.02_seed2": {"seed": 2},
        "match_sinkhorn_w1": SINKHORN,
        "match_sinkhorn_w10": {**SINKHORN, "loss.weights.match": 10.0},
        "match_mmd_w1": {**SINKHORN, "loss.match": "mmd"},
        "match_mmd_w10": {**SINKHORN, "loss.match": "mmd", "loss.weights.match": 10.0},
        "match_sinkhorn_w1_p256": {**SINKHORN, "loss.match_points": 256},
        "match_sinkhorn_w1_p256_6k": {**SINKHORN, "loss.match_points": 256, "steps": 6000,
                                      "loss.dynamics_start": 3000},
        "match_sinkhorn_w1_it50": {**SINKHORN, "loss.match_iterations": 50},
    }),
    **based_on(WP, {
        "wp_paper": PAPER,
        "wp_original_warmup": {},
        "wp_original_warmup_latent4": {"model.latent_dim": 4},
        "wp_original_warmup_fdpv1e3": {"loss.weights.fd": 1e3, "loss.weights.pv": 1e3},
        "wp_latent4_noise0.02": {"model.latent_dim": 4, "loss.noise": 0.02},
        "wp_latent4_noise0.2": {"model.latent_dim": 4, "loss.noise": 0.2},
        "wp_latent4_ae5": {"model.latent_dim": 4, "loss.weights.ae": 5.0},
        "wp_latent4_pdec0.2": {"model.latent_dim": 4, "loss.decoder_noise_scale": {"pendulum": 0.2}},
    }),
    **{f"tempo{period}{suffix}": {**TEMPO, "systems": ("walker2d", f"pendulum{period}"), **extra}
       for period in (16, 25)
       for suffix, extra in {"_plain": {}, "": {"model.tempo": True},
                             "_speed0": {"model.tempo": True, "loss.weights.speed": 0.0},
                             "_seed1": {"model.tempo": True, "seed": 1},
                             "_16k": {"model.tempo": True, "steps": 16000},
                             # the main pair's match term (round 10), on half its points for time
                             "_match": TEMPO_MATCH,
                             # the rates start at the cycles measured in the data (T_1 / T_k)
                             "_datainit": {"model.tempo": True, "model.tempo_init": "data"},
                             "_datainit_match": DATAINIT_MATCH,
                             "_datainit_match10": {**DATAINIT_MATCH, "loss.weights.match": 10.0},
                             **{f"_dm_{name}": {**DATAINIT_MATCH, **more}
                                for name, more in {"latent2": {"model.latent_dim": 2},
                                                   "fdpv10": {"loss.weights.fd": 10.0, "loss.weights.pv": 10.0},
                                                   "noise0.02": {"loss.noise": 0.02}}.items()},
                             # four seeds trained together, to see the spread and choose by loss
                             "_match_seeds4": {**TEMPO_MATCH, "members": SEEDS4},
                             "_datainit_match_seeds4": {**DATAINIT_MATCH, "members": SEEDS4},
                             # FD and PV (so the shared dynamics) from step 0, before the codes meet
                             "_match_fd0_seeds3": {**TEMPO_MATCH, "loss.dynamics_start": 0,
                                                   "members": SEEDS4[:3]}}.items()},
    **based_on({**R12, "systems": ("walker2d", "pendulum")}, {
        "r12_wp": {},
        "r12_wp_anneal": ANNEAL,
        "r12_wp_pdec5": {"loss.decoder_noise_scale": {"pendulum": 5.0}},
        "r12_wp_target0.3": {"loss.speed_target": 0.3},
    }),
    **{f"r12_t{period}{suffix}": {**R12_TEMPO, "systems": ("walker2d", f"pendulum{period}"), **extra}
       for period in (16, 25)
       for suffix, extra in {"": {}, "_anneal": ANNEAL, "_target0.3": {"loss.speed_target": 0.3},
                             "_pdec5": {"loss.decoder_noise_scale": {f"pendulum{period}": 5.0}}}.items()},
    # Round 13: the same levers on seeds 10 ... (run with --seeds N), so that the seeds 0 ... the
    # make targets publish on test states are not the ones a choice was made on.
    **based_on({**SINKHORN, "systems": ("walker2d", "pendulum"), "seed": 10}, {
        "r13_wp": {},
        "r13_wp_pdec5": {"loss.decoder_noise_scale": {"pendulum": 5.0}},
        # ... the other way (round 13's pdec5 doubled PLP and every seed's WLP): less noise there.
        "r13_wp_pdec0.2": {"loss.decoder_noise_scale": {"pendulum": 0.2}},
        "r13_wp_anneal": ANNEAL,
        # Round 14: the pair's objective again, its held-out label-free figures logged every 500
        # steps: at which step does a seed that fails show it?
        "r14_wp": {"train.eval_every": 500},
        # ... and the second candidates of those seeds (seed + 1000: restarts.SEED_STRIDE), so that
        # restarts of two candidates chosen at any logged step can be read off the two runs.
        "r14_wp_c1": {"train.eval_every": 500, "seed": 1010},
        # Round 15: round 14's logs show every seed's held-out maps at 1.8-1.9x / 1.2x before step
        # 4,000 and two of three thrown to 8-9x / 3.5x the step after FD/PV switch on at weight
        # 1e3: is the switch what loses a seed? FD/PV ramped in over 1,000 steps instead.
        "r15_wp_ramp1k": {"train.eval_every": 500, "loss.dynamics_ramp": 1000},
        "r15_wp_ramp3k": {"train.eval_every": 500, "loss.dynamics_ramp": 3000},
        # Round 17: ramped in, FD/PV still throw every seed (the codes rebuilt for PV: the match
        # value 0.006 -> 0.10 within 200 steps). FD/PV on from the first step instead, beside the
        # match term (round 1's warm-up was chosen before there was a match term).
        "r17_wp_dyn0": {"train.eval_every": 500, "loss.dynamics_start": 0},
        # Round 18: with FD/PV on (from 0, or after the switch) the match value sits at 0.04-0.07
        # against 0.006 without them: at weight 1 beside FD/PV's 1e3 it cannot hold the codes
        # together while PV rebuilds them. The match term at weight 10.
        "r18_wp_match10": {"train.eval_every": 500, "loss.weights.match": 10.0},
        # Round 16: restarts as the pipeline runs them: two candidates per seed (s and s + 1000,
        # the seeds of r14_wp and r14_wp_c1) trained to step 5,000 (the first logged step after
        # every seed's disruption at 4,500 in round 14), the better by held-out figures kept.
        "r16_wp_k2": {"train.eval_every": 500, "train.candidates": 2, "train.choose_at": 5000},
    }),
    # walker2d <-> pendulum's round-7 recipe (latent 4, σ 0.1), without and with the match term.
    **based_on({**WP_R7, "loss.dynamics_start": 4000}, {
        "wp_r10": {},
        "wp_r10_match_sinkhorn_w1": {"loss.weights.match": 1.0},
    }),
}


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
    seeded = [(name, s) for name, s in scored if "members" in s and "agreement" in next(iter(s["members"].values()))]
    if seeded:
      out.append(member_table(a, b, seeded, tempo))
  return "\n\n".join(out)


def member_table(a, b, scored, tempo):
  """One row per member of the variants that trained several together: each cross path over its
  floor, R and the step agreement each way, the decoded rollout's period, the learnt tempo."""
  A, B = short(a), short(b)
  rows = [f"| variant | member | {A}L{B} / floor | {B}L{A} / floor | R {A}→{B} | R {B}→{A} | agreement {A}→{B} "
          f"| agreement {B}→{A} | slope {A}→{B} (p) | slope {B}→{A} (p) | rollout period {A} / {B} |"
          + (f" tempo {B} |" if tempo else ""),
          "|---|---|" + "---|" * (10 if tempo else 9)]
  ab, ba = f"{a}>{b}", f"{b}>{a}"

  def slope(m, key):  # members scored before the per-member slopes have none
    w = m.get("slope", {}).get(key)
    return f"{w['beta']:+.3f} ({w['p']:.0e})" if w else ""

  for name, s in scored:
    for member, m in s["members"].items():
      row = (f"| {name} | {member} | {m['ratio'][ab]:.2f} | {m['ratio'][ba]:.2f} | {m['R'][ab]:.2f} | {m['R'][ba]:.2f} "
             f"| {m['agreement'][ab]:.2f} | {m['agreement'][ba]:.2f} | {slope(m, ab)} | {slope(m, ba)} "
             f"| {m['period'][a]:.1f} / {m['period'][b]:.1f} |")
      if tempo:
        row += f" {m['tempo'][b]:.3f} |" if "tempo" in m else " |"
      rows.append(row)
  return "\n".join(rows)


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
  p.add_argument("--seeds", type=int, metavar="N",
                 help="N seeds of each variant as the members s0 ... of one run (its own members "
                      "replaced), in OUT/VARIANT_seedsN")
  p.add_argument("--rescore", action="store_true",
                 help="score the variants' trained runs again (after a change to the scores), without training")
  p.add_argument("--table", action="store_true", help="print the table of scored variants")
  p.add_argument("--table-out", type=pathlib.Path, help="write that table to this file too")
  args = p.parse_args(argv)
  compile_cache.enable()
  for name in args.variants:
    if name not in VARIANTS:
      p.error(f"unknown variant {name!r}; known: {', '.join(VARIANTS)}")
  for name in args.variants:
    run_dir = args.out / (name if args.seeds is None else f"{name}_seeds{args.seeds}")
    if args.rescore:
      if not (run_dir / "score.json").exists():
        p.error(f"--rescore: {run_dir} has not been trained and scored")
      result = {**json.loads((run_dir / "score.json").read_text()), **variants.score(run_dir, args.data, args.split)}
      writing.write_text(run_dir / "score.json", json.dumps(result, indent=1))
      print(f"{run_dir.name}: scored again", flush=True)
      continue
    if (run_dir / "score.json").exists():
      print(f"{run_dir.name}: scored already", flush=True)
      continue
    if args.seeds is None:
      config = variants.variant_config(VARIANTS[name], args.steps, args.batch)
    else:
      one = variants.variant_config({**VARIANTS[name], "members": []}, args.steps, args.batch)
      config = config_lib.validate(config_lib.with_seeds(config_lib.to_configdict(one), args.seeds))
    if args.collect:
      variants.collect_missing(args.data, config.systems)
    datasets = {n: dataset.load(args.data / f"{n}_train.npz", expect_system=n) for n in config.systems}
    start = time.time()
    train.train(config, run_dir, datasets, force=True, progress=False)
    minutes = (time.time() - start) / 60
    result = {"variant": run_dir.name, "overrides": VARIANTS[name], "train_min": minutes,
              **variants.score(run_dir, args.data, args.split)}
    writing.write_text(run_dir / "score.json", json.dumps(result, indent=1))
    print(f"{run_dir.name}: {json.dumps({k: result.get(k) for k in ('ratio', 'R', 'knn', 'tempo', 'train_min')})}",
          flush=True)
    for member, m in result.get("members", {}).items():
      print(f"  {member}: {json.dumps(m)}", flush=True)
  if args.table or args.table_out:
    variants.emit_table(table(args.out), args.table_out)
  return 0


if __name__ == "__main__":
  sys.exit(main())
