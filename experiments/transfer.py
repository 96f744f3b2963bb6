"""`make transfer` (issue 51, docs/transfer.md): one biped's walk performed by the other, through
the shipped correspondence (experiments/models/walker_ostrich).

  .venv/bin/python experiments/transfer.py [RUN ...] [--rollout] [--out-root runs/transfer]
      [--target-speed SYSTEM=M_PER_S] [--force] [--tiny]

RUN: walker2d_to_ostrich2d and ostrich2d_to_walker2d (the default: both), or either with
_rollout (--rollout adds those of the runs named). Each run writes OUT_ROOT/RUN/ (TRANSFER_DIR,
else runs/transfer) in stages, each skipped when its output is there already, so a run cut off
resumes at the stage it was in; a stage whose input was made anew is redone.

1. collect, into OUT_ROOT/data/ (shared by the runs): each biped's test states, the data
   protocol's test split as the pipeline collects it (5 episodes x 200 steps, seed 1000), and its
   training states (500 episodes, seed 0), under its shipped policy (`l2cds collect`);
2. retarget: gait.npz (`l2cds retarget`), from the source's test states, or --rollout's;
3. train: policy/ (`l2cds policy train --reference gait.npz`) with the shipped config,
   experiments/policies/ppo_TARGET.py, as `make policies` trained the hand-built reference's
   (walking 8M steps, then pushes 6M, seed 0); the trainer does not resume, so a training cut
   off starts over. Then learning_curves.png: its evaluations during training beside those of
   the hand-built reference's policy (experiments/policies/TARGET/), by env steps;
4. evaluate: evaluation_walk.json (calm, --push-every 0) and evaluation.json (pushed), by
   `l2cds policy evaluate` (64 episodes x 1000 steps, seed 1); states.npz, the transferred
   policy's 1,000 states (`l2cds collect`: 5 episodes of seed 0, the keys of the training
   split's first five episodes); figures.json: their MSNN against the target's test states over
   the target's sampling floor (the MSNN between its test states and 1,000 of its training
   states: evaluation/evaluate.py, as the pipeline's), and their phase lock (R of each state's
   phase clock against the phase of its nearest target test state: evaluation/analysis.py); the
   same for the target's own policy on the same keys (its training split's first five episodes);
5. side_by_side.mp4 (the source body on its own policy, its test states; the target body on
   the transferred policy, states.npz; both under the protocol's noise and pushes) and
   summary.json: issue 51's bars, met or not. The training logs hold no never-fall fraction:
   "calm 95 %" is read off the walking stage's evaluations (64 episodes, action noise, no
   pushes) as mean episode length >= 0.95 x the episode length, which the never-fall fraction
   cannot pass before it.

A complete run (summary.json) is refused unless --force, which redoes it (its data too); a run
resumed must have the settings it was started with (settings.json). A run that fails (a verb's
error, such as a collection whose every episode fell too often) stops, and the runs after it go
on. --target-speed walker2d=1.0 trains the walker to that speed instead of its retargeted
cycle's own (config `target_speed`, through RUN/ppo_config.py). --tiny: a smoke run (one cycle
of states a collection, a few PPO iterations, one evaluation episode each), for the tests.
"""

import argparse
import json
import os
import pathlib
import shlex
import sys
import time

import numpy as np

from l2cds_jax import cli
from l2cds_jax.errors import UserError
from l2cds_jax.io import paths, writing
from l2cds_jax.data import dataset, protocol
from l2cds_jax.pipeline.progress import log

MODEL = paths.EXPERIMENTS_DIR / "models" / "walker_ostrich"
HAND_BUILT = paths.EXPERIMENTS_DIR / "policies"  # `make policies`' policies and their logs
BIPEDS = ("walker2d", "ostrich2d")
RUNS = {f"{a}_to_{b}{tail}": (a, b, bool(tail)) for a, b in (BIPEDS, BIPEDS[::-1]) for tail in ("", "_rollout")}
ME = "experiments/transfer.py"

# Collections (episodes, horizon, seed): the data protocol's test and training splits, and the
# transferred policy's states on the training split's first keys; then the policy evaluation's
# episodes and steps (its seed: 1), and config overrides of the PPO.
_DATA = protocol.data_config()
FULL = {"test": (_DATA["test_episodes"], _DATA["horizon"], _DATA["test_seed"]),
        "train": (_DATA["train_episodes"], _DATA["horizon"], _DATA["train_seed"]),
        "states": (_DATA["test_episodes"], _DATA["horizon"], _DATA["train_seed"]),
        "evaluate": (64, 1000), "ppo": [], "states_flags": []}
