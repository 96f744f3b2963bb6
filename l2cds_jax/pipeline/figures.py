"""Figures of a trained correspondence: the latent in PCA with F as a vector field, the
perturbation regression, phase offsets, rendered motions (filmstrips and videos), and the
wedges experiment's three panels."""

import jax
import numpy as np
# Figures made directly, not through pyplot: no backend to choose, so importing this module
# leaves the process's matplotlib backend as it was.
from matplotlib.figure import Figure

from l2cds_jax import systems
from l2cds_jax.io import writing, render
from l2cds_jax.systems.base import CONTROL_DT, CYCLE_STEPS
from l2cds_jax.core import rundir
from l2cds_jax.core import model as model_lib
from l2cds_jax.core.correspond import correspond
from l2cds_jax.evaluation.analysis import phase_consistency
from l2cds_jax.evaluation.mirror import A, B, MIRROR

COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red")


def _save(fig, path):
  with writing.atomic_path(path, force=True) as tmp:
    fig.savefig(tmp, dpi=110, format="png")


def pca(x):
  """(mean, components (k, latent)) of the rows of x, largest variance first."""
  mean = x.mean(axis=0)
  _, _, vt = np.linalg.svd(x - mean, full_matrices=False)
  return mean, vt


def plot_latent(codes, rollout_z, dynamics_fn, path, grid=15, knn_accuracy=None):
  """codes: {system: (N, latent)}; rollout_z: (T, latent); dynamics_fn: (M, latent) -> F.

  Plotted in the plane of the first two principal components of all codes; the field is F at
  grid points lifted back into the latent with the other components at their mean. The title
  gives the latent classifier's accuracy when known (chance = fused, 1 = disjoint)."""
  everything = np.concatenate(list(codes.values()))
  mean, comps = pca(everything)
  k = min(2, comps.shape[0])
  proj = lambda z: (np.asarray(z) - mean) @ comps[:k].T
  fig = Figure(figsize=(6, 5))
  ax = fig.subplots()
  for (name, z), color in zip(codes.items(), COLORS):
    p = proj(z)
    ax.scatter(p[:, 0], p[:, 1] if k > 1 else np.zeros(len(p)), s=3, alpha=0.35, color=color,
               label=f"{name} codes")
  lo, hi = np.percentile(proj(everything), [1, 99], axis=0)
  gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], grid), np.linspace(lo[-1], hi[-1], grid))
  plane = np.stack([gx.ravel(), gy.ravel()], axis=1)[:, :k]
  lifted = mean + plane @ comps[:k]
  field = np.asarray(dynamics_fn(lifted.astype(np.float32))) @ comps[:k].T
  ax.quiver(plane[:, 0], plane[:, -1], field[:, 0], field[:, -1], color="0.35", angles="xy",
            scale_units="xy", scale=1.0, width=0.003, label="F (one step)")
  r = proj(rollout_z)
  ax.plot(r[:, 0], r[:, -1], color="tab:purple", lw=1.2, label="latent rollout")
  ax.plot(r[0, 0], r[0, -1], "o", color="tab:purple")
  ax.set_xlabel("PC 1")
  ax.set_ylabel("PC 2")
  title = "shared latent (PCA) and latent dynamics F"
  if knn_accuracy is not None:
    title += (f"\n5-NN accuracy telling the systems apart: {knn_accuracy:.2f} "
              f"(chance {1 / len(codes):.2f} = fused, 1 = disjoint)")
  ax.set_title(title, fontsize=9)
  ax.legend(loc="upper right", fontsize=7, markerscale=3)
  fig.tight_layout()
  _save(fig, path)


def _pushed_name(system_name):
  """The state entry a push changes: v_root_x for a biped, v_theta for the pendulum."""
  system = systems.get(system_name)
  return system.state_names[system.push_index]


