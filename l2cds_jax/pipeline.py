"""One experiment end to end: collect -> train -> evaluate -> analyses -> export -> figures.

  python -m l2cds_jax.pipeline walker_ostrich --workdir runs/walker_ostrich [--scale cpu|full|smoke] [--force]

The experiment is a config in experiments/ (its `get_config(scale)` holds the model, the
objective, the data protocol and what to report, at each scale). Every stage writes into the
workdir and is skipped when its output is already there, so an interrupted run continues where
it stopped and nothing finished is redone or lost; `--force` starts the workdir over, removing
only what the pipeline wrote there (the workdir's manifest, .pipeline-manifest, lists it).
A stage is done only when all its outputs are there and whole; one that runs again makes every
later one run again.
"""

import argparse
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

from l2cds_jax import cache, collect, correspond, dataset, errors, evaluate, export, paths, rundir
from l2cds_jax import protocol, render, sharding, systems, tables, train, wedges_experiment
from l2cds_jax import config as config_lib
from l2cds_jax import model as model_lib
from l2cds_jax.errors import UserError
from l2cds_jax.policies.resolve import resolve_policy

EXPERIMENTS = ("walker_ostrich", "walker_pendulum", "walker_ostrich_pendulum", "ablation", "wedges")
ROLLOUT_STEPS = 200


def log(msg):
  print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def write_text(path, text):
  rundir.write_text(path, text)


def save_array(path, **arrays):
  """One array (.npy, under the key "a") or several (.npz), written atomically."""
  with paths.atomic_path(path, force=True) as tmp:
    with open(tmp, "wb") as f:
      np.save(f, arrays["a"]) if path.suffix == ".npy" else np.savez(f, **arrays)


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
    return path.name in self.names or path.name == MANIFEST

  def record(self):
    names = self.names | (self._names() - self.found)
    if names != self.names or not self.path.is_file():
      self.names = names
      write_text(self.path, "".join(f"{n}\n" for n in sorted(names)))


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


def stage_outputs(config, workdir):
  """{stage: the files that make it done}, for the stages after training, in their order."""
  from l2cds_jax import analysis  # scipy (~0.4 s of import): not for a refused command line

  keys = [f"{src}_{dst}" for src, dst in analysis.ordered_pairs(config.systems)]
  a, target = config.systems[0], "_".join(config.systems[1:])
  plots, videos = workdir / "plots", workdir / "videos"
  out = {"evaluate": [workdir / "eval.json"]}
  if config.outputs.figures or config.outputs.ablation_table:
    out["analysis"] = ([workdir / "analysis.json"] + [workdir / f"phase_offsets_{k}.npy" for k in keys]
                       + [workdir / f"perturbation_{k}.npz" for k in keys])
  if config.outputs.figures:
    out["export"] = [workdir / "latents.npz"]
    out["figures"] = [*(plots / f for f in ("latent_pca.png", "perturbation.png", "phase_offsets.png",
                                            "latent_rollout.png", f"{a}_to_{target}.png")),
                      videos / "latent_rollout.mp4", videos / f"{a}_to_{target}.mp4", plots / "DONE"]
  if config.outputs.mirror:
    out["mirror"] = [workdir / "mirror.json", plots / "wedges.png"]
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


# Config keys added after workdirs were first fingerprinted, with their defaults: at the default
# they are left out of the fingerprint, so a workdir made before they existed is still its own.
LATER_KEYS = {("loss", "speed_with_dynamics"): False, ("loss", "speed_target"): 1.0, ("loss", "nn_trim"): 0.0,
              ("train", "members_loop"): "vmap", ("outputs", "video_frames"): 200,
              ("model", "tempo"): False, ("loss", "speed_systems"): "all"}


def fingerprint(config):
  """The config's digest, as `pipeline.json` records it."""
  d = config.to_dict()
  for (section, key), default in LATER_KEYS.items():
    if section in d and d[section].get(key, default) == default:
      d[section].pop(key, None)
  return hashlib.sha1(config_lib.dict_to_json(d).encode()).hexdigest()[:12]


