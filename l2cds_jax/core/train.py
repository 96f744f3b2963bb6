"""Training runs: the loop over chunks of the jitted step (train_step.py), the run directory it
writes and resumes (rundir.py: config, model.json, metrics, checkpoints, outlier reference).
The `l2cds train` command is cli/train.py.
"""

import contextlib
import dataclasses
import json
import pathlib
import sys
import time
import types

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization
from tqdm import tqdm

from l2cds_jax import errors
from l2cds_jax.errors import UserError
from l2cds_jax.io import tensorboard, writing
from l2cds_jax.runtime import memory, hosts, sharding
from l2cds_jax.data import dataset
from l2cds_jax.config import schema
from l2cds_jax.config import loader as config_lib
from l2cds_jax.core import holdout, outliers, checkpoint, restarts, rundir, train_step
from l2cds_jax.core import metrics as metrics_lib
from l2cds_jax.core import model as model_lib


# ---------------------------------------------------------------------------------------------
# Data and the run directory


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


def _on_chunk(step):
  """Called after every chunk; tests replace it to simulate a killed run."""


def _parameter_count(spec):
  """The parameters of one member, from the shapes model.init would give (nothing allocated)."""
  shapes = jax.eval_shape(lambda key: model_lib.init(spec, key), jax.random.PRNGKey(0))
  return sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(shapes))


def _check_memory(config, spec, n_members, datasets):
  """Refuses a batch size, a model size or a member count this machine cannot hold, before any
  work. The figure is rough: every member's parameters four times over (themselves, their
  gradients and Adam's two moments) and once more in the checkpoint being written, the
  activations of every network for the batch, kept for the backward pass, and the NN search's
  distance blocks."""
  batch = int(config.train.batch_size)
  params = 5 * n_members * _parameter_count(spec)
  widths = sum(spec.hidden) + spec.latent_dim
  per_system = 2 * batch * (max(spec.state_dims) + widths) * 3 * 3  # E on s and s', D, F; fwd + bwd
  nn = min(int(config.loss.nn_block), batch) * batch * 3
  data = sum(2 * d.s.nbytes for d in datasets.values())
  # vmapped members hold their temporaries side by side; mapped ones one member at a time
  at_once = 1 if config.train.members_loop == "map" else n_members
  memory.check(4 * (at_once * (len(spec.systems) * per_system + nn) + params) + data,
                  f"training {n_members} member(s) at batch {batch}",
                  "ask for a smaller train.batch_size or fewer members")


def _check_resume(workdir, config, spec, prints, names, params, from_checkpoint):
  """The scalers of the run to resume, after checking it is the same run on the same data (what
  config.json and model.json record of it), with an optimiser whose state has the structure of
  the saved one. A run stopped before its first checkpoint (`from_checkpoint` False) may lack
  model.json: it starts over from step 0 (None: its scalers are fitted again)."""
  stored = None
  if (workdir / "config.json").is_file() or from_checkpoint:
    stored = schema.from_json(json.dumps(rundir.read_json(workdir / "config.json", "the run's config")))
    outside_train = lambda c: schema.to_json(dataclasses.replace(c, train=schema.TrainConfig()))
    if outside_train(stored) != outside_train(config):
      raise UserError(f"{workdir}: config differs from the run's config.json outside train.*; "
                      "resume with the same config")
  if not (workdir / "model.json").is_file() and not from_checkpoint:
    return None
  saved_spec, _, scalers, saved = rundir.read_model_json(workdir)
  if saved_spec != spec:
    raise UserError(f"{workdir}: model.json describes another model than config.json")
  for name in spec.systems:
    if saved.get("data", {}).get(name) != prints[name]:
      raise UserError(f"{workdir}: dataset for {name!r} differs from the one this run trained on")
    if tuple(saved.get("state_names", {}).get(name, names[name])) != tuple(names[name]):
      raise UserError(f"{workdir}: the {name} data name their columns ({', '.join(names[name])}), "
                      f"the run's ({', '.join(saved['state_names'][name])})")
  if from_checkpoint:
    _check_optimiser(workdir, stored, config, params)
  return scalers


