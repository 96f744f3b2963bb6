"""The pipeline's text: the ablation table (paper Table 1) as markdown beside the paper's own
figures, its note, the summary of a run and the wedges' mirror errors (stages.py writes them;
this module formats); and `l2cds evaluate`'s table of an evaluation."""

import numpy as np

from l2cds_jax.core import restarts
from l2cds_jax.core.metrics import AGREEMENT_TRUST


# Paper Table 1 (DART states; ours are MuJoCo states, so only the pattern should carry over).
PAPER = {
    "full": (0.89, 0.78, 1.07, 1.09, 1.35, 1.30),
    "no_fdpv": (0.33, 0.29, 0.47, 0.41, 1.64, 1.44),
    "no_nn": (0.72, 0.64, 39.00, 28.78, 26.07, 25.65),
    "full_nonoise": (0.56, 0.47, 1.57, 2.75, 3.87, 3.40),
    "no_fdpv_nonoise": (0.30, 0.29, 0.58, 0.52, 2.32, 1.88),
    "no_nn_nonoise": (0.54, 0.52, 28.90, 44.52, 43.48, 46.89),
}
# "full_match" is not in the paper: the full model with the match term beside NN (loss.weights.match).
ROWS = (("full", "with noise", "full model"), ("full_match", "with noise", "full + match"),
        ("no_fdpv", "with noise", "without FD, PV"), ("no_nn", "with noise", "without NN"),
        ("full_nonoise", "without noise", "full model"),
        ("no_fdpv_nonoise", "without noise", "without FD, PV"),
        ("no_nn_nonoise", "without noise", "without NN"))
W, O = "walker2d", "ostrich2d"
COLUMNS = (("WLW", f"{W}>{W}"), ("OLO", f"{O}>{O}"), ("WLOLW", f"{W}>{O}>{W}"),
           ("OLWLO", f"{O}>{W}>{O}"), ("WLO", f"{W}>{O}"), ("OLW", f"{O}>{W}"))


def ablation_markdown(evaluation, analysis, note=""):
  """evaluation: the batched run's evaluation (evaluate.evaluate, with floors); analysis: the
  pipeline's analysis.json (phase consistency per member)."""
  head = ("| noise | model | " + " | ".join(c for c, _ in COLUMNS)
          + " | WLO / floor | OLW / floor | R W→O | R O→W | 5-NN |")
  lines = [head, "|" + "---|" * (len(COLUMNS) + 7)]
  for group, noise, label in ROWS:
    if group not in evaluation["groups"]:
      continue
    g = evaluation["groups"][group]
    cells = [f"{g[key]['mean']:.2f} ± {g[key]['std']:.2f}" for _, key in COLUMNS]
    for key in (f"{W}>{O}", f"{O}>{W}"):
      cells.append(f"{g[key]['ratio']:.2f}" if "ratio" in g[key] else "")
    for key in (f"{W}>{O}", f"{O}>{W}"):
      rs = [m["R"] for m in analysis["phase"][key].values() if m["group"] == group]
      cells.append(f"{np.mean(rs):.2f} ± {np.std(rs):.2f}")
    lo = g.get("latent_overlap")
    cells.append(f"{lo['mean']:.2f} ± {lo['std']:.2f}" if lo else "")
    lines.append(f"| {noise} | {label} | " + " | ".join(cells) + " |")
  lines += ["", "The paper's Table 1 (DART states, 5 seeds):", "",
            "| noise | model | " + " | ".join(c for c, _ in COLUMNS) + " |",
            "|" + "---|" * (len(COLUMNS) + 2)]
  for group, noise, label in ROWS:
    if group in PAPER:
      lines.append(f"| {noise} | {label} | " + " | ".join(f"{v:.2f}" for v in PAPER[group]) + " |")
  return "\n".join(([note, ""] if note else []) + lines) + "\n"


