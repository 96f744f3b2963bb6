"""`l2cds evaluate`: MSNN of every projection path of a trained run (evaluate.py)."""

import json

from l2cds_jax.io import writing
from l2cds_jax.cli import args as args_lib


def add_cli(subparsers):
  p = args_lib.run_reader(subparsers, "evaluate", "MSNN of every projection path of a trained run",
                          "MSNN (paper Eq. 9) of every projection path of a trained run, over its members, "
                          "beside the sampling floor of each target system, and how well the systems' "
                          "codes can be told apart.")
  args_lib.named_files(p, "--test", "test data of one system; once per system")
  args_lib.named_files(p, "--reference", "other data of one system (e.g. its training set) for "
                       "the sampling floor of the cross paths into it; once per system")
  p.add_argument("--n", type=args_lib.at_least(2, ""), default=1000,
                 help="test states per system (default 1000)")
  args_lib.output(p, ".json", "JSON file to write")
  p.set_defaults(func=run)


def run(args):
  from l2cds_jax.data import dataset  # JAX: after the parse
  from l2cds_jax.evaluation import evaluate as evaluate_lib
  from l2cds_jax.pipeline import tables

  trained = args_lib.open_run(args, ".json")
  test_sets = dataset.load_named(dataset.parse_named_files(args.test, "--test"), trained.spec.dims, "--test",
                                 what="test data", names=trained.state_names)
  tests = {n: d.s for n, d in test_sets.items()}
  refs = dataset.parse_named_files(args.reference, "--reference")
  references = (dataset.load_named(refs, trained.spec.dims, "--reference", require_all=False, states=True,
                                   names=trained.state_names)
                if refs else None)
  args_lib.status(args, f"evaluate: every path of {len(trained.members)} member(s) on up to {args.n} test "
                        "states per system (compiling first)")
  with writing.atomic_path(args.out, force=args.force) as tmp:
    result = evaluate_lib.evaluate(trained, tests, n=args.n, references=references,
                                   transitions={n: (d.s, d.s_next) for n, d in test_sets.items()})
    tmp.write_text(json.dumps(result, indent=1, allow_nan=False))  # strict JSON: evaluate refuses NaN
  print(tables.evaluation_table(result))
  print(f"wrote {args.out}")
  return 0
