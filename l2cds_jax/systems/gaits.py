"""Reference walking cycles the bodies can walk: planted feet, a root that advances at v*.

A biped's reference is built, not read: for each foot a path in the world (planted on the floor
for `DUTY` of the cycle, then a cycloid swing that lifts it `CLEARANCE` m and sets it down one
stride ahead with zero speed), a root moving at `TARGET_SPEED` with a level pelvis and a small
bob (highest at mid-stance), and planar inverse kinematics of each leg onto its foot. The leg
lengths come from the MJCF, so the reference fits the model it drives. Joint angles are sampled
on a fine grid and the velocities taken there by periodic central differences (exact to 1e-4),
then both are read at the CYCLE_STEPS control phases.

The keyframes shipped in `data/` (one cycle of the original implementation) give the joint
pattern kept here: knees that fold back, the walker's sole held level, the ostrich's linkage
(its tarsometatarsus parallel to its thigh, foot = -shin, and its toe level, toe = -thigh).
They cannot be walked as they are: by forward kinematics the walker's stance ankle slides at
about -0.66 m/s and the ostrich's root does not advance (`keyframe_gait`, docs/systems.md).

The left leg runs the right leg's path half a cycle later and half a stride ahead, so phase
p + CYCLE_STEPS // 2 is the mirror of phase p by construction (the symmetric policies need it).
"""

import dataclasses
import functools
import pathlib

import mujoco
import numpy as np

from l2cds_jax.errors import UserError
from l2cds_jax.io import paths
from l2cds_jax.systems.base import CONTROL_DT, CYCLE_STEPS

TARGET_SPEED = 1.0  # m/s, v*: the root's speed in the reference and what the reward asks for
DUTY = 0.6          # fraction of a cycle a foot is planted: 0.1 of double support at each switch
CLEARANCE = 0.08    # m, the swing foot's lift at mid-swing
BOB = 0.02          # m, the root's rise from double support to mid-stance
FINE = 40           # grid points per control step for the kinematics and the velocities
ASSETS_DIR = pathlib.Path(__file__).resolve().parent / "assets"  # the original's keyframes (CSV)

# The planted point of each leg (the body whose origin is on the floor line) and the height of
# its origin above the floor, the radius of the sole capsule. `reach` is the hip-to-foot
# distance at the extreme of stance as a fraction of the fully stretched leg: it sets the
# root height, so the knees stay bent and away from the straight-knee singularity.
_LEGS = {
    "walker2d": dict(links=("thigh", "shin", "foot"), planted="foot", reach=0.98),
    "ostrich2d": dict(links=("thigh", "shin", "foot", "toe"), planted="toe", reach=0.95),
}

SYSTEMS = tuple(_LEGS)  # the bipeds that have a reference gait


def planted_body(system):
  """The planted body of `system`'s right leg: its origin is the foot's point on the floor, at
  the height of its sole capsule's radius when planted."""
  return f"{_LEGS[system]['planted']}_r"


@dataclasses.dataclass(frozen=True)
class Gait:
  joint_names: tuple[str, ...]  # MuJoCo joint order: root_x, root_z, root_rot, right leg, left leg
  qpos: np.ndarray     # (CYCLE_STEPS, nq) reference pose at each phase; root_x of the first cycle
  qvel: np.ndarray     # (CYCLE_STEPS, nv) its velocity at each phase
  advance: float       # root x travelled per cycle (m)
  planted: np.ndarray  # (CYCLE_STEPS, 2) bool: right, left foot on the floor at that phase
  foot_body: str = ""  # the planted body of the right leg (its origin is the foot's point)
  # The same cycle on the fine grid (FINE points per control step; empty for keyframes), for
  # the servo feedforward (systems/servo.py).
  fine_qpos: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0)))
  fine_qvel: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0)))


def leg_swap(names) -> np.ndarray:
  """The permutation of `names` that swaps every `_r` joint with its `_l` partner."""
  names = list(names)
  perm = np.arange(len(names))
  for i, n in enumerate(names):
    for a, b in (("_r", "_l"), ("_l", "_r")):
      if n.endswith(a):
        partner = n[: -len(a)] + b
        if partner not in names:
          raise ValueError(f"{n!r} has no mirror partner {partner!r} among {names}")
        perm[i] = names.index(partner)
  return perm


def _mirror(q, names):
  """q with every `_r` joint swapped with its `_l` partner."""
  return q[..., leg_swap(names)]