def ablation_note(scale, members, step, batch_size, n_train, n_test, test_seed):
  """The paragraph above the ablation table: how it was measured and what its columns mean."""
  return (f"Measured by `make ablation` (scale `{scale}`): {members} members in one "
          f"vmapped program, {step} steps at batch {batch_size}, "
          f"{', '.join(f'{v} {k} transitions' for k, v in n_train.items())}; MSNN on n = "
          f"{n_test} test states (seed {test_seed}), mean ± std over seeds; "
          "a cross path's floor is the MSNN between the target's test set and as many of its "
          "training states; R is the phase consistency of each cross projection (1 = constant "
          "timing); 5-NN is the accuracy of telling the systems apart from their test codes "
          "(0.5 = fused, 1 = disjoint).")


def member_rows(evaluation, result):
  """{member: {"ratio": {"a>b": MSNN / floor}, "R": {"a>b": R}, "agreement": {"a>b": step agreement},
  "period": {system: the decoded rollout's period}, "slope": {"a>b": the within-state perturbation
  slope and its p}}}: each member's own scores, as a run of
  several seeds reports them one row per seed (what is missing from the inputs is left out)."""
  names = list(next(iter(evaluation["paths"].values()))["members"])
  rows = {m: {"ratio": {}, "R": {}, "agreement": {}, "period": {}, "slope": {}} for m in names}
  for key, st in evaluation["paths"].items():
    if "floor" in st:
      for m, v in st["members"].items():
        rows[m]["ratio"][key] = v / st["floor"]
  for key, st in evaluation.get("step_agreement", {}).items():
    for m, v in st["members"].items():
      rows[m]["agreement"][key] = v
  for key, members in result.get("phase", {}).items():
    for m, v in members.items():
      rows[m]["R"][key] = v["R"]
  for key, reg in result.get("perturbation", {}).items():
    for m, w in reg.get("members", {}).items():
      rows[m]["slope"][key] = w
  for m, gaits in result.get("rollout", {}).get("members", {}).items():
    rows[m]["period"] = {n: g["period"] for n, g in gaits.items()}
  return rows


def evaluation_table(result):
  """`l2cds evaluate`'s plain-text table of an evaluation (evaluate.evaluate): one row per path,
  mean ± std over members, cross paths beside their floor; then the latent classifier's
  accuracy and the step agreements."""
  lines = [f"{'path':40s} {'MSNN':>18s}   {'floor':>6s} {'ratio':>6s}"]
  for key, st in result["paths"].items():
    tail = f"   {st['floor']:6.3f} {st['ratio']:6.2f}" if "ratio" in st else ""
    lines.append(f"{key:40s} {st['mean']:9.4f} ± {st['std']:.4f}{tail}")
  lo = result["latent_overlap"]
  value = f"undefined, {lo['undefined']}" if "undefined" in lo else f"{lo['mean']:.3f} ± {lo['std']:.3f}"
  lines.append(f"latent {lo['k']}-NN accuracy (chance {lo['chance']:.2f} = fused, 1 = disjoint): {value}")
  lines += agreement_lines(result)
  return "\n".join(lines)


def agreement_lines(result):
  """The step agreements of an evaluation, a line per ordered pair, each with its verdict."""
  lines = []
  for key, st in result.get("step_agreement", {}).items():
    low = [m for m, v in st["members"].items() if v < AGREEMENT_TRUST]
    named = ", ".join(low) if len(low) <= 4 else f"{len(low)} of {len(st['members'])} members"
    verdict = (f"below {AGREEMENT_TRUST:g} for {named}: do not trust that map" if low else
               f"at or above {AGREEMENT_TRUST:g}: one map")
    lines.append(f"step agreement {key}: {st['mean']:.2f} ± {st['std']:.2f} (1 = the mapped steps go where "
                 f"the target's own go; {verdict})")
  return lines


def mirror_lines(result):
  """The wedges' mirror errors (evaluation/mirror.py), a line per member."""
  return [f"{e['member']:>12s}: mirror error A>B {e['a>b']:.4f}  B>A {e['b>a']:.4f}  "
          f"(mean |s| {e['mean_norm_a']:.4f})" for e in result["members"]]


