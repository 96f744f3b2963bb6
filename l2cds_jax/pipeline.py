"""One experiment end to end: collect -> train -> evaluate -> export -> analyses -> figures.

  python -m l2cds_jax.pipeline walker_ostrich --workdir runs/walker_ostrich [--scale cpu|full|smoke] [--force]

Every stage writes into the workdir and is skipped when its output is already there, so an
interrupted run continues where it stopped and nothing finished is redone or lost; `--force`
starts the workdir over. The CPU default is sized to finish in about 30 minutes on 2 cores;
`--scale full` runs the paper's scale (DESIGN.md: 100k transitions per system, 72k steps at batch 4096).
"""

import argparse
import dataclasses
import json
import pathlib
import shutil
import sys
import time

import numpy as np

from l2cds_jax import cli, dataset, paths, systems
from l2cds_jax.errors import UserError

TEST_SEED = 1000  # test data: another seed, otherwise the same protocol
TEST_EPISODES = 5  # x 200 steps = the paper's n = 1000 test states
# A few steps of everything, for the pipeline's own test: not a result.
SMOKE = dict(episodes=2, test_episodes=1, horizon=40, burn_in=5, overrides=(
    "--config.train.steps=2", "--config.train.batch_size=64", "--config.train.checkpoint_every=1",
    "--config.train.log_every=1", "--config.model.hidden=(32,32)"))


@dataclasses.dataclass(frozen=True)
class Experiment:
  config: str                      # a name in experiments/
  systems: tuple[str, ...]
  cpu_overrides: tuple[str, ...]   # --config.* overrides of the CPU default size
  cpu_episodes: int = 500          # training episodes per system (x 200 steps)
  figures: bool = True             # latent, perturbation, videos (off for the ablation)
  table: str | None = None         # results file for the ablation table, under experiments/


# The CPU defaults trade batch size for steps: RAdam's step size does not grow with the batch,
# and with FD/PV weighted 1e3 the loss sits on a plateau (PV stuck near 3) for a seed-dependent
# number of steps before AE and NN can work (seed 0: 2,000-3,000 steps at batch 4096 and 2048
# alike; in the ablation at batch 256, 2,400 to over 4,500; see the README's results).
EXPERIMENTS = {
    "walker_ostrich": Experiment(
        "walker_ostrich", ("walker2d", "ostrich2d"),
        ("--config.train.steps=16000", "--config.train.batch_size=2048",
         "--config.train.checkpoint_every=2000")),
    "walker_pendulum": Experiment(
        "walker_pendulum", ("walker2d", "pendulum"),
        ("--config.train.steps=6000", "--config.train.batch_size=2048",
         "--config.train.checkpoint_every=1000")),
    "ablation": Experiment(
        "ablation", ("walker2d", "ostrich2d"),
        ("--config.train.steps=4500", "--config.train.batch_size=256",
         "--config.train.checkpoint_every=500"), figures=False,
        table="results/ablation_walker_ostrich.md"),
}


def log(msg):
  print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def call(argv):
  """Runs an `l2cds` verb in this process; a failure stops the pipeline with its message."""
  rc = cli.main(argv)
  if rc != 0:
    raise UserError(f"stage `l2cds {' '.join(argv[:1])}` failed (exit code {rc}); see above")


def write_text(path, text):
  """Atomic: a run killed mid-write leaves the old file or none, never half of one."""
  with paths.atomic_path(path, force=True) as tmp:
    tmp.write_text(text)


def check_provenance(name, workdir, scale, policies):
  """Records what a workdir is made of; refuses to reuse one made with other settings, since
  every stage reuses the outputs it finds."""
  wanted = {"experiment": name, "scale": scale, "policies": dict(sorted(policies.items()))}
  record = workdir / "pipeline.json"
  if record.exists():
    had = json.loads(record.read_text())
    if had != wanted:
      raise UserError(f"{workdir} was made with {json.dumps(had)}, not {json.dumps(wanted)}; "
                      "pass --force to start it over, or choose another --workdir")
  else:
    write_text(record, json.dumps(wanted, indent=1) + "\n")