def _leg_geometry(model, system):
  """(hip height at root_z = 0, upper length, lower length, sole radius) from the MJCF."""
  spec = _LEGS[system]
  hip_z = model.body("pelvis").pos[2] + model.body("thigh_r").pos[2]
  seg = [abs(model.body(f"{n}_r").pos[2]) for n in spec["links"][1:]]  # knee, ankle, (toe) offsets
  if system == "walker2d":
    upper, lower = seg[0], seg[1]            # thigh, shin
  else:
    upper, lower = seg[0] + seg[2], seg[1]   # thigh + tarsometatarsus (parallel), shin
  sole = float(model.geom(f"{spec['planted']}_r").size[0])
  return float(hip_z), float(upper), float(lower), sole


def _foot_path(t, stride, sole, clearance, duty):
  """World (x, z) of the right foot's planted point at times t (in cycles), for a root at x = 0
  at t = 0 moving one stride per cycle: planted on [0, duty), swinging on [duty, 1)."""
  u = np.mod(t, 1.0)
  n = np.floor(t)
  half_stance = duty * stride / 2
  x_plant = n * stride + half_stance            # planted at touchdown (t = n), ahead of the hip
  s = np.clip((u - duty) / (1 - duty), 0.0, 1.0)
  swing = u >= duty
  x = np.where(swing, x_plant + stride * (s - np.sin(2 * np.pi * s) / (2 * np.pi)), x_plant)
  z = sole + np.where(swing, clearance * (1 - np.cos(2 * np.pi * s)) / 2, 0.0)
  return x, z, ~swing


def _two_link(dx, dz, upper, lower):
  """Hip angle a and knee angle b <= 0 (about -y, 0 = straight down) reaching (dx, dz)."""
  r2 = dx ** 2 + dz ** 2
  c = (r2 - upper ** 2 - lower ** 2) / (2 * upper * lower)
  if np.any(c > 1.0):
    raise ValueError(f"foot out of reach (|d| up to {np.sqrt(r2.max()):.3f} m, leg {upper + lower:.3f} m)")
  b = -np.arccos(np.clip(c, -1.0, 1.0))
  a = np.arctan2(dx, -dz) - np.arctan2(lower * np.sin(b), upper + lower * np.cos(b))
  return a, b


def _leg_angles(system, a, b):
  """The leg's joint angles (thigh, shin, foot[, toe]) for a level pelvis."""
  if system == "walker2d":
    return np.stack([a, b, -(a + b)], axis=-1)  # the sole level
  return np.stack([a, b, -b, -a], axis=-1)      # tarsometatarsus parallel to the thigh, toe level


def build(system, model, speed=TARGET_SPEED, duty=DUTY, clearance=CLEARANCE, bob=BOB):
  """The planted-foot reference of `system` ("walker2d" or "ostrich2d") on MjModel `model`."""
  if system not in _LEGS:
    raise UserError(f"no reference gait for {system!r}; gaits exist for {', '.join(_LEGS)}")
  names = tuple(model.joint(i).name for i in range(model.njnt))
  hip0, upper, lower, sole = _leg_geometry(model, system)
  period = CYCLE_STEPS * CONTROL_DT
  stride = speed * period  # one cycle: two steps of stride / 2
  half_stance = duty * stride / 2
  # Hip height: the leg reaches `reach` of its length at touchdown and lift-off.
  reach = _LEGS[system]["reach"] * (upper + lower)
  hip_low = sole + np.sqrt(reach ** 2 - half_stance ** 2)
  n = CYCLE_STEPS * FINE
  t = np.arange(n) / n  # cycles
  root_x = stride * t
  # Highest at mid-stance of either foot (t = duty / 2 and duty / 2 + 1 / 2), lowest at the switches.
  hip_z = hip_low + bob * (1 + np.cos(4 * np.pi * (t - duty / 2))) / 2
  legs, planted = [], []
  for shift in (0.0, 0.5):  # right leg, then the left half a cycle later
    fx, fz, down = _foot_path(t - shift, stride, sole, clearance, duty)
    fx = fx + shift * stride
    a, b = _two_link(fx - root_x, fz - hip_z, upper, lower)
    legs.append(_leg_angles(system, a, b))
    planted.append(down)
  qpos = np.concatenate([root_x[:, None], (hip_z - hip0)[:, None], np.zeros((n, 1))] + legs, axis=1)
  if qpos.shape[1] != len(names):
    raise ValueError(f"gait has {qpos.shape[1]} coordinates, model {model.njnt} joints")
  h = CONTROL_DT / FINE
  nxt, prv = np.roll(qpos, -1, axis=0), np.roll(qpos, 1, axis=0)
  nxt[-1, 0] += stride
  prv[0, 0] -= stride
  qvel = (nxt - prv) / (2 * h)
  take = np.arange(CYCLE_STEPS) * FINE
  lo, hi = model.jnt_range[3:].T
  q = qpos[take]
  out = (q[:, 3:] < lo - 1e-6) | (q[:, 3:] > hi + 1e-6)
  if out.any():
    p, j = np.argwhere(out)[0]
    raise ValueError(f"{system} reference leaves the range of {names[3 + j]} at phase {p}: "
                     f"{q[p, 3 + j]:.3f} not in [{lo[j]:.3f}, {hi[j]:.3f}]")
  return Gait(joint_names=names, qpos=q.astype(np.float32), qvel=qvel[take].astype(np.float32),
              advance=float(stride), planted=np.stack(planted, axis=1)[take],
              foot_body=f"{_LEGS[system]['planted']}_r", fine_qpos=qpos, fine_qvel=qvel)


