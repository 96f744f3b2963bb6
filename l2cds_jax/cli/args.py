"""The arguments that several `l2cds` verbs share, written once: the parser of a verb that
reads a trained run, the file it writes, the member of a batched run, files of named systems."""

import argparse
import pathlib

from l2cds_jax import rundir, sharding
from l2cds_jax.errors import UserError


def flag(field):
  """The command-line flag of a library field ("noise_shape" -> "--noise-shape")."""
  return "--" + field.replace("_", "-")


def run_reader(subparsers, name, help, description):
  """The parser of a verb that reads a trained run (`--workdir`)."""
  p = subparsers.add_parser(name, help=help, description=description)
  p.add_argument("--workdir", required=True, help="a trained run directory")
  return p


def named_files(p, flag, help):
  """`flag NAME=FILE.npz`, once per system (dataset.parse_named_files reads them)."""
  p.add_argument(flag, action="append", default=[], metavar="NAME=FILE.npz", help=help)


def member(p):
  p.add_argument("--member", help="which member of a batched run (default: the first)")


def output(p, suffix, help):
  """`--out FILE<suffix>` and `--force` to overwrite it; `open_run` checks the suffix."""
  p.add_argument("--out", required=True, metavar=f"FILE{suffix}", help=help)
  p.add_argument("--force", action="store_true", help="overwrite --out")


def at_least(low, why=""):
  """An argparse type: an integer >= `low` (a usage error, one line, otherwise)."""
  def parse(text):
    try:
      value = int(text)
    except ValueError:
      raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < low:
      raise argparse.ArgumentTypeError(f"must be >= {low}{why}, got {value}")
    return value
  return parse


def open_run(args, suffix):
  """The trained run of `--workdir`, once `--out` is checked to end in `suffix`."""
  if not str(args.out).endswith(suffix):
    raise UserError(f"--out {args.out}: must end in {suffix}")
  run = rundir.load_run(args.workdir)
  out, workdir = pathlib.Path(args.out).resolve(), pathlib.Path(args.workdir).resolve()
  if out.exists() and workdir in out.parents and rundir.is_ours(workdir / out.relative_to(workdir).parts[0]):
    raise UserError(f"--out {args.out}: is a file of the run it reads (--workdir {args.workdir}); "
                    "write it elsewhere (--force does not overwrite a run's own files)")
  return run


PROCESS_FLAGS = ("--coordinator", "--num-processes", "--process-id")


def several_processes(parser):
  """--coordinator/--num-processes/--process-id: one process per host, the same command on each."""
  g = parser.add_argument_group("several processes (jax.distributed; every process runs the same command)")
  g.add_argument("--coordinator", metavar="HOST:PORT", help="address of process 0")
  g.add_argument("--num-processes", type=int, help="how many processes take part")
  g.add_argument("--process-id", type=int, help="this process's index (0 writes the outputs)")


def join_processes(args):
  """Joins the multi-process run the flags of several_processes ask for (sharding.initialize),
  a bad combination of them named by flag."""
  given = (args.coordinator, args.num_processes, args.process_id)
  if any(v is not None for v in given):
    sharding.check_processes(*given, names=PROCESS_FLAGS)
  sharding.initialize(*given)