def stage_data(exp, workdir, scale, policies):
  files = {}
  train_episodes = {"full": 500, "cpu": exp.cpu_episodes, "smoke": SMOKE["episodes"]}[scale]
  test_episodes = SMOKE["test_episodes"] if scale == "smoke" else TEST_EPISODES
  for name in exp.systems:
    for split, seed, episodes in (("train", 0, train_episodes), ("test", TEST_SEED, test_episodes)):
      out = workdir / "data" / f"{name}_{split}.npz"
      files[name, split] = out
      if out.exists():
        log(f"data: reusing {out}")
        continue
      horizon = SMOKE["horizon"] if scale == "smoke" else 200
      log(f"data: collecting {name} {split} ({episodes} episodes x {horizon} steps, seed {seed})")
      call(["collect", "--system", name, "--episodes", str(episodes), "--seed", str(seed),
            "--out", str(out),
            *(("--horizon", str(SMOKE["horizon"]), "--burn-in", str(SMOKE["burn_in"]))
              if scale == "smoke" else ()),
            *(("--policy", policies[name]) if name in policies else ())])
  fell = {n: dataset.load(files[n, "train"]).meta.get("fallen_episodes", 0) for n in exp.systems}
  for n, f in fell.items():
    if f:
      log(f"data: WARNING {f} of the {n} training episodes fell (a policy that falls under "
          "the protocol's noise and pushes, or none): falls are part of the data")
  return files


def stage_train(exp, workdir, files, scale):
  model_dir = workdir / "model"
  if (model_dir / "DONE").exists():
    log(f"train: reusing {model_dir}")
    return model_dir
  argv = ["train", "--config", exp.config, "--workdir", str(model_dir)]
  argv += [f"--data={n}={files[n, 'train']}" for n in exp.systems]
  checkpoints = model_dir / "checkpoints"
  if checkpoints.is_dir() and any(p.name.isdigit() for p in checkpoints.iterdir()):
    argv.append("--resume")  # continue an interrupted run from its last checkpoint
  elif model_dir.exists():
    argv.append("--force")   # killed before its first checkpoint: nothing to keep
  argv += {"full": [], "cpu": list(exp.cpu_overrides), "smoke": list(SMOKE["overrides"])}[scale]
  log(f"train: {' '.join(argv[1:])}")
  call(argv)
  write_text(model_dir / "DONE", "")
  return model_dir


def stage_evaluate(exp, workdir, model_dir, files):
  out = workdir / "eval.json"
  if not out.exists():
    log("evaluate: MSNN for every path")
    call(["evaluate", "--workdir", str(model_dir), "--out", str(out)]
         + [f"--test={n}={files[n, 'test']}" for n in exp.systems])
  return json.loads(out.read_text())


def stage_export(exp, workdir, model_dir, files):
  out = workdir / "latents.npz"
  if not out.exists():
    log("export: latent codes of the test states and a 200-step latent rollout")
    call(["export", "--workdir", str(model_dir), "--steps", "200", "--out", str(out)]
         + [f"--data={n}={files[n, 'test']}" for n in exp.systems])
  return out


def stage_analysis(exp, workdir, model_dir, files):
  """Phase consistency for every member and direction; perturbation regression (member 0)."""
  from l2cds_jax import analysis, train

  out = workdir / "analysis.json"
  if out.exists():
    return json.loads(out.read_text())
  log("analysis: phase consistency and perturbation regression")
  run = train.load_run(model_dir)
  tests = {n: dataset.load(files[n, "test"]) for n in exp.systems}
  result = {"phase": {}, "perturbation": {}}
  a, b = exp.systems
  for src, dst in ((a, b), (b, a)):
    key = f"{src}>{dst}"
    per_member = {}
    for i, m in enumerate(run.members):
      off = analysis.phase_offsets(run, src, dst, tests[src].s, tests[src].phase, tests[dst].s,
                                   tests[dst].phase, member=i)
      per_member[m.name] = {**analysis.phase_consistency(off), "group": m.group}
      if i == 0:
        np.save(workdir / f"phase_offsets_{src}_{dst}.npy", off)
    result["phase"][key] = per_member
    reg = analysis.perturbation_regression(
        run, src, dst, tests[src].s, push_index_source=systems.get(src).push_index,
        push_index_target=systems.get(dst).push_index, width=systems.get(src).push_scale or 1.0)
    np.savez(workdir / f"perturbation_{src}_{dst}.npz", x=reg.pop("x"), y=reg.pop("y"))
    result["perturbation"][key] = reg
  write_text(out, json.dumps(result, indent=1))
  return result


