"""Training: TrainState, the jitted step, the loop, checkpoints, and runs trained together.

Every run is a *member* of a batch with a leading member axis (a lone run is a batch of one),
so several seeds and loss configurations train in one jitted program: `jax.vmap` over members,
with the loss weights and σ as per-member arrays. Randomness is `fold_in(member_key, step)`, so a
step's batch and noise depend only on the seed and the step number: a resumed run replays the
same steps as an unbroken one, and a member batched with others sees what it sees alone.
"""

import contextlib
import dataclasses
import functools
import hashlib
import json
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization, struct
from tqdm import tqdm

from l2cds_jax import config as config_lib
from l2cds_jax import cli_args, dataset, losses, outliers, paths, resources, rundir, sharding
from l2cds_jax import metrics as metrics_lib
from l2cds_jax import model as model_lib
from l2cds_jax.errors import UserError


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
  """The static arguments of member_step for a validated config (one place builds them);
  with a device mesh (sharding.py), each member's batch is split over its "data" axis."""
  loss = config.loss
  return dict(spec=model_lib.Spec.from_config(config), opt=opt or optimizer(config),
              batch_size=int(batch_size or config.train.batch_size), nn_block=int(loss.nn_block),
              reduction=str(loss.reduction), dynamics_start=int(loss.dynamics_start),
              dynamics_ramp=int(loss.dynamics_ramp), speed_with_dynamics=bool(loss.speed_with_dynamics),
              speed_target=float(loss.speed_target), speed_systems=str(loss.speed_systems),
              nn_trim=float(loss.nn_trim),
              members_loop=str(config.train.members_loop),
              batch_sharding=None if mesh is None else sharding.batch_sharding(mesh))


def dynamics_factor(step, start, ramp):
  """The FD/PV weight multiplier at `step`: 0 before `start`, then linear to 1 over `ramp`
  steps (a hard switch when ramp is 0). Codes that are fused first and given dynamics second
  avoid the plateau in which heavily weighted FD/PV terms hold the systems' codes apart."""
  step = jnp.asarray(step, jnp.float32)
  if ramp <= 0:
    return (step >= start).astype(jnp.float32)
  return jnp.clip((step - start + 1) / ramp, 0.0, 1.0)


def member_keys(seed):
  """A member's init and training keys, split from its seed by purpose."""
  k_init, k_train = jax.random.split(jax.random.PRNGKey(seed))
  return k_init, k_train


def init_state(spec, members, opt) -> TrainState:
  """A stacked TrainState; each member initialised on its own, so batching changes nothing."""
  states = []
  for m in members:
    k_init, k_train = member_keys(m.seed)
    params = model_lib.init(spec, k_init)
    states.append(TrainState(step=jnp.asarray(0, jnp.int32), params=params,
                             opt_state=opt.init(params), key=k_train))
  return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *states)


def hyper(members) -> Hyper:
  return Hyper(
      weights={k: jnp.asarray([m.weights[k] for m in members], jnp.float32)
               for k in config_lib.LOSS_TERMS},
      noise=jnp.asarray([m.noise for m in members], jnp.float32))


def setup(config, mesh=None):
  """What a training step needs besides data, for a validated config: (the initial stacked
  TrainState, the per-member Hyper, the step's static keyword arguments), placed on `mesh`
  (sharding.py: members over its "members" axis) when given."""
  mems = config_lib.members(config)
  kw = step_kwargs(config, mesh=mesh)
  state, hp = init_state(kw["spec"], mems, kw["opt"]), hyper(mems)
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


def member_step(state, data, hp, *, spec, opt, batch_size, nn_block, reduction="paper",
                dynamics_start=0, dynamics_ramp=0, speed_with_dynamics=False, speed_target=1.0,
                speed_systems="all", nn_trim=0.0, batch_sharding=None):
  """One optimiser step of one member (unbatched). Returns (state, metrics)."""
  k_sample, k_noise = jax.random.split(jax.random.fold_in(state.key, state.step))
  batch = sample_batch(data, k_sample, batch_size, spec.systems, batch_sharding)
  factor = dynamics_factor(state.step, dynamics_start, dynamics_ramp)
  weights = dict(hp.weights, fd=hp.weights["fd"] * factor, pv=hp.weights["pv"] * factor)
  if speed_with_dynamics:  # the speed term shapes F's steps, which only FD ties to the data
    weights["speed"] = hp.weights["speed"] * factor
  loss_fn = functools.partial(losses.l2cds_loss, spec=spec, weights=weights, noise=hp.noise,
                              nn_block=nn_block, reduction=reduction, speed_target=speed_target,
                              speed_systems=speed_systems, nn_trim=nn_trim)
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


