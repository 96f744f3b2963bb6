"""Figures of a trained correspondence: the latent in PCA with F as a vector field, the
perturbation regression, phase offsets, and rendered motions (filmstrips and videos)."""

import numpy as np
# Figures made directly, not through pyplot: no backend to choose, so importing this module
# leaves the process's matplotlib backend as it was.
from matplotlib.figure import Figure

from l2cds_jax import systems
from l2cds_jax.io import writing, render
from l2cds_jax.systems.base import CONTROL_DT, CYCLE_STEPS
from l2cds_jax.evaluation.analysis import phase_consistency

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
