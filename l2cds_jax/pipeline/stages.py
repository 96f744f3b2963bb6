"""One experiment end to end: collect -> train -> evaluate -> export -> analyses -> figures.

  l2cds pipeline walker_ostrich --workdir runs/walker_ostrich [--scale cpu|full|smoke] [--force] [--publish]

The experiment is a config in experiments/ (its `get_config(scale)` holds the model, the
objective, the data protocol and what to report, at each scale). Every stage writes into the
workdir and is skipped when its output is already there (stage_cache.py), so an interrupted run
continues where it stopped and nothing finished is redone or lost; `--force` starts the workdir
over. Stages hand their results to later ones as values; artefacts.py names the files, report.py
computes and draws. `--publish` (the make targets pass it) then copies the small results into
experiments/results/ (publish.py); without it a run writes nothing outside its workdir. The
command line is cli/pipeline.py; this module knows nothing of it.
"""

import time

import numpy as np

from l2cds_jax import systems
from l2cds_jax.errors import UserError
from l2cds_jax.io import writing
from l2cds_jax.runtime import hosts
from l2cds_jax.data import collect, dataset, protocol
from l2cds_jax.config import loader as config_lib
from l2cds_jax.core import export, checkpoint, restarts, rundir, train
from l2cds_jax.policies.resolve import resolve_policy
from l2cds_jax.evaluation import mirror
from l2cds_jax.pipeline import publish, report, stage_cache, tables
from l2cds_jax.pipeline.artefacts import Analysis, Files, save_array, save_json
from l2cds_jax.pipeline.progress import log

ROLLOUT_STEPS = 200


def stage_data(config, files, policies):
  """{(system, split): Dataset} for splits train and test, collected or reused."""
  out = {}
  for i, name in enumerate(config.systems):
    system = systems.get(name)
    policy, policy_name = resolve_policy(system, policies.get(name))
    for split in ("train", "test"):
      path = files.data(name, split)
      plan = protocol.for_split(config.data, split, index=i)
      out[name, split] = stage_cache.reusable_data(path, system, plan)
      if out[name, split] is not None:
        log(f"data: reusing {path}")
        continue
      log(f"data: collecting {name} {split} ({plan.episodes} episodes x {plan.horizon} steps, seed {plan.seed})")
      # Both splits run chunks of one size, so the test split reuses the training one's program.
      chunk = min(protocol.CHUNK, int(config.data.train_episodes))
      collected = collect.collect(system, policy, plan, chunk=chunk, pad=True, policy_name=policy_name)
      if hosts.is_writer():
        dataset.save(path, collected, force=True)  # a damaged one of ours goes
      hosts.barrier(f"data {path}")  # a multi-host run shares its workdir
      out[name, split] = dataset.load(path, expect_dim=system.state_dim)
  for note in filter(None, (report.falls(name, out[name, "train"].meta) for name in config.systems)):
    log(f"data: {note}")
  return out


def stage_train(config, files, data):
  """The trained run's directory, and whether it was trained now (not reused)."""
  model_dir = files.model
  same_data = stage_cache.trained_on(model_dir, {n: data[n, "train"] for n in config.systems})
  steps = checkpoint.checkpoint_steps(model_dir)
  if (model_dir / "DONE").is_file() and same_data and steps:
    log(f"train: reusing {model_dir}")
    return model_dir, False
  (model_dir / "DONE").unlink(missing_ok=True)
  # A run stopped among its restarts' candidates has their checkpoints only.
  resume = same_data and bool(steps or checkpoint.checkpoint_steps(model_dir / restarts.DIR))
  t = config.train
  log(f"train: {len(config.runs)} member(s), {t.steps} steps at batch {t.batch_size}"
      + (f", {t.candidates} candidates each to step {t.choose_at}" if t.candidates > 1 else "")
      + (" (resuming)" if resume else ""))
  start = time.time()
  # Killed before its first checkpoint: nothing to keep, so start over.
  train.train(config, model_dir, {n: data[n, "train"] for n in config.systems},
              resume=resume, force=not resume)
  log(f"train: {time.time() - start:.0f} s")
  if hosts.is_writer():
    writing.write_text(model_dir / "DONE", "")
  return model_dir, True


def stage_evaluate(config, files, run, data, plan):
  """eval.json: MSNN of every path with the sampling floors, and the latent overlap."""
  if plan.reuse("evaluate"):
    return rundir.read_json(files.eval, "the evaluation")
  log("evaluate: MSNN of every path, sampling floors, latent overlap")
  result = report.evaluation(config, run, data)
  save_json(files.eval, result)
  return result


def stage_analysis(config, files, run, data, latents, plan):
  """Phase consistency (every member), the appendix-B perturbation regression (member 0) for
  every ordered pair of systems, and the gait of member 0's decoded latent rollout (from
  `latents`, the export's arrays; computed here when None). An Analysis."""
  if plan.reuse("analysis"):
    return Analysis.load(files)
  if latents is None:
    latents = export_arrays(config, run, data)
  log("analysis: phase consistency, perturbation regression, latent rollout gait")
  result = report.analyse(config, run, data, latents, ROLLOUT_STEPS)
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
  save_array(files.latents, **arrays)
  return arrays