def stage_figures(exp, workdir, model_dir, files, result):
  import jax

  from l2cds_jax import correspond, model, render, train, viz

  plots = workdir / "plots"
  if (plots / "DONE").exists():
    return
  plots.mkdir(parents=True, exist_ok=True)
  log("figures: latent field, perturbation, phase offsets, filmstrips, videos")
  run = train.load_run(model_dir)
  params = train.member_params(run, 0)
  lat = np.load(workdir / "latents.npz")
  a, b = exp.systems
  codes = {n: lat[f"z_{n}"] for n in exp.systems}
  field = jax.jit(lambda z: model.dynamics(run.spec, params, z))
  viz.plot_latent(codes, lat["rollout_z"], field, plots / "latent_pca.png")
  regs = {}
  for key in result["perturbation"]:
    src, dst = key.split(">")
    xy = np.load(workdir / f"perturbation_{src}_{dst}.npz")
    regs[key] = {**result["perturbation"][key], "x": xy["x"], "y": xy["y"]}
  viz.plot_perturbation(regs, plots / "perturbation.png")
  viz.plot_phase_offsets({f"{s}>{d}": np.load(workdir / f"phase_offsets_{s}_{d}.npy")
                          for s, d in ((a, b), (b, a))}, plots / "phase_offsets.png")
  # Appendix A: the latent rollout decoded into both systems.
  decoded = {n: viz.render_states(systems.get(n), lat[f"rollout_{n}"][:60]) for n in exp.systems}
  render.save_filmstrip([decoded[n][::6][:10] for n in exp.systems], plots / "latent_rollout.png",
                        labels=[f"t={t}" for t in range(0, 60, 6)], row_labels=list(exp.systems))
  videos = workdir / "videos"
  videos.mkdir(exist_ok=True)
  render.save_video(viz.side_by_side([decoded[n] for n in exp.systems]), videos / "latent_rollout.mp4")
  # Qualitative: the source under its policy, with pushes, beside its corresponded states.
  test = dataset.load(files[a, "test"])
  s_src = test.s[test.episode == test.episode[0]]
  s_dst = correspond.correspond(run, a, b, s_src)
  frames = viz.side_by_side([viz.render_states(systems.get(a), s_src),
                             viz.render_states(systems.get(b), s_dst)])
  render.save_video(frames, videos / f"{a}_to_{b}.mp4")
  shown = list(range(0, min(len(frames), 100), 10))
  render.save_filmstrip(frames[shown], plots / f"{a}_to_{b}.png", labels=[f"t={t}" for t in shown])
  write_text(plots / "DONE", "")


def stage_table(exp, workdir, evaluation, result, scale):
  """Writes the ablation table into the workdir and, for a real run, into experiments/."""
  from l2cds_jax import tables, train

  run = train.load_run(workdir / "model")
  config = json.loads((workdir / "model" / "config.json").read_text())
  n_train = {n: len(dataset.load(workdir / "data" / f"{n}_train.npz")) for n in exp.systems}
  note = (f"Measured by `make ablation` (scale `{scale}`): {len(run.members)} members in one vmapped "
          f"program, {run.step} steps at batch {config['train']['batch_size']}, "
          f"{', '.join(f'{v} {k} transitions' for k, v in n_train.items())}; MSNN on n = "
          f"{evaluation['n']} test states (seed {TEST_SEED}), mean ± std over seeds; R is the "
          "phase consistency of each cross projection (1 = constant timing).")
  text = tables.ablation_markdown(evaluation, result, note)
  write_text(workdir / "ablation.md", text)
  if scale != "smoke":
    target = paths.EXPERIMENTS_DIR / exp.table
    write_text(target, text)
    log(f"table: wrote {target}")
  print(text)


def publish(name, workdir):
  """Copies the small results (figures, JSON, summary) to experiments/results/NAME/, where they
  are committed; datasets, checkpoints and videos stay in the workdir."""
  target = paths.EXPERIMENTS_DIR / "results" / name
  target.mkdir(parents=True, exist_ok=True)
  for src in [workdir / "eval.json", workdir / "analysis.json", workdir / "summary.txt",
              *sorted((workdir / "plots").glob("*.png"))]:
    if src.exists():
      shutil.copyfile(src, target / src.name)
  log(f"published figures and results to {target}")


