"""A reference cycle on disk: the walking cycle a biped's policy tracks when it is not the body's
built one (gaits.build) but one made elsewhere (`l2cds retarget`), and the biped that tracks it.

An npz file, schema 1 (CYCLE_STEPS = 20 control phases, nq = nv joints of the MJCF):
  schema       ()          int    1
  system       ()          str    the biped it is for (walker2d, ostrich2d)
  joint_names  (nq,)       str    the MJCF's joints in MuJoCo's order: root_x, root_z, root_rot, legs
  qpos         (20, nq)    float  the pose at each control phase; root_x of the first cycle
  qvel         (20, nv)    float  its velocity at each phase
  advance      ()          float  root x travelled per cycle (m); the root speed is advance / 1 s
  planted      (20, 2)     bool   right, left foot on the floor at each phase
  foot_body    ()          str    the planted body of the right leg (gaits.planted_body)
  fine_qpos    (20 k, nq)  float  optional: the cycle on a fine grid, k points per control step
  fine_qvel    (20 k, nv)  float  optional, with fine_qpos
  meta         ()          str    optional JSON object: how the cycle was made

Phase p + 10 must be the mirror of phase p (the symmetric policies and the servo feedforward's
learning both rely on it, policies/obs.py, systems/servo.py), and every pose must lie in the
MJCF's joint ranges: `load` refuses a file that breaks either. A file without a fine grid gets
one (`fine_grid`): a periodic cubic spline through the 20 phases, its derivative the velocities,
as the built reference's velocities come from its positions.
"""

import hashlib
import io
import json
import pathlib

import mujoco
import numpy as np

from l2cds_jax.errors import UserError
from l2cds_jax.io import paths, writing
from l2cds_jax.systems import gaits
from l2cds_jax.systems.base import CONTROL_DT, CYCLE_STEPS

SCHEMA = 1
KEYS = ("schema", "system", "joint_names", "qpos", "qvel", "advance", "planted", "foot_body")
OPTIONAL = ("fine_qpos", "fine_qvel", "meta")
POLICY_COPY = "reference.npz"  # the copy `policy train --reference` keeps in the policy directory
MIRROR_TOLERANCE = 1e-4  # rad, rad/s, m: a mirrored phase written in float32
RANGE_TOLERANCE = 1e-6   # rad beyond a joint's range still taken as in it (as gaits.build)
PLANT_MARGIN = 0.01      # m above its sole's radius at which a foot still counts as planted


def digest(data: bytes) -> str:
  return hashlib.sha256(data).hexdigest()


def model_of(system):
  """The MjModel of biped `system`'s shipped MJCF."""
  return mujoco.MjModel.from_xml_path(str(paths.XML_DIR / f"{system}.xml"))


def mirror_gap(gait_qpos, gait_qvel, names, advance):
  """(largest |phase p + 10 - mirror(phase p)| over phases and coordinates, coordinate name,
  phase p + 10): 0 for a cycle whose second half mirrors its first. root_x is compared after
  half a cycle's advance."""
  half = CYCLE_STEPS // 2
  perm = gaits.leg_swap(names)
  q, v = np.asarray(gait_qpos, np.float64), np.asarray(gait_qvel, np.float64)
  dq = q[half:] - q[:half][:, perm]
  dq[:, 0] -= advance / 2
  dv = v[half:] - v[:half][:, perm]
  gap = np.abs(np.concatenate([dq, dv], axis=1))
  p, j = np.unravel_index(np.argmax(gap), gap.shape)
  label = ("q_" if j < len(names) else "v_") + names[j % len(names)]
  return float(gap[p, j]), label, int(p + half)


def range_gap(model, qpos):
  """(largest distance outside its joint's range over phases and joints, joint index, phase):
  0 where every pose lies in the MJCF's ranges (the root's three joints have none)."""
  lo, hi = model.jnt_range[3:].T
  q = np.asarray(qpos, np.float64)[:, 3:]
  out = np.maximum(lo - q, q - hi)
  p, j = np.unravel_index(np.argmax(out), out.shape)
  return float(max(out[p, j], 0.0)), int(3 + j), int(p)


def fine_grid(qpos, advance, fine=gaits.FINE):
  """(fine_qpos, fine_qvel) of a cycle given at its CYCLE_STEPS phases: a periodic cubic spline
  through them (root_x less its steady advance, which is added back), sampled `fine` points per
  control step, and its derivative."""
  from scipy.interpolate import CubicSpline  # scipy: only where a cycle is interpolated

  q = np.asarray(qpos, np.float64)
  n = len(q)
  u = np.arange(n + 1) / n  # cycles
  y = q.copy()
  y[:, 0] -= advance * u[:-1]
  spline = CubicSpline(u, np.concatenate([y, y[:1]]), axis=0, bc_type="periodic")
  t = np.arange(n * fine) / (n * fine)
  period = n * CONTROL_DT
  fq, fv = spline(t), spline(t, 1) / period
  fq[:, 0] += advance * t
  fv[:, 0] += advance / period
  return fq, fv