# ---------------------------------------------------------------------------------------------
# Data and the run directory


def _fingerprint(data):
  h = hashlib.sha1()
  h.update(np.ascontiguousarray(data.s).tobytes())
  h.update(np.ascontiguousarray(data.s_next).tobytes())
  return h.hexdigest()


@jax.jit
def _params_finite(params):
  """Per member: are all parameters finite? (A step can turn them non-finite after a finite loss.)"""
  leaves = [jnp.all(jnp.isfinite(x.reshape(x.shape[0], -1)), axis=1) for x in jax.tree_util.tree_leaves(params)]
  return jnp.all(jnp.stack(leaves), axis=0)


def split_holdout(data, episodes):
  """(training part, held-out part) of a dataset: its last `episodes` whole episodes are held
  out (whole episodes, so no held-out state has a neighbour in time among the training ones).
  Data with no more than 4x that many episodes are not split (held-out part None)."""
  ids = np.unique(data.episode)
  if episodes <= 0 or len(ids) <= 4 * episodes:
    return data, None
  held = np.isin(data.episode, ids[-episodes:])

  def part(mask):
    return dataset.Dataset(s=data.s[mask], s_next=data.s_next[mask], phase=data.phase[mask],
                           episode=data.episode[mask], state_names=data.state_names, meta=data.meta)
  return part(~held), part(held)


def _holdout_monitor(spec, scalers, held):
  """A function of the stacked params giving, per member, the k-NN accuracy of telling the
  systems apart from the codes of their held-out states (None when any system has none)."""
  if any(h is None for h in held.values()):
    return None
  encode = outliers.member_encoder(spec, {n: scalers[n].scale(held[n].s) for n in spec.systems})

  def monitor(params):
    codes = encode(params)
    codes = [codes[n] for n in spec.systems]
    return [metrics_lib.knn_accuracy([c[i] for c in codes]) for i in range(codes[0].shape[0])]
  return monitor


def _on_chunk(step):
  """Called after every chunk; tests replace it to simulate a killed run."""


def _check_memory(config, spec, n_members, datasets):
  """Refuses a batch size (or a member count) this machine cannot hold, before any work. The
  figure is rough: activations of every network for the batch, kept for the backward pass, and
  the NN search's distance blocks."""
  batch = int(config.train.batch_size)
  widths = sum(spec.hidden) + spec.latent_dim
  per_system = 2 * batch * (max(spec.state_dims) + widths) * 3 * 3  # E on s and s', D, F; fwd + bwd
  nn = min(int(config.loss.nn_block), batch) * batch * 3
  data = sum(2 * d.s.nbytes for d in datasets.values())
  # vmapped members hold their temporaries side by side; mapped ones one member at a time
  at_once = 1 if config.train.members_loop == "map" else n_members
  resources.check(4 * at_once * (len(spec.systems) * per_system + nn) + data,
                  f"training {n_members} member(s) at batch {batch}",
                  "ask for a smaller train.batch_size or fewer members")


def _check_resume(workdir, config, spec, prints, params):
  """The scalers of the run to resume, after checking it is the same run on the same data,
  with an optimiser whose state has the structure of the saved one."""
  stored = config_lib.from_json(json.dumps(rundir.read_json(workdir / "config.json", "the run's config")))
  a, b = dict(stored.to_dict()), dict(config.to_dict())
  a.pop("train"), b.pop("train")
  if json.dumps(a, sort_keys=True, default=list) != json.dumps(b, sort_keys=True, default=list):
    raise UserError(f"{workdir}: config differs from the run's config.json outside train.*; "
                    "resume with the same config")
  saved_spec, _, scalers, saved = rundir.read_model_json(workdir)
  if saved_spec != spec:
    raise UserError(f"{workdir}: model.json describes another model than config.json")
  for name in spec.systems:
    if saved.get("data", {}).get(name) != prints[name]:
      raise UserError(f"{workdir}: dataset for {name!r} differs from the one this run trained on")
  _check_optimiser(workdir, stored, config, params)
  return scalers


