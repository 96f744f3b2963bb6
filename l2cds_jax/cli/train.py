"""`l2cds train`: train L2CDS on datasets of two or more systems (train.py)."""

import json
import pathlib

from l2cds_jax.errors import UserError
from l2cds_jax.cli import args as args_lib


def add_cli(subparsers):
  p = subparsers.add_parser(
      "train", help="train L2CDS on datasets of two or more systems",
      description="Train L2CDS. Config values can be overridden with --config.a.b=v, "
                  "e.g. --config.train.steps=300 --config.model.latent_dim=8.")
  p.add_argument("--config", help="config file, or a name in experiments/ (e.g. wedges); "
                 "optional with --resume (the run's config.json is used)")
  p.add_argument("--workdir", required=True, help="run directory (created)")
  args_lib.named_files(p, "--data", "training data of one system; once per system")
  p.add_argument("--force", action="store_true", help="start over in a non-empty workdir")
  p.add_argument("--resume", action="store_true", help="continue from the workdir's last checkpoint")
  args_lib.progress(p)
  args_lib.several_processes(p)
  p.set_defaults(func=run, accepts_overrides=True)


def run(args, extra):
  import numpy as np

  from l2cds_jax.config import loader as config_lib  # JAX and Flax: after the parse
  from l2cds_jax.data import dataset
  from l2cds_jax.core import rundir
  from l2cds_jax.config import schema
  from l2cds_jax.runtime import hosts, sharding
  from l2cds_jax.core import train as train_lib

  if args.force and args.resume:
    raise UserError("--force and --resume exclude each other")
  args_lib.join_processes(args)
  if args.config:
    config = config_lib.from_file(args.config)
  elif args.resume:
    stored = rundir.read_json(pathlib.Path(args.workdir) / "config.json", "the run's config to resume with; or give --config")
    config = config_lib.to_configdict(schema.from_json(json.dumps(stored)))
  else:
    raise UserError("--config is required (unless --resume)")
  config = config_lib.validate(config_lib.apply_overrides(config, extra))
  files = dataset.parse_named_files(args.data, "--data")
  # Resumed, the data must name their columns as the run's do (model.json).
  names = rundir.state_names(args.workdir) if args.resume else None
  datasets = dataset.load_named(files, {n: config.state_dims[n] for n in config.systems}, "--data", names=names)
  state = train_lib.train(config, args.workdir, datasets, force=args.force, resume=args.resume,
                progress=args_lib.show_progress(args))
  step = int(np.asarray(sharding.to_host(state.step))[0])  # a collective: every process gathers
  if hosts.is_writer():
    print(f"trained {len(config.runs)} member(s) to step {step} in {args.workdir}")
  return 0