def check_provenance(name, workdir, config, policies):
  """Records what a workdir is made of (experiment, scale, the config's fingerprint, policies);
  refuses to reuse one made otherwise, since every stage reuses the outputs it finds."""
  digest = fingerprint(config)
  wanted = {"experiment": name, "scale": config.scale, "config": digest,
            "policies": dict(sorted(policies.items()))}
  record = workdir / "pipeline.json"
  if record.exists():
    had = rundir.read_json(record, "the pipeline's record of this workdir")
    if had != wanted:
      raise UserError(f"{workdir} was made with {json.dumps(had)}, not {json.dumps(wanted)}; "
                      "pass --force to start it over, or choose another --workdir")
  else:
    write_text(record, json.dumps(wanted, indent=1) + "\n")


def _reusable_data(path, system):
  """The dataset at `path` if it is there and whole, else None (a damaged one is said so)."""
  if not path.exists():
    return None
  try:
    return dataset.load(path, expect_dim=system.state_dim)
  except UserError as e:
    log(f"data: {e}; collecting it again")
    return None


def stage_data(config, workdir, policies):
  """{(system, split): Dataset} for splits train and test, collected or reused."""
  d = config.data
  out = {}
  for i, name in enumerate(config.systems):
    system = systems.get(name)
    policy, policy_name = resolve_policy(system, policies.get(name))
    for split in ("train", "test"):
      path = workdir / "data" / f"{name}_{split}.npz"
      reused = _reusable_data(path, system)
      if reused is not None:
        log(f"data: reusing {path}")
      else:
        plan = protocol.for_split(d, split, index=i)
        log(f"data: collecting {name} {split} ({plan.episodes} episodes x {plan.horizon} steps, seed {plan.seed})")
        collected = collect.collect(system, policy, plan, policy_name=policy_name)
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


def stage_train(config, workdir, data):
  model_dir = workdir / "model"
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
    write_text(model_dir / "DONE", "")
  return model_dir, True


def _trained_on(model_dir, datasets):
  """Whether the run in `model_dir` was trained on exactly these datasets."""
  try:
    saved = rundir.read_json(model_dir / "model.json", "the run's model description").get("data", {})
  except (UserError, AttributeError):
    return False
  return all(saved.get(n) == train._fingerprint(d) for n, d in datasets.items())


def stage_evaluate(config, workdir, run, data, plan):
  out = workdir / "eval.json"
  if not plan.reuse("evaluate"):
    log("evaluate: MSNN of every path, sampling floors, latent overlap")
    result = evaluate.evaluate(run, {n: data[n, "test"].s for n in config.systems},
                               references={n: data[n, "train"].s for n in config.systems})
    write_text(out, json.dumps(result, indent=1))
  return rundir.read_json(out, "the evaluation")


def stage_analysis(config, workdir, run, data, plan):
  """Phase consistency (every member), the appendix-B perturbation regression (member 0) for
  every ordered pair of systems, and the gait of member 0's decoded latent rollout."""
  from l2cds_jax import analysis  # scipy: as in stage_outputs

  out = workdir / "analysis.json"
  if plan.reuse("analysis"):
    return rundir.read_json(out, "the analysis")
  log("analysis: phase consistency, perturbation regression, latent rollout gait")
  tests = {n: data[n, "test"] for n in config.systems}
  result = {"phase": {}, "perturbation": {}, "rollout": {}}
  for src, dst in analysis.ordered_pairs(config.systems):
    key = f"{src}>{dst}"
    per_member = {}
    for i, m in enumerate(run.members):
      off = analysis.phase_offsets(run, src, dst, tests[src].s, tests[src].phase, tests[dst].s,
                                   tests[dst].phase, member=i)
      per_member[m.name] = {**analysis.phase_consistency(off), "group": m.group}
      if i == 0:
        save_array(workdir / f"phase_offsets_{src}_{dst}.npy", a=off)
    result["phase"][key] = per_member
    reg = analysis.perturbation_regression(
        run, src, dst, tests[src].s, push_index_source=systems.get(src).push_index,
        push_index_target=systems.get(dst).push_index,
        width=protocol.Protocol().resolved(systems.get(src)).push_scale or 1.0)
    save_array(workdir / f"perturbation_{src}_{dst}.npz", x=reg.pop("x"), y=reg.pop("y"))
    result["perturbation"][key] = reg
  start = config.systems[0]
  lat = export.export(run, {n: tests[n].s for n in config.systems}, ROLLOUT_STEPS, start)
  result["rollout"] = {"start": f"{start}:0", "steps": ROLLOUT_STEPS, "systems": {
      n: analysis.rollout_gait(lat[f"rollout_{n}"], tests[n].state_names, tests[n].s,
                               cycle_steps=systems.cycle_steps(n))
      for n in config.systems}}
  write_text(out, json.dumps(result, indent=1))
  return result


