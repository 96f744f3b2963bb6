"""The ablation table (paper Table 1) as markdown, beside the paper's own figures."""

import numpy as np

# Paper Table 1 (DART states; ours are MuJoCo states, so only the pattern should carry over).
PAPER = {
    "full": (0.89, 0.78, 1.07, 1.09, 1.35, 1.30),
    "no_fdpv": (0.33, 0.29, 0.47, 0.41, 1.64, 1.44),
    "no_nn": (0.72, 0.64, 39.00, 28.78, 26.07, 25.65),
    "full_nonoise": (0.56, 0.47, 1.57, 2.75, 3.87, 3.40),
    "no_fdpv_nonoise": (0.30, 0.29, 0.58, 0.52, 2.32, 1.88),
    "no_nn_nonoise": (0.54, 0.52, 28.90, 44.52, 43.48, 46.89),
}
ROWS = (("full", "with noise", "full model"), ("no_fdpv", "with noise", "without FD, PV"),
        ("no_nn", "with noise", "without NN"), ("full_nonoise", "without noise", "full model"),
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
    lines.append(f"| {noise} | {label} | " + " | ".join(f"{v:.2f}" for v in PAPER[group]) + " |")
  return "\n".join(([note, ""] if note else []) + lines) + "\n"
