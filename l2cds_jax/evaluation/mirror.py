"""The wedges experiment (paper appendix C): score a trained run against the true mirror map
and draw the paper's three panels. The pipeline runs it (`make wedges`).

The true correspondence A -> B is (x, y) -> (-x, y) (systems/wedges.py). We report the mean
Euclidean error of the learned map against it on test states, both directions, next to the
mean state norm (the error of mapping everything to the origin) for scale.
"""

import jax
import numpy as np

from l2cds_jax.errors import UserError
from l2cds_jax.io import writing
from l2cds_jax.core import rundir
from l2cds_jax.core import model as model_lib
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


BLUE, ORANGE = "tab:blue", "tab:orange"  # system A, system B


def draw(run, data_a, data_b, test_a, png, member=0, n_lines=150, seed=0, caption=None):
  """The paper's three panels of `member`: the two systems' trajectories, their latent codes
  under the learned dynamics, and the learned A -> B map against the true mirror."""
  import matplotlib  # import time (~0.5 s): only when the figure is drawn
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  params = rundir.member_params(run, member)
  rng = np.random.default_rng(seed)
  fig, axes = plt.subplots(1, 3, figsize=(15, 5))
  _draw_systems(axes[0], data_a, data_b, rng)
  _draw_latents(axes[1], run.spec, params, run.scalers, data_a, data_b)
  _draw_correspondence(axes[2], run, data_b, test_a, member, n_lines, rng)
  if caption:
    fig.suptitle(caption, fontsize=10)
  fig.tight_layout()
  with writing.atomic_path(png, force=True) as tmp:
    fig.savefig(tmp, dpi=90, format="png")
  plt.close(fig)


def _draw_systems(ax, data_a, data_b, rng):
  """Both systems' states, with three episodes of each drawn as trajectories."""
  ax.scatter(data_a.s[:, 0], data_a.s[:, 1], s=2, c=BLUE, alpha=0.4, label=f"{A} (turns ccw)")
  ax.scatter(data_b.s[:, 0], data_b.s[:, 1], s=2, c=ORANGE, alpha=0.4, label=f"{B} (turns cw)")
  for data, color in ((data_a, BLUE), (data_b, ORANGE)):
    episodes = np.unique(data.episode)
    for e in rng.choice(episodes, min(3, len(episodes)), replace=False):
      tr = data.s[data.episode == e]
      ax.plot(tr[:, 0], tr[:, 1], "-", c=color, lw=1.2)
      ax.plot(tr[0, 0], tr[0, 1], "o", c=color, ms=5, mec="k")
  ax.set_title("the two systems (3 episodes each, ● start)")
  ax.set(xlabel="state x", ylabel="state y")
  ax.set_aspect("equal")
  ax.legend(loc="lower left", fontsize=8, markerscale=4)


def _draw_latents(ax, spec, params, scalers, data_a, data_b):
  """Both systems' codes, with the shared latent dynamics as arrows on a grid over them."""
  enc = jax.jit(lambda p, name, x: model_lib.encode(spec, p, name, x), static_argnums=1)
  za = np.asarray(enc(params, A, scalers[A].scale(data_a.s)))
  zb = np.asarray(enc(params, B, scalers[B].scale(data_b.s)))
  ax.scatter(za[:, 0], za[:, 1], s=2, c=BLUE, alpha=0.35, label=f"E_a({A})")
  ax.scatter(zb[:, 0], zb[:, 1], s=2, c=ORANGE, alpha=0.35, label=f"E_b({B})")
  allz = np.concatenate([za, zb])
  lo, hi = allz.min(0), allz.max(0)
  pad = 0.1 * (hi - lo)
  gx, gy = np.meshgrid(np.linspace(lo[0] - pad[0], hi[0] + pad[0], 17),
                       np.linspace(lo[1] - pad[1], hi[1] + pad[1], 17))
  grid = np.stack([gx.ravel(), gy.ravel()], 1).astype(np.float32)
  dz = np.asarray(jax.jit(lambda p, z: model_lib.dynamics(spec, p, z))(params, grid))
  ax.quiver(grid[:, 0], grid[:, 1], dz[:, 0], dz[:, 1], angles="xy", scale_units="xy", scale=1,
            color="k", width=0.003, alpha=0.7)
  ax.set_title("latent codes, F(s') as arrows")
  ax.set(xlabel="latent s'_1", ylabel="latent s'_2")
  ax.set_aspect("equal")
  ax.legend(loc="lower left", fontsize=8, markerscale=4)


def _draw_correspondence(ax, run, data_b, test_a, member, n_lines, rng):
  """Up to `n_lines` test states of A joined to their learned image in B, beside the true mirror."""
  idx = rng.choice(len(test_a), min(n_lines, len(test_a)), replace=False)
  src = test_a[idx]
  dst = correspond(run, A, B, src, member=member)
  ax.scatter(data_b.s[:, 0], data_b.s[:, 1], s=2, c=ORANGE, alpha=0.15, label=f"{B} states")
  for p, q in zip(src, dst):
    ax.plot([p[0], q[0]], [p[1], q[1]], "-", c=BLUE, lw=0.5, alpha=0.6)
  ax.scatter(src[:, 0], src[:, 1], s=6, c=BLUE, label=f"{A} test states")
  ax.scatter(dst[:, 0], dst[:, 1], s=6, c="red", label=f"learned C(s) in {B}")
  mir = src * MIRROR
  ax.scatter(mir[:, 0], mir[:, 1], s=14, facecolors="none", edgecolors="k", lw=0.5, label="true mirror(s)")
  ax.set_title("correspondence A -> B vs true mirror")
  ax.set(xlabel="state x", ylabel="state y")
  ax.set_aspect("equal")
  ax.legend(loc="lower left", fontsize=8, markerscale=2)


def score(run, data_a, data_b, test_a, test_b, png, member=None):
  """Mirror errors of every member; draws `member` (default: the lowest A->B error) to `png`.
  Returns {members, summary, drawn, step}."""
  if tuple(run.spec.systems) != (A, B):
    raise UserError(f"not a wedges run (systems {run.spec.systems})")
  errors = mirror_errors(run, test_a, test_b)
  best = (rundir.member_index(run, member) if member
          else int(np.argmin([e["a>b"] for e in errors])))
  summary = {k: {"mean": float(np.mean([e[k] for e in errors])), "std": float(np.std([e[k] for e in errors]))}
             for k in ("a>b", "b>a", "mean_norm_a", "mean_norm_b")}
  e = errors[best]
  how = "chosen" if member else f"the lowest A->B error of {len(errors)} members"
  caption = (f"member {e['member']} ({how}): mean |C(s) - mirror(s)| = {e['a>b']:.3f} A->B, "
             f"{e['b>a']:.3f} B->A; mean |s| = {e['mean_norm_a']:.3f}")
  draw(run, data_a, data_b, test_a, png, member=best, caption=caption)
  for e in errors:
    print(f"{e['member']:>12s}: mirror error A>B {e['a>b']:.4f}  B>A {e['b>a']:.4f}  "
          f"(mean |s| {e['mean_norm_a']:.4f})")
  return {"members": errors, "summary": summary, "drawn": run.members[best].name, "step": run.step}