def stage_export(config, workdir, run, data, plan):
  out = workdir / "latents.npz"
  if not plan.reuse("export"):
    log(f"export: latent codes of the test states and a {ROLLOUT_STEPS}-step latent rollout")
    arrays = export.export(run, {n: data[n, "test"].s for n in config.systems}, ROLLOUT_STEPS,
                           config.systems[0])
    with paths.atomic_path(out, force=True) as tmp:
      with open(tmp, "wb") as f:
        np.savez(f, **arrays)
  return out


def stage_figures(config, workdir, run, data, evaluation, result, plan):
  from l2cds_jax import viz  # matplotlib (~0.5 s of import): only when figures are drawn

  plots = workdir / "plots"
  if plan.reuse("figures"):
    return
  plots.mkdir(parents=True, exist_ok=True)
  log("figures: latent field, perturbation, phase offsets, filmstrips, videos")
  params = rundir.member_params(run, 0)
  lat = np.load(workdir / "latents.npz")
  names = tuple(config.systems)
  codes = {n: lat[f"z_{n}"] for n in names}
  field = jax.jit(lambda z: model_lib.dynamics(run.spec, params, z))
  knn = evaluation["latent_overlap"]["members"][run.members[0].name]
  viz.plot_latent(codes, lat["rollout_z"], field, plots / "latent_pca.png", knn_accuracy=knn)
  regs = {}
  for key in result["perturbation"]:
    src, dst = key.split(">")
    xy = np.load(workdir / f"perturbation_{src}_{dst}.npz")
    regs[key] = {**result["perturbation"][key], "x": xy["x"], "y": xy["y"]}
  viz.plot_perturbation(regs, plots / "perturbation.png")
  viz.plot_phase_offsets({key: np.load(workdir / f"phase_offsets_{key.replace('>', '_')}.npy")
                          for key in result["phase"]}, plots / "phase_offsets.png")
  # Appendix A: the latent rollout decoded into every system.
  frames = min(60, int(config.outputs.video_frames))
  decoded = {n: viz.render_states(systems.get(n), lat[f"rollout_{n}"][:frames]) for n in names}
  render.save_filmstrip([decoded[n][::6][:10] for n in names], plots / "latent_rollout.png",
                        labels=[f"t={t}" for t in range(0, frames, 6)], row_labels=list(names))
  videos = workdir / "videos"
  videos.mkdir(exist_ok=True)
  render.save_video(viz.side_by_side([decoded[n] for n in names]), videos / "latent_rollout.mp4")
  # Qualitative: the first system under its policy, with pushes, beside its correspondences.
  a = names[0]
  test = data[a, "test"]
  s_src = test.s[test.episode == test.episode[0]][:int(config.outputs.video_frames)]
  frames = viz.side_by_side([viz.render_states(systems.get(a), s_src)]
                            + [viz.render_states(systems.get(b), correspond.correspond(run, a, b, s_src))
                               for b in names[1:]])
  target = "_".join(names[1:])
  render.save_video(frames, videos / f"{a}_to_{target}.mp4")
  shown = list(range(0, min(len(frames), 100), 10))
  render.save_filmstrip(frames[shown], plots / f"{a}_to_{target}.png", labels=[f"t={t}" for t in shown])
  write_text(plots / "DONE", "")


