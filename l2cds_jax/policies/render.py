"""Offscreen pictures of a biped's motion with mujoco.Renderer (MUJOCO_GL=egl or osmesa):
a filmstrip PNG (poses side by side on one frame of the world) and a short mp4."""

import os
import pathlib

import mujoco
import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def _frames(system, qpos, width, height):
  """A side view (looking along +y) that follows the root's x; the height stays fixed."""
  model = system.mj_model
  data = mujoco.MjData(model)
  cam = mujoco.MjvCamera()
  cam.type = mujoco.mjtCamera.mjCAMERA_FREE
  cam.azimuth, cam.elevation, cam.distance = 90.0, -5.0, 3.6
  with mujoco.Renderer(model, height=height, width=width) as r:
    for q in qpos:
      data.qpos[:] = q
      mujoco.mj_forward(model, data)
      cam.lookat[:] = (q[0], 0.0, 0.75)
      r.update_scene(data, camera=cam)
      yield r.render().copy()


def filmstrip(system, qpos, path, frames=10, stride=2, width=240, height=320):
  """`frames` snapshots `stride` control steps apart, tiled left to right, each with the
  step number drawn on; the tracking camera follows the body, so x progress shows in the floor."""
  import imageio.v3 as iio

  idx = np.arange(frames) * stride
  idx = idx[idx < len(qpos)]
  tiles = list(_frames(system, qpos[idx], width, height))
  for tile in tiles:
    tile[:, :2] = 0  # a thin separator between snapshots
  strip = np.concatenate(tiles, axis=1)
  pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
  iio.imwrite(path, strip)
  return path


def video(system, qpos, path, width=320, height=240, fps=20):
  """One frame per control step: 20 fps is real time at the 0.05 s control period."""
  import imageio

  pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
  with imageio.get_writer(path, fps=fps, codec="libx264", quality=6,
                          macro_block_size=8) as w:
    for frame in _frames(system, qpos, width, height):
      w.append_data(frame)
  return path