# A smoke run: 20 states a collection (one cycle), tests/test_retarget.py's few PPO iterations
# (one stage, tiny networks) and evaluation; its policy falls, so its states are recorded through
# the falls (the test shares these programs with that file's, through the compile cache).
TINY = {"test": (1, 20, 1000), "train": (1, 20, 0), "states": (1, 20, 0), "evaluate": (1, 2 * protocol.BURN_IN + 1),
        "ppo": ["--config.walk_timesteps=0", "--config.num_timesteps=400", "--config.num_envs=8",
                "--config.batch_size=8", "--config.num_minibatches=2", "--config.unroll_length=5",
                "--config.num_evals=1", "--config.num_eval_envs=8", "--config.episode_length=20",
                "--config.num_updates_per_batch=1", "--config.policy_hidden=(8,)", "--config.value_hidden=(8,)"],
        "states_flags": ["--record-falls"]}
# What a run directory holds (--force removes these, and nothing else).
OURS = ("settings.json", "stages.json", "gait.npz", "ppo_config.py", "policy", "evaluation_walk.json",
        "evaluation.json", "states.npz", "figures.json", "side_by_side.mp4", "learning_curves.png", "summary.json")

# --target-speed's config: the shipped one, with `target_speed` (policies/ppo.py) set. (Its lines
# are listed so that this script does not read as an experiment config: config.loader.experiment_names.)
SPEED_CONFIG = "\n".join([
    '"""experiments/transfer.py --target-speed: the shipped PPO config of {target}, asking {speed} m/s."""',
    "", "from l2cds_jax.config import loader", "from l2cds_jax.policies import ppo", "", "",
    "def get_config():",
    '  c = loader.from_file(str(ppo.default_config_path("{target}")))',
    "  c.target_speed = {speed}",
    "  return c", ""])


def _ours(relative):
  """Whether this script writes `relative` (a path in a run directory)."""
  return pathlib.PurePath(relative).parts[0] in OURS


# The bars of issue 51 (the policy evaluation protocol, seed 1).
CALM_ALIVE, PUSHED_ALIVE, SPEED, PUSHED_SPEED = 0.95, 0.8, (0.8, 1.2), 0.7
STEPS_RATIO, MSNN_RATIO, PHASE_R = 1.25, 1.3, 0.95


def _verb(*argv):
  """(what it runs, a function that runs it): an `l2cds` verb in this process, whose failure
  (which the verb reports) ends the script."""
  argv = [str(a) for a in argv]

  def run():
    rc = cli.main(argv)
    if rc:
      raise SystemExit(rc)
  return "l2cds " + shlex.join(argv), run


def _data_path(root, system, split):
  return root / "data" / f"{system}_{split}.npz"


def _plan_of(path):
  """(episodes, horizon, seed) a dataset file says it was collected with."""
  with np.load(path, allow_pickle=False) as z:
    meta = json.loads(str(z["meta"]))
  return meta.get("episodes"), meta.get("horizon"), meta.get("seed")


