"""Reference walking cycles: keyframes -> phase-indexed pose and velocity targets.

Each biped ships one walking cycle as 11 keyframes (`data/<system>_keyframes.csv`, the last
equal to the first). We take the first half cycle (keyframes 0..5), interpolate it linearly to
CYCLE_STEPS // 2 control steps, and build the second half by swapping the legs (mirroring),
so the cycle is left/right symmetric by construction. Velocities are central finite
differences over the periodic cycle at the control period.

Column names map onto the MuJoCo joints: root_x, root_y (height offset; `root_z` in the MJCF,
where z is up), root_rot, then each leg's joints. The joint sign convention of the keyframes is
the one the MJCF files use (hinges about -y), checked by rendering `docs/*_reference.png`.
"""

import dataclasses
import functools

import numpy as np

from l2cds_jax import paths
from l2cds_jax.errors import UserError
from l2cds_jax.systems.base import CONTROL_DT, CYCLE_STEPS

TARGET_SPEED = 1.0  # m/s, the forward speed the walking reward asks for


@dataclasses.dataclass(frozen=True)
class Gait:
  joint_names: tuple[str, ...]  # MuJoCo joint order: root_x, root_z, root_rot, right leg, left leg
  qpos: np.ndarray  # (CYCLE_STEPS, nq) reference pose at each phase; root_x of the first cycle
  qvel: np.ndarray  # (CYCLE_STEPS, nv) finite-difference velocity at each phase
  advance: float    # root x travelled per cycle (m)


def _read_keyframes(path):
  with open(path) as f:
    header = f.readline().strip().split(",")
  rows = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
  if rows.shape[1] != len(header):
    raise UserError(f"{path}: {rows.shape[1]} columns but {len(header)} names in the header")
  return header, rows


def _mirror(q, names):
  """Swaps every `_r` joint with its `_l` partner."""
  out = q.copy()
  for i, n in enumerate(names):
    if n.endswith("_r"):
      out[..., i], out[..., names.index(n[:-2] + "_l")] = q[..., names.index(n[:-2] + "_l")], q[..., i]
  return out


@functools.cache
def load(system: str) -> Gait:
  path = paths.DATA_DIR / f"{system}_keyframes.csv"
  if not path.is_file():
    raise UserError(f"no reference gait for {system!r} (looked for {path})")
  header, keys = _read_keyframes(path)
  names = tuple("root_z" if n == "root_y" else n for n in header)
  if not np.allclose(keys[0, 1:], keys[-1, 1:], atol=1e-2):
    raise UserError(f"{path}: the last keyframe must repeat the first (a closed cycle)")
  n_seg = keys.shape[0] - 1  # segments per cycle
  half = CYCLE_STEPS // 2
  # Phase k sits at keyframe position k * n_seg / CYCLE_STEPS along the first half.
  pos = np.arange(half) * n_seg / CYCLE_STEPS
  first = np.stack([np.interp(pos, np.arange(n_seg // 2 + 1), keys[: n_seg // 2 + 1, j])
                    for j in range(keys.shape[1])], axis=1)
  advance_half = keys[n_seg // 2, 0] - keys[0, 0]
  second = _mirror(first, names)
  second[:, 0] = first[:, 0] + advance_half
  qpos = np.concatenate([first, second], axis=0)
  advance = 2 * advance_half
  # Periodic central difference; root_x wraps by the advance of one cycle.
  nxt = np.roll(qpos, -1, axis=0)
  prv = np.roll(qpos, 1, axis=0)
  nxt[-1, 0] += advance
  prv[0, 0] -= advance
  qvel = (nxt - prv) / (2 * CONTROL_DT)
  if advance == 0.0:
    # The ostrich's keyframes carry no forward travel (the walker's advance 1 m per cycle);
    # start it at the speed the walking reward asks for.
    qvel[:, 0] = TARGET_SPEED
  return Gait(joint_names=names, qpos=qpos.astype(np.float32), qvel=qvel.astype(np.float32),
              advance=float(advance))
