"""Restarts (train.candidates K > 1): each member of a run trains K candidates, at seeds seed,
seed + SEED_STRIDE, ..., to step train.choose_at, and keeps the one whose held-out label-free
figures (holdout.py) are best; the run then goes on with the kept ones alone.

A candidate batched with others trains as it would alone (train_step.py) to rounding, so the
kept one's run is that seed's run: the choice only decides which seed. (Where training is
chaotic, as through walker2d <-> pendulum's FD/PV switch, rounding can grow into another
outcome: recipe_search.md, round 16.) Ranking (`rank`): a candidate whose
cross maps all keep their steps (held-out step agreement >= metrics.AGREEMENT_TRUST on every
cross path) comes before one that does not; among those alike, the lower worst cross-path ratio
(held-out MSNN over the target's floor) wins. Neither figure needs phase labels or test states.

The candidates' run lives in the run directory's `candidates/` (its own checkpoints, log and
events: its members are not the run's); `choice.json` records what each member kept and why.
"""

import dataclasses
import json
import pathlib

import jax
import numpy as np

from l2cds_jax.io import writing
from l2cds_jax.core import metrics

SEED_STRIDE = 1000  # candidate j of a member of seed s has seed s + j * SEED_STRIDE
DIR = "candidates"
CHOICE = "choice.json"
MEMBERS = "members.json"  # the candidates' run: its members, so a resume can check them


def candidate_seed(seed, j):
  """Candidate j's seed, of a member of seed `seed`."""
  return (int(seed) + j * SEED_STRIDE) % 2 ** 32


def candidates(members, k):
  """The K candidates of every member, member by member: "NAME~j" at candidate_seed(seed, j)."""
  return tuple(dataclasses.replace(m, name=f"{m.name}~{j}", seed=candidate_seed(m.seed, j))
               for m in members for j in range(int(k)))


def worst(row, figure):
  """The worst value of `figure` ("ratio": the largest; "agreement": the smallest) over the
  cross paths of a holdout.monitor row."""
  values = [v for key, v in row.items() if key.startswith(figure + "/")]
  return max(values) if figure == "ratio" else min(values)


def rank(row):
  """The sort key of a candidate's held-out figures (lower is better); NaN ranks last."""
  ratio, agreement = worst(row, "ratio"), worst(row, "agreement")
  steps_kept = bool(agreement >= metrics.AGREEMENT_TRUST)
  return (not steps_kept, ratio if np.isfinite(ratio) else np.inf)


def choose(members, k, rows, step):
  """(the kept candidates' indices among candidates(members, k), the choice record) from
  `rows`, the candidates' holdout.monitor figures at `step`."""
  kept, record = [], {"step": int(step), "candidates": int(k), "members": {}}
  for i, m in enumerate(members):
    mine = rows[i * k:(i + 1) * k]
    j = min(range(k), key=lambda j: rank(mine[j]))
    kept.append(i * k + j)
    record["members"][m.name] = {
        "kept": j, "seed": candidate_seed(m.seed, j),
        "figures": [{"seed": candidate_seed(m.seed, c),
                     "worst_ratio": worst(mine[c], "ratio"), "worst_agreement": worst(mine[c], "agreement")}
                    for c in range(k)]}
  return np.asarray(kept), record


def select(tree, indices):
  """The stacked tree's members at `indices` (on the host; the caller places them)."""
  indices = np.asarray(indices)
  return jax.tree_util.tree_map(lambda x: np.asarray(x)[indices], tree)


def kept_lines(lines, members, k, kept):
  """The candidates' log lines with the kept candidates' figures under their members' names."""
  names = {f"{m.name}~{int(c) - i * k}": m.name for i, (m, c) in enumerate(zip(members, kept))}
  return [{**line, "members": {names[n]: v for n, v in line["members"].items() if n in names}}
          for line in lines]


def write_choice(workdir, record):
  writing.write_text(pathlib.Path(workdir) / CHOICE, json.dumps(record, indent=1))


def read_choice(workdir):
  """choice.json's record, or None for a run without restarts."""
  path = pathlib.Path(workdir) / CHOICE
  return json.loads(path.read_text()) if path.is_file() else None


def describe(record):
  """A line per member: the candidate it kept and the figures it was kept by."""
  out = []
  for name, m in record["members"].items():
    figures = "; ".join(f"seed {f['seed']}: ratio {f['worst_ratio']:.2f}, agreement {f['worst_agreement']:.2f}"
                        for f in m["figures"])
    out.append(f"{name}: kept seed {m['seed']} of {record['candidates']} candidates at step "
               f"{record['step']} (held-out worst cross path; {figures})")
  return out
