"""The arguments that several `l2cds` verbs share, written once: the parser of a verb that
reads a trained run, the file it writes, the member of a batched run, files of named systems."""

import argparse
import os
import pathlib
import sys

from l2cds_jax.errors import UserError
from l2cds_jax.io import writing


def flag(field):
  """The command-line flag of a library field ("noise_shape" -> "--noise-shape")."""
  return "--" + field.replace("_", "-")


def run_reader(subparsers, name, help, description):
  """The parser of a verb that reads a trained run (`--workdir`)."""
  p = subparsers.add_parser(name, help=help, description=description)
  p.add_argument("--workdir", required=True, help="a trained run directory")
  progress(p)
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


# JAX counts steps, episodes and indices in 32-bit integers (x64 is off): a count past this
# wraps or overflows inside a jitted program.
INT32_MAX = 2 ** 31 - 1
SEED_MAX = 2 ** 32 - 1  # a PRNG key holds 32 bits of a seed


JAX_BITS = " (JAX counts in 32-bit integers)"


def integer(low, high=INT32_MAX, why=JAX_BITS):
  """The one parser of an integer flag, an argparse type: an integer in [low, high], else a
  usage error (one line naming the flag, the bound and the value given; `why`: the upper
  bound's reason)."""
  bound = {INT32_MAX: "2^31 - 1", SEED_MAX: "2^32 - 1"}.get(high, str(high))

  def parse(text):
    try:
      value = int(text)
    except ValueError:  # a long one: Python refuses over 4300 digits
      shown = text if len(text) <= 24 else f"{text[:20]}... ({len(text)} characters)"
      raise argparse.ArgumentTypeError(f"expected an integer, got {shown!r}") from None
    digits = str(value)
    shown = digits if len(digits) <= 24 else f"{digits[:20]}... ({len(digits)} digits)"
    if value < low:
      raise argparse.ArgumentTypeError(f"must be at least {low}, got {shown}")
    if value > high:
      raise argparse.ArgumentTypeError(f"must be at most {bound}{why}, got {shown}")
    return value
  return parse


def at_least(low, why=JAX_BITS):
  """An integer flag >= `low` (and within 32 bits, as every count in a jitted program)."""
  return integer(low, INT32_MAX, why or JAX_BITS)


def seed(p, default, help=None):
  """`--seed`: an integer in [0, 2^32 - 1]."""
  p.add_argument("--seed", type=integer(0, SEED_MAX, " (a PRNG key holds 32 bits)"), default=default,
                 help=help)


def progress(p):
  """`--no-progress`, which every verb takes: no progress bar or status lines on stderr."""
  p.add_argument("--no-progress", action="store_true",
                 help="no progress bar or status lines on stderr (also off when stderr is not a terminal)")


def show_progress(args):
  """Whether a verb shows its progress: asked for (no --no-progress) and seen (stderr a terminal)."""
  return not getattr(args, "no_progress", False) and sys.stderr.isatty()


def status(args, text):
  """One status line on stderr before long work (`VERB: what it does`), when progress is shown."""
  if show_progress(args):
    sys.stderr.write(f"{text}\n")
    sys.stderr.flush()


def check_suffix(flag, path, suffixes):
  """An output file's name ends in one of `suffixes` (its format), checked before any work."""
  if not str(path).endswith(tuple(suffixes)):
    raise UserError(f"{flag} {path}: must end in {' or '.join(suffixes)}")


# The input flags of the verbs, as argparse stores them: a file or directory, or NAME=FILE lists.
INPUT_FLAGS = {"inp": "--in", "policy": "--policy", "data": "--data", "test": "--test",
               "reference": "--reference"}


def _inputs(args):
  """[(flag, path)] of every input `args` names."""
  out = []
  for field, flag_name in INPUT_FLAGS.items():
    value = getattr(args, field, None)
    if isinstance(value, (list, tuple)):  # NAME=FILE, once per system (parsed with messages later)
      out += [(flag_name, v.split("=", 1)[1]) for v in value if isinstance(v, str) and "=" in v]
    elif isinstance(value, (str, os.PathLike)):
      out.append((flag_name, value))
  return out


def not_an_input(out_flag, out, args):
  """Refuses an output (`out_flag` `out`) that is one of the verb's own inputs (the same path
  after links, or a hard link to it), `--force` or not: writing it would replace what the verb
  reads. (A new file inside an input directory, a policy's evaluation beside it, is allowed.)"""
  if out is None:
    return
  target = pathlib.Path(os.path.realpath(out))
  for flag_name, path in _inputs(args):
    source = pathlib.Path(os.path.realpath(path))
    if target == source or (target.exists() and source.exists() and os.path.samefile(target, source)):
      raise UserError(f"{out_flag} {out}: is the input {flag_name} {path}; write it elsewhere "
                      "(--force does not overwrite a verb's own input)")


def check_encodable(args):
  """Refuses, before any work, an argument that is not valid UTF-8 (bytes that the shell passed
  through as surrogates, `--workdir $'wd\\xff'`): orbax and MuJoCo take paths as UTF-8 strings
  and fail on them late, at the first checkpoint, with a message that blames something else."""
  for field, value in sorted(vars(args).items()):
    for item in value if isinstance(value, (list, tuple)) else [value]:
      if isinstance(item, (str, os.PathLike)):
        try:
          os.fspath(item).encode("utf-8")
        except UnicodeEncodeError:
          raise UserError(f"{flag(field)} {os.fspath(item)!a}: not valid UTF-8; name it in UTF-8 "
                          "(the checkpoint and model libraries need that)") from None


def open_run(args, suffix):
  """The trained run of `--workdir`, once `--out` is checked (paths.check_output) to end in
  `suffix`, to be writable and to be none of the verb's inputs."""
  from l2cds_jax.core import rundir  # orbax and JAX: after the parse

  check_suffix("--out", args.out, (suffix,))
  not_an_input("--out", args.out, args)
  writing.check_output(args.out, args.force)
  run = rundir.load_run(args.workdir)
  out, workdir = pathlib.Path(os.path.realpath(args.out)), pathlib.Path(args.workdir).resolve()
  if out.exists() and workdir in out.parents and rundir.is_ours(workdir / out.relative_to(workdir).parts[0]):
    raise UserError(f"--out {args.out}: is a file of the run it reads (--workdir {args.workdir}); "
                    "write it elsewhere (--force does not overwrite a run's own files)")
  return run


PROCESS_FLAGS = ("--coordinator", "--num-processes", "--process-id")


def several_processes(parser):
  """--coordinator/--num-processes/--process-id: one process per host, the same command on each."""
  g = parser.add_argument_group("several processes (jax.distributed; every process runs the same command)")
  g.add_argument("--coordinator", metavar="HOST:PORT", help="address of process 0")
  g.add_argument("--num-processes", type=at_least(1), help="how many processes take part")
  g.add_argument("--process-id", type=at_least(0), help="this process's index (0 writes the outputs)")


def join_processes(args):
  """Joins the multi-process run the flags of several_processes ask for (hosts.initialize),
  a bad combination of them named by flag."""
  from l2cds_jax.runtime import hosts  # JAX: after the parse

  given = (args.coordinator, args.num_processes, args.process_id)
  if any(v is not None for v in given):
    hosts.check_processes(*given, names=PROCESS_FLAGS)
  hosts.initialize(*given)