class Runner:
  """One invocation: the runs' stages, what this invocation made (a stage whose input is among
  them is redone), and each run's stage times (stages.json)."""

  def __init__(self, root, plan, force, target_speed):
    self.root, self.plan, self.force, self.target_speed = root, plan, force, target_speed
    self.made = set()

  def stage(self, run_dir, label, output, inputs, work, complete=None):
    """Makes `output` by `work`, (what it does, a function), unless it is complete and none of
    `inputs` was made in this invocation."""
    complete = complete or output.exists
    if complete() and not (set(inputs) & self.made):
      log(f"{label}: done already ({paths.display(output)})")
      return
    log(f"{label}: starting: {work[0]}")
    t0 = time.time()
    work[1]()
    self.made.add(output)
    wall = time.time() - t0
    times_path = run_dir / "stages.json"
    times = json.loads(times_path.read_text()) if times_path.exists() else {}
    times[label.split(": ", 1)[1]] = {"wall_s": round(wall, 1), "finished": time.strftime("%Y-%m-%d %H:%M:%S")}
    writing.write_text(times_path, json.dumps(times, indent=1) + "\n")
    log(f"{label}: wrote {paths.display(output)} ({wall / 60:.1f} min)")

  def collect(self, system, split, run_dir, label):
    path = _data_path(self.root, system, split)
    episodes, horizon, seed = self.plan[split]
    redo = self.force and path not in self.made  # --force: collected anew, once per invocation
    self.stage(run_dir, f"{label}: collect {system} {split}", path, [],
               _verb("collect", "--system", system, "--episodes", episodes, "--horizon", horizon,
                     "--seed", seed, "--out", path, "--force"),
               complete=lambda: path.exists() and not redo)

  def run(self, name):
    source, target, rollout = RUNS[name]
    d, p = self.root / name, self.plan
    gait, policy = d / "gait.npz", d / "policy"
    test, train = (_data_path(self.root, target, s) for s in ("test", "train"))
    source_test = _data_path(self.root, source, "test")
    for system, split in ((source, "test"), (target, "test"), (target, "train")):
      self.collect(system, split, d, name)
    retarget = ["--rollout"] if rollout else ["--source", source, "--in", source_test]
    self.stage(d, f"{name}: retarget", gait, [] if rollout else [source_test],
               _verb("retarget", "--workdir", MODEL, "--target", target, *retarget, "--out", gait, "--force"))
    config = []
    if self.target_speed.get(target):  # the shipped config, asking another speed
      config = ["--config", d / "ppo_config.py"]
      writing.write_text(config[1], SPEED_CONFIG.format(target=target, speed=self.target_speed[target]))
    config += p["ppo"]
    shown = [paths.display(c) if isinstance(c, pathlib.Path) else c for c in config]
    command = (f"make transfer ({ME}: l2cds policy train --system {target} --reference {paths.display(gait)} "
               f"--out {paths.display(policy)}{''.join(' ' + c for c in shown)})")
    self.stage(d, f"{name}: train", policy, [gait],
               _verb("policy", "train", "--system", target, "--reference", gait, "--out", policy,
                     "--force", "--command", command, *config),
               complete=(policy / "COMMAND.txt").exists)  # written last
    curves = d / "learning_curves.png"
    self.stage(d, f"{name}: learning curves", curves, [policy],
               ("beside the hand-built reference's",
                lambda: draw_curves(name, target, policy, HAND_BUILT / target, curves)))
    episodes, steps = p["evaluate"]
    for out, pushes in ((d / "evaluation_walk.json", ["--push-every", "0"]), (d / "evaluation.json", [])):
      self.stage(d, f"{name}: evaluate {'calm' if pushes else 'pushed'}", out, [policy],
                 _verb("policy", "evaluate", "--system", target, "--policy", policy, "--episodes", episodes,
                       "--steps", steps, *pushes, "--json", out, "--force"))
    states = d / "states.npz"
    episodes, horizon, seed = p["states"]
    self.stage(d, f"{name}: collect the transferred states", states, [policy],
               _verb("collect", "--system", target, "--policy", policy, "--episodes", episodes,
                     "--horizon", horizon, "--seed", seed, *p["states_flags"], "--out", states, "--force"))
    figures = d / "figures.json"
    self.stage(d, f"{name}: figures", figures, [states, test, train],
               ("MSNN over the floor, phase lock", lambda: writing.write_text(
                   figures, json.dumps(state_figures(target, test, train, states), indent=1) + "\n")))
    video = d / "side_by_side.mp4"
    self.stage(d, f"{name}: video", video, [source_test, states],
               ("rendering both bodies' states", lambda: side_by_side(source, target, source_test, states, video)))
    summary = d / "summary.json"
    self.stage(d, f"{name}: summary", summary,
               [gait, policy, d / "evaluation_walk.json", d / "evaluation.json", figures],
               ("the bars", lambda: writing.write_text(
                   summary, json.dumps(summarize(name, d, target), indent=1) + "\n")))


def state_figures(target, test_path, train_path, states_path):
  """figures.json: the transferred states' MSNN against the target's test states over its
  sampling floor, and their phase lock; the same for the target's own policy on the same keys."""
  from l2cds_jax import systems
  from l2cds_jax.core.metrics import msnn, nearest
  from l2cds_jax.evaluation.analysis import phase_consistency
  from l2cds_jax.evaluation.evaluate import sampling_floors

  test, train = (dataset.load(p, expect_system=target) for p in (test_path, train_path))
  cycle = systems.cycle_steps(target)
  floor = sampling_floors({target: test.s}, {target: train.s})[target]

  def scored(data):
    index = nearest(data.s, test.s)[1]
    lock = phase_consistency(((test.phase[index] - data.phase) % cycle) / cycle)
    value = float(msnn(data.s, test.s))
    return {"n": len(data), "msnn": value, "ratio": value / floor, "R": lock["R"], "mean_offset": lock["mean_offset"]}

  transferred = dataset.load(states_path, expect_system=target)
  own = train.episode < transferred.meta["episodes"]  # the keys fold_in(seed, e) of those episodes
  own_data = dataset.Dataset(train.s[own], train.s_next[own], train.phase[own], train.episode[own],
                             train.state_names, train.meta)
  return {"target": target, "floor": floor, "n_test": len(test),
          "floor_is": "MSNN between the target's test states and 1,000 of its training states "
                      "(evaluate.sampling_floors)",
          "transferred": scored(transferred), "own_policy_same_keys": scored(own_data),
          "fallen_episodes": transferred.meta.get("fallen_episodes"),
          "dropped_episodes": transferred.meta.get("dropped_episodes")}


