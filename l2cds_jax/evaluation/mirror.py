"""The wedges experiment (paper appendix C): a trained run scored against the true mirror map.
The pipeline runs it (`make wedges`) and draws the paper's three panels beside it
(pipeline/figures.py, plot_wedges).

The true correspondence A -> B is (x, y) -> (-x, y) (systems/wedges.py). We report the mean
Euclidean error of the learned map against it on test states, both directions, next to the
mean state norm (the error of mapping everything to the origin) for scale.
"""

import numpy as np

from l2cds_jax.errors import UserError
from l2cds_jax.core import rundir
from l2cds_jax.core.correspond import correspond

A, B = "wedges_a", "wedges_b"
MIRROR = np.array([-1.0, 1.0], np.float32)


def mirror_errors(run, test_a, test_b):
  """Per member: mean ‖C(s) − mirror(s)‖ for A -> B and B -> A, and the mean ‖s‖ for scale."""
  out = []
  for i, m in enumerate(run.members):
    ab = correspond(run, A, B, test_a, member=i)
    ba = correspond(run, B, A, test_b, member=i)
    out.append({
        "member": m.name,
        "a>b": float(np.linalg.norm(ab - test_a * MIRROR, axis=1).mean()),
        "b>a": float(np.linalg.norm(ba - test_b * MIRROR, axis=1).mean()),
        "mean_norm_a": float(np.linalg.norm(test_a, axis=1).mean()),
        "mean_norm_b": float(np.linalg.norm(test_b, axis=1).mean()),
    })
  return out


def score(run, test_a, test_b, member=None):
  """Mirror errors of every member, their mean and std, and the member to draw (`drawn`:
  `member` when given, else the one of the lowest A->B error). Returns {members, summary,
  drawn, step}."""
  if tuple(run.spec.systems) != (A, B):
    raise UserError(f"not a wedges run (systems {run.spec.systems})")
  errors = mirror_errors(run, test_a, test_b)
  best = (rundir.member_index(run, member) if member
          else int(np.argmin([e["a>b"] for e in errors])))
  summary = {k: {"mean": float(np.mean([e[k] for e in errors])), "std": float(np.std([e[k] for e in errors]))}
             for k in ("a>b", "b>a", "mean_norm_a", "mean_norm_b")}
  return {"members": errors, "summary": summary, "drawn": run.members[best].name, "step": run.step}
