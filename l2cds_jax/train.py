"""Training: TrainState, the jitted step, the loop, checkpoints, and runs trained together.

Every run is a *member* of a batch with a leading member axis (a lone run is a batch of one),
so several seeds and loss configurations train in one jitted program: `jax.vmap` over members,
with the loss weights and σ as per-member arrays. Randomness is `fold_in(member_key, step)`, so a
step's batch and noise depend only on the seed and the step number: a resumed run replays the
same steps as an unbroken one, and a member batched with others sees what it sees alone.
"""

import argparse
import dataclasses
import functools
import hashlib
import json
import math
import pathlib
import shutil
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization, struct

from l2cds_jax import config as config_lib
from l2cds_jax import dataset, losses, paths
from l2cds_jax import model as model_lib
from l2cds_jax.errors import UserError

CHECKPOINT_DIR = "checkpoints"
OUR_FILES = ("config.json", "model.json", "metrics.jsonl", CHECKPOINT_DIR)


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


def optimizer(config):
  return optax.radam(config.train.lr)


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


def sample_batch(data, key, batch_size, systems):
  """Each system's batch drawn independently, uniformly with replacement."""
  batch = {}
  for i, name in enumerate(systems):
    s, s_next = data[name]
    idx = jax.random.randint(jax.random.fold_in(key, i), (batch_size,), 0, s.shape[0])
    batch[name] = (s[idx], s_next[idx])
  return batch


def member_step(state, data, hp, *, spec, opt, batch_size, nn_block):
  """One optimiser step of one member (unbatched). Returns (state, metrics)."""
  k_sample, k_noise = jax.random.split(jax.random.fold_in(state.key, state.step))
  batch = sample_batch(data, k_sample, batch_size, spec.systems)
  loss_fn = functools.partial(losses.l2cds_loss, spec=spec, weights=hp.weights,
                              noise=hp.noise, nn_block=nn_block)
  (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, batch, k_noise)
  updates, opt_state = opt.update(grads, state.opt_state, state.params)
  params = optax.apply_updates(state.params, updates)
  return state.replace(step=state.step + 1, params=params, opt_state=opt_state), metrics


def batched_step(state, data, hp, **kw):
  """member_step vmapped over the leading member axis (data shared)."""
  return jax.vmap(functools.partial(member_step, **kw), in_axes=(0, None, 0))(state, data, hp)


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


def parse_named_files(items, flag):
  """["name=file", ...] -> {name: path}; a malformed or repeated name is a UserError."""
  out = {}
  for item in items or []:
    if "=" not in item:
      raise UserError(f"{flag} {item!r}: expected NAME=FILE.npz")
    name, path = item.split("=", 1)
    if name in out:
      raise UserError(f"{flag}: system {name!r} given twice")
    out[name] = pathlib.Path(path)
  return out


def load_datasets(files, systems, state_dims, flag="--data"):
  """Loads one dataset per system, checking names, state sizes and the file's own system."""
  unknown = sorted(set(files) - set(systems))
  if unknown:
    raise UserError(f"{flag}: system {unknown[0]!r} is not in this model's systems ({', '.join(systems)})")
  missing = [s for s in systems if s not in files]
  if missing:
    raise UserError(f"{flag}: no dataset for system(s) {', '.join(missing)}")
  out = {}
  for name in systems:
    data = dataset.load(files[name], expect_dim=int(state_dims[name]))
    declared = data.meta.get("system")
    if declared is not None and declared != name:
      raise UserError(f"{files[name]}: holds system {declared!r}, given as {name!r}")
    if len(data) < 1:
      raise UserError(f"{files[name]}: holds no transitions")
    out[name] = data
  return out


def _fingerprint(data):
  h = hashlib.sha1()
  h.update(np.ascontiguousarray(data.s).tobytes())
  h.update(np.ascontiguousarray(data.s_next).tobytes())
  return h.hexdigest()


def _checkpointer(workdir):
  import orbax.checkpoint as ocp
  return ocp.CheckpointManager(
      (pathlib.Path(workdir) / CHECKPOINT_DIR).absolute(),
      options=ocp.CheckpointManagerOptions(max_to_keep=2, create=True, enable_async_checkpointing=False))


def _save(mngr, state):
  import orbax.checkpoint as ocp
  step = int(np.asarray(state.step)[0])
  mngr.save(step, args=ocp.args.StandardSave(serialization.to_state_dict(state)), force=True)
  mngr.wait_until_finished()


def _restore(mngr, target, step=None):
  import orbax.checkpoint as ocp
  step = mngr.latest_step() if step is None else step
  abstract = jax.tree_util.tree_map(
      lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype), serialization.to_state_dict(target))
  restored = mngr.restore(step, args=ocp.args.StandardRestore(abstract))
  return serialization.from_state_dict(target, restored)