def _recorded_qpos(system, data):
  """The qpos of one episode of recorded states (the first with no reset in it, else the first
  episode up to its first reset); root x integrated from the root's speed (not in a state)."""
  from l2cds_jax.io import render
  from l2cds_jax.systems.base import CONTROL_DT

  n_pos = system.nq - 1  # a state: qpos[1:], then qvel (a push changes only the velocities)
  first = None
  for e in np.unique(data.episode):
    rows = data.episode == e
    s, s_next = data.s[rows], data.s_next[rows]
    breaks = np.flatnonzero(np.abs(s_next[:-1, :n_pos] - s[1:, :n_pos]).max(axis=1) > 1e-4)
    if not len(breaks):
      first = (s, s_next)
      break
    first = first or (s[: breaks[0] + 1], s_next[: breaks[0] + 1])
  s, s_next = first
  vx = 0.5 * (s[:, n_pos] + s_next[:, n_pos])
  return render.qpos_from_states(system, s, np.concatenate([[0.0], np.cumsum(vx[:-1]) * CONTROL_DT]))


def side_by_side(source, target, source_states, target_states, path):
  """A video of the source body on its own policy beside the target body on the transferred one."""
  from l2cds_jax import systems
  from l2cds_jax.io import render

  panels = []
  for name, states, words in ((source, source_states, "its own policy (source)"),
                              (target, target_states, "the transferred policy (target)")):
    system = systems.get(name)
    qpos = _recorded_qpos(system, dataset.load(states, expect_system=name))
    panels.append(render.caption(render.render_qpos(system, qpos), f"{name}: {words}"))
  n = min(len(p) for p in panels)
  frames = np.concatenate([p[:n] for p in panels], axis=2)
  render.save_video(render.caption(frames, f"data protocol: action noise, pushes every {protocol.PUSH_EVERY} steps"),
                    path, force=True)


def curve(policy_dir):
  """[(env steps, mean episode length / episode length, mean forward speed m/s, calm, stage)] of
  a policy directory's training evaluations, stage after stage (walk/ first), the steps summed."""
  points, offset = [], 0
  for stage, d in enumerate((pathlib.Path(policy_dir) / "walk", pathlib.Path(policy_dir))):
    if not (d / "progress.jsonl").is_file():
      continue
    cfg = json.loads((d / "config.json").read_text())
    rows = [json.loads(line) for line in (d / "progress.jsonl").read_text().splitlines() if line.strip()]
    for r in rows:
      length = r["eval/avg_episode_length"]
      points.append((offset + r["step"], length / cfg["episode_length"], r["eval/episode_v_x"] / max(length, 1.0),
                     float(cfg["eval_push_scale"]) == 0.0, stage))
    offset += rows[-1]["step"] if rows else 0
  return points


def steps_to_calm(points, alive=CALM_ALIVE):
  """The env steps of the first calm evaluation whose episodes last `alive` of their length."""
  return next((step for step, a, _, calm, _ in points if calm and a >= alive), None)


