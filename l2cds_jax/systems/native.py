"""A biped stepped by native MuJoCo instead of MJX, behind the same pure-JAX System interface.

On a CPU, MuJoCo's C core steps these models about 5x faster than MJX (the collector
benchmark: ~50k against 7-10k control steps/s on 2 cores), so the walking policies train on
it. `step` is a `jax.pure_callback` into `mujoco.rollout` (one call per control step for every
vmapped env at once, on a persistent thread pool), so it runs inside brax's jitted, vmapped
PPO loop unchanged. The same MJCF and solver as the MJX system: `test_native_matches_mjx`
checks that the two agree. Collection stays on MJX, as the rest of the pipeline is built.

State.data is a NativeData (qpos, qvel, act) rather than an mjx.Data: that is all a biped's
reward, fall test, observation and push read.
"""

import functools
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import rollout as mj_rollout

from l2cds_jax import systems
from l2cds_jax.systems.base import next_phase


@struct.dataclass
class NativeData:
  qpos: jax.Array
  qvel: jax.Array
  act: jax.Array  # the actuators' filter state (empty for a model without actuator dynamics)


class Stepper:
  """Host side: steps a batch of (qpos, qvel, act) under held PD targets for `substeps` physics
  steps with mujoco.rollout. The warm start is reset every call, so a step depends only on
  its inputs (deterministic, whatever thread runs it)."""

  def __init__(self, model, substeps, nthread=None):
    self.model, self.substeps = model, substeps
    self.nthread = nthread or min(os.cpu_count() or 1, 4)
    self.datas = [mujoco.MjData(model) for _ in range(self.nthread)]
    self.runner = mj_rollout.Rollout(nthread=self.nthread)
    self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    nstate = mujoco.mj_stateSize(model, self.spec)
    if nstate != 1 + model.nq + model.nv + model.na:  # time, qpos, qvel, act: no plugins
      raise ValueError(f"native stepping expects a model without plugins (state size {nstate}, "
                       f"1 + nq + nv + na = {1 + model.nq + model.nv + model.na})")

  def __call__(self, qpos, qvel, act, ctrl):
    shape = qpos.shape[:-1]
    nq, nv, na = self.model.nq, self.model.nv, self.model.na
    qpos = np.asarray(qpos, np.float64).reshape(-1, nq)
    qvel = np.asarray(qvel, np.float64).reshape(-1, nv)
    act = np.asarray(act, np.float64).reshape(len(qpos), na)
    ctrl = np.asarray(ctrl, np.float64).reshape(len(qpos), 1, -1)
    initial = np.concatenate([np.zeros((len(qpos), 1)), qpos, qvel, act], axis=1)
    control = np.repeat(ctrl, self.substeps, axis=1)
    state, _ = self.runner.rollout(self.model, self.datas, initial, control,
                                   initial_warmstart=np.zeros((len(qpos), nv)))
    last = state[:, -1]
    return (last[:, 1:1 + nq].astype(np.float32).reshape(*shape, nq),
            last[:, 1 + nq:1 + nq + nv].astype(np.float32).reshape(*shape, nv),
            last[:, 1 + nq + nv:1 + nq + nv + na].astype(np.float32).reshape(*shape, na))


def native(system_cls):
  """A subclass of the MJX biped `system_cls` whose physics runs in native MuJoCo."""

  class Native(system_cls):
    backend = "native"

    def __init__(self, *args, nthread=None, **kwargs):
      super().__init__(*args, **kwargs)
      self._stepper = Stepper(self.mj_model, self.substeps, nthread)

    def make_state(self, qpos, qvel, phase=0, act=None):
      act = jnp.zeros(self.mj_model.na) if act is None else act
      data = NativeData(qpos=jnp.asarray(qpos, jnp.float32), qvel=jnp.asarray(qvel, jnp.float32),
                        act=jnp.asarray(act, jnp.float32))
      return self._state(data, phase, 0)

    def step(self, state, action):
      d = state.data
      out = tuple(jax.ShapeDtypeStruct(a.shape, jnp.float32) for a in (d.qpos, d.qvel, d.act))
      qpos, qvel, act = jax.pure_callback(self._stepper, out, d.qpos, d.qvel, d.act,
                                          jnp.asarray(action, jnp.float32), vmap_method="broadcast_all")
      return self._state(NativeData(qpos=qpos, qvel=qvel, act=act), next_phase(state.phase), state.t + 1)

  Native.__name__ = Native.__qualname__ = f"Native{system_cls.__name__}"
  return Native


@functools.cache
def get(name):
  """The native-MuJoCo twin of biped `name` (built once)."""
  return native(type(systems.get(name)))()
