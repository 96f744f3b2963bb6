"""One experiment end to end: collect -> train -> evaluate -> export -> analyses -> figures.

  python -m l2cds_jax.pipeline walker_ostrich --workdir runs/walker_ostrich [--scale cpu|full|smoke] [--force] [--publish]

The experiment is a config in experiments/ (its `get_config(scale)` holds the model, the
objective, the data protocol and what to report, at each scale). Every stage writes into the
workdir and is skipped when its output is already there, so an interrupted run continues where
it stopped and nothing finished is redone or lost; `--force` starts the workdir over, removing
only what the pipeline wrote there (the workdir's manifest, .pipeline-manifest, lists it).
A stage is done only when all its outputs are there and whole; one that runs again makes every
later one run again. Stages hand their results to later ones as values; artefacts.py names the
files. `--publish` (the make targets pass it) then copies the small results into
experiments/results/; without it a run writes nothing outside its workdir.
"""

import contextlib
import hashlib
import json
import pathlib
import shutil
import sys
import time
import zipfile

import jax
import numpy as np

from l2cds_jax import cache, cli, collect, correspond, dataset, errors, evaluate, export, paths
from l2cds_jax import protocol, render, rundir, sharding, systems, tables, train, wedges_experiment
from l2cds_jax.artefacts import Analysis, Files, save_json
from l2cds_jax import config as config_lib
from l2cds_jax import model as model_lib
from l2cds_jax.errors import UserError
from l2cds_jax.policies.resolve import resolve_policy

EXPERIMENTS = ("walker_ostrich", "walker_pendulum", "walker_ostrich_pendulum", "ablation", "wedges")
ROLLOUT_STEPS = 200
ABLATION_TABLE = "ablation_walker_ostrich.md"  # experiments/results/: the published ablation table
# Experiments whose trained model --publish also ships (experiments/models/NAME/): a few MB, so
# that `l2cds correspond` and `l2cds export` work from a fresh clone without training.
SHIPPED_MODELS = ("walker_ostrich",)
EXAMPLE_STATES = 20  # held-out test states per system shipped beside the model (example_SYSTEM.npz)


def log(msg):
  print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


MANIFEST = ".pipeline-manifest"
# What a workdir made before the manifest existed holds: adopted as the pipeline's there.
KNOWN = ("pipeline.json", "data", "model", "eval.json", "analysis.json", "latents.npz", "plots",
         "videos", "summary.txt", "ablation.md", "mirror.json", "phase_offsets_", "perturbation_")


class Manifest:
  """The top-level entries of a workdir that the pipeline wrote, one name a line in MANIFEST:
  all that --force may remove. An entry is recorded when it appears during a run (which holds
  the workdir's lock), so what the user put there is never taken for the pipeline's."""

  def __init__(self, workdir):
    self.workdir, self.path = workdir, workdir / MANIFEST
    if self.path.is_file():
      self.names = set(self.path.read_text(errors="replace").splitlines()) - {""}
    elif (workdir / "pipeline.json").is_file():
      self.names = {n for n in self._names() if n in KNOWN or n.startswith(KNOWN[-2:])}
    else:
      self.names = set()
    self.found = self._names() - self.names  # the user's, as the run found them

  def _names(self):
    if not self.workdir.is_dir():
      return set()
    return {p.name for p in self.workdir.iterdir()} - {MANIFEST, paths.LOCK}

  def ours(self, path):
    name = path.name
    # A temporary of one of ours (paths.atomic_path's ".NAME.xxxx") that a killed run left.
    temporary = name.startswith(".") and any(name.startswith(f".{n}.") for n in self.names)
    return name in self.names or name == MANIFEST or temporary

  def record(self):
    self._update(self._names() - self.found)

  def expect(self, *entries):
    """Records the top-level names of `entries` (paths in the workdir) before a stage writes
    them, so that a run killed mid-stage (kill -9) still owns what it began."""
    self._update({pathlib.Path(e).relative_to(self.workdir).parts[0] for e in entries} - self.found)

  def _update(self, new):
    names = self.names | new
    if names != self.names or not self.path.is_file():
      self.names = names
      paths.write_text(self.path, "".join(f"{n}\n" for n in sorted(names)))