def draw_curves(name, target, policy_dir, hand_built_dir, path):
  import matplotlib  # import time: only when a figure is drawn

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, axes = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
  for i, (points, label, style) in enumerate(((curve(policy_dir), f"transferred ({name})", "-o"),
                                              (curve(hand_built_dir), "hand-built reference (make policies)", "--s"))):
    for stage in sorted({p[4] for p in points}):  # each stage its own segment, in one colour
      steps, alive, speed, calm, _ = (np.asarray(c) for c in zip(*(p for p in points if p[4] == stage)))
      for ax, y in zip(axes, (alive, speed)):
        ax.plot(steps, y, style, ms=3, color=f"C{i}", label=label if stage == points[0][4] else None)
      if not calm[0] and stage:
        axes[0].axvline(steps[0], color="0.7", lw=0.8, ls=":")
  axes[0].axhline(CALM_ALIVE, color="0.5", lw=0.8)
  axes[0].set_ylabel("mean episode length / episode length\n(>= the never-fall fraction)")
  axes[1].set_ylabel("mean forward speed (m/s)")
  axes[1].set_xlabel("env steps (walking stage, no pushes; then pushes from the dotted line)")
  axes[0].set_title(f"{target}: PPO's evaluations during training (action noise)", fontsize=10)
  axes[0].legend(fontsize=8)
  fig.tight_layout()
  with writing.atomic_path(path, force=True) as tmp:
    fig.savefig(tmp, dpi=110, format="png")
  plt.close(fig)


def _bar(value, met):
  return {"value": value, "met": None if value is None else bool(met(value))}


def _config_differences(policy_dir, hand_built_dir):
  """The config keys (per stage) in which the transferred policy's training differs from the
  hand-built reference's, other than the reference file itself."""
  same_by_design = {"reference", "reference_sha256", "restore_from"}
  out = []
  for stage in ("walk", "."):
    files = [pathlib.Path(p) / stage / "config.json" for p in (policy_dir, hand_built_dir)]
    if not all(f.is_file() for f in files):
      out += [f"{stage}: a stage only one of them has"] if any(f.is_file() for f in files) else []
      continue
    mine, theirs = (json.loads(f.read_text()) for f in files)
    out += [f"{stage}: {k}" for k in sorted((set(mine) | set(theirs)) - same_by_design)
            if mine.get(k, 0.0) != theirs.get(k, 0.0)]
  return out


def summarize(name, d, target):
  """summary.json: the run's figures and issue 51's bars."""
  calm, pushed, figures = (json.loads((d / f).read_text())
                           for f in ("evaluation_walk.json", "evaluation.json", "figures.json"))
  with np.load(d / "gait.npz", allow_pickle=False) as z:
    made = json.loads(str(z["meta"]))
  mine, theirs = steps_to_calm(curve(d / "policy")), steps_to_calm(curve(HAND_BUILT / target))
  ratio = mine / max(theirs, 1) if mine is not None and theirs is not None else None
  # Never reached: missed; reached where the hand-built reference never did: undefined (None).
  steps_bar = {"value": ratio, "met": False if mine is None else None if theirs is None else ratio <= STEPS_RATIO}
  times = json.loads((d / "stages.json").read_text())
  t = figures["transferred"]
  return {
      "run": name, "settings": json.loads((d / "settings.json").read_text()),
      "retarget": made,
      "calm": {k: calm.get(k) for k in ("fall_rate", "mean_speed", "gait_period", "period_fraction_20",
                                        "mean_steps_before_fall", "offset_mean_abs")},
      "pushed": {k: pushed.get(k) for k in ("fall_rate", "mean_speed", "gait_period", "mean_steps_before_fall",
                                          "offset_mean_abs")},
      "steps_to_calm_95": {"transferred": mine, "hand_built": theirs, "ratio": ratio,
                           "read_off": "the walking stage's training evaluations: mean episode length >= 0.95 x "
                                       "the episode length (an upper bound on the never-fall fraction)"},
      "states": figures,
      "config_differs_from_hand_built": _config_differences(d / "policy", HAND_BUILT / target),
      "bars": {
          "calm never fall >= 95 %": _bar(1 - calm["fall_rate"], lambda v: v >= CALM_ALIVE),
          "calm speed 0.8-1.2 m/s": _bar(calm.get("mean_speed"), lambda v: SPEED[0] <= v <= SPEED[1]),
          "calm gait period 20": _bar(calm.get("gait_period"), lambda v: v == 20),
          "pushed never fall >= 80 %": _bar(1 - pushed["fall_rate"], lambda v: v >= PUSHED_ALIVE),
          "pushed speed >= 0.7 m/s": _bar(pushed.get("mean_speed"), lambda v: v >= PUSHED_SPEED),
          "env steps to calm 95 % <= 1.25x the hand-built's": steps_bar,
          "MSNN <= 1.3x the target's floor": _bar(t["ratio"], lambda v: v <= MSNN_RATIO),
          "phase lock R >= 0.95": _bar(t["R"], lambda v: v >= PHASE_R)},
      "wall_s": {"stages": {k: v["wall_s"] for k, v in times.items()},
                 "total": round(sum(v["wall_s"] for v in times.values()), 1)},
  }