def stage_figures(config, files, run, data, evaluation, result, latents, plan):
  """The figures and videos (report.draw_figures), then their DONE marker."""
  if plan.reuse("figures"):
    return
  files.plots.mkdir(parents=True, exist_ok=True)
  log("figures: latent field, perturbation, phase offsets, filmstrips, videos")
  report.draw_figures(config, files, run, data, evaluation, result, latents)
  writing.write_text(files.figures_done, "")


def stage_ablation_table(config, files, run, data, evaluation, result):
  """The ablation table (tables.py), written into the workdir; returns its text."""
  n_train = {n: len(data[n, "train"]) for n in config.systems}
  text = tables.ablation_markdown(evaluation, result.summary, tables.ablation_note(
      config.scale, len(run.members), run.step, config.train.batch_size, n_train, evaluation["n"],
      config.data.test_seed))
  writing.write_text(files.ablation, text)
  print(text)
  return text


def stage_mirror(config, files, run, data, plan):
  """The wedges' true correspondence is the mirror map: score every member against it
  (evaluation/mirror.py) and draw the member of the lowest error (figures.plot_wedges)."""
  if plan.reuse("mirror"):
    return rundir.read_json(files.mirror, "the mirror score")
  from l2cds_jax.pipeline import figures  # matplotlib (~0.5 s of import): only when figures are drawn

  a, b = config.systems
  result = mirror.score(run, data[a, "test"].s, data[b, "test"].s)
  figures.plot_wedges(run, data[a, "train"], data[b, "train"], data[a, "test"].s, files.mirror_plot,
                      member=rundir.member_index(run, result["drawn"]), caption=tables.mirror_caption(result))
  print("\n".join(tables.mirror_lines(result)))
  save_json(files.mirror, result)
  return result


def run_experiment(name, workdir, scale="cpu", force=False, policies=None, publish_results=False,
                   overrides=(), seeds=None):
  """Runs experiment `name` (a config in experiments/) at `scale` into `workdir`; returns
  (the evaluation, the analysis summary with the mirror score when there is one) of the
  trained run. `publish_results`: then publish() them, while the workdir is still locked.
  `overrides`: `--config.a.b=v` arguments applied to the experiment's config (not published);
  `seeds`: N seeds of the experiment's runs as its members (config.with_seeds), trained
  together and scored one by one."""
  known = config_lib.experiment_names()
  if name not in known:
    raise UserError(f"unknown experiment {name!r}; known: {', '.join(known)}")
  if overrides and publish_results:
    raise UserError("--publish: a run with --config overrides is not the experiment's result; "
                    "leave out one or the other")
  config = config_lib.from_file(name, scale)
  if seeds is not None:
    config = config_lib.with_seeds(config, seeds)
  config = config_lib.validate(config_lib.apply_overrides(config, overrides))
  policies = dict(policies or {})
  for system in policies:
    if system not in config.systems:
      raise UserError(f"--policy {system}=...: {system!r} is not a system of {name} "
                      f"({', '.join(config.systems)})")
  files = Files(workdir)
  with stage_cache.opened(name, files, config, policies, force) as manifest:
    hosts.barrier("workdir")
    results = _stages(config, files, policies, manifest)
    if publish_results and hosts.is_writer():
      publish.publish(name if seeds is None else f"{name}_seeds{seeds}", files.root,
                      ship=seeds is None)
    return results


def _stages(config, files, policies, manifest):
  """The stages in their order; `manifest` records what each is about to write (a kill -9
  during it leaves them the pipeline's), then what appeared in the workdir since."""
  start = time.time()
  manifest.expect(files.data(config.systems[0], "train").parent)  # data/: every system's splits
  data = stage_data(config, files, policies)
  manifest.record()
  manifest.expect(files.model)
  model_dir, retrained = stage_train(config, files, data)
  manifest.record()
  if not hosts.is_writer():  # the other processes' share ends with training
    return None, None
  run = rundir.load_run(model_dir)
  outputs = stage_cache.stage_outputs(config, files)
  manifest.expect(*(f for stage in outputs.values() for f in stage), files.summary)
  plan = stage_cache.Plan(outputs, retrained, files.root)
  evaluation = stage_evaluate(config, files, run, data, plan)
  result = None
  if config.outputs.figures or config.outputs.ablation_table:
    latents = None  # the export's arrays, which the analysis decodes; written with the figures
    if config.outputs.figures:
      latents = stage_export(config, files, run, data, plan)
      manifest.record()
    result = stage_analysis(config, files, run, data, latents, plan)
    if config.outputs.figures:
      stage_figures(config, files, run, data, evaluation, result, latents, plan)
    if config.outputs.ablation_table:
      stage_ablation_table(config, files, run, data, evaluation, result)
  summary = dict(result.summary) if result is not None else {}
  if config.outputs.mirror:
    summary["mirror"] = stage_mirror(config, files, run, data, plan)
  plan.finish()
  text = tables.summary_text(config, files.root.name, data, evaluation, summary, restarts.read_choice(files.model))
  writing.write_text(files.summary, text + "\n")
  print(text)
  log(f"done in {time.time() - start:.0f} s")
  return evaluation, summary