def intact(files):
  """Whether every file is there and whole (a JSON parses, an .npz is a zip; a DONE marker is
  empty, anything else is not)."""
  for f in map(pathlib.Path, files):
    if not f.is_file() or (f.stat().st_size == 0) != (f.name == "DONE"):
      return False
    if f.suffix == ".npz" and not zipfile.is_zipfile(f):
      return False
    if f.suffix == ".json":
      try:
        json.loads(f.read_text())
      except (json.JSONDecodeError, UnicodeDecodeError, OSError):
        return False
  return True


def stage_outputs(config, files):
  """{stage: the files that make it done}, for the stages after training, in their order."""
  from l2cds_jax import analysis  # scipy (~0.4 s of import): not for a refused command line

  keys = [f"{src}>{dst}" for src, dst in analysis.ordered_pairs(config.systems)]
  out = {"evaluate": [files.eval]}
  if config.outputs.figures:  # before the analysis, which decodes its latent rollout
    out["export"] = [files.latents]
  if config.outputs.figures or config.outputs.ablation_table:
    out["analysis"] = files.analysis_outputs(keys)
  if config.outputs.figures:
    out["figures"] = files.figures(tuple(config.systems))
  if config.outputs.mirror:
    out["mirror"] = [files.mirror, files.mirror_plot]
  return out


class Plan:
  """Which stages after training run. A stage is reused only when all its outputs are intact
  and no stage before it ran; one that runs first removes its outputs and every later stage's
  (so a rerun interrupted half-way cannot take a stale output for a finished one)."""

  def __init__(self, outputs, retrained):
    self.outputs, self.redo = outputs, False
    if retrained:
      self._invalidate(0)

  def _invalidate(self, start):
    for stage in list(self.outputs)[start:]:
      for f in self.outputs[stage]:
        f.unlink(missing_ok=True)
    self.redo = True

  def reuse(self, stage):
    if not self.redo and intact(self.outputs[stage]):
      return True
    if not self.redo:
      self._invalidate(list(self.outputs).index(stage))
    return False


# Config keys (paths into the config) added after workdirs were first fingerprinted, with their
# defaults: at the default they are left out of the fingerprint, so a workdir made before they
# existed is still its own.
LATER_KEYS = {("loss", "speed_with_dynamics"): False, ("loss", "speed_target"): 1.0,
              ("loss", "weights", "match"): 0.0, ("loss", "nn_trim"): 0.0, ("loss", "nn_trim_factor"): 0.0, ("loss", "nn_trim_start"): 0,
              ("train", "members_loop"): "vmap", ("outputs", "video_frames"): 200,
              ("model", "tempo"): False, ("loss", "decoder_noise_scale"): {},
              ("loss", "match"): "sinkhorn", ("loss", "match_blur"): 0.3, ("loss", "match_points"): 512,
              ("loss", "match_iterations"): 500}


def fingerprint(config):
  """The config's digest, as `pipeline.json` records it."""
  d = config.to_dict()
  for (*parents, key), default in LATER_KEYS.items():
    node = d
    for part in parents:
      node = node.get(part, {})
    if node.get(key, default) == default:
      node.pop(key, None)
  return hashlib.sha1(config_lib.dict_to_json(d).encode()).hexdigest()[:12]


def check_provenance(name, files, config, policies):
  """Records what a workdir is made of (experiment, scale, the config's fingerprint, policies);
  refuses to reuse one made otherwise, since every stage reuses the outputs it finds."""
  digest = fingerprint(config)
  wanted = {"experiment": name, "scale": config.scale, "config": digest,
            "policies": dict(sorted(policies.items()))}
  if files.record.exists():
    had = rundir.read_json(files.record, "the pipeline's record of this workdir")
    if had != wanted:
      raise UserError(f"{files.root} was made with {json.dumps(had)}, not {json.dumps(wanted)}; "
                      "pass --force to start it over, or choose another --workdir")
  else:
    paths.write_text(files.record, json.dumps(wanted, indent=1) + "\n")


def _reusable_data(path, system):
  """The dataset at `path` if it is there and whole, else None (a damaged one is said so)."""
  if not path.exists():
    return None
  try:
    return dataset.load(path, expect_dim=system.state_dim)
  except UserError as e:
    log(f"data: {e}; collecting it again")
    return None


