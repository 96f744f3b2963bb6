"""Why a pair's appendix-B slopes have the sign they have: the perturbation regression at several
widths, the mapped velocity against the source's across unperturbed states, and the two
systems' mean pushed velocity by phase, compared at the timing the model learnt.

  python experiments/perturbation_alignment.py --workdir runs/walker_ostrich

WORKDIR is a pipeline workdir of two systems (model/, data/{system}_{train,test}.npz,
analysis.json). Prints JSON per ordered pair:
- `within_slope` / `within_p` at each width: the within-state slope of analysis.py (width 1 is
  the pipeline's); a slope that stays put as the width shrinks is no extrapolation artefact;
- `across_states_slope`: the mapped pushed velocity regressed on the source's over the test
  states as they are, without perturbation;
- `profile_corr_at_learnt_offset`: the correlation of the source's mean pushed velocity by phase
  (training data) with the target's, shifted by the learnt mean phase offset (analysis.json);
  `profile_corr_by_shift` the same at every shift of whole steps. Negative at the learnt offset:
  the timing the model chose pairs one system's fast phases with the other's slow ones, so a
  faster source state maps to a slower target state.
"""

import argparse
import json
import pathlib

import numpy as np

from l2cds_jax import systems
from l2cds_jax.data import dataset
from l2cds_jax.core import rundir
from l2cds_jax.core.correspond import correspond
from l2cds_jax.evaluation import analysis

WIDTHS = (1.0, 0.3, 0.1, 0.03)


def velocity_by_phase(data, name):
  """Mean pushed velocity of `name`'s data at each phase of its cycle."""
  index, steps = systems.get(name).push_index, systems.cycle_steps(name)
  return np.array([data.s[data.phase == p, index].mean() for p in range(steps)])


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--workdir", required=True, type=pathlib.Path)
  parser.add_argument("--n", type=int, default=1000, help="test states per system")
  args = parser.parse_args(argv)
  run = rundir.load_run(args.workdir / "model")
  phase = json.loads((args.workdir / "analysis.json").read_text())["phase"]
  names = run.spec.systems
  train = {n: dataset.load(args.workdir / "data" / f"{n}_train.npz") for n in names}
  test = {n: dataset.load(args.workdir / "data" / f"{n}_test.npz") for n in names}
  out = {}
  for src, dst in analysis.ordered_pairs(names):
    si, di = systems.get(src).push_index, systems.get(dst).push_index
    s = test[src].s[: args.n]
    rec = {}
    for width in WIDTHS:
      r = analysis.perturbation_regression(run, src, dst, s, push_index_source=si,
                                           push_index_target=di, width=width)
      rec[f"within_slope_w{width}"] = r["within_state"]["beta"]
      rec[f"within_p_w{width}"] = r["within_state"]["p"]
    y = correspond(run, src, dst, s)[:, di]
    rec["across_states_slope"] = float(np.polyfit(s[:, si], y, 1)[0])
    if systems.cycle_steps(src) == systems.cycle_steps(dst):
      steps = systems.cycle_steps(src)
      a, b = velocity_by_phase(train[src], src), velocity_by_phase(train[dst], dst)
      offset = next(iter(phase[f"{src}>{dst}"].values()))["mean_offset"]  # member 0's
      by_shift = [float(np.corrcoef(a, np.roll(b, -k))[0, 1]) for k in range(steps)]
      rec.update(learnt_offset=offset, profile_corr_at_learnt_offset=by_shift[round(offset * steps) % steps],
                 profile_corr_by_shift=[round(c, 2) for c in by_shift])
    out[f"{src}>{dst}"] = rec
  print(json.dumps(out, indent=1))


if __name__ == "__main__":
  main()