def _check_optimiser(workdir, stored, config, params):
  """Names the train.* setting whose change gives the optimiser's state another structure than
  the checkpoint's (restoring would fail on every checkpoint, which is no damage)."""
  def structure(c):
    return jax.tree_util.tree_structure(jax.eval_shape(optimizer(c).init, params))

  if structure(stored) == structure(config):
    return
  for key in sorted(k for k in config.train if stored.train.get(k) != config.train[k]):
    trial = config_lib.from_json(config_lib.to_json(stored))
    trial.train[key] = config.train[key]
    if structure(trial) != structure(stored):
      raise UserError(f"{workdir}: config train.{key}={config.train[key]!r} gives the optimiser "
                      f"another state than the run's ({stored.train[key]!r}), so its checkpoints "
                      f"cannot be resumed with it; resume with train.{key}={stored.train[key]!r}")
  raise UserError(f"{workdir}: this config's optimiser state differs from the run's; resume with "
                  "the run's train.* settings")


def _model_json(spec, mems, scalers, datasets, prints, held):
  return json.dumps({
      "spec": dataclasses.asdict(spec),
      "members": [dataclasses.asdict(m) for m in mems],
      "scalers": {n: scalers[n].to_dict() for n in spec.systems},
      "state_names": {n: list(datasets[n].state_names) for n in spec.systems},
      "data": prints,
      "holdout_states": {n: 0 if held[n] is None else len(held[n]) for n in spec.systems}}, indent=1)


def train(config, workdir, datasets, *, force=False, resume=False, progress=True, devices=None):
  """Trains every member of `config` on `datasets` ({system: Dataset}) into `workdir`.

  Returns the final stacked TrainState. Writes the run directory (rundir.py): config.json,
  model.json, metrics.jsonl and TensorBoard events (one point per chunk of train.log_every
  steps), orbax checkpoints, and when training ends reference.npz (outliers.py). The last
  train.holdout_episodes episodes of each dataset are not trained on: every train.eval_every
  steps the log gets `holdout_knn`, the k-NN accuracy of telling the systems apart from their
  held-out codes (1/len(systems) = fused, 1 = disjoint).
  Every device (`devices`, default all, of every process) trains: members split over them,
  and each member's batch too when devices are left over (sharding.py).
  """
  config_lib.validate(config)
  spec = model_lib.Spec.from_config(config)
  mems = config_lib.members(config)
  _check_memory(config, spec, len(mems), datasets)
  mesh = sharding.mesh_for(len(mems), int(config.train.batch_size), devices)
  if config.train.members_loop == "map" and mesh.devices.size > 1:
    raise UserError(f"config train.members_loop: 'map' runs on one device, this run has "
                    f"{mesh.devices.size}; use 'vmap' (members then split over the devices)")
  writer = sharding.is_writer()  # every process computes; process 0 writes
  workdir, stale = rundir.prepare(workdir, force, resume) if writer else (pathlib.Path(workdir), [])
  # One writer per run directory: a second `train` there is refused, not interleaved.
  with paths.locked(workdir, "l2cds train") if writer else contextlib.nullcontext():
    paths.remove(stale)
    return _train(config, workdir, datasets, spec, mems, mesh, resume, progress)


def _train(config, workdir, datasets, spec, mems, mesh, resume, progress):
  """train(), in a checked run directory that this process holds."""
  writer = sharding.is_writer()
  sharding.barrier("prepare")
  prints = {name: _fingerprint(datasets[name]) for name in spec.systems}
  split = {n: split_holdout(datasets[n], int(config.train.holdout_episodes)) for n in spec.systems}
  held = {n: split[n][1] for n in spec.systems}
  datasets = {n: split[n][0] for n in spec.systems}
  state, hp, kw = setup(config, mesh)
  if resume:  # every check before anything of the run is changed
    member0 = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), state.params)
    scalers = _check_resume(workdir, config, spec, prints, member0)
    restored, done = rundir.restore_intact(workdir, rundir.abstract_of(serialization.to_state_dict(state)))
    if done > config.train.steps:  # config.json would record steps the run went past
      raise UserError(f"{workdir}: the run is at step {done}, past train.steps={config.train.steps}; "
                      f"ask for at least {done} steps")
    state = place_members(serialization.from_state_dict(state, restored), mesh)
    sharding.barrier("restored")
    if writer:
      rundir.set_aside_newer(workdir, done)
      rundir.truncate_metrics(workdir, done)
  else:
    scalers = {n: model_lib.Scaler.fit(datasets[n].s) for n in spec.systems}
    if writer:
      rundir.write_text(workdir / "model.json", _model_json(spec, mems, scalers, datasets, prints, held))
      rundir.write_text(workdir / rundir.METRICS, "")
    done = 0
  if writer:
    rundir.write_text(workdir / "config.json", config_lib.to_json(config, runtime=sharding.describe(mesh)))
  sharding.barrier("written")
  data = scale_data(datasets, scalers, mesh)
  mngr = rundir.checkpointer(workdir)
  try:
    state = _loop(config, workdir, state, data, hp, kw, mems, mngr, done,
                  _holdout_monitor(spec, scalers, held), progress)
  finally:
    mngr.close()
  # The final codes' reference for outlier scores (outliers.py); only a finished run has one
  # that matches its last checkpoint.
  reference = outliers.build(spec, state.params, scalers, datasets, held, int(config.train.steps),
                             [m.name for m in mems])
  if writer:
    outliers.write(workdir, reference)
  return state