def stage_data(config, files, policies):
  """{(system, split): Dataset} for splits train and test, collected or reused."""
  out = {}
  for i, name in enumerate(config.systems):
    system = systems.get(name)
    policy, policy_name = resolve_policy(system, policies.get(name))
    for split in ("train", "test"):
      path = files.data(name, split)
      reused = _reusable_data(path, system)
      if reused is not None:
        log(f"data: reusing {path}")
      else:
        plan = protocol.for_split(config.data, split, index=i)
        log(f"data: collecting {name} {split} ({plan.episodes} episodes x {plan.horizon} steps, seed {plan.seed})")
        # Both splits run chunks of one size, so the test split reuses the training one's program.
        chunk = min(collect.CHUNK, int(config.data.train_episodes))
        collected = collect.collect(system, policy, plan, chunk=chunk, pad=True, policy_name=policy_name)
        if sharding.is_writer():
          dataset.save(path, collected, force=True)  # a damaged one of ours goes
        sharding.barrier(f"data {path}")  # a multi-host run shares its workdir
      if reused is None:
        reused = dataset.load(path, expect_dim=system.state_dim)
      out[name, split] = reused
  for name in config.systems:
    meta = out[name, "train"].meta
    fell, dropped = meta.get("fallen_episodes", 0), len(meta.get("dropped_episodes", []))
    if fell or dropped:
      recorded = ("and were reset (no fallen state recorded)" if meta.get("reset_on_fall")
                  else "and were recorded through the fall")
      log(f"data: {fell} of the {meta['episodes']} {name} training episodes fell {recorded}; "
          f"{dropped} dropped")
  return out


def stage_train(config, files, data):
  """The trained run's directory, and whether it was trained now (not reused)."""
  model_dir = files.model
  same_data = _trained_on(model_dir, {n: data[n, "train"] for n in config.systems})
  steps = rundir.checkpoint_steps(model_dir)
  if (model_dir / "DONE").is_file() and same_data and steps:
    log(f"train: reusing {model_dir}")
    return model_dir, False
  (model_dir / "DONE").unlink(missing_ok=True)
  resume = same_data and bool(steps)
  t = config.train
  log(f"train: {len(config_lib.members(config))} member(s), {t.steps} steps at batch {t.batch_size}"
      + (" (resuming)" if resume else ""))
  start = time.time()
  # Killed before its first checkpoint: nothing to keep, so start over.
  train.train(config, model_dir, {n: data[n, "train"] for n in config.systems},
              resume=resume, force=not resume)
  log(f"train: {time.time() - start:.0f} s")
  if sharding.is_writer():
    paths.write_text(model_dir / "DONE", "")
  return model_dir, True


def _trained_on(model_dir, datasets):
  """Whether the run in `model_dir` was trained on exactly these datasets."""
  try:
    saved = rundir.read_json(model_dir / "model.json", "the run's model description").get("data", {})
  except (UserError, AttributeError):
    return False
  return all(saved.get(n) == dataset.fingerprint(d) for n, d in datasets.items())


def stage_evaluate(config, files, run, data, plan):
  """eval.json: MSNN of every path with the sampling floors, and the latent overlap."""
  if plan.reuse("evaluate"):
    return rundir.read_json(files.eval, "the evaluation")
  log("evaluate: MSNN of every path, sampling floors, latent overlap")
  result = evaluate.evaluate(run, {n: data[n, "test"].s for n in config.systems},
                             references={n: data[n, "train"].s for n in config.systems})
  save_json(files.eval, result)
  return result


def stage_analysis(config, files, run, data, latents, plan):
  """Phase consistency (every member), the appendix-B perturbation regression (member 0) for
  every ordered pair of systems, and the gait of member 0's decoded latent rollout (from
  `latents`, the export's arrays; computed here when None). An Analysis."""
  from l2cds_jax import analysis  # scipy: as in stage_outputs

  if plan.reuse("analysis"):
    return Analysis.load(files)
  if latents is None:
    latents = export_arrays(config, run, data)
  log("analysis: phase consistency, perturbation regression, latent rollout gait")
  tests = {n: data[n, "test"] for n in config.systems}
  result = Analysis(summary={"phase": {}, "perturbation": {}, "rollout": {}}, phase_offsets={},
                    perturbation={})
  for src, dst in analysis.ordered_pairs(config.systems):
    key = f"{src}>{dst}"
    per_member = {}
    for i, m in enumerate(run.members):
      off = analysis.phase_offsets(run, src, dst, tests[src].s, tests[src].phase, tests[dst].s,
                                   tests[dst].phase, member=i)
      per_member[m.name] = {**analysis.phase_consistency(off), "group": m.group}
      if i == 0:
        result.phase_offsets[key] = off
    result.summary["phase"][key] = per_member
    reg = analysis.perturbation_regression(
        run, src, dst, tests[src].s, push_index_source=systems.get(src).push_index,
        push_index_target=systems.get(dst).push_index,
        width=protocol.Protocol().resolved(systems.get(src)).push_scale or 1.0)
    result.perturbation[key] = {"x": reg.pop("x"), "y": reg.pop("y")}
    result.summary["perturbation"][key] = reg
  result.summary["rollout"] = {"start": f"{config.systems[0]}:0", "steps": ROLLOUT_STEPS, "systems": {
      n: analysis.rollout_gait(latents[f"rollout_{n}"], tests[n].state_names, tests[n].s,
                               cycle_steps=systems.cycle_steps(n))
      for n in config.systems}}
  result.save(files)
  return result