def _write_text(path, text):
  with paths.atomic_path(path, force=True) as tmp:
    tmp.write_text(text)


def _prepare_workdir(workdir, force, resume):
  workdir = pathlib.Path(workdir)
  if resume:
    if not (workdir / "model.json").is_file() or not (workdir / CHECKPOINT_DIR).is_dir():
      raise UserError(f"{workdir}: no run to resume (needs model.json and {CHECKPOINT_DIR}/)")
    return workdir
  if workdir.exists() and not workdir.is_dir():
    raise UserError(f"{workdir}: exists and is not a directory")
  if workdir.is_dir() and any(workdir.iterdir()):
    if not force:
      raise UserError(f"{workdir}: not empty; pass --force to start over or --resume to continue")
    for name in OUR_FILES:  # only what a run writes; anything else the user put there stays
      p = workdir / name
      if p.is_dir():
        shutil.rmtree(p)
      elif p.exists():
        p.unlink()
  workdir.mkdir(parents=True, exist_ok=True)
  return workdir


@jax.jit
def _params_finite(params):
  """Per member: are all parameters finite? (A step can turn them non-finite after a finite loss.)"""
  leaves = [jnp.all(jnp.isfinite(x.reshape(x.shape[0], -1)), axis=1) for x in jax.tree_util.tree_leaves(params)]
  return jnp.all(jnp.stack(leaves), axis=0)


def _on_chunk(step):
  """Called after every chunk; tests replace it to simulate a killed run."""


def train(config, workdir, datasets, *, force=False, resume=False, progress=True):
  """Trains every member of `config` on `datasets` ({system: Dataset}) into `workdir`.

  Returns the final stacked TrainState. Writes config.json, model.json (spec, scalers,
  members, data fingerprints), metrics.jsonl (one line per chunk) and orbax checkpoints.
  """
  config_lib.validate(config)
  workdir = _prepare_workdir(workdir, force, resume)
  spec = model_lib.Spec.from_config(config)
  mems = config_lib.members(config)
  prints = {name: _fingerprint(datasets[name]) for name in spec.systems}

  if resume:
    saved = json.loads((workdir / "model.json").read_text())
    stored = config_lib.from_json((workdir / "config.json").read_text())
    a, b = dict(stored.to_dict()), dict(config.to_dict())
    a.pop("train"), b.pop("train")
    if json.dumps(a, sort_keys=True, default=list) != json.dumps(b, sort_keys=True, default=list):
      raise UserError(f"{workdir}: config differs from the run's config.json outside train.*; "
                      "resume with the same config")
    for name in spec.systems:
      if saved["data"][name] != prints[name]:
        raise UserError(f"{workdir}: dataset for {name!r} differs from the one this run trained on")
    scalers = {n: model_lib.Scaler.from_dict(saved["scalers"][n]) for n in spec.systems}
  else:
    scalers = {n: model_lib.Scaler.fit(datasets[n].s) for n in spec.systems}
    _write_text(workdir / "model.json", json.dumps({
        "spec": dataclasses.asdict(spec),
        "members": [dataclasses.asdict(m) for m in mems],
        "scalers": {n: scalers[n].to_dict() for n in spec.systems},
        "state_names": {n: list(datasets[n].state_names) for n in spec.systems},
        "data": prints}, indent=1))
  _write_text(workdir / "config.json", config_lib.to_json(config))

  data = {n: (jnp.asarray(scalers[n].scale(datasets[n].s)), jnp.asarray(scalers[n].scale(datasets[n].s_next)))
          for n in spec.systems}
  opt = optimizer(config)
  hp = hyper(mems)
  state = init_state(spec, mems, opt)
  mngr = _checkpointer(workdir)
  metrics_path = workdir / "metrics.jsonl"
  if resume:
    if mngr.latest_step() is None:
      raise UserError(f"{workdir}: no checkpoint to resume from")
    state = _restore(mngr, state)
    done = int(np.asarray(state.step)[0])
    # Drop metric lines past the checkpoint, so the file ends as an unbroken run's does.
    if metrics_path.exists():
      kept = [l for l in metrics_path.read_text().splitlines() if l and json.loads(l)["step"] <= done]
      _write_text(metrics_path, "".join(l + "\n" for l in kept))
  else:
    done = 0
    metrics_path.write_text("")

  t = config.train
  kw = dict(spec=spec, opt=opt, batch_size=int(t.batch_size), nn_block=int(config.loss.nn_block))
  chunks = {}
  from tqdm import tqdm
  bar = tqdm(total=int(t.steps), initial=done, disable=not progress, unit="step", dynamic_ncols=True)
  start = time.time()
  last_saved = mngr.latest_step()
  try:
    while done < t.steps:
      n = min(int(t.log_every) - done % int(t.log_every), int(t.steps) - done)
      if n not in chunks:
        chunks[n] = make_chunk(n, **kw)
      state, metrics = chunks[n](state, data, hp)
      metrics = jax.device_get(metrics)
      done += n
      finite = np.asarray(_params_finite(state.params))
      bad = [m.name for i, m in enumerate(mems) if not (np.isfinite(metrics["loss"][i]) and finite[i])]
      if bad:
        where = f"step {last_saved} in {workdir / CHECKPOINT_DIR}" if last_saved is not None else "none saved yet"
        raise UserError(f"loss became non-finite by step {done} (member(s) {', '.join(bad)}); "
                        f"stopped; last good checkpoint: {where}")
      line = {"step": done, "wall_s": round(time.time() - start, 3), "members": {
          m.name: {k: float(v[i]) for k, v in metrics.items()} for i, m in enumerate(mems)}}
      with open(metrics_path, "a") as f:
        f.write(json.dumps(line) + "\n")
      bar.update(n)
      bar.set_postfix(loss=f"{float(np.mean(metrics['loss'])):.4g}")
      if done % int(t.checkpoint_every) == 0 or done == t.steps:
        _save(mngr, state)
        last_saved = done
      _on_chunk(done)
  finally:
    bar.close()
    mngr.close()
  return state