def _loop(config, workdir, state, data, hp, kw, mems, mngr, done, monitor, progress):
  """Runs chunks of train.log_every steps to train.steps, logging and checkpointing; returns
  the final state."""
  t = config.train
  chunks = {}
  writer = sharding.is_writer()
  curves = rundir.Curves(workdir) if writer else None
  bar = tqdm(total=int(t.steps), initial=done, disable=not progress, unit="step", dynamic_ncols=True)
  start = time.time()
  last_saved = done or None  # the checkpoint a resume started from
  try:
    while done < t.steps:
      n = min(int(t.log_every) - done % int(t.log_every), int(t.steps) - done)
      if n not in chunks:
        chunks[n] = make_chunk(n, **kw)
      state, metrics = chunks[n](state, data, hp)
      metrics, finite = sharding.to_host((metrics, _params_finite(state.params)))  # one transfer
      done += n
      bad = [m.name for i, m in enumerate(mems) if not (np.isfinite(metrics["loss"][i]) and finite[i])]
      if bad:
        where = (f"step {last_saved} in {workdir / rundir.CHECKPOINT_DIR}" if last_saved is not None
                 else "none saved yet")
        raise UserError(f"loss became non-finite by step {done} (member(s) {', '.join(bad)}); "
                        f"stopped; last good checkpoint: {where}")
      line = {"step": done, "wall_s": round(time.time() - start, 3), "members": {
          m.name: {k: float(v[i]) for k, v in metrics.items()} for i, m in enumerate(mems)}}
      if monitor is not None and (done % int(t.eval_every) == 0 or done == t.steps):
        for m, acc in zip(mems, monitor(state.params)):
          line["members"][m.name]["holdout_knn"] = acc
      if writer:
        rundir.append_metrics(workdir, line)
        curves.write(done, line["members"])
      bar.update(n)
      bar.set_postfix(loss=f"{float(np.mean(metrics['loss'])):.4g}")
      if done % int(t.checkpoint_every) == 0 or done == t.steps:
        rundir.save(mngr, state, done)
        last_saved = done
      _on_chunk(done)
  finally:
    bar.close()
    if curves is not None:
      curves.close()
  return state


# ---------------------------------------------------------------------------------------------
# CLI


def add_cli(subparsers):
  p = subparsers.add_parser(
      "train", help="train L2CDS on datasets of two or more systems",
      description="Train L2CDS. Config values can be overridden with --config.a.b=v, "
                  "e.g. --config.train.steps=300 --config.model.latent_dim=8.")
  p.add_argument("--config", help="config file, or a name in experiments/ (e.g. wedges); "
                 "optional with --resume (the run's config.json is used)")
  p.add_argument("--workdir", required=True, help="run directory (created)")
  cli_args.named_files(p, "--data", "training data of one system; once per system")
  p.add_argument("--force", action="store_true", help="start over in a non-empty workdir")
  p.add_argument("--resume", action="store_true", help="continue from the workdir's last checkpoint")
  p.add_argument("--no-progress", action="store_true", help="no progress bar")
  sharding.add_cli_flags(p)
  p.set_defaults(func=run, accepts_overrides=True)


def run(args, extra):
  if args.force and args.resume:
    raise UserError("--force and --resume exclude each other")
  sharding.initialize_from(args)
  if args.config:
    config = config_lib.load(args.config)
  elif args.resume:
    stored = rundir.read_json(pathlib.Path(args.workdir) / "config.json", "the run's config to resume with")
    config = config_lib.from_json(json.dumps(stored))
  else:
    raise UserError("--config is required (unless --resume)")
  config = config_lib.validate(config_lib.apply_overrides(config, extra))
  files = dataset.parse_named_files(args.data, "--data")
  datasets = dataset.load_named(files, {n: config.state_dims[n] for n in config.systems}, "--data")
  state = train(config, args.workdir, datasets, force=args.force, resume=args.resume,
                progress=not args.no_progress)
  if sharding.is_writer():
    print(f"trained {len(config_lib.members(config))} member(s) to step "
          f"{int(np.asarray(sharding.to_host(state.step))[0])} in {args.workdir}")
  return 0