def export_arrays(config, run, data):
  """The latent codes of the test states and a latent rollout from the first system's first
  test state, decoded into every system (export.py)."""
  return export.export(run, {n: data[n, "test"].s for n in config.systems}, ROLLOUT_STEPS,
                       config.systems[0])


def stage_export(config, files, run, data, plan):
  """export_arrays, written to latents.npz (read back when reused)."""
  if plan.reuse("export"):
    with np.load(files.latents) as z:
      return dict(z)
  log(f"export: latent codes of the test states and a {ROLLOUT_STEPS}-step latent rollout")
  arrays = export_arrays(config, run, data)
  with paths.atomic_path(files.latents, force=True) as tmp:
    with open(tmp, "wb") as f:
      np.savez(f, **arrays)
  return arrays


def stage_figures(config, files, run, data, evaluation, result, latents, plan):
  from l2cds_jax import viz  # matplotlib (~0.5 s of import): only when figures are drawn

  plots = files.plots
  if plan.reuse("figures"):
    return
  plots.mkdir(parents=True, exist_ok=True)
  log("figures: latent field, perturbation, phase offsets, filmstrips, videos")
  params = rundir.member_params(run, 0)
  names = tuple(config.systems)
  codes = {n: latents[f"z_{n}"] for n in names}
  field = jax.jit(lambda z: model_lib.dynamics(run.spec, params, z))
  knn = evaluation["latent_overlap"]["members"][run.members[0].name]
  viz.plot_latent(codes, latents["rollout_z"], field, plots / "latent_pca.png", knn_accuracy=knn)
  regs = {key: {**result.summary["perturbation"][key], **xy} for key, xy in result.perturbation.items()}
  viz.plot_perturbation(regs, plots / "perturbation.png")
  viz.plot_phase_offsets(result.phase_offsets, plots / "phase_offsets.png")
  # Appendix A: the latent rollout decoded into every system.
  frames = min(60, int(config.outputs.video_frames))
  decoded = {n: viz.render_states(systems.get(n), latents[f"rollout_{n}"][:frames]) for n in names}
  render.save_filmstrip([decoded[n][::6][:10] for n in names], plots / "latent_rollout.png",
                        labels=[f"t={t}" for t in range(0, frames, 6)], row_labels=list(names))
  files.videos.mkdir(exist_ok=True)
  render.save_video(viz.side_by_side([decoded[n] for n in names]), files.videos / "latent_rollout.mp4")
  # Qualitative: the first system under its policy, with pushes, beside its correspondences.
  a = names[0]
  test = data[a, "test"]
  s_src = test.s[test.episode == test.episode[0]][:int(config.outputs.video_frames)]
  frames = viz.side_by_side([viz.render_states(systems.get(a), s_src)]
                            + [viz.render_states(systems.get(b), correspond.correspond(run, a, b, s_src))
                               for b in names[1:]])
  target = "_".join(names[1:])
  render.save_video(frames, files.videos / f"{a}_to_{target}.mp4")
  shown = list(range(0, min(len(frames), 100), 10))
  render.save_filmstrip(frames[shown], plots / f"{a}_to_{target}.png", labels=[f"t={t}" for t in shown])
  paths.write_text(files.figures_done, "")


def stage_ablation_table(config, files, run, data, evaluation, result):
  """The ablation table (tables.py), written into the workdir; returns its text."""
  n_train = {n: len(data[n, "train"]) for n in config.systems}
  text = tables.ablation_markdown(evaluation, result.summary, tables.ablation_note(
      config.scale, len(run.members), run.step, config.train.batch_size, n_train, evaluation["n"],
      config.data.test_seed))
  paths.write_text(files.ablation, text)
  print(text)
  return text


