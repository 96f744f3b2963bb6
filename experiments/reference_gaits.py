"""Measures the bipeds' reference gaits and their servo feedforward, and draws their cycles.

    .venv/bin/python experiments/reference_gaits.py [--png-dir docs]

For each biped, on its MJCF by MuJoCo's forward kinematics: the speed of the planted foot over
the phases it is planted (the built reference against the original's keyframes, whose lower
foot is taken as the planted one), the root's speed, and on the rail of systems/servo.py (the
root carried along the reference, zero policy offsets) the RMS joint error under the reference
pose as PD target and under the feedforward table, without the floor and with it. Writes
docs/<system>_reference.png (every other phase of the cycle) unless --png-dir is "".
"""

import argparse
import pathlib

import numpy as np

from l2cds_jax import systems
from l2cds_jax.io import render
from l2cds_jax.systems import gaits, servo
from l2cds_jax.systems.base import CONTROL_DT, CYCLE_STEPS
from l2cds_jax.policies import walk_eval as evaluate


def measure(name):
  system = systems.get(name)
  model, gait = system.mj_model, system.gait
  keys = gaits.keyframe_gait(name)
  speed, key_speed = gaits.stance_foot_speed(model, gait), gaits.stance_foot_speed(model, keys)
  plain = np.roll(gait.qpos[:, 3:], -1, axis=0)
  table = np.asarray(system.ref_ctrl)
  rail = servo.floorless(model)
  ac = evaluate.lag1_autocorrelation(np.tile(gait.qvel, (10, 1))[None])
  joints = gait.joint_names

  def smooth(part):
    vals = [a for n, a in zip(joints, ac) if n.startswith(part)]
    return f"{min(vals):.2f}"

  return {
      "planted foot, max / mean (m/s)": f"{speed[gait.planted].max():.3f} / {speed[gait.planted].mean():.3f}",
      "keyframes' lower foot, max / mean (m/s)": f"{key_speed[keys.planted].max():.2f} / {key_speed[keys.planted].mean():.2f}",
      "root speed (m/s); keyframes'": f"{gait.advance / (CYCLE_STEPS * CONTROL_DT):.2f}; {keys.advance / (CYCLE_STEPS * CONTROL_DT):.2f}",
      "rail RMS, reference pose as target (rad)": f"{servo.rail_tracking(rail, gait, plain)[0]:.3f}",
      "rail RMS, feedforward (rad)": f"{servo.rail_tracking(rail, gait, table)[0]:.4f}",
      "same on the floor: pose / feedforward (rad)": f"{servo.rail_tracking(model, gait, plain)[0]:.3f} / "
                                                      f"{servo.rail_tracking(model, gait, table)[0]:.3f}",
      "feedforward - pose target, mean / max (rad)": f"{np.abs(table - plain).mean():.2f} / {np.abs(table - plain).max():.2f}",
      "reference lag-1 autocorrelation: hips / knees / ankles (feet)": f"{smooth('thigh')} / {smooth('shin')} / {smooth('foot')}",
  }


def draw(name, out):
  system = systems.get(name)
  gait = system.gait
  shown = np.arange(0, CYCLE_STEPS, 2)
  side = {(True, False): "R", (False, True): "L", (True, True): "R+L"}
  labels = [f"phase {p} ({side[tuple(gait.planted[p])]})" for p in shown]
  render.save_filmstrip(render.render_qpos(system, gait.qpos[shown], 240, 320), out, labels=labels)


def main():
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--png-dir", default="docs", help='where to write <system>_reference.png ("": none)')
  args = p.parse_args()
  rows = {name: measure(name) for name in ("walker2d", "ostrich2d")}
  print("| | walker2d | ostrich2d |\n|---|---|---|")
  for key in rows["walker2d"]:
    print(f"| {key} | {rows['walker2d'][key]} | {rows['ostrich2d'][key]} |")
  if args.png_dir:
    for name in rows:
      draw(name, pathlib.Path(args.png_dir) / f"{name}_reference.png")


if __name__ == "__main__":
  main()
