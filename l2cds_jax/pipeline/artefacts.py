"""An experiment workdir's files and the typed results its stages hand on (stages.py).

`Files` names every file a pipeline run writes; nothing else in the pipeline spells a file
name. A stage returns its result as a value (`Analysis`, a dict of arrays), which later stages
take as an argument; a stage reused from an earlier run reads its result back here.
"""

import dataclasses
import json
import pathlib

import numpy as np

from l2cds_jax.io import writing
from l2cds_jax.core import rundir


# Every fixed file of a workdir, relative to it, by the attribute of `Files` that names it.
LAYOUT = {
    "record": "pipeline.json",
    "model": "model",
    "eval": "eval.json",
    "analysis": "analysis.json",
    "latents": "latents.npz",
    "plots": "plots",
    "videos": "videos",
    "figures_done": "plots/DONE",
    "mirror": "mirror.json",
    "mirror_plot": "plots/wedges.png",
    "summary": "summary.txt",
    "ablation": "ablation.md",
}
DATA_DIR = "data"  # the datasets: data/SYSTEM_SPLIT.npz
# The per-pair arrays: PREFIX + "src_dst" + suffix, at the top of the workdir.
PHASE_OFFSETS, PERTURBATION = "phase_offsets_", "perturbation_"


def names_an_entry(name):
  """Whether `name`, a top-level entry of a workdir, is one that Files names (so a workdir made
  before the pipeline kept a manifest can be adopted)."""
  tops = {relative.split("/")[0] for relative in LAYOUT.values()} | {DATA_DIR}
  return name in tops or name.startswith((PHASE_OFFSETS, PERTURBATION))


class Files:
  """The paths of a pipeline workdir: the LAYOUT's as attributes, per-system and per-pair ones
  as methods."""

  def __init__(self, workdir):
    self.root = pathlib.Path(workdir)
    for name, relative in LAYOUT.items():
      setattr(self, name, self.root / relative)

  def data(self, system, split):
    return self.root / DATA_DIR / f"{system}_{split}.npz"

  def phase_offsets(self, key):
    """Member 0's phase offsets of the ordered pair `key` ("src>dst")."""
    return self.root / f"{PHASE_OFFSETS}{key.replace('>', '_')}.npy"

  def perturbation(self, key):
    """Member 0's appendix-B regression points (x, y) of the pair `key`."""
    return self.root / f"{PERTURBATION}{key.replace('>', '_')}.npz"

  def analysis_outputs(self, keys):
    """The analysis stage's outputs, for the ordered pairs `keys`."""
    return [self.analysis, *(self.phase_offsets(k) for k in keys), *(self.perturbation(k) for k in keys)]

  def figures(self, systems):
    """The figure stage's outputs: plots, videos, then its DONE marker (written last)."""
    a, target = systems[0], "_".join(systems[1:])
    plots = [self.plots / f for f in ("latent_pca.png", "perturbation.png", "phase_offsets.png",
                                      "latent_rollout.png", f"{a}_to_{target}.png")]
    return [*plots, self.videos / "latent_rollout.mp4", self.videos / f"{a}_to_{target}.mp4",
            self.figures_done]


def save_array(path, **arrays):
  """One array (.npy, under the key "a") or several (.npz), written atomically."""
  path = pathlib.Path(path)
  with writing.atomic_path(path, force=True) as tmp:
    with open(tmp, "wb") as f:
      np.save(f, arrays["a"]) if path.suffix == ".npy" else np.savez(f, **arrays)


def save_json(path, value):
  writing.write_text(path, json.dumps(value, indent=1))


@dataclasses.dataclass
class Analysis:
  """The analysis stage's result: `summary` is analysis.json (phase consistency per member, the
  perturbation regressions' statistics, the rollout's gait); the arrays are member 0's phase
  offsets and regression points per ordered pair ("src>dst")."""
  summary: dict
  phase_offsets: dict    # {key: (n,) offsets in cycle fractions}
  perturbation: dict     # {key: {"x": (n,), "y": (n,)}}

  def save(self, files):
    for key, off in self.phase_offsets.items():
      save_array(files.phase_offsets(key), a=off)
    for key, xy in self.perturbation.items():
      save_array(files.perturbation(key), **xy)
    save_json(files.analysis, self.summary)  # last: its presence says the stage finished

  @classmethod
  def load(cls, files):
    summary = rundir.read_json(files.analysis, "the analysis")
    keys = list(summary["phase"])
    offsets = {k: np.load(files.phase_offsets(k)) for k in keys}
    points = {}
    for k in summary["perturbation"]:
      with np.load(files.perturbation(k)) as xy:
        points[k] = {"x": xy["x"], "y": xy["y"]}
    return cls(summary=summary, phase_offsets=offsets, perturbation=points)