def stage_ablation_table(config, workdir, run, data, evaluation, result):
  """Writes the ablation table into the workdir and, for a real run, into experiments/results/."""
  n_train = {n: len(data[n, "train"]) for n in config.systems}
  note = (f"Measured by `make ablation` (scale `{config.scale}`): {len(run.members)} members in one "
          f"vmapped program, {run.step} steps at batch {config.train.batch_size}, "
          f"{', '.join(f'{v} {k} transitions' for k, v in n_train.items())}; MSNN on n = "
          f"{evaluation['n']} test states (seed {config.data.test_seed}), mean ± std over seeds; "
          "a cross path's floor is the MSNN between the target's test set and as many of its "
          "training states; R is the phase consistency of each cross projection (1 = constant "
          "timing); 5-NN is the accuracy of telling the systems apart from their test codes "
          "(0.5 = fused, 1 = disjoint).")
  text = tables.ablation_markdown(evaluation, result, note)
  write_text(workdir / "ablation.md", text)
  if config.scale != "smoke":
    target = paths.EXPERIMENTS_DIR / "results" / "ablation_walker_ostrich.md"
    write_text(target, text)
    log(f"table: wrote {target.relative_to(paths.REPO_DIR)}")
  print(text)


def stage_mirror(config, workdir, run, data, plan):
  """The wedges' true correspondence is the mirror map: score every member against it."""
  out = workdir / "mirror.json"
  if plan.reuse("mirror"):
    return rundir.read_json(out, "the mirror score")
  a, b = config.systems
  result = wedges_experiment.score(run, data[a, "train"], data[b, "train"], data[a, "test"].s,
                                   data[b, "test"].s, workdir / "plots" / "wedges.png")
  write_text(out, json.dumps(result, indent=1))
  return result


def publish(name, workdir):
  """Copies the small results (figures, JSON, summary) to experiments/results/NAME/, where they
  are committed; datasets, checkpoints and videos stay in the workdir."""
  target = paths.EXPERIMENTS_DIR / "results" / name
  target.mkdir(parents=True, exist_ok=True)
  for src in [workdir / "eval.json", workdir / "analysis.json", workdir / "mirror.json",
              workdir / "summary.txt", *sorted((workdir / "plots").glob("*.png"))]:
    if src.exists():
      shutil.copyfile(src, target / src.name)
  log(f"published figures and results to {target.relative_to(paths.REPO_DIR)}")


def summary(config, workdir, data, evaluation, result):
  lines = [f"== {workdir.name} (scale {config.scale}, {evaluation['step']} training steps) =="]
  for n in config.systems:
    meta = data[n, "train"].meta
    lines.append(f"data {n}: {meta['episodes']} episodes x {meta['horizon']} steps, policy "
                 f"{meta['policy']}, {meta.get('fallen_episodes', 0)} episodes fell"
                 + (" (reset, not recorded)" if meta.get("reset_on_fall") else ""))
  lines.append(f"MSNN (raw state space, n={evaluation.get('n')}), mean ± std over members"
               " (cross paths: / the target's sampling floor):")
  for key, v in evaluation["paths"].items():
    tail = f"   floor {v['floor']:.3f}, ratio {v['ratio']:.2f}" if "ratio" in v else ""
    lines.append(f"  {key:<32} {v['mean']:8.3f} ± {v['std']:.3f}{tail}")
  lo = evaluation["latent_overlap"]
  lines.append(f"latent {lo['k']}-NN accuracy: {lo['mean']:.3f} (chance {lo['chance']:.2f} = fused, 1 = disjoint)")
  for key, members in result.get("phase", {}).items():
    rs = [m["R"] for m in members.values()]
    lines.append(f"phase consistency {key}: R = {np.mean(rs):.3f} (1 = constant timing)")
  for key, r in result.get("perturbation", {}).items():
    w = r["within_state"]
    lines.append(f"perturbation {key}: within-state slope {w['beta']:.3f} (p = {w['p']:.1e}, "
                 f"{w['n_states']} states); pooled beta = {r['no_intercept']['beta']:.3f}, "
                 f"beta1 = {r['intercept']['beta1']:.3f}")
  for n, g in result.get("rollout", {}).get("systems", {}).items():
    extra = "".join(f", {k} {g[k]:.2f}" for k in ("mean_vx", "min_height") if k in g)
    lines.append(f"latent rollout decoded into {n}: period {g['period']:.1f} steps, amplitude "
                 f"{g['amplitude']:.2f} of the data's{extra}")
  text = "\n".join(lines)
  write_text(workdir / "summary.txt", text + "\n")
  print(text)


