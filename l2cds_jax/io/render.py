"""Offscreen rendering of MuJoCo systems: frames, PNG filmstrips, mp4/GIF videos.

Uses mujoco.Renderer, which needs an offscreen GL: MUJOCO_GL=egl (Mesa EGL, the package's
default, set in l2cds_jax/__init__.py) or osmesa.
"""

import os
import warnings

import imageio.v2 as imageio
import mujoco
import numpy as np

import l2cds_jax
from l2cds_jax.errors import UserError
from l2cds_jax.io import writing


def renderer(model, height, width):
  """mujoco.Renderer, or a UserError that says which MUJOCO_GL to set: the GL set-up is
  checked here, when something is rendered, not when the package is imported."""
  hint = "set MUJOCO_GL=egl (or osmesa) to render offscreen"
  if l2cds_jax.BAD_MUJOCO_GL is not None:
    raise UserError(f"MUJOCO_GL={l2cds_jax.BAD_MUJOCO_GL!r} is not a GL backend MuJoCo knows; {hint}")
  if os.environ.get("MUJOCO_GL", "").lower() in ("disable", "disabled", "off", "false", "0"):
    raise UserError(f"rendering is disabled (MUJOCO_GL={os.environ['MUJOCO_GL']}); {hint}")
  try:
    return mujoco.Renderer(model, height=height, width=width)
  except Exception as e:  # MuJoCo raises several types when no GL context can be made
    first = (str(e).splitlines() or [""])[0][:160]
    raise UserError(f"cannot render with MUJOCO_GL={os.environ.get('MUJOCO_GL')} "
                    f"({type(e).__name__}: {first}); {hint}") from None


def render_qpos(system, qpos_seq, width=320, height=320, camera="track"):
  """RGB frames (T, H, W, 3) of `system` posed at each row of `qpos_seq` (T, nq)."""
  model = system.mj_model
  data = mujoco.MjData(model)
  frames = []
  with renderer(model, height, width) as renderer_:
    for qpos in np.asarray(qpos_seq):
      data.qpos[:] = qpos
      mujoco.mj_forward(model, data)
      renderer_.update_scene(data, camera=camera)
      frames.append(renderer_.render().copy())
  return np.stack(frames)


def qpos_from_states(system, s, root_x=None):
  """Rebuilds qpos rows from L2CDS states (root x is not in the state: pass it, or 0)."""
  s = np.asarray(s)
  if system.nq == 1:
    return s[:, :1]
  x = np.zeros((len(s), 1)) if root_x is None else np.asarray(root_x).reshape(-1, 1)
  return np.concatenate([x, s[:, : system.nq - 1]], axis=1)


def save_filmstrip(frames, path, labels=None, row_labels=None, force=True, title=None):
  """Writes frames side by side into one PNG, with optional labels above each frame, a label
  beside each row and a title above all.

  `frames` is (T, H, W, 3) for one row, or a list of such arrays for several rows. An existing
  `path` is overwritten only with `force` (a verb passes its --force)."""
  import matplotlib  # import time (~0.5 s): only when a filmstrip is drawn

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  rows = [frames] if np.asarray(frames[0]).ndim == 3 else list(frames)
  n = len(rows[0])
  fig, axes = plt.subplots(len(rows), n, figsize=(1.6 * n, 1.9 * len(rows)), squeeze=False)
  for r, row in enumerate(rows):
    for i, ax in enumerate(axes[r]):
      ax.imshow(row[i])
      ax.set_axis_off()
      if labels is not None and r == 0:
        ax.set_title(labels[i], fontsize=8)
    if row_labels is not None:
      axes[r][0].text(-0.05, 0.5, row_labels[r], transform=axes[r][0].transAxes, rotation=90,
                      ha="right", va="center", fontsize=8)
  if title:
    fig.suptitle(title, fontsize=9)
  fig.tight_layout(pad=0.2)
  with writing.atomic_path(path, force=force) as tmp:
    fig.savefig(tmp, dpi=110, format="png")
  plt.close(fig)


def caption(frames, text, height=24):
  """Frames (T, H, W, 3) under a white band that says `text` (a video's caption; a panel's
  before render side by side). Text wider than the frame is cut at its edge."""
  from PIL import Image, ImageDraw, ImageFont

  frames = np.asarray(frames)
  band = Image.new("RGB", (frames.shape[2], height), "white")
  font = ImageFont.load_default(size=int(height * 0.6))
  ImageDraw.Draw(band).text((6, height // 2), text, fill="black", anchor="lm", font=font)
  band = np.asarray(band, dtype=frames.dtype)
  return np.concatenate([np.broadcast_to(band, (len(frames), *band.shape)), frames], axis=1)


def save_video(frames, path, fps=20, force=True):
  """Writes an mp4 (imageio-ffmpeg's bundled ffmpeg) or a GIF, by the suffix of `path`; an
  existing `path` is overwritten only with `force`."""
  # imageio-ffmpeg starts ffmpeg as a subprocess; the fork happens before any JAX work in the
  # child, so JAX's fork warning does not apply.
  warnings.filterwarnings("ignore", message="os.fork\\(\\) was called")
  with writing.atomic_path(path, force=force) as tmp:
    if str(path).endswith(".gif"):
      imageio.mimsave(tmp, list(frames), format="GIF", duration=1.0 / fps, loop=0)
    else:
      imageio.mimsave(tmp, list(frames), format="FFMPEG", fps=fps, codec="libx264",
                      macro_block_size=1, pixelformat="yuv420p")