def stage_mirror(config, files, run, data, plan):
  """The wedges' true correspondence is the mirror map: score every member against it."""
  if plan.reuse("mirror"):
    return rundir.read_json(files.mirror, "the mirror score")
  a, b = config.systems
  result = wedges_experiment.score(run, data[a, "train"], data[b, "train"], data[a, "test"].s,
                                   data[b, "test"].s, files.mirror_plot)
  save_json(files.mirror, result)
  return result


def publish(name, workdir):
  """Copies a finished run's small results (figures, JSON, summary; the ablation table) to
  experiments/results/, where they are committed; datasets, checkpoints and videos stay in the
  workdir. Only on request (--publish): a run never writes into the source tree by itself."""
  files = Files(workdir)
  if not files.summary.is_file():
    raise UserError(f"{files.root}: no finished pipeline run to publish (no {files.summary.name})")
  scale = rundir.read_json(files.record, "the pipeline's record of this workdir").get("scale")
  if scale == "smoke":
    raise UserError(f"{files.root}: a smoke run (a test of the pipeline, not a result) is not published")
  target = paths.EXPERIMENTS_DIR / "results" / name
  target.mkdir(parents=True, exist_ok=True)
  for src in [files.eval, files.analysis, files.mirror, files.summary, *sorted(files.plots.glob("*.png"))]:
    if src.exists():
      shutil.copyfile(src, target / src.name)
  if files.ablation.is_file():
    shutil.copyfile(files.ablation, paths.EXPERIMENTS_DIR / "results" / ABLATION_TABLE)
  log(f"published figures and results to {paths.display(target)}")
  if name in SHIPPED_MODELS:
    ship_model(files, paths.EXPERIMENTS_DIR / "models" / name)