def _check_optimiser(workdir, stored, config, params):
  """Names the train.* setting whose change gives the optimiser's state another structure than
  the checkpoint's (restoring would fail on every checkpoint, which is no damage)."""
  def structure(c):
    return jax.tree_util.tree_structure(jax.eval_shape(train_step.optimizer(c).init, params))

  if structure(stored) == structure(config):
    return
  changed = [f.name for f in dataclasses.fields(config.train)
             if getattr(stored.train, f.name) != getattr(config.train, f.name)]
  for key in sorted(changed):
    new, old = getattr(config.train, key), getattr(stored.train, key)
    # Only the optimiser is built from the trial, so its train section goes unchecked: a change
    # of one key alone may break a rule between keys (train.log_every's multiples).
    trial = types.SimpleNamespace(train=types.SimpleNamespace(**{**schema.to_dict(stored.train), key: new}))
    if structure(trial) != structure(stored):
      raise UserError(f"{workdir}: config train.{key}={new!r} gives the optimiser another state than "
                      f"the run's ({old!r}), so its checkpoints cannot be resumed with it; resume "
                      f"with train.{key}={old!r}")
  raise UserError(f"{workdir}: this config's optimiser state differs from the run's; resume with "
                  "the run's train.* settings")


def train(config, workdir, datasets, *, force=False, resume=False, progress=True, devices=None):
  """Trains every member of `config` on `datasets` ({system: Dataset}) into `workdir`.

  Returns the final stacked TrainState. Writes the run directory (rundir.py): config.json,
  model.json, metrics.jsonl and TensorBoard events (one point per chunk of train.log_every
  steps), orbax checkpoints, and when training ends reference.npz (outliers.py). The last
  train.holdout_episodes episodes of each dataset are not trained on: every train.eval_every
  steps the log gets their label-free figures (holdout.py): `holdout_knn`, the k-NN accuracy of
  telling the systems apart from their codes (1/len(systems) = fused, 1 = disjoint), and per
  cross path `holdout_ratio/a>b` (MSNN over the floor) and `holdout_agreement/a>b`.
  Every device (`devices`, default all, of every process) trains: members split over them,
  and each member's batch too when devices are left over (sharding.py).
  """
  config = config_lib.validate(config)
  spec = model_lib.Spec.from_config(config)
  mems = config.runs
  _check_memory(config, spec, len(mems) * int(config.train.candidates), datasets)
  mesh = sharding.mesh_for(len(mems), int(config.train.batch_size), devices)
  candidates_mesh = sharding.mesh_for(len(mems) * int(config.train.candidates), int(config.train.batch_size), devices)
  if config.train.members_loop == "map" and mesh.devices.size > 1:
    raise UserError(f"config train.members_loop: 'map' runs on one device, this run has "
                    f"{mesh.devices.size}; use 'vmap' (members then split over the devices)")
  writer = hosts.is_writer()  # every process computes; process 0 writes
  workdir, stale = rundir.prepare(workdir, force, resume) if writer else (pathlib.Path(workdir), [])
  try:
    # One writer per run directory: a second `train` there is refused, not interleaved.
    with writing.locked(workdir, "l2cds train") if writer else contextlib.nullcontext():
      writing.remove(stale)
      # A signal stops the run between chunks (errors.deferred_signals), never inside a library's
      # threads (orbax's), where raising could leave one that never ends; a long chunk is left
      # running after errors.GRACE_S (errors.interruptible).
      with errors.deferred_signals():
        return _train(config, workdir, datasets, spec, mems, (mesh, candidates_mesh), resume, progress)
  except writing.WriteError as e:  # a full disk: what was written stays, the run can go on
    if (pathlib.Path(workdir) / "config.json").is_file():
      raise UserError(f"{e}; once there is room, --resume continues the run") from None
    raise


