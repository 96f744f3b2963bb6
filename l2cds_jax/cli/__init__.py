"""The `l2cds` command: one verb per job, each in a module of this package that exposes
`add_cli(subparsers)` and parses, checks and reports around the library function it calls
(cli/train.py around train.train, ...); the library modules know nothing of argparse. This
file only dispatches and turns a UserError into one line on stderr and exit code 2
(run_reporting).

Building the parsers loads no JAX, MuJoCo or Flax (tests/test_cli.py checks it), so that
`--help` answers at once: the verb modules import them in their `run` functions."""

import argparse
import importlib
import signal
import sys
import traceback

import l2cds_jax

from l2cds_jax import errors
from l2cds_jax.errors import UserError
from l2cds_jax.runtime import compile_cache
from l2cds_jax.cli import args as args_lib

# Modules that define verbs, in the order `l2cds --help` lists them.
VERB_MODULES = (
    "l2cds_jax.cli.collect",
    "l2cds_jax.cli.train",
    "l2cds_jax.cli.evaluate",
    "l2cds_jax.cli.correspond",
    "l2cds_jax.cli.calibrate",
    "l2cds_jax.cli.export",
    "l2cds_jax.cli.retarget",
    "l2cds_jax.cli.policy",
    "l2cds_jax.cli.pipeline",
)


class HelpFormatter(argparse.HelpFormatter):
  """argparse's help, each flag's default appended where its help does not say it already."""

  def _get_help_string(self, action):
    text = action.help or ""
    if (not action.option_strings or "default" in text or any(action.default is v for v in (None, False, argparse.SUPPRESS))
        or action.default == [] or text == argparse.SUPPRESS):  # `is`: a default of 0 is shown
      return text
    return f"{text} (default: %(default)s)"


class Parser(argparse.ArgumentParser):
  """argparse, but a usage error is one line on stderr (and exit code 2), and every flag's
  help gives its default."""

  def __init__(self, *args, formatter_class=HelpFormatter, **kwargs):
    super().__init__(*args, formatter_class=formatter_class, **kwargs)

  def error(self, message):
    sys.stderr.write(f"{self.prog}: error: {message} (see --help)\n")
    sys.exit(2)


def build_parser():
  parser = Parser(prog="l2cds", description="Learning to Correspond Dynamical Systems, in JAX.")
  parser.add_argument("--version", action="version", version=f"l2cds-jax {l2cds_jax.__version__}")
  sub = parser.add_subparsers(dest="verb", required=True, parser_class=Parser)
  for name in VERB_MODULES:
    importlib.import_module(name).add_cli(sub)
  return parser


def main(argv=None):
  parser = build_parser()
  try:
    args, extra = parser.parse_known_args(argv)
  except SystemExit:  # --help, or a usage error: its text may meet a closed pipe
    errors.flush_stdout()
    raise
  if extra and not getattr(args, "accepts_overrides", False):
    parser.error(f"unrecognized arguments: {' '.join(extra)}")

  def verb():
    from l2cds_jax.runtime import backend, hosts  # JAX: after the parse

    args_lib.check_encodable(args)
    compile_cache.enable()
    backend.check_backend()  # JAX_PLATFORMS and XLA_FLAGS, before any verb starts the backend
    rc = args.func(args, extra) if getattr(args, "accepts_overrides", False) else args.func(args)
    if rc == 0:
      hosts.finish()
    return rc
  sub = getattr(args, "policy_verb", None)  # `l2cds policy train|evaluate`
  return run_reporting(f"l2cds {args.verb}" + (f" {sub}" if sub else ""), verb,
                       interrupted=getattr(args, "interrupted", "interrupted"))


def run_reporting(label, fn, interrupted="interrupted"):
  """fn()'s exit code, with what ends it early reported on one line of stderr that begins with
  `label` (`l2cds VERB`): the user's mistake or the machine's as an error
  (code 2), Ctrl-C or SIGTERM as `interrupted` (the signal's code; temporary files are gone by
  then), a bug as an internal error after its traceback (code 1). A reader of stdout that went
  away (`| head`) ends it quietly, with the code of the SIGPIPE that would end a C tool."""
  errors.set_label(label)
  try:
    with errors.sigterm_raises():
      rc = fn()
    if not errors.flush_stdout():  # the closed pipe shows here, not at the exit's last flush
      return 128 + signal.SIGPIPE
    return rc
  except UserError as e:
    sys.stderr.write(f"{label}: error: {e}\n")
    return 2
  except KeyboardInterrupt as e:
    sys.stderr.write(f"{label}: {interrupted}\n")
    errors.end_if_abandoned(errors.exit_code(e))  # a computation left running in XLA
    return errors.exit_code(e)
  except MemoryError:
    sys.stderr.write(f"{label}: error: out of memory; ask for less (fewer steps, "
                     "episodes or states)\n")
    return 2
  except Exception as e:  # a bug, not bad input (unless the machine or a path is at fault)
    if isinstance(e, BrokenPipeError) and errors.stdout_closed():
      errors.flush_stdout()
      return 128 + signal.SIGPIPE
    problem = errors.environment_problem(e)
    if problem is not None:
      sys.stderr.write(f"{label}: error: {problem}\n")
      return 2
    traceback.print_exc()
    sys.stderr.write(f"{label}: internal error (a bug in l2cds-jax, not in your input); "
                     "please report it with the command line and the traceback above\n")
    return 1
