"""`l2cds pipeline`: one experiment end to end, every stage reused when already done (pipeline/stages.py)."""

from l2cds_jax.errors import UserError
from l2cds_jax.config import schema
from l2cds_jax.config import loader as config_lib
from l2cds_jax.cli import args as args_lib


def add_cli(subparsers):
  p = subparsers.add_parser(
      "pipeline", help="run an experiment end to end: collect, train, evaluate, export, analyses, figures",
      description="One experiment end to end (a config in experiments/): collect -> train -> evaluate -> "
                  "export -> analyses -> figures, into --workdir; a stage already done there is reused.",
      epilog="Config values can be overridden with --config.a.b=v (as with `l2cds train`), e.g. "
             "--config.loss.weights.match=0.0; such a run is not published.")
  p.add_argument("experiment", help=", ".join(config_lib.experiment_names()))
  p.add_argument("--workdir", required=True)
  p.add_argument("--scale", choices=schema.SCALES, default="cpu",
                 help="cpu: sized for a 2-core CPU (default); full: the paper's scale (hours "
                      "on a CPU); smoke: a few steps of every stage, to test the pipeline")
  p.add_argument("--force", action="store_true",
                 help="start the workdir over (removes only what the pipeline wrote there)")
  p.add_argument("--policy", action="append", default=[], metavar="SYSTEM=DIR",
                 help="collect SYSTEM with the policy in DIR (default: the shipped one)")
  p.add_argument("--publish", action="store_true",
                 help="when the run is done, copy its small results into experiments/results/ "
                      "(the make targets do; not a smoke run)")
  p.add_argument("--seeds", type=args_lib.at_least(1, ""), metavar="N",
                 help="train N seeds of the experiment's runs together (members s0 ... or "
                      "GROUP/s0 ...), each scored on its own; published to experiments/results/"
                      "NAME_seedsN/, without shipping a model")
  args_lib.several_processes(p)
  # Ctrl-C or SIGTERM: what is finished stays, temporaries go.
  p.set_defaults(func=run, accepts_overrides=True, interrupted="interrupted; run it again to continue")


def run(args, extra):
  from l2cds_jax.data import dataset  # JAX: after the parse
  from l2cds_jax.pipeline import stages

  unknown = [arg for arg in extra if not arg.startswith("--config.")]
  if unknown:
    raise UserError(f"unrecognized arguments: {' '.join(unknown)} (overrides look like --config.train.steps=300)")
  args_lib.join_processes(args)
  policies = {system: str(path)
              for system, path in dataset.parse_named_files(args.policy, "--policy").items()}
  if args.publish and args.scale == "smoke":
    raise UserError("--publish: a smoke run is a test of the pipeline, not a result to publish")
  stages.run_experiment(args.experiment, args.workdir, scale=args.scale, force=args.force,
                          policies=policies, publish_results=args.publish, overrides=extra,
                          seeds=args.seeds)
  return 0