def initial_tempo(config, datasets):
  """{system: log τ} where model.tempo's rates start: None (every τ 1) unless model.tempo_init
  is 'data', then log(T_1 / T_k) of the cycles measured in each system's training states
  (metrics.cycle_period), so the learnt ratios start at the data's."""
  if config.model.tempo_init != "data":
    return None
  periods = {}
  for name, d in datasets.items():
    periods[name] = metrics_lib.cycle_period(d.s, d.episode)
    if periods[name] is None:
      raise UserError(f"config model.tempo_init 'data': the {name} training states repeat no cycle "
                      "that their autocorrelation shows; use tempo_init 'equal'")
  first = periods[config.systems[0]]
  return {name: float(np.log(first / p)) for name, p in periods.items()}


def _restored(config, workdir, state, mesh, writer):
  """(state, step) of the newest intact checkpoint of the run to resume, placed on `mesh`; the
  writer sets newer damaged ones aside, cuts the log back to that step and writes config.json."""
  restored, done = checkpoint.restore_intact(workdir, checkpoint.abstract_of(serialization.to_state_dict(state)))
  if done > config.train.steps:  # config.json would record steps the run went past
    raise UserError(f"{workdir}: the run is at step {done}, past train.steps={config.train.steps}; "
                    f"ask for at least {done} steps")
  state = train_step.place_members(serialization.from_state_dict(state, restored), mesh)
  hosts.barrier("restored")
  if writer:
    checkpoint.set_aside_newer(workdir, done)
    rundir.truncate_metrics(workdir, done)
    writing.write_text(workdir / "config.json", schema.to_json(config, runtime=sharding.describe(mesh)))
  return state, done


def _train(config, workdir, datasets, spec, mems, meshes, resume, progress):
  """train(), in a checked run directory that this process holds. meshes: (the members', the
  restarts' candidates')."""
  mesh, candidates_mesh = meshes
  writer = hosts.is_writer()
  hosts.barrier("prepare")
  prints = {name: dataset.fingerprint(datasets[name]) for name in spec.systems}
  split = {n: split_holdout(datasets[n], int(config.train.holdout_episodes)) for n in spec.systems}
  held = {n: split[n][1] for n in spec.systems}
  datasets = {n: split[n][0] for n in spec.systems}
  # A run stopped before its first checkpoint resumes from step 0, as it began.
  from_checkpoint = resume and bool(checkpoint.checkpoint_steps(workdir))
  log_tempo = None if from_checkpoint else initial_tempo(config, datasets)
  state, hp, kw = train_step.setup(config, mesh, log_tempo)
  scalers = None
  if resume:  # every check before anything of the run is changed
    member0 = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), state.params)
    names = {n: datasets[n].state_names for n in spec.systems}
    scalers = _check_resume(workdir, config, spec, prints, names, member0, from_checkpoint)
  if from_checkpoint:
    state, done = _restored(config, workdir, state, mesh, writer)
  else:
    if resume and writer and not checkpoint.checkpoint_steps(workdir / restarts.DIR):
      sys.stderr.write(f"{workdir}: no checkpoint yet; the run starts over from step 0\n")
    scalers = scalers or {n: model_lib.Scaler.fit(datasets[n].s) for n in spec.systems}
    if writer:  # config.json first: it is what --resume needs to know the run
      writing.write_text(workdir / "config.json", schema.to_json(config, runtime=sharding.describe(mesh)))
      rundir.write_model_json(workdir, spec, mems, scalers, {n: datasets[n].state_names for n in spec.systems},
                              prints, {n: 0 if held[n] is None else len(held[n]) for n in spec.systems})
      writing.write_text(workdir / rundir.METRICS, "")
    done = 0
  hosts.barrier("written")
  data = train_step.scale_data(datasets, scalers, mesh)
  t = config.train
  monitor = holdout.monitor(spec, scalers, held, datasets)
  mngr = checkpoint.checkpointer(workdir)
  log = None
  try:
    if int(t.candidates) > 1 and not from_checkpoint:
      if monitor is None:
        raise UserError(f"config train.candidates {t.candidates}: the candidates are compared on "
                        "held-out episodes, and a system's data are too few to hold out "
                        f"train.holdout_episodes={t.holdout_episodes} of them")
      kept = _train_candidates(config, workdir, data, mems, monitor, candidates_mesh, log_tempo, progress)
      state = train_step.place_members(kept, mesh)
      done = int(t.choose_at)
      checkpoint.save(mngr, state, done)
    checkpoints = Checkpoints(mngr, int(t.checkpoint_every), int(t.steps), last_saved=done or None)
    log = MetricsLog(workdir, mems, monitor, int(t.eval_every), int(t.steps), writer)
    callbacks = (FiniteCheck(mems, workdir, checkpoints), log, checkpoints,
                 lambda step, *_: _on_chunk(step))
    errors.raise_if_signalled()  # one that came while the run was set up
    state = loop(state, data, hp, kw, steps=int(t.steps), log_every=int(t.log_every), done=done,
                 callbacks=callbacks, progress=progress)
  finally:
    if log is not None:
      log.close()
    mngr.close()
  # The final codes' reference for outlier scores (outliers.py); only a finished run has one
  # that matches its last checkpoint.
  reference = outliers.build(spec, state.params, scalers, datasets, held, int(config.train.steps),
                             [m.name for m in mems], config.loss)
  if writer:
    outliers.write(workdir, reference)
  return state