@functools.cache
def shipped_reference(system: str) -> Gait:
  """The reference of a shipped biped, on its MJCF in envs_xml/."""
  model = mujoco.MjModel.from_xml_path(str(paths.XML_DIR / f"{system}.xml"))
  return build(system, model)


# --- the original's keyframes, kept to measure what the built reference replaces ---------------

def _read_keyframes(path):
  with open(path) as f:
    header = f.readline().strip().split(",")
  rows = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
  if rows.shape[1] != len(header):
    raise UserError(f"{path}: {rows.shape[1]} columns but {len(header)} names in the header")
  return header, rows


def keyframe_gait(system: str) -> Gait:
  """The original's keyframe cycle: the first half interpolated linearly to CYCLE_STEPS // 2
  control steps, the second its mirror, velocities by periodic central differences. Which foot
  is planted is not stated by keyframes: `planted` marks the lower foot."""
  path = ASSETS_DIR / f"{system}_keyframes.csv"
  if not path.is_file():
    raise UserError(f"no keyframes for {system!r} (looked for {path})")
  header, keys = _read_keyframes(path)
  names = tuple("root_z" if n == "root_y" else n for n in header)
  if not np.allclose(keys[0, 1:], keys[-1, 1:], atol=1e-2):
    raise UserError(f"{path}: the last keyframe must repeat the first (a closed cycle)")
  n_seg = keys.shape[0] - 1
  half = CYCLE_STEPS // 2
  pos = np.arange(half) * n_seg / CYCLE_STEPS
  first = np.stack([np.interp(pos, np.arange(n_seg // 2 + 1), keys[: n_seg // 2 + 1, j])
                    for j in range(keys.shape[1])], axis=1)
  advance_half = keys[n_seg // 2, 0] - keys[0, 0]
  second = _mirror(first, names)
  second[:, 0] = first[:, 0] + advance_half
  qpos = np.concatenate([first, second], axis=0)
  nxt, prv = np.roll(qpos, -1, axis=0), np.roll(qpos, 1, axis=0)
  nxt[-1, 0] += 2 * advance_half
  prv[0, 0] -= 2 * advance_half
  qvel = (nxt - prv) / (2 * CONTROL_DT)
  model = mujoco.MjModel.from_xml_path(str(paths.XML_DIR / f"{system}.xml"))
  foot = f"{_LEGS[system]['planted']}_r"
  z = np.stack([foot_positions(model, qpos, foot, side)[:, 1] for side in ("r", "l")], axis=1)
  planted = z <= z.min(axis=1, keepdims=True)
  return Gait(joint_names=names, qpos=qpos.astype(np.float32), qvel=qvel.astype(np.float32),
              advance=float(2 * advance_half), planted=planted, foot_body=foot)


def foot_positions(model, qpos, foot_body, side="r"):
  """World (x, z) of the origin of `foot_body` (its `_r` name) on side "r" or "l", by MuJoCo's
  forward kinematics, for each row of qpos (T, nq)."""
  data = mujoco.MjData(model)
  bid = model.body(foot_body[:-2] + "_" + side).id
  out = np.zeros((len(qpos), 2))
  for i, q in enumerate(np.asarray(qpos, np.float64)):
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    out[i] = data.xpos[bid][[0, 2]]
  return out


def stance_foot_speed(model, gait, eps=1e-5):
  """Per phase and foot, the world speed (m/s) of the foot's point along the reference's own
  velocity (forward kinematics at qpos and at qpos + eps * qvel); (CYCLE_STEPS, 2)."""
  speeds = np.zeros(gait.planted.shape)
  for k, side in enumerate(("r", "l")):
    a = foot_positions(model, gait.qpos, gait.foot_body, side)
    b = foot_positions(model, gait.qpos + eps * gait.qvel, gait.foot_body, side)
    speeds[:, k] = np.linalg.norm(b - a, axis=1) / eps
  return speeds
