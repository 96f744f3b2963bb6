"""`--publish`: a finished pipeline run's small results copied into experiments/results/, and
the main job's trained model into experiments/models/, where they are committed."""

import shutil

import numpy as np

from l2cds_jax.errors import UserError
from l2cds_jax.io import paths, writing
from l2cds_jax.data import dataset
from l2cds_jax.config import schema
from l2cds_jax.core import checkpoint, restarts, rundir
from l2cds_jax.pipeline.artefacts import Files
from l2cds_jax.pipeline.progress import log

ABLATION_TABLE = "ablation_walker_ostrich.md"  # experiments/results/: the published ablation table
# Experiments whose trained model --publish also ships (experiments/models/NAME/): a few MB, so
# that `l2cds correspond` and `l2cds export` work from a fresh clone without training.
SHIPPED_MODELS = ("walker_ostrich",)
EXAMPLE_STATES = 20  # held-out test states per system shipped beside the model (example_SYSTEM.npz)


def publish(name, workdir, ship=True):
  """Copies a finished run's small results (figures, JSON, summary; the ablation table) to
  experiments/results/NAME/, where they are committed; datasets, checkpoints and videos stay in
  the workdir. Only on request (--publish): a run never writes into the source tree by itself.
  `ship`: an experiment of SHIPPED_MODELS also ships its trained model."""
  files = Files(workdir)
  if not files.summary.is_file():
    raise UserError(f"{files.root}: no finished pipeline run to publish (no {files.summary.name})")
  scale = rundir.read_json(files.record, "the pipeline's record of this workdir").get("scale")
  if scale == "smoke":
    raise UserError(f"{files.root}: a smoke run (a test of the pipeline, not a result) is not published")
  if not paths.IN_CLONE:
    raise UserError("--publish writes into a clone's experiments/results/; this l2cds-jax is installed "
                    "from a wheel: run without --publish (the results stay in the workdir)")
  target = paths.EXPERIMENTS_DIR / "results" / name
  target.mkdir(parents=True, exist_ok=True)
  for src in [files.eval, files.analysis, files.mirror, files.summary, files.model / restarts.CHOICE,
              *sorted(files.plots.glob("*.png"))]:
    if src.exists():
      shutil.copyfile(src, target / src.name)
  if files.ablation.is_file():
    table = ABLATION_TABLE if name == "ablation" else f"{name}_{ABLATION_TABLE}"
    shutil.copyfile(files.ablation, paths.EXPERIMENTS_DIR / "results" / table)
  log(f"published figures and results to {paths.display(target)}")
  if ship and name in SHIPPED_MODELS:
    ship_model(files, paths.EXPERIMENTS_DIR / "models" / name)


def ship_model(files, target):
  """Copies the trained run's files that `l2cds correspond` / `export` read (config.json,
  model.json, reference.npz, the newest checkpoint and its checksums; not the metrics or the
  older checkpoint) to `target`, replacing what was there, with EXAMPLE_STATES held-out test
  states of each system as example_SYSTEM.npz (key `s`)."""
  run = files.model
  step = checkpoint.checkpoint_steps(run)[0]
  staging = target.with_name(f".{target.name}.new")
  shutil.rmtree(staging, ignore_errors=True)
  (staging / checkpoint.CHECKPOINT_DIR / checkpoint.CHECKSUMS).mkdir(parents=True)
  for name in ("config.json", "model.json", rundir.REFERENCE):
    shutil.copyfile(run / name, staging / name)
  shipped = staging / checkpoint.CHECKPOINT_DIR
  shutil.copytree(run / checkpoint.CHECKPOINT_DIR / str(step), shipped / str(step))
  # orbax's commit notes name the directory they were written to: this machine's, absolute.
  for note in (shipped / str(step)).rglob("commit_success.txt"):
    note.write_text(f"Checkpoint commit was successful to {paths.display(target / note.parent.relative_to(staging))}")
  checkpoint.record_checksums(shipped, step)
  config = schema.from_json((run / "config.json").read_text())
  for system in config.systems:
    s = dataset.load(files.data(system, "test")).s[:EXAMPLE_STATES]
    np.savez(staging / f"example_{system}.npz", s=s)
  a, b = config.systems[0], config.systems[1]
  writing.write_text(staging / "README.md", (
      f"# {target.name}: a trained model, shipped\n\n"
      f"The main job's trained model (`make train-walker-ostrich`, which remakes this folder), "
      f"checkpoint step {step}, with {EXAMPLE_STATES} held-out test states of each system. From a "
      f"fresh clone, after `make setup` (the command is `.venv/bin/l2cds`):\n\n"
      f"    l2cds correspond --workdir {paths.display(target)} --source {a} --target {b} \\\n"
      f"        --in {paths.display(target)}/example_{a}.npz --out mapped.npz\n"
      f"    l2cds export --workdir {paths.display(target)} --data {a}={paths.display(target)}/example_{a}.npz \\\n"
      f"        --steps 200 --out latents.npz\n"))
  old = target.with_name(f".{target.name}.old")
  shutil.rmtree(old, ignore_errors=True)
  if target.exists():
    target.rename(old)
  staging.rename(target)
  shutil.rmtree(old, ignore_errors=True)
  log(f"shipped the trained model (step {step}) to {paths.display(target)}")