def _train_candidates(config, workdir, data, mems, monitor, mesh, log_tempo, progress):
  """Restarts (restarts.py): trains every member's train.candidates candidates to
  train.choose_at in workdir/candidates (resuming its checkpoint when there is one), chooses by
  `monitor`'s held-out figures, writes choice.json and the kept candidates' log as the run's
  own metrics.jsonl; returns the kept candidates' state (stacked in the members' order, on the
  host)."""
  t, writer = config.train, hosts.is_writer()
  k, at = int(t.candidates), int(t.choose_at)
  cands = restarts.candidates(mems, k)
  root = workdir / restarts.DIR
  state, hp, kw = train_step.setup(config, mesh, log_tempo, members=cands)
  listed = [{"name": m.name, "seed": int(m.seed)} for m in cands]
  done = 0
  if checkpoint.checkpoint_steps(root):
    stored = json.loads((root / restarts.MEMBERS).read_text()) if (root / restarts.MEMBERS).is_file() else None
    if stored != listed:
      raise UserError(f"{root}: its candidates ({', '.join(c['name'] for c in stored or [])}) are not "
                      f"this config's ({', '.join(c['name'] for c in listed)}); resume with the "
                      "run's train.candidates, or train again with --force")
    restored, done = checkpoint.restore_intact(root, checkpoint.abstract_of(serialization.to_state_dict(state)))
    state = train_step.place_members(serialization.from_state_dict(state, restored), mesh)
    if writer:
      checkpoint.set_aside_newer(root, done)
      rundir.truncate_metrics(root, done)
    sys.stderr.write(f"{workdir}: resuming the restarts' {len(cands)} candidates at step {done}\n")
  elif writer:
    root.mkdir(exist_ok=True)
    writing.write_text(root / restarts.MEMBERS, json.dumps(listed, indent=1))
    writing.write_text(root / rundir.METRICS, "")
  hosts.barrier("candidates")
  mngr = checkpoint.checkpointer(root)
  log = None
  try:
    checkpoints = Checkpoints(mngr, int(t.checkpoint_every), at, last_saved=done or None)
    # No FiniteCheck: a candidate that diverges ranks last (restarts.rank) instead of stopping the run.
    log = MetricsLog(root, cands, monitor, int(t.eval_every), at, writer)
    state = loop(state, data, hp, kw, steps=at, log_every=int(t.log_every), done=done,
                 callbacks=(log, checkpoints, lambda step, *_: _on_chunk(step)), progress=progress)
  finally:
    if log is not None:
      log.close()
    mngr.close()
  kept, record = restarts.choose(mems, k, monitor(state.params), at)
  if writer:
    lines = restarts.kept_lines(rundir.read_metrics(root), mems, k, kept)
    writing.write_text(workdir / rundir.METRICS, "".join(json.dumps(l) + "\n" for l in lines))
    restarts.write_choice(workdir, record)
    for line in restarts.describe(record):
      sys.stderr.write(f"restarts: {line}\n")
  return restarts.select(sharding.to_host(state), kept)