def plot_perturbation(results, path):
  """results: {"a>b": perturbation_regression(...)}; one panel per direction."""
  fig = Figure(figsize=(5 * len(results), 4))
  axes = fig.subplots(1, len(results), squeeze=False)
  for ax, (key, r) in zip(axes[0], results.items()):
    x, y = r["x"], r["y"]
    ax.scatter(x, y, s=2, alpha=0.25, color="tab:blue")
    xs = np.linspace(x.min(), x.max(), 50)
    b = r["no_intercept"]
    ax.plot(xs, b["beta"] * xs, color="tab:red",
            label=f"y = βx: β={b['beta']:.3f}, p={b['p']:.1e}")
    c = r["intercept"]
    ax.plot(xs, c["beta0"] + c["beta1"] * xs, color="tab:orange",
            label=f"y = β0+β1x: β1={c['beta1']:.3f}, p={c['p']:.1e}")
    if "within_state" in r:
      w = r["within_state"]
      ax.plot([], [], " ", label=f"within-state slope {w['beta']:.3f}, p={w['p']:.1e}")
    src, dst = key.split(">")
    ax.set_xlabel(f"{src} {_pushed_name(src)} (perturbed)")
    ax.set_ylabel(f"corresponded {dst} {_pushed_name(dst)}")
    ax.set_title(key)
    ax.legend(fontsize=7)
  fig.tight_layout()
  _save(fig, path)


def plot_phase_offsets(offsets, path):
  """offsets: {label: Δφ array in cycle fractions}; a histogram per label (bins of 1/CYCLE_STEPS),
  titled with its consistency R."""
  fig = Figure(figsize=(4 * len(offsets), 3))
  axes = fig.subplots(1, len(offsets), squeeze=False)
  for ax, (label, off) in zip(axes[0], offsets.items()):
    ax.hist(off, bins=(np.arange(CYCLE_STEPS + 1) - 0.5) / CYCLE_STEPS, color="tab:green")
    ax.set_title(f"{label}: R = {phase_consistency(off)['R']:.2f}", fontsize=9)
    ax.set_xlabel("phase offset Δφ (cycle fraction)")
    ax.set_ylabel("test states")
  fig.tight_layout()
  _save(fig, path)


def root_x_from_states(system, s):
  """Root x integrated from the root x-velocity, so rendered walkers travel."""
  v = np.asarray(s)[:, system.push_index]
  return np.concatenate([[0.0], np.cumsum(v[:-1] * CONTROL_DT)])


def render_states(system, s, width=240, height=240):
  """Frames of `system` at L2CDS states `s` (root x integrated for bipeds)."""
  root_x = root_x_from_states(system, s) if system.nq > 1 else None
  return render.render_qpos(system, render.qpos_from_states(system, s, root_x), width, height)


def side_by_side(frame_sets):
  """Concatenates equally long frame sequences horizontally."""
  n = min(len(f) for f in frame_sets)
  return np.concatenate([np.asarray(f[:n]) for f in frame_sets], axis=2)


# The wedges: system A, system B.
BLUE, ORANGE = "tab:blue", "tab:orange"


def plot_wedges(run, data_a, data_b, test_a, png, member=0, n_lines=150, seed=0, caption=None):
  """The wedges experiment's figure (paper appendix C; its score: evaluation/mirror.py), the
  three panels of `member`: the two systems' trajectories, their latent codes under the learned
  dynamics, and the learned A -> B map against the true mirror."""
  params = rundir.member_params(run, member)
  rng = np.random.default_rng(seed)
  fig = Figure(figsize=(15, 5))
  axes = fig.subplots(1, 3)
  _draw_systems(axes[0], data_a, data_b, rng)
  _draw_latents(axes[1], run.spec, params, run.scalers, data_a, data_b)
  _draw_correspondence(axes[2], run, data_b, test_a, member, n_lines, rng)
  if caption:
    fig.suptitle(caption, fontsize=10)
  fig.tight_layout()
  with writing.atomic_path(png, force=True) as tmp:
    fig.savefig(tmp, dpi=90, format="png")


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
