"""Variants of an experiment (config overrides) trained outside the pipeline and scored on
held-out splits, as the pipeline's stages score a finished experiment: the harness that
experiments/recipe_search.py and experiments/outlier_runs.py share, so that choosing a recipe
measures a run the way the published results do.

A variant is a dict {config path: value}, plus the SPECIAL keys: "experiment" (the config it
overrides, walker_ostrich unless named), "steps" (its own length) and "systems" (its own
systems). A data folder holds SYSTEM_{train,val,test}.npz (SPLITS).
"""

import pathlib

from l2cds_jax import systems
from l2cds_jax.io import writing
from l2cds_jax.data import collect, dataset, protocol
from l2cds_jax.config import schema
from l2cds_jax.config import loader as config_lib
from l2cds_jax.core import rundir
from l2cds_jax.core import model as model_lib
from l2cds_jax.policies.resolve import resolve_policy
from l2cds_jax.pipeline import stages, report, tables

SPECIAL = ("experiment", "steps", "systems")
DEFAULT_EXPERIMENT = "walker_ostrich"

# The splits of a data folder: training and test as the pipeline collects them (the base
# config's data section), validation as test but from seed 2000.
_DATA = schema.DataConfig()  # the protocol's defaults
SPLITS = {"train": protocol.for_split(_DATA, "train"), "val": protocol.for_split(_DATA, "test", seed=2000),
          "test": protocol.for_split(_DATA, "test")}


def variant_config(variant, steps, batch):
  """The checked config of `variant` at `steps` steps of batch `batch` (one checkpoint, at the
  end); the variant's own values win, its "steps" included."""
  c = config_lib.from_file(variant.get("experiment", DEFAULT_EXPERIMENT))
  if "systems" in variant:
    c.systems = tuple(variant["systems"])
    c.state_dims = {}  # each system's own (validate fills them in)
  steps = int(variant.get("steps", steps))
  c.train.steps, c.train.batch_size, c.train.checkpoint_every = steps, batch, steps
  c.train.eval_every = 1000 if steps % 1000 == 0 else steps
  for key, value in variant.items():
    if key not in SPECIAL:
      config_lib.set_path(c, key, value)
  return config_lib.validate(c)


def collect_missing(data_dir, names):
  """Collects each split of `names` that `data_dir` lacks, with the shipped policies."""
  for name in names:
    missing = {split: pathlib.Path(data_dir) / f"{name}_{split}.npz" for split in SPLITS}
    missing = {split: path for split, path in missing.items() if not path.exists()}
    if not missing:
      continue
    system = systems.get(name)
    policy, policy_name = resolve_policy(system, None)  # loaded once per system
    for split, path in missing.items():
      plan = SPLITS[split]
      print(f"collecting {name} {split} ({plan.episodes} episodes, seed {plan.seed}) -> {path}", flush=True)
      path.parent.mkdir(parents=True, exist_ok=True)
      dataset.save(path, collect.collect(system, policy, plan, policy_name=policy_name))


def score(run_dir, data_dir, split="val"):
  """Scores of a trained run on the `split` states, by the pipeline's evaluation and analysis
  stages compute (report.py), with those states as the test states and the training states as the floors'
  references: MSNN with floors, latent overlap, member 0's phase consistency (cycle fractions)
  and within-state perturbation slopes, the decoded latent rollout's gait, and the learnt tempo
  ratios (model.tempo). Nothing is written."""
  run_dir, data_dir = pathlib.Path(run_dir), pathlib.Path(data_dir)
  run = rundir.load_run(run_dir)
  config = schema.from_json((run_dir / "config.json").read_text())
  names = run.spec.systems
  data = {}
  for n in names:
    data[n, "test"] = dataset.load(data_dir / f"{n}_{split}.npz")
    data[n, "train"] = dataset.load(data_dir / f"{n}_train.npz")
  ev = report.evaluation(config, run, data)
  summary = report.analyse(config, run, data, stages.export_arrays(config, run, data),
                           stages.ROLLOUT_STEPS).summary
  per_member = member_scores(run, summary["phase"], rundir.read_metrics(run_dir),
                             rows=tables.member_rows(ev, summary))
  first = per_member[run.members[0].name]
  out = {"split": split, "systems": list(names), "step": run.step,
         "paths": {k: v["mean"] for k, v in ev["paths"].items()},
         "ratio": {k: v["ratio"] for k, v in ev["paths"].items() if "ratio" in v},
         "floors": ev["floors"], "knn": ev["latent_overlap"]["mean"], "R": first["R"],
         "agreement": {k: v["members"][run.members[0].name] for k, v in ev.get("step_agreement", {}).items()},
         "slope": {k: {s: reg["within_state"][s] for s in ("beta", "p")}
                   for k, reg in summary["perturbation"].items()}}
  if run.spec.tempo:
    params = rundir.member_params(run, 0)
    out["tempo"] = first["tempo"]
    out["tempo_own"] = {n: float(model_lib.tempo(run.spec, params, n)) for n in names}
    out["true_tempo"] = {n: systems.cycle_steps(names[0]) / systems.cycle_steps(n) for n in names}
  out["rollout"] = summary["rollout"]["systems"]
  if len(run.members) > 1:
    out["members"] = per_member
  return out


def member_scores(run, phase, metrics, tail=0.1, rows=None):
  """{member: its R each way, its learnt tempo ratios (model.tempo) and `final_loss`, the mean
  total training loss over the last `tail` of metrics.jsonl's lines (None without a log)}: what
  choosing among members trained together by their loss alone (no phase labels) would see.
  `rows` (tables.member_rows): each member's cross ratios, step agreements, rollout periods and
  within-state perturbation slopes too."""
  last = metrics[-max(1, int(len(metrics) * tail)):]
  out = {}
  for i, m in enumerate(run.members):
    losses = [line["members"][m.name]["loss"] for line in last]
    out[m.name] = {"seed": m.seed, "R": {k: members[m.name]["R"] for k, members in phase.items()},
                   "final_loss": sum(losses) / len(losses) if losses else None}
    if rows is not None:
      out[m.name].update({k: rows[m.name][k] for k in ("ratio", "agreement", "period", "slope")})
    if run.spec.tempo:
      params = rundir.member_params(run, i)
      out[m.name]["tempo"] = {n: float(model_lib.tempo_ratio(run.spec, params, n)) for n in run.spec.systems}
  return out


def emit_table(text, path=None):
  """Prints a table, and writes it to `path` too when given."""
  print(text)
  if path:
    writing.write_text(path, text + "\n")
