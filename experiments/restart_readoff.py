"""What restarts (train.candidates) would have kept, read off runs trained without them.

A candidate trains as its seed trains alone (core/restarts.py), so two-candidate restarts of
seeds s, s + 1000 chosen at step c are exactly: the run of seed s and the run of seed s + 1000,
the one that core/restarts.rank prefers at step c of their logs, taken to the end. Given
recipe_search runs whose members are the first and the second candidates (their held-out figures
logged every train.eval_every steps), this prints per choice step the kept seed of every member
and its final scores (the runs' score.json), beside the figures it was kept by.

  python experiments/restart_readoff.py runs/search/r14/r14_wp_seeds3 runs/search/r14/r14_wp_c1_seeds3
"""

import argparse
import json
import pathlib
import sys

from l2cds_jax.core import restarts, rundir


def logged_rows(run_dir):
  """{step: {member name: {figure: value}}} of the held-out figures in a run's log."""
  out = {}
  for line in rundir.read_metrics(run_dir):
    for name, m in line["members"].items():
      row = {k[len("holdout_"):]: v for k, v in m.items() if k.startswith("holdout_")}
      if row:
        out.setdefault(line["step"], {})[name] = row
  return out


def final(score, name):
  """A member's final cross ratios, step agreements and R (score.json's per-member scores)."""
  m = score["members"][name]
  return {"ratio": m["ratio"], "agreement": m["agreement"], "R": m["R"]}


def readoff(runs):
  """{step: [(member, kept run's index, its held-out rank key, its final scores)]} for the
  candidate runs `runs` (directories; run i holds candidate i of every member, in order)."""
  logs = [logged_rows(r) for r in runs]
  scores = [json.loads((pathlib.Path(r) / "score.json").read_text()) for r in runs]
  members = [list(scores[i]["members"]) for i in range(len(runs))]
  out = {}
  for step in sorted(set.intersection(*(set(l) for l in logs))):
    out[step] = []
    for j, name in enumerate(members[0]):
      keys = [restarts.rank(logs[i][step][members[i][j]]) for i in range(len(runs))]
      kept = min(range(len(runs)), key=lambda i: keys[i])
      out[step].append((name, kept, keys, final(scores[kept], members[kept][j])))
  return out


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("runs", nargs="+", type=pathlib.Path, help="run i: the i-th candidate of every member")
  args = p.parse_args(argv)
  for step, rows in readoff(args.runs).items():
    print(f"choose at step {step}:")
    for name, kept, keys, f in rows:
      cross = "  ".join(f"{k} {f['ratio'][k]:.2f}x (agreement {f['agreement'][k]:.2f})" for k in sorted(f["ratio"]))
      why = ", ".join(f"{'kept steps' if not a else 'steps lost'} ratio {b:.2f}" for a, b in keys)
      print(f"  {name}: keeps run {kept} -> {cross}; R {min(f['R'].values()):.2f}   [held-out: {why}]")
  return 0


if __name__ == "__main__":
  sys.exit(main())