def loop(state, data, hp, kw, *, steps, log_every, done=0, callbacks=(), progress=True):
  """Runs the jitted step (train_step.make_chunk) in chunks of `log_every` steps from step
  `done` to `steps`, and after each chunk every callback(done, state, metrics) in turn, with the
  chunk's per-member mean metrics on the host; returns the final state. IO lives in the
  callbacks (a callback that raises stops the run)."""
  chunks = {}
  bar = tqdm(total=int(steps), initial=done, disable=not progress, unit="step", dynamic_ncols=True)
  try:
    while done < steps:
      n = min(log_every - done % log_every, steps - done)
      if n not in chunks:
        chunks[n] = train_step.make_chunk(n, **kw)
      # On a worker thread, so that a signal is seen while a long chunk runs (errors.interruptible).
      state, metrics = errors.interruptible(_run_chunk, chunks[n], state, data, hp)
      done += n
      for callback in callbacks:
        callback(done, state, metrics)
      errors.raise_if_signalled()  # a deferred SIGTERM / Ctrl-C stops here, after a whole chunk
      bar.update(n)
      bar.set_postfix(loss=f"{float(np.mean(metrics['loss'])):.4g}")
  finally:
    bar.close()
  return state


def _run_chunk(chunk, state, data, hp):
  state, metrics = chunk(state, data, hp)
  return state, sharding.to_host(metrics)


class Checkpoints:
  """Callback: an orbax checkpoint every `every` steps and at the last one."""

  def __init__(self, mngr, every, steps, last_saved=None):
    self.mngr, self.every, self.steps = mngr, every, steps
    self.last_saved = last_saved  # the step of the newest checkpoint (a resume's start)

  def __call__(self, done, state, metrics):
    if done % self.every == 0 or done == self.steps:
      checkpoint.save(self.mngr, state, done)
      self.last_saved = done


class FiniteCheck:
  """Callback: stops the run with a UserError when a member's loss or parameters turned
  non-finite, naming the members and the last good checkpoint."""

  def __init__(self, mems, workdir, checkpoints):
    self.mems, self.workdir, self.checkpoints = mems, workdir, checkpoints

  def __call__(self, done, state, metrics):
    finite = sharding.to_host(_params_finite(state.params))
    bad = [m.name for i, m in enumerate(self.mems) if not (np.isfinite(metrics["loss"][i]) and finite[i])]
    if bad:
      last = self.checkpoints.last_saved
      where = f"step {last} in {self.workdir / rundir.CHECKPOINT_DIR}" if last is not None else "none saved yet"
      raise UserError(f"loss became non-finite by step {done} (member(s) {', '.join(bad)}); "
                      f"stopped; last good checkpoint: {where}")


class MetricsLog:
  """Callback: a line of metrics.jsonl and a TensorBoard point per chunk (this process writes
  when `writer`), with the held-out figures (`monitor`: holdout.monitor) every `eval_every`
  steps and at the last one. close() when done."""

  def __init__(self, workdir, mems, monitor, eval_every, steps, writer):
    self.workdir, self.mems, self.monitor = workdir, mems, monitor
    self.eval_every, self.steps, self.writer = eval_every, steps, writer
    self.curves = tensorboard.Curves(workdir) if writer else None
    self.start = time.time()

  def __call__(self, done, state, metrics):
    line = {"step": done, "wall_s": round(time.time() - self.start, 3), "members": {
        m.name: {k: float(v[i]) for k, v in metrics.items()} for i, m in enumerate(self.mems)}}
    if self.monitor is not None and (done % self.eval_every == 0 or done == self.steps):
      for m, figures in zip(self.mems, self.monitor(state.params)):
        line["members"][m.name].update({f"holdout_{k}": v for k, v in figures.items()})
    if self.writer:
      rundir.append_metrics(self.workdir, line)
      self.curves.write(done, line["members"])

  def close(self):
    if self.curves is not None:
      self.curves.close()