def summary(exp, workdir, evaluation, result, scale):
  lines = [f"== {exp.config} (scale {scale}, {evaluation['step']} training steps): results in {workdir} =="]
  for n in exp.systems:
    meta = dataset.load(workdir / "data" / f"{n}_train.npz").meta
    lines.append(f"data {n}: {meta['episodes']} episodes x {meta['horizon']} steps, policy "
                 f"{meta['policy']}, {meta.get('fallen_episodes', 0)} episodes fell")
  lines.append(f"MSNN (raw state space, n={evaluation.get('n')}), mean ± std over members:")
  for key, v in evaluation["paths"].items():
    lines.append(f"  {key:<32} {v['mean']:8.3f} ± {v['std']:.3f}")
  for key, members in result["phase"].items():
    rs = [m["R"] for m in members.values()]
    lines.append(f"phase consistency {key}: R = {np.mean(rs):.3f} (1 = constant timing)")
  for key, r in result["perturbation"].items():
    w = r["within_state"]
    lines.append(f"perturbation {key}: beta = {r['no_intercept']['beta']:.3f} "
                 f"(p = {r['no_intercept']['p']:.1e}); beta1 = {r['intercept']['beta1']:.3f} "
                 f"(p = {r['intercept']['p']:.1e}); within-state slope {w['beta']:.3f} "
                 f"(p = {w['p']:.1e}, {w['n_states']} states)")
  text = "\n".join(lines)
  write_text(workdir / "summary.txt", text + "\n")
  print(text)


def run_experiment(name, workdir, scale="cpu", force=False, policies=None):
  if name not in EXPERIMENTS:
    raise UserError(f"unknown experiment {name!r}; known: {', '.join(EXPERIMENTS)}")
  exp = EXPERIMENTS[name]
  workdir = pathlib.Path(workdir)
  if force and workdir.exists():
    shutil.rmtree(workdir)
  workdir.mkdir(parents=True, exist_ok=True)
  check_provenance(name, workdir, scale, policies or {})
  start = time.time()
  files = stage_data(exp, workdir, scale, policies or {})
  model_dir = stage_train(exp, workdir, files, scale)
  evaluation = stage_evaluate(exp, workdir, model_dir, files)
  result = stage_analysis(exp, workdir, model_dir, files)
  if exp.figures:
    stage_export(exp, workdir, model_dir, files)
    stage_figures(exp, workdir, model_dir, files, result)
  if exp.table:
    stage_table(exp, workdir, evaluation, result, scale)
  summary(exp, workdir, evaluation, result, scale)
  if scale != "smoke":
    publish(name, workdir)
  log(f"done in {time.time() - start:.0f} s")
  return exp, evaluation, result


def main(argv=None):
  parser = cli.Parser(prog="python -m l2cds_jax.pipeline", description=__doc__.split("\n\n")[0])
  parser.add_argument("experiment", help=", ".join(EXPERIMENTS))
  parser.add_argument("--workdir", required=True)
  parser.add_argument("--scale", choices=("cpu", "full", "smoke"), default="cpu",
                      help="cpu: ~30 min on 2 cores (default); full: the paper's scale (hours on "
                           "a CPU); smoke: a few steps of every stage, to test the pipeline")
  parser.add_argument("--force", action="store_true", help="start the workdir over")
  parser.add_argument("--policy", action="append", default=[], metavar="SYSTEM=DIR",
                      help="collect SYSTEM with the policy in DIR (default: the shipped one)")
  args = parser.parse_args(argv)
  policies = {}
  for item in args.policy:
    system, _, directory = item.partition("=")
    if not directory:
      parser.error(f"--policy {item}: expected SYSTEM=DIR")
    if args.experiment in EXPERIMENTS and system not in EXPERIMENTS[args.experiment].systems:
      parser.error(f"--policy {item}: {system!r} is not a system of {args.experiment} "
                   f"({', '.join(EXPERIMENTS[args.experiment].systems)})")
    if system in policies:
      parser.error(f"--policy {item}: {system} given twice")
    policies[system] = directory
  cli.enable_compilation_cache()
  try:
    run_experiment(args.experiment, args.workdir, scale=args.scale, force=args.force,
                   policies=policies)
  except UserError as e:
    sys.stderr.write(f"pipeline {args.experiment}: error: {e}\n")
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
