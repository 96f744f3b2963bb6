"""MuJoCo systems stepped on MJX: an MJCF file, PD servos, and `substeps` physics steps per
control step. Ids and sizes are looked up once on the host, at construction."""

import contextlib
import io
import pathlib

import jax
import jax.numpy as jnp
import mujoco

# mujoco.mjx prints "Failed to import warp" on stdout when the optional GPU backend is absent.
with contextlib.redirect_stdout(io.StringIO()):
  from mujoco import mjx

from l2cds_jax.errors import UserError
from l2cds_jax.io import paths
from l2cds_jax.systems.base import CONTROL_DT, State, System, next_phase


def load_model(path: pathlib.Path, expect_joints: tuple[str, ...], expect_actuators: int):
  """Loads and checks an MJCF file; every problem is a UserError naming the file."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise UserError(f"{path}: MJCF file not found")
  try:
    model = mujoco.MjModel.from_xml_path(str(path))
  except ValueError as e:
    first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    raise UserError(f"{path}: malformed MJCF ({first})") from None
  joints = tuple(model.joint(i).name for i in range(model.njnt))
  if joints != expect_joints:
    raise UserError(f"{path}: joints {joints}, expected {expect_joints} in that order")
  if model.nu != expect_actuators:
    raise UserError(f"{path}: {model.nu} actuators, expected {expect_actuators}")
  substeps = CONTROL_DT / model.opt.timestep
  if abs(substeps - round(substeps)) > 1e-6:
    raise UserError(f"{path}: timestep {model.opt.timestep} does not divide the control period {CONTROL_DT}")
  return model


class MjxSystem(System):
  """A system whose state is qpos[1:] (root x dropped: the data must not depend on how far a
  walker has gone) followed by qvel."""

  joint_names: tuple[str, ...]

  def __init__(self, xml_path=None):
    self.xml_path = pathlib.Path(xml_path or paths.XML_DIR / f"{self.name}.xml")
    self.mj_model = load_model(self.xml_path, self.joint_names, self.action_dim)
    self.mjx_model = mjx.put_model(self.mj_model)
    self.substeps = int(round(CONTROL_DT / self.mj_model.opt.timestep))
    self.nq, self.nv = self.mj_model.nq, self.mj_model.nv
    pos_names = self.joint_names[1:] if self.nq > 1 else self.joint_names
    self.state_names = tuple(f"q_{n}" for n in pos_names) + tuple(f"v_{n}" for n in self.joint_names)
    # A push changes qvel[0]: the root x-velocity of a biped, θ̇ of the pendulum.
    self.push_index = len(pos_names)

  def state_vector(self, data) -> jax.Array:
    qpos = data.qpos[1:] if self.nq > 1 else data.qpos
    return jnp.concatenate([qpos, data.qvel]).astype(jnp.float32)

  def _state(self, data, phase, t):
    return State(data=data, s=self.state_vector(data), phase=jnp.asarray(phase, jnp.int32),
                 t=jnp.asarray(t, jnp.int32))

  def make_state(self, qpos, qvel, phase=0, act=None):
    data = mjx.make_data(self.mjx_model).replace(qpos=qpos, qvel=qvel)
    if act is not None:
      data = data.replace(act=jnp.asarray(act, data.act.dtype))
    return self._state(mjx.forward(self.mjx_model, data), phase, 0)

  def step(self, state, action):
    data = state.data.replace(ctrl=jnp.asarray(action, state.data.ctrl.dtype))
    data = jax.lax.fori_loop(0, self.substeps, lambda _, d: mjx.step(self.mjx_model, d), data)
    return self._state(data, next_phase(state.phase, self.cycle_steps), state.t + 1)

  def push(self, state, delta):
    data = state.data.replace(qvel=state.data.qvel.at[0].add(delta))
    return state.replace(data=data, s=self.state_vector(data))