def feet_heights(model, system, qpos):
  """(T, 2) heights of the right and left foot's planted point above its sole's radius: 0 for a
  foot resting on the floor."""
  body = gaits.planted_body(system)
  sole = float(model.geom(body).size[0])
  return np.stack([gaits.foot_positions(model, qpos, body, side)[:, 1] for side in "rl"], axis=1) - sole


def from_cycle(system, model, qpos, advance):
  """The Gait of `system` whose poses at the CYCLE_STEPS phases are qpos (T, nq, root_x of the
  first cycle) advancing `advance` m per cycle: velocities and the fine grid from fine_grid,
  the planted feet by forward kinematics (within PLANT_MARGIN of the floor)."""
  names = tuple(model.joint(i).name for i in range(model.njnt))
  if model.nq != model.nv:
    raise ValueError(f"{system}: nq {model.nq} != nv {model.nv}; a planar biped's joints are hinges and slides")
  fq, fv = fine_grid(qpos, advance)
  take = np.arange(CYCLE_STEPS) * (len(fq) // CYCLE_STEPS)
  planted = feet_heights(model, system, qpos) <= PLANT_MARGIN
  return gaits.Gait(joint_names=names, qpos=np.asarray(qpos, np.float32), qvel=fv[take].astype(np.float32),
                    advance=float(advance), planted=planted, foot_body=gaits.planted_body(system),
                    fine_qpos=fq, fine_qvel=fv)


def save(path, gait, system, meta=None, force=False):
  """Writes `gait` of `system` to `path` (an .npz) atomically; refuses an existing file unless
  `force`. The fine grid goes with it where the gait has one."""
  path = pathlib.Path(path)
  if path.suffix != ".npz":
    raise UserError(f"{path}: a reference cycle file must end in .npz")
  arrays = dict(schema=np.asarray(SCHEMA, np.int32), system=np.asarray(system),
                joint_names=np.asarray(gait.joint_names, dtype=str), qpos=np.asarray(gait.qpos),
                qvel=np.asarray(gait.qvel), advance=np.asarray(gait.advance, np.float64),
                planted=np.asarray(gait.planted, bool), foot_body=np.asarray(gait.foot_body),
                meta=np.asarray(json.dumps(meta or {}, sort_keys=True)))
  if len(gait.fine_qpos):
    arrays.update(fine_qpos=np.asarray(gait.fine_qpos), fine_qvel=np.asarray(gait.fine_qvel))
  with writing.atomic_path(path, force=force) as tmp:
    with open(tmp, "wb") as f:
      np.savez(f, **arrays)


def read(path):
  """(the file's bytes, its sha256, {key: array}) of a reference file, or a UserError naming the
  file and what is wrong with it as a file (the content is checked by `load`)."""
  path = pathlib.Path(path)
  if not path.is_file():
    kind = "a directory, not a" if path.is_dir() else "no such"
    raise UserError(f"{path}: {kind} reference cycle file")
  data = path.read_bytes()
  try:
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
      missing = [k for k in KEYS if k not in z.files]
      if missing:
        raise UserError(f"{path}: missing key(s) {', '.join(missing)} (a reference cycle holds "
                        f"{', '.join(KEYS)})")
      arrays = {k: z[k] for k in (*KEYS, *OPTIONAL) if k in z.files}
  except UserError:
    raise
  except Exception as e:  # a truncated or foreign file
    raise UserError(f"{path}: not a readable npz file ({type(e).__name__}: {e})") from None
  raw = [k for k, v in arrays.items() if not isinstance(v, np.ndarray)]
  if raw:
    raise UserError(f"{path}: key(s) {', '.join(raw)} are not npy arrays")
  return data, digest(data), arrays


def _string(path, arrays, key):
  a = arrays[key]
  if a.dtype.kind not in "US" or a.ndim:
    raise UserError(f"{path}: key '{key}' must be one string, got {a.dtype} of shape {a.shape}")
  return str(a)


def _floats(path, arrays, key, shape):
  a = arrays[key]
  if a.dtype.kind not in "fiu":
    raise UserError(f"{path}: key '{key}' must hold real numbers, got dtype {a.dtype}")
  if a.shape != shape:
    raise UserError(f"{path}: key '{key}' must have shape {shape}, got {a.shape}")
  bad = ~np.isfinite(a)
  if bad.any():
    raise UserError(f"{path}: key '{key}' holds {int(bad.sum())} non-finite value(s)")
  return a


def load(path, system, model=None):
  """The Gait in reference file `path` for biped `system` (on MjModel `model`, default its
  shipped MJCF), checked key by key: every problem a UserError naming the file, the key and the
  shape or value at fault."""
  path = pathlib.Path(path)
  _, _, arrays = read(path)
  return gait_of(path, arrays, system, model)


def gait_of(path, arrays, system, model=None):
  """load's checks and Gait of the arrays `read` returned for `path`."""
  if system not in gaits.SYSTEMS:
    raise UserError(f"{path}: a reference cycle is for a biped ({', '.join(gaits.SYSTEMS)}), not {system!r}")
  model = model_of(system) if model is None else model
  schema = arrays["schema"]
  if schema.dtype.kind not in "iu" or schema.ndim or int(schema) != SCHEMA:
    raise UserError(f"{path}: key 'schema' is {schema.tolist()!r}; this version reads schema {SCHEMA}")
  declared = _string(path, arrays, "system")
  if declared != system:
    raise UserError(f"{path}: key 'system' is {declared!r}: a reference for {declared}, given for {system}")
  names = tuple(model.joint(i).name for i in range(model.njnt))
  got = arrays["joint_names"]
  if got.dtype.kind not in "US" or tuple(str(n) for n in got.reshape(-1)) != names or got.ndim != 1:
    raise UserError(f"{path}: key 'joint_names' is {got.tolist()}, expected {system}'s joints {list(names)}")
  qpos = _floats(path, arrays, "qpos", (CYCLE_STEPS, model.nq))
  qvel = _floats(path, arrays, "qvel", (CYCLE_STEPS, model.nv))
  advance = float(_floats(path, arrays, "advance", ()))
  if advance < 0:
    raise UserError(f"{path}: key 'advance' is {advance:g} m per cycle; a walking reference advances (>= 0)")
  planted = arrays["planted"]
  if planted.dtype != bool or planted.shape != (CYCLE_STEPS, 2):
    raise UserError(f"{path}: key 'planted' must be bool of shape ({CYCLE_STEPS}, 2), got {planted.dtype} {planted.shape}")
  foot = _string(path, arrays, "foot_body")
  if foot != gaits.planted_body(system):
    raise UserError(f"{path}: key 'foot_body' is {foot!r}; {system}'s planted body is {gaits.planted_body(system)!r}")
  if "meta" in arrays:
    try:
      meta = json.loads(_string(path, arrays, "meta"))
    except json.JSONDecodeError as e:
      raise UserError(f"{path}: key 'meta' is not a JSON string ({e})") from None
    if not isinstance(meta, dict):
      raise UserError(f"{path}: key 'meta' must be a JSON object, got {type(meta).__name__}")
  fine = [k for k in ("fine_qpos", "fine_qvel") if k in arrays]
  if len(fine) == 1:
    raise UserError(f"{path}: key '{fine[0]}' without its partner; a fine grid is fine_qpos and fine_qvel together")
  if fine:
    rows = arrays["fine_qpos"].shape[0] if arrays["fine_qpos"].ndim else 0
    if rows < CYCLE_STEPS or rows % CYCLE_STEPS:
      raise UserError(f"{path}: key 'fine_qpos' has {rows} rows, not a multiple of {CYCLE_STEPS} phases")
    fq = _floats(path, arrays, "fine_qpos", (rows, model.nq)).astype(np.float64)
    fv = _floats(path, arrays, "fine_qvel", (rows, model.nv)).astype(np.float64)
    if np.abs(fq[:: rows // CYCLE_STEPS] - qpos).max() > MIRROR_TOLERANCE:
      raise UserError(f"{path}: key 'fine_qpos' does not pass through 'qpos' at the phases "
                      f"(off by {np.abs(fq[:: rows // CYCLE_STEPS] - qpos).max():.3g})")
  else:
    fq, fv = fine_grid(qpos, advance)
  gap, label, phase = mirror_gap(qpos, qvel, names, advance)
  if gap > MIRROR_TOLERANCE:
    raise UserError(f"{path}: phase {phase} is not the mirror of phase {phase - CYCLE_STEPS // 2}: {label} "
                    f"differs by {gap:.3g} (tolerance {MIRROR_TOLERANCE:g}; the symmetric policies need it)")
  out, j, p = range_gap(model, qpos)
  if out > RANGE_TOLERANCE:
    lo, hi = model.jnt_range[j]
    raise UserError(f"{path}: key 'qpos' leaves the range of {names[j]} by {out:.3f} rad at phase {p} "
                    f"({qpos[p, j]:.3f} not in [{lo:.3f}, {hi:.3f}])")
  return gaits.Gait(joint_names=names, qpos=qpos.astype(np.float32), qvel=qvel.astype(np.float32),
                    advance=advance, planted=planted.copy(), foot_body=foot, fine_qpos=fq, fine_qvel=fv)


_BUILT = {}  # (system, sha256, backend) -> the biped on that reference, built once per process


def system(name, path, backend="mjx"):
  """Biped `name` tracking the reference in file `path`, its servo feedforward fitted for it
  (biped.feedforward), on MJX or on native MuJoCo (`backend`); built once per process per file
  content. Its `reference_sha256` and `reference_path` say which file it tracks."""
  from l2cds_jax import systems
  from l2cds_jax.systems import native

  if name not in gaits.SYSTEMS:
    raise UserError(f"--reference {path}: {name} has no reference gait (walking references are for "
                    f"{', '.join(gaits.SYSTEMS)})")
  path = pathlib.Path(path)
  _, sha, arrays = read(path)
  key = (name, sha, backend)
  if key not in _BUILT:
    base = systems.get(name)
    gait = gait_of(path, arrays, name, base.mj_model)
    cls = type(base) if backend == "mjx" else native.native(type(base))
    built = cls(gait=gait)
    built.reference_sha256, built.reference_path = sha, paths.display(path)
    _BUILT[key] = built
  return _BUILT[key]