def mirror_caption(result, chosen=False):
  """The caption of the wedges' figure: the drawn member's mirror errors, and why it is drawn
  (`chosen`: asked for, else the lowest A->B error)."""
  e = next(e for e in result["members"] if e["member"] == result["drawn"])
  how = "chosen" if chosen else f"the lowest A->B error of {len(result['members'])} members"
  return (f"member {e['member']} ({how}): mean |C(s) - mirror(s)| = {e['a>b']:.3f} A->B, "
          f"{e['b>a']:.3f} B->A; mean |s| = {e['mean_norm_a']:.3f}")


def _member_lines(rows):
  lines = ["per member (cross path / floor, R, step agreement, within-state perturbation slope; "
           "decoded rollout's period):"]
  for m, row in rows.items():
    cells = [f"{key} {row['ratio'][key]:.2f}x R {row['R'].get(key, float('nan')):.2f} agreement "
             f"{row['agreement'].get(key, float('nan')):.2f}" + _slope_cell(row, key) for key in row["ratio"]]
    periods = ", ".join(f"{n} {p:.1f}" for n, p in row["period"].items())
    lines.append(f"  {m}: " + "; ".join(cells) + (f"; period {periods}" if periods else ""))
  return lines


def _slope_cell(row, key):
  w = row.get("slope", {}).get(key)
  return f" slope {w['beta']:+.3f} (p {w['p']:.0e})" if w else ""


def summary_text(config, name, data, evaluation, result, choice=None):
  """The run's summary (summary.txt): the data, the restarts' `choice` (restarts.py's record,
  when the run had restarts), every path's MSNN with the floors, the latent overlap, and from
  `result` (the analysis summary) phase consistency, the perturbation regressions and the
  decoded rollout's gait."""
  lines = [f"== {name} (scale {config.scale}, {evaluation['step']} training steps) =="]
  for n in config.systems:
    meta = data[n, "train"].meta
    lines.append(f"data {n}: {meta['episodes']} episodes x {meta['horizon']} steps, policy "
                 f"{meta['policy']}, {meta.get('fallen_episodes', 0)} episodes fell"
                 + (" (reset, not recorded)" if meta.get("reset_on_fall") else ""))
  lines += [f"restarts {line}" for line in (restarts.describe(choice) if choice else [])]
  lines.append(f"MSNN (raw state space, n={evaluation.get('n')}), mean ± std over members"
               " (cross paths: / the target's sampling floor):")
  for key, v in evaluation["paths"].items():
    tail = f"   floor {v['floor']:.3f}, ratio {v['ratio']:.2f}" if "ratio" in v else ""
    lines.append(f"  {key:<32} {v['mean']:8.3f} ± {v['std']:.3f}{tail}")
  lo = evaluation["latent_overlap"]
  lines.append(f"latent {lo['k']}-NN accuracy: {lo['mean']:.3f} (chance {lo['chance']:.2f} = fused, 1 = disjoint)")
  for key, members in result.get("phase", {}).items():
    rs = [m["R"] for m in members.values()]
    lines.append(f"phase consistency {key}: R = {np.mean(rs):.3f} (1 = constant timing)")
  for key, r in result.get("perturbation", {}).items():
    w = r["within_state"]
    along = [side for side, on in r.get("along_motion", {}).items() if on]
    lines.append(f"perturbation {key}: within-state slope {w['beta']:.3f} (p = {w['p']:.1e}, "
                 f"{w['n_states']} states); pooled beta = {r['no_intercept']['beta']:.3f}, "
                 f"beta1 = {r['intercept']['beta1']:.3f}"
                 + (f"; {' and '.join(along)} velocity read along its swing" if along else ""))
  for n, g in result.get("rollout", {}).get("systems", {}).items():
    extra = "".join(f", {k} {g[k]:.2f}" for k in ("mean_vx", "min_height") if k in g)
    lines.append(f"latent rollout decoded into {n}: period {g['period']:.1f} steps, amplitude "
                 f"{g['amplitude']:.2f} of the data's{extra}")
  lines += agreement_lines(evaluation)
  rows = member_rows(evaluation, result)
  if len(rows) > 1:
    lines += _member_lines(rows)
  return "\n".join(lines)
