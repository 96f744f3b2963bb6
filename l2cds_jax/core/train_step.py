"""The training step, pure and jitted: TrainState, the per-member Hyper, the optimiser, the
members' initial state, batches, one member's step, and the batched step and its chunks.

Every run is a *member* of a batch with a leading member axis (a lone run is a batch of one),
so several seeds and loss configurations train in one jitted program: `jax.vmap` over members,
with the loss weights and σ as per-member arrays. Randomness is `fold_in(member_key, step)`, so a
step's batch and noise depend only on the seed and the step number: a resumed run replays the
same steps as an unbroken one, and a member batched with others sees what it sees alone.
The loop, the run directory and the CLI that drive it are train.py's.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from l2cds_jax.runtime import sharding
from l2cds_jax.config import schema
from l2cds_jax.core import losses
from l2cds_jax.core import model as model_lib


@struct.dataclass
class TrainState:
  step: jax.Array      # int32, (M,) in a batch
  params: dict
  opt_state: optax.OptState
  key: jax.Array       # the member's training key; a step uses fold_in(key, step)


@struct.dataclass
class Hyper:
  """Per-member loss configuration, traced (so members with different weights share a program)."""
  weights: dict        # {term: float32 (M,)}
  noise: jax.Array     # (M,)


def learning_rate(config):
  """The step size: constant (the paper's), or a cosine decay from lr to lr·lr_final over
  train.steps (a resumed run that changes train.steps changes the schedule)."""
  t = config.train
  if t.lr_schedule == "cosine":
    return optax.cosine_decay_schedule(float(t.lr), int(t.steps), alpha=float(t.lr_final))
  return float(t.lr)


def optimizer(config):
  """RAdam (the paper's). train.decoder_lr_scale scales the decoders' step size alone: the
  reconstruction is what a short run leaves least trained."""
  scale = float(config.train.decoder_lr_scale)
  if scale == 1.0:
    return optax.radam(learning_rate(config))
  lr = learning_rate(config)
  decoder_lr = (lambda step: scale * lr(step)) if callable(lr) else scale * lr
  labels = lambda params: {k: jax.tree_util.tree_map(lambda _: "decoders" if k == "decoders" else "rest", v)
                           for k, v in params.items()}
  return optax.multi_transform({"decoders": optax.radam(decoder_lr), "rest": optax.radam(lr)}, labels)


def step_kwargs(config, opt=None, batch_size=None, mesh=None):
  """The static arguments of member_step for a Config (one place builds them); with a device
  mesh (sharding.py), each member's batch is split over its "data" axis."""
  return dict(spec=model_lib.Spec.from_config(config), opt=opt or optimizer(config),
              batch_size=int(batch_size or config.train.batch_size), loss=config.loss,
              # The match term is built into the step only when a member weighs it.
              with_match=config.matches, members_loop=config.train.members_loop,
              batch_sharding=None if mesh is None else sharding.batch_sharding(mesh))


def dynamics_factor(step, start, ramp):
  """The FD/PV weight multiplier at `step`: 0 before `start`, then linear to 1 over `ramp`
  steps (a hard switch when ramp is 0). Codes that are fused first and given dynamics second
  avoid the plateau in which heavily weighted FD/PV terms hold the systems' codes apart."""
  step = jnp.asarray(step, jnp.float32)
  if ramp <= 0:
    return (step >= start).astype(jnp.float32)
  return jnp.clip((step - start + 1) / ramp, 0.0, 1.0)


def match_blur(step, loss):
  """The match term's blur at `step`: loss.match_blur, or annealed from loss.match_blur_start
  to it geometrically over loss.match_anneal_steps (None when not annealed)."""
  if not loss.match_blur_start:
    return None
  t = jnp.clip(jnp.asarray(step, jnp.float32) / loss.match_anneal_steps, 0.0, 1.0)
  return loss.match_blur_start ** (1.0 - t) * loss.match_blur ** t


def member_keys(seed):
  """A member's init and training keys, split from its seed by purpose."""
  k_init, k_train = jax.random.split(jax.random.PRNGKey(seed))
  return k_init, k_train


def init_state(spec, members, opt, log_tempo=None) -> TrainState:
  """A stacked TrainState; each member initialised on its own, so batching changes nothing.
  `log_tempo`: model.init's, for every member."""
  states = []
  for m in members:
    k_init, k_train = member_keys(m.seed)
    params = model_lib.init(spec, k_init, log_tempo)
    states.append(TrainState(step=jnp.asarray(0, jnp.int32), params=params,
                             opt_state=opt.init(params), key=k_train))
  return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *states)


def hyper(members) -> Hyper:
  return Hyper(
      weights={k: jnp.asarray([m.weights[k] for m in members], jnp.float32)
               for k in schema.LOSS_TERMS},
      noise=jnp.asarray([m.noise for m in members], jnp.float32))


def setup(config, mesh=None, log_tempo=None, members=None):
  """What a training step needs besides data, for a Config: (the initial stacked TrainState,
  the per-member Hyper, the step's static keyword arguments), placed on `mesh` (sharding.py:
  members over its "members" axis) when given. `log_tempo`: where model.tempo's rates start;
  `members`: the members to set up (default config.runs; restarts.py's candidates)."""
  kw = step_kwargs(config, mesh=mesh)
  members = config.runs if members is None else members
  state, hp = init_state(kw["spec"], members, kw["opt"], log_tempo), hyper(members)
  if mesh is not None:
    state, hp = place_members(state, mesh), place_members(hp, mesh)
  return state, hp, kw


def place_members(tree, mesh):
  return sharding.put(tree, sharding.member_sharding(mesh))


def scale_data(datasets, scalers, mesh=None):
  """{system: (scaled s, scaled s_next)} on the device (on every device of `mesh`), as the
  step samples from them."""
  data = {n: (np.asarray(scalers[n].scale(d.s), np.float32), np.asarray(scalers[n].scale(d.s_next), np.float32))
          for n, d in datasets.items()}
  if mesh is None:
    return jax.tree_util.tree_map(jnp.asarray, data)
  return sharding.put(data, sharding.replicated(mesh))


def sample_batch(data, key, batch_size, systems, batch_sharding=None):
  """Each system's batch drawn independently, uniformly with replacement (its rows split over
  the devices of `batch_sharding`, when given)."""
  batch = {}
  for i, name in enumerate(systems):
    s, s_next = data[name]
    idx = jax.random.randint(jax.random.fold_in(key, i), (batch_size,), 0, s.shape[0])
    if batch_sharding is not None:
      idx = jax.lax.with_sharding_constraint(idx, batch_sharding)
    batch[name] = (s[idx], s_next[idx])
  return batch


def member_step(state, data, hp, *, spec, opt, batch_size, loss, with_match=False, batch_sharding=None):
  """One optimiser step of one member (unbatched), on the objective `loss` (a LossConfig;
  `with_match`: whether the match term is built in). Returns (state, metrics)."""
  k_sample, k_noise = jax.random.split(jax.random.fold_in(state.key, state.step))
  batch = sample_batch(data, k_sample, batch_size, spec.systems, batch_sharding)
  factor = dynamics_factor(state.step, loss.dynamics_start, loss.dynamics_ramp)
  weights = dict(hp.weights, fd=hp.weights["fd"] * factor, pv=hp.weights["pv"] * factor)
  if loss.speed_with_dynamics:  # the speed term shapes F's steps, which only FD ties to the data
    weights["speed"] = hp.weights["speed"] * factor
  loss_fn = functools.partial(losses.l2cds_loss, spec=spec, weights=weights, noise=hp.noise, config=loss,
                              trim_on=None if loss.nn_trim_start <= 0 else state.step >= loss.nn_trim_start,
                              with_match=with_match, match_blur=match_blur(state.step, loss))
  (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, batch, k_noise)
  updates, opt_state = opt.update(grads, state.opt_state, state.params)
  params = optax.apply_updates(state.params, updates)
  return state.replace(step=state.step + 1, params=params, opt_state=opt_state), metrics


def batched_step(state, data, hp, *, members_loop="vmap", **kw):
  """member_step over the leading member axis (data shared).

  members_loop "vmap" batches the members into each matrix product; "map" runs them one after
  another (lax.map) inside the same program, which holds one member's temporaries at a time
  (benchmarks/members.py times both). Members placed over a
  mesh's "members" axis stay there by sharding propagation; a batch split over "data" adds a
  sharding constraint inside member_step, which names the vmapped axis (spmd_axis_name).
  """
  step = functools.partial(member_step, **kw)
  if members_loop == "map":
    if kw.get("batch_sharding") is not None:
      raise ValueError("members_loop 'map' is for one device; a batch split over devices needs 'vmap'")
    return jax.lax.map(lambda args: step(args[0], data, args[1]), (state, hp))
  axis = "members" if kw.get("batch_sharding") is not None else None
  if axis is None and state.step.shape[0] == 1:
    # One member: stepped without vmap. XLA:CPU runs some batch-1 products inside loops (the
    # match term's Sinkhorn iterations) several times slower than the same unbatched ones.
    one = lambda tree: jax.tree_util.tree_map(lambda x: x[0], tree)
    return jax.tree_util.tree_map(lambda x: x[None], step(one(state), data, one(hp)))
  return jax.vmap(step, in_axes=(0, None, 0), spmd_axis_name=axis)(state, data, hp)


def make_chunk(n_steps, **kw):
  """A jitted, state-donating function running `n_steps` batched steps in one lax.scan;
  its metrics are the per-member means over those steps."""
  def chunk(state, data, hp):
    def body(st, _):
      return batched_step(st, data, hp, **kw)
    state, metrics = jax.lax.scan(body, state, None, length=n_steps)
    return state, jax.tree_util.tree_map(lambda m: jnp.mean(m, axis=0), metrics)
  return jax.jit(chunk, donate_argnums=0)
