"""What the pipeline's stages make of their data and trained run (stages.py runs them and
keeps what they make): a note on fallen episodes, the evaluation, the measures of analysis.py over
every ordered pair of systems, and the figures and videos of figures.py."""

import jax

from l2cds_jax import systems
from l2cds_jax.io import render
from l2cds_jax.data import protocol
from l2cds_jax.core import correspond, export, rundir
from l2cds_jax.core import model as model_lib
from l2cds_jax.evaluation import evaluate
from l2cds_jax.pipeline.artefacts import Analysis


def falls(name, meta):
  """What `meta`, a training set's, says of its episodes that fell (None when none did)."""
  fell, dropped = meta.get("fallen_episodes", 0), len(meta.get("dropped_episodes", []))
  if not (fell or dropped):
    return None
  recorded = ("and were reset (no fallen state recorded)" if meta.get("reset_on_fall")
              else "and were recorded through the fall")
  return f"{fell} of the {meta['episodes']} {name} training episodes fell {recorded}; {dropped} dropped"


def evaluation(config, run, data):
  """MSNN of every path with the sampling floors (the training states as their references), the
  latent overlap and the step agreements, on the test states of `data` (evaluate.py)."""
  return evaluate.evaluate(run, {n: data[n, "test"].s for n in config.systems},
                           references={n: data[n, "train"].s for n in config.systems},
                           transitions={n: (data[n, "test"].s, data[n, "test"].s_next) for n in config.systems})


def analyse(config, run, data, latents, rollout_steps):
  """Phase consistency (every member), the appendix-B perturbation regression (member 0) for
  every ordered pair of systems, and the gait of every member's decoded latent rollout of
  `rollout_steps` steps (member 0's from `latents`, the export's arrays; under "systems", and
  every member's under "members"). An Analysis, not yet saved."""
  from l2cds_jax.evaluation import analysis  # scipy (~0.4 s of import): not for a refused command line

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
    regs = [analysis.perturbation_regression(
        run, src, dst, tests[src].s, push_index_source=systems.get(src).push_index,
        push_index_target=systems.get(dst).push_index,
        width=protocol.Protocol().resolved(systems.get(src)).push_scale or 1.0,
        swings_source=systems.get(src).swings, swings_target=systems.get(dst).swings, member=i)
        for i in range(len(run.members))]
    reg = regs[0]  # member 0's fits and points; every member's within-state slope beside them
    result.perturbation[key] = {"x": reg.pop("x"), "y": reg.pop("y")}
    reg["members"] = {m.name: r["within_state"] for m, r in zip(run.members, regs)}
    result.summary["perturbation"][key] = reg
  def gaits(arrays):
    return {n: analysis.rollout_gait(arrays[f"rollout_{n}"], tests[n].state_names, tests[n].s,
                                     cycle_steps=systems.cycle_steps(n)) for n in config.systems}

  per_member = {run.members[0].name: gaits(latents)}
  for i, m in enumerate(run.members[1:], start=1):
    per_member[m.name] = gaits(export.export(run, {n: tests[n].s[:1] for n in config.systems},
                                             rollout_steps, config.systems[0], member=i))
  result.summary["rollout"] = {"start": f"{config.systems[0]}:0", "steps": rollout_steps,
                               "systems": per_member[run.members[0].name], "members": per_member}
  return result


def draw_figures(config, files, run, data, evaluation, result, latents):
  """The latent field, the perturbation regressions, the phase offsets, and filmstrips and
  videos of the latent rollout and of the first system beside its correspondences, into the
  workdir's plots/ and videos/ (`files`)."""
  from l2cds_jax.pipeline import figures  # matplotlib (~0.5 s of import): only when figures are drawn

  plots = files.plots
  params = rundir.member_params(run, 0)
  names = tuple(config.systems)
  codes = {n: latents[f"z_{n}"] for n in names}
  field = jax.jit(lambda z: model_lib.dynamics(run.spec, params, z))
  knn = evaluation["latent_overlap"]["members"][run.members[0].name]
  figures.plot_latent(codes, latents["rollout_z"], field, plots / "latent_pca.png", knn_accuracy=knn)
  regs = {key: {**result.summary["perturbation"][key], **xy} for key, xy in result.perturbation.items()}
  figures.plot_perturbation(regs, plots / "perturbation.png")
  figures.plot_phase_offsets(result.phase_offsets, plots / "phase_offsets.png")
  # Appendix A: the latent rollout decoded into every system.
  frames = min(60, int(config.outputs.video_frames))
  decoded = {n: figures.render_states(systems.get(n), latents[f"rollout_{n}"][:frames]) for n in names}
  render.save_filmstrip([decoded[n][::6][:10] for n in names], plots / "latent_rollout.png",
                        labels=[f"t={t}" for t in range(0, frames, 6)], row_labels=list(names),
                        title="the latent dynamics F run from one encoded state, decoded into each system "
                              "(t: control steps)")
  files.videos.mkdir(exist_ok=True)
  render.save_video(figures.side_by_side([render.caption(decoded[n], f"{n}: decoded latent rollout") for n in names]),
                    files.videos / "latent_rollout.mp4")
  # Qualitative: the first system under its policy, with pushes, beside its correspondences.
  a = names[0]
  test = data[a, "test"]
  s_src = test.s[test.episode == test.episode[0]][:int(config.outputs.video_frames)]
  frames = figures.side_by_side(
      [render.caption(figures.render_states(systems.get(a), s_src), f"{a} (source, test states)")]
      + [render.caption(figures.render_states(systems.get(b), correspond.correspond(run, a, b, s_src)),
                        f"{b} (mapped from {a})") for b in names[1:]])
  target = "_".join(names[1:])
  render.save_video(frames, files.videos / f"{a}_to_{target}.mp4")
  # One cycle's phases: 10 frames 2 control steps apart (a gait of 20), a row per body.
  shown = list(range(0, min(len(s_src), systems.cycle_steps(a)), 2))
  rows = [figures.render_states(systems.get(a), s_src[shown])]
  rows += [figures.render_states(systems.get(b), correspond.correspond(run, a, b, s_src[shown])) for b in names[1:]]
  render.save_filmstrip(rows, plots / f"{a}_to_{target}.png", labels=[f"t={t}" for t in shown],
                        row_labels=[f"{a} (source)"] + [f"{b} (mapped)" for b in names[1:]],
                        title=f"{a} walking under its policy (top) and its correspondence in "
                              f"{', '.join(names[1:])} (t: control steps, one cycle)")
