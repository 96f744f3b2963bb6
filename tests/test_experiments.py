"""Every experiment of experiments/ loads and validates at every scale it offers (no training);
the recipe search's variants build checked configs; the choice rule of the outlier experiment's
script."""

import importlib.util
import inspect

import numpy as np
import pytest

from l2cds_jax import systems
from l2cds_jax.io import paths
from l2cds_jax.config import schema
from l2cds_jax.config import loader as config_lib
from l2cds_jax.pipeline import variants


def _cases():
  """(experiment, scale) for each experiment and each scale its get_config accepts (as
  config.from_file reads it: one without a `scale` argument has only "full")."""
  for name in config_lib.experiment_names():
    get_config = config_lib.load_module(name).get_config
    scales = schema.SCALES if "scale" in inspect.signature(get_config).parameters else ("full",)
    for scale in scales:
      yield name, scale


CASES = list(_cases())


def test_every_experiment_is_covered():
  names = {name for name, _ in CASES}
  assert names == set(config_lib.experiment_names()) and {"wedges", "walker_ostrich", "ablation"} <= names


@pytest.mark.parametrize("name,scale", CASES)
def test_experiment_loads_and_validates(name, scale):
  c = config_lib.validate(config_lib.from_file(name, scale))
  assert c.scale == scale
  # the systems are registered ones, and the config's state sizes are theirs
  assert len(c.systems) >= 2 and set(c.state_dims) == set(c.systems)
  for s in c.systems:
    assert c.state_dims[s] == systems.get(s).state_dim, s
  t = c.train
  assert t.steps > 0 and t.log_every <= t.steps
  # the scale's settings are the ones applied: the experiment's own CPU sizes (not another
  # experiment's it builds on), and the smoke sizes on top of them
  cpu = getattr(config_lib.load_module(name), "CPU", {})
  applied = {"full": {}, "cpu": cpu, "smoke": {**cpu, **config_lib.SMOKE}}[scale]
  for key, value in applied.items():
    node = c
    for part in key.split("."):
      node = getattr(node, part)
    assert node == value, (key, node, value)
  # FD and PV (when weighed) switch on before training ends, at smoke scale too (its 2 steps
  # then run every term of the objective).
  weights = [m.weights for m in c.runs]
  if any(w["fd"] > 0 or w["pv"] > 0 for w in weights):
    assert c.loss.dynamics_start < t.steps
  names = [m.name for m in c.runs]
  assert names and len(set(names)) == len(names)
  # what the pipeline collects (system i with seed + i * seed_stride): no test episode shares
  # its seed with a training episode of any system
  d = c.data
  seeds = {split: {base + i * d.seed_stride for i in range(len(c.systems))}
           for split, base in (("train", d.train_seed), ("test", d.test_seed))}
  assert d.train_episodes >= 1 and d.test_episodes >= 1 and not seeds["train"] & seeds["test"]


SCRIPTS = ("recipe_search", "outlier_runs")  # the scripts that train variants (l2cds_jax.pipeline.variants)


def _script(name):
  """The module of a script of experiments/ (not a config: for its own helpers)."""
  spec = importlib.util.spec_from_file_location(f"_script_{name}", paths.EXPERIMENTS_DIR / f"{name}.py")
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


@pytest.mark.parametrize("name", SCRIPTS)
def test_script_imports_the_package_not_its_siblings(name):
  assert "sys.path" not in (paths.EXPERIMENTS_DIR / f"{name}.py").read_text()


def test_recipe_search_variants_build_checked_configs():
  """Every variant of experiments/recipe_search.py is a valid config of its experiment, at its
  own length where it names one (no training)."""
  recipe_search = _script("recipe_search")
  named = {"paper", "original_warmup", "match_sinkhorn_w1", "wp_r10", "tempo16", "tempo25_plain"}
  assert named <= set(recipe_search.VARIANTS)
  for name, variant in recipe_search.VARIANTS.items():
    c = variants.variant_config(variant, 8000, 2048)
    assert c.train.steps == variant.get("steps", 8000) and c.loss.dynamics_start < c.train.steps, name
    assert tuple(c.systems) == tuple(variant.get("systems", c.systems)), name


def test_outlier_flags_factor_chosen_on_validation():
  """experiments/outlier_runs.py's choice of the flags' factor: of the factors with the best
  validation F1, the middle one (the lower of two middles); precision and recall by hand."""
  outliers_script = _script("outlier_runs")
  clean, far = np.asarray([0.5, 2.5, 6.5]), np.asarray([5.0, 9.0, 12.0])
  assert outliers_script.flag_counts(clean, far, 4.0) == {"precision": 0.75, "recall": 1.0, "flagged_clean": 1}
  assert outliers_script.flag_counts(clean, far, 6.0) == {"precision": 2 / 3, "recall": 2 / 3, "flagged_clean": 1}
  assert outliers_script.flag_counts(clean, far, 20.0) == {"precision": 0.0, "recall": 0.0, "flagged_clean": 0}
  perfect, half = {"precision": 1.0, "recall": 1.0}, {"precision": 1.0, "recall": 0.5}
  grid = lambda fs: {"neighbour_median_factors": fs}
  assert outliers_script.chosen_factor(grid({"3": half, "6": perfect, "7": perfect, "8": perfect}), "neighbour") == 7.0
  assert outliers_script.chosen_factor(grid({"5": perfect, "6": perfect, "7": perfect, "8": perfect, "10": half}),
                                       "neighbour") == 6.0
  assert outliers_script.chosen_factor(grid({"3": half, "4": perfect}), "neighbour") == 4.0
  assert outliers_script.chosen_factor({}, "neighbour") is None


def test_member_scores_average_the_last_tenth_of_the_log():
  """variants.member_scores: each member's R from the analysis' phase block, and its final loss
  as the mean total of the last tenth of metrics.jsonl's lines (one line at least)."""
  from types import SimpleNamespace
  members = [schema.Member(name=n, group="g", seed=s, weights={}, noise=0.0) for n, s in (("a", 3), ("b", 7))]
  run = SimpleNamespace(members=members, spec=SimpleNamespace(tempo=False, systems=("x", "y")))
  phase = {"x>y": {"a": {"R": 0.9}, "b": {"R": 0.4}}, "y>x": {"a": {"R": 0.8}, "b": {"R": 0.5}}}
  lines = [{"step": i, "members": {"a": {"loss": float(i)}, "b": {"loss": 2.0 * i}}} for i in range(1, 21)]
  out = variants.member_scores(run, phase, lines)
  assert out["a"] == {"seed": 3, "R": {"x>y": 0.9, "y>x": 0.8}, "final_loss": 19.5}
  assert out["b"]["final_loss"] == 39.0 and "tempo" not in out["b"]
  assert variants.member_scores(run, phase, lines[:3])["a"]["final_loss"] == 3.0