def ship_model(files, target):
  """Copies the trained run's files that `l2cds correspond` / `export` read (config.json,
  model.json, reference.npz, the newest checkpoint and its checksums; not the metrics or the
  older checkpoint) to `target`, replacing what was there, with EXAMPLE_STATES held-out test
  states of each system as example_SYSTEM.npz (key `s`)."""
  run = files.model
  step = rundir.checkpoint_steps(run)[0]
  staging = target.with_name(f".{target.name}.new")
  shutil.rmtree(staging, ignore_errors=True)
  (staging / rundir.CHECKPOINT_DIR / rundir.CHECKSUMS).mkdir(parents=True)
  for name in ("config.json", "model.json", rundir.REFERENCE):
    shutil.copyfile(run / name, staging / name)
  shipped = staging / rundir.CHECKPOINT_DIR
  shutil.copytree(run / rundir.CHECKPOINT_DIR / str(step), shipped / str(step))
  # orbax's commit notes name the directory they were written to: this machine's, absolute.
  for note in (shipped / str(step)).rglob("commit_success.txt"):
    note.write_text(f"Checkpoint commit was successful to {paths.display(target / note.parent.relative_to(staging))}")
  rundir.record_checksums(shipped, step)
  config = config_lib.from_json((run / "config.json").read_text())
  for system in config.systems:
    s = dataset.load(files.data(system, "test")).s[:EXAMPLE_STATES]
    np.savez(staging / f"example_{system}.npz", s=s)
  a, b = config.systems[0], config.systems[1]
  paths.write_text(staging / "README.md", (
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


def run_experiment(name, workdir, scale="cpu", force=False, policies=None, publish_results=False):
  """Runs experiment `name` (a config in experiments/) at `scale` into `workdir`; returns
  (the evaluation, the analysis summary with the mirror score when there is one) of the
  trained run. `publish_results`: then publish() them, while the workdir is still locked."""
  if name not in EXPERIMENTS:
    raise UserError(f"unknown experiment {name!r}; known: {', '.join(EXPERIMENTS)}")
  config = config_lib.validate(config_lib.load(name, scale))
  policies = dict(policies or {})
  for system in policies:
    if system not in config.systems:
      raise UserError(f"--policy {system}=...: {system!r} is not a system of {name} "
                      f"({', '.join(config.systems)})")
  files = Files(workdir)
  writer = sharding.is_writer()
  stale = _claim(files.root, force) if writer else []
  with paths.locked(files.root, "pipeline run") if writer else contextlib.nullcontext():
    paths.remove(stale)
    manifest = Manifest(files.root) if writer else None
    try:
      if writer:
        check_provenance(name, files, config, policies)
        manifest.record()
      sharding.barrier("workdir")
      results = _stages(config, files, policies, manifest)
      if publish_results and writer:
        publish(name, files.root)
      return results
    finally:
      if writer:
        manifest.record()


def _claim(workdir, force):
  """What --force is to remove from `workdir`: only what the pipeline wrote there (a workdir
  holding anything else is refused); a non-empty folder that is no pipeline's workdir is
  refused too, so that the pipeline never writes among the user's files."""
  if (workdir / "pipeline.json").is_file() and not force:
    return []
  return paths.claim_dir(workdir, force, Manifest(workdir).ours, "the pipeline",
                         hint="it holds no pipeline run (no pipeline.json); choose a new or empty --workdir")


def _stages(config, files, policies, manifest):
  def record():
    """What appeared in the workdir since."""
    if manifest is not None:
      manifest.record()

  def expect(*entries):
    """What a stage is about to write (a kill -9 during it leaves them the pipeline's)."""
    if manifest is not None:
      manifest.expect(*entries)

  start = time.time()
  expect(files.data(config.systems[0], "train"))
  data = stage_data(config, files, policies)
  record()
  expect(files.model)
  model_dir, retrained = stage_train(config, files, data)
  record()
  if not sharding.is_writer():  # the other processes' share ends with training
    return None, None
  run = rundir.load_run(model_dir)
  outputs = stage_outputs(config, files)
  expect(*(f for stage in outputs.values() for f in stage), files.summary)
  plan = Plan(outputs, retrained)
  evaluation = stage_evaluate(config, files, run, data, plan)
  result = None
  if config.outputs.figures or config.outputs.ablation_table:
    latents = None  # the export's arrays, which the analysis decodes; written with the figures
    if config.outputs.figures:
      latents = stage_export(config, files, run, data, plan)
      record()
    result = stage_analysis(config, files, run, data, latents, plan)
    if config.outputs.figures:
      stage_figures(config, files, run, data, evaluation, result, latents, plan)
    if config.outputs.ablation_table:
      stage_ablation_table(config, files, run, data, evaluation, result)
  summary = dict(result.summary) if result is not None else {}
  if config.outputs.mirror:
    summary["mirror"] = stage_mirror(config, files, run, data, plan)
  text = tables.summary_text(config, files.root.name, data, evaluation, summary)
  paths.write_text(files.summary, text + "\n")
  print(text)
  log(f"done in {time.time() - start:.0f} s")
  return evaluation, summary


def main(argv=None):
  parser = cli.Parser(prog="python -m l2cds_jax.pipeline", description=__doc__.split("\n\n")[0])
  parser.add_argument("experiment", help=", ".join(EXPERIMENTS))
  parser.add_argument("--workdir", required=True)
  parser.add_argument("--scale", choices=config_lib.SCALES, default="cpu",
                      help="cpu: sized for a 2-core CPU (default); full: the paper's scale (hours "
                           "on a CPU); smoke: a few steps of every stage, to test the pipeline")
  parser.add_argument("--force", action="store_true",
                      help="start the workdir over (removes only what the pipeline wrote there)")
  parser.add_argument("--policy", action="append", default=[], metavar="SYSTEM=DIR",
                      help="collect SYSTEM with the policy in DIR (default: the shipped one)")
  parser.add_argument("--publish", action="store_true",
                      help="when the run is done, copy its small results into experiments/results/ "
                           "(the make targets do; not a smoke run)")
  sharding.add_cli_flags(parser)
  args = parser.parse_args(argv)
  cache.enable()
  try:
    with errors.sigterm_raises():
      sharding.initialize_from(args)
      policies = {}
      for system, path in dataset.parse_named_files(args.policy, "--policy").items():
        policies[system] = str(path)
      if args.publish and args.scale == "smoke":
        raise UserError("--publish: a smoke run is a test of the pipeline, not a result to publish")
      run_experiment(args.experiment, args.workdir, scale=args.scale, force=args.force,
                     policies=policies, publish_results=args.publish)
      sharding.finish()
  except UserError as e:
    sys.stderr.write(f"pipeline {args.experiment}: error: {e}\n")
    return 2
  except KeyboardInterrupt as e:  # Ctrl-C or SIGTERM: what is finished stays, temporaries go
    sys.stderr.write(f"pipeline {args.experiment}: interrupted; run it again to continue\n")
    return errors.exit_code(e)
  except Exception as e:  # the machine or a path at fault is one line; a bug keeps its traceback
    problem = errors.environment_problem(e)
    if problem is None:
      raise
    sys.stderr.write(f"pipeline {args.experiment}: error: {problem}\n")
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