# ---------------------------------------------------------------------------------------------
# Reading a trained run back


@dataclasses.dataclass(frozen=True)
class Run:
  spec: model_lib.Spec
  scalers: dict
  members: list
  params: dict          # stacked over members
  step: int
  state_names: dict


def load_run(workdir) -> Run:
  """The spec, scalers and latest parameters of a trained run in `workdir`."""
  workdir = pathlib.Path(workdir)
  if not (workdir / "model.json").is_file():
    raise UserError(f"{workdir}: no trained run here (model.json missing)")
  saved = json.loads((workdir / "model.json").read_text())
  sd = saved["spec"]
  spec = model_lib.Spec(**{**sd, "systems": tuple(sd["systems"]), "state_dims": tuple(sd["state_dims"]),
                           "hidden": tuple(sd["hidden"])})
  mems = [config_lib.Member(**m) for m in saved["members"]]
  mngr = _checkpointer(workdir)
  try:
    if mngr.latest_step() is None:
      raise UserError(f"{workdir}: no checkpoint yet")
    target_params = jax.tree_util.tree_map(
        lambda *xs: np.stack(xs), *[model_lib.init(spec, jax.random.PRNGKey(0)) for _ in mems])
    import orbax.checkpoint as ocp
    restored = mngr.restore(mngr.latest_step(), args=ocp.args.StandardRestore())
    params = serialization.from_state_dict(target_params, restored["params"])
    step = int(np.asarray(restored["step"])[0])
  finally:
    mngr.close()
  return Run(spec=spec, scalers={n: model_lib.Scaler.from_dict(saved["scalers"][n]) for n in spec.systems},
             members=mems, params=jax.tree_util.tree_map(jnp.asarray, params), step=step,
             state_names=saved.get("state_names", {}))


def member_params(run, index):
  return jax.tree_util.tree_map(lambda x: x[index], run.params)


def member_index(run, name):
  """Index of the member called `name` (None: the first)."""
  if name is None:
    return 0
  names = [m.name for m in run.members]
  if name not in names:
    raise UserError(f"--member {name!r}: not in this run (members: {', '.join(names)})")
  return names.index(name)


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
  p.add_argument("--data", action="append", metavar="NAME=FILE.npz", default=[],
                 help="training data of one system; once per system")
  p.add_argument("--force", action="store_true", help="start over in a non-empty workdir")
  p.add_argument("--resume", action="store_true", help="continue from the workdir's last checkpoint")
  p.add_argument("--no-progress", action="store_true", help="no progress bar")
  p.set_defaults(func=run, accepts_overrides=True)


def run(args, extra):
  if args.force and args.resume:
    raise UserError("--force and --resume exclude each other")
  if args.config:
    config = config_lib.load(args.config)
  elif args.resume:
    cfg_path = pathlib.Path(args.workdir) / "config.json"
    if not cfg_path.is_file():
      raise UserError(f"{args.workdir}: no config.json to resume with")
    config = config_lib.from_json(cfg_path.read_text())
  else:
    raise UserError("--config is required (unless --resume)")
  config = config_lib.validate(config_lib.apply_overrides(config, extra))
  files = parse_named_files(args.data, "--data")
  datasets = load_datasets(files, tuple(config.systems), config.state_dims)
  state = train(config, args.workdir, datasets, force=args.force, resume=args.resume,
                progress=not args.no_progress)
  print(f"trained {len(config_lib.members(config))} member(s) to step "
        f"{int(np.asarray(state.step)[0])} in {args.workdir}")
  return 0