def run_experiment(name, workdir, scale="cpu", force=False, policies=None):
  """Runs experiment `name` (a config in experiments/) at `scale` into `workdir`."""
  if name not in EXPERIMENTS:
    raise UserError(f"unknown experiment {name!r}; known: {', '.join(EXPERIMENTS)}")
  config = config_lib.validate(config_lib.load(name, scale))
  policies = dict(policies or {})
  for system in policies:
    if system not in config.systems:
      raise UserError(f"--policy {system}=...: {system!r} is not a system of {name} "
                      f"({', '.join(config.systems)})")
  workdir = pathlib.Path(workdir)
  writer = sharding.is_writer()
  stale = _claim(workdir, force) if writer else []
  with paths.locked(workdir, "pipeline run") if writer else contextlib.nullcontext():
    paths.remove(stale)
    manifest = Manifest(workdir) if writer else None
    try:
      if writer:
        check_provenance(name, workdir, config, policies)
        manifest.record()
      sharding.barrier("workdir")
      return _stages(name, config, workdir, policies, manifest)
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


def _stages(name, config, workdir, policies, manifest):
  def record():
    if manifest is not None:
      manifest.record()

  start = time.time()
  data = stage_data(config, workdir, policies)
  record()
  model_dir, retrained = stage_train(config, workdir, data)
  record()
  if not sharding.is_writer():  # the other processes' share ends with training
    return None, None
  run = rundir.load_run(model_dir)
  plan = Plan(stage_outputs(config, workdir), retrained)
  evaluation = stage_evaluate(config, workdir, run, data, plan)
  result = {}
  if config.outputs.figures or config.outputs.ablation_table:
    result = stage_analysis(config, workdir, run, data, plan)
  if config.outputs.figures:
    stage_export(config, workdir, run, data, plan)
    record()
    stage_figures(config, workdir, run, data, evaluation, result, plan)
  if config.outputs.ablation_table:
    stage_ablation_table(config, workdir, run, data, evaluation, result)
  if config.outputs.mirror:
    result["mirror"] = stage_mirror(config, workdir, run, data, plan)
  summary(config, workdir, data, evaluation, result)
  if config.scale != "smoke":
    publish(name, workdir)
  log(f"done in {time.time() - start:.0f} s")
  return evaluation, result


class _Parser(argparse.ArgumentParser):
  def error(self, message):
    sys.stderr.write(f"{self.prog}: error: {message} (see --help)\n")
    sys.exit(2)


def main(argv=None):
  parser = _Parser(prog="python -m l2cds_jax.pipeline", description=__doc__.split("\n\n")[0])
  parser.add_argument("experiment", help=", ".join(EXPERIMENTS))
  parser.add_argument("--workdir", required=True)
  parser.add_argument("--scale", choices=config_lib.SCALES, default="cpu",
                      help="cpu: sized for a 2-core CPU (default); full: the paper's scale (hours "
                           "on a CPU); smoke: a few steps of every stage, to test the pipeline")
  parser.add_argument("--force", action="store_true",
                      help="start the workdir over (removes only what the pipeline wrote there)")
  parser.add_argument("--policy", action="append", default=[], metavar="SYSTEM=DIR",
                      help="collect SYSTEM with the policy in DIR (default: the shipped one)")
  sharding.add_cli_flags(parser)
  args = parser.parse_args(argv)
  cache.enable()
  try:
    with errors.sigterm_raises():
      sharding.initialize_from(args)
      policies = {}
      for system, path in dataset.parse_named_files(args.policy, "--policy").items():
        policies[system] = str(path)
      run_experiment(args.experiment, args.workdir, scale=args.scale, force=args.force,
                     policies=policies)
  except UserError as e:
    sys.stderr.write(f"pipeline {args.experiment}: error: {e}\n")
    return 2
  except KeyboardInterrupt as e:  # Ctrl-C or SIGTERM: what is finished stays, temporaries go
    sys.stderr.write(f"pipeline {args.experiment}: interrupted; run it again to continue\n")
    return errors.exit_code(e)
  return 0


if __name__ == "__main__":
  sys.exit(main())