def _settings(name, tiny, target_speed):
  source, target, rollout = RUNS[name]
  return {"source": source, "target": target, "reference": "rollout" if rollout else "source states",
          "model": paths.display(MODEL), "config": paths.display(HAND_BUILT / f"ppo_{target}.py"),
          "target_speed": target_speed.get(target), "tiny": tiny}


def check(root, names, plan, args, speeds):
  """Every refusal before any work: a complete run without --force, a run started with other
  settings, a file in a run's directory that this script did not write, data collected otherwise."""
  for name in names:
    d = root / name
    writing.claim_dir(d, True, _ours, ME)
    if args.force:
      continue
    if (d / "summary.json").exists():
      raise UserError(f"{d}: complete already (summary.json); pass --force to redo it, or choose another --out-root")
    wanted = _settings(name, args.tiny, speeds)
    if (d / "settings.json").exists() and json.loads((d / "settings.json").read_text()) != wanted:
      raise UserError(f"{d}: started with other settings ({d / 'settings.json'}); pass --force to redo it, "
                      "or choose another --out-root")
  if args.force:
    return
  for system in BIPEDS:
    for split in ("test", "train"):
      path = _data_path(root, system, split)
      if path.exists() and _plan_of(path) != tuple(plan[split]):
        raise UserError(f"{path}: collected as {_plan_of(path)} (episodes, horizon, seed), not {tuple(plan[split])}; "
                        "remove it, pass --force, or choose another --out-root")


def _speeds(items):
  out = {}
  for item in items:
    system, _, value = item.partition("=")
    try:
      out[system] = float(value)
    except ValueError:
      raise UserError(f"--target-speed {item!r}: expected SYSTEM=M_PER_S, e.g. walker2d=1.0") from None
    if system not in BIPEDS or not 0 < out[system] < 5:
      raise UserError(f"--target-speed {item!r}: expected a biped ({', '.join(BIPEDS)}) and a speed in (0, 5) m/s")
  return out


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("runs", nargs="*", default=[n for n in RUNS if not RUNS[n][2]], help=", ".join(RUNS))
  p.add_argument("--rollout", action="store_true", help="also the --rollout variant of each run named")
  p.add_argument("--out-root", type=pathlib.Path,
                 default=pathlib.Path(os.environ.get("TRANSFER_DIR") or "runs/transfer"),
                 help="where the runs go (default: $TRANSFER_DIR, else runs/transfer)")
  p.add_argument("--target-speed", action="append", default=[], metavar="SYSTEM=M_PER_S",
                 help="config target_speed of that target's training (default: the retargeted cycle's own speed)")
  p.add_argument("--force", action="store_true", help="redo the runs named, their data too")
  p.add_argument("--tiny", action="store_true", help="a smoke run: tiny collections, PPO and evaluations")
  args = p.parse_args(argv)
  for name in args.runs:
    if name not in RUNS:
      p.error(f"unknown run {name!r}; known: {', '.join(RUNS)}")
  rollouts = [f"{n}_rollout" for n in args.runs if not RUNS[n][2]] if args.rollout else []
  names = list(dict.fromkeys(args.runs + rollouts))
  plan = TINY if args.tiny else FULL

  def work():
    speeds = _speeds(args.target_speed)
    root = args.out_root
    check(root, names, plan, args, speeds)
    rc = 0
    with writing.locked(root, ME):
      runner = Runner(root, plan, args.force, speeds)
      for name in names:
        d = root / name
        writing.remove(writing.claim_dir(d, True, _ours, ME)
                       if args.force else writing.temporaries(d))
        writing.write_text(d / "settings.json", json.dumps(_settings(name, args.tiny, speeds), indent=1) + "\n")
        try:
          runner.run(name)
        except (SystemExit, UserError) as e:  # a verb said why (SystemExit), or this script does
          if isinstance(e, UserError):
            sys.stderr.write(f"{ME}: error: {e}\n")
          rc = max(rc, e.code if isinstance(e, SystemExit) else 2)
          log(f"{name}: stopped; the runs after it go on")
          continue
        summary = json.loads((d / "summary.json").read_text())
        missed = [k for k, v in summary["bars"].items() if v["met"] is not True]
        log(f"{name}: bars missed or undefined: {', '.join(missed) or 'none'} ({paths.display(d / 'summary.json')})")
    return rc

  return cli.run_reporting(ME, work)


if __name__ == "__main__":
  sys.exit(main())
