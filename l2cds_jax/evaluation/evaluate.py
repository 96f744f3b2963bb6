"""MSNN (paper Eq. 9) for every projection path of a trained run, over its members, beside the
sampling floor of each target system, and how well the systems' codes can be told apart.

MSNN is measured in the raw (unscaled) state space of the path's last system (metrics.py).
Paths: each system to itself ("a>a", the paper's WLW), to every other ("a>b", WLO), and round
trips ("a>b>a", WLOLW). A cross path is read against the target's floor, the MSNN between its
test states and an independent same-size sample of the same system (`references`, e.g. its
training data): `ratio` = MSNN / floor, about 1 for a perfect cross map. Self paths and round
trips pair each state with its own reconstruction and have no such floor.
"""

import itertools

import jax
import numpy as np

from l2cds_jax.errors import UserError
from l2cds_jax.core import rundir
from l2cds_jax.core import model as model_lib
from l2cds_jax.core.metrics import KNN_K, knn_accuracy, knn_defined, msnn, step_agreement, subsample

# The layout of evaluate's result (eval.json); docs/usage.md lists its keys. Bumped when a key
# changes meaning or goes.
SCHEMA = 1


def all_paths(systems):
  """Self, cross and round-trip paths, in a fixed order."""
  out = [(a, a) for a in systems]
  out += [(a, b) for a, b in itertools.permutations(systems, 2)]
  out += [(a, b, a) for a, b in itertools.permutations(systems, 2)]
  return out


def path_key(path):
  return ">".join(path)


def _stats(values):
  v = np.asarray(values, np.float64)
  if not v.size:
    return {"mean": None, "std": None, "n": 0}
  return {"mean": float(v.mean()), "std": float(v.std()), "n": int(v.size)}


def agreements(run, transitions, n=1000, mapper=None):
  """{"a>b": {mean, std, n, members: {name: step agreement}}} for every ordered pair of systems:
  metrics.step_agreement of each member's cross map on the source's transitions against the
  target's. transitions: {system: (raw s, raw s_next)}, up to `n` of each (a fixed subset).
  mapper: evaluate's jitted map (params, s, path), so its programs are not compiled again."""
  pairs = {k: np.split(subsample(np.concatenate([np.asarray(a, np.float32), np.asarray(b, np.float32)], 1), n), 2, axis=1)
           for k, (a, b) in transitions.items()}
  fn = mapper or jax.jit(lambda params, s, path: model_lib.map_along(run.spec, params, run.scalers, path, s),
                         static_argnums=2)
  out = {}
  for a, b in itertools.permutations(run.spec.systems, 2):
    scores = {}
    for i, m in enumerate(run.members):
      params = rundir.member_params(run, i)
      mapped, mapped_next = (np.asarray(fn(params, x, (a, b))) for x in pairs[a])
      scores[m.name] = step_agreement(mapped, mapped_next, *pairs[b], scale=np.asarray(run.scalers[b].std))
    out[f"{a}>{b}"] = {**_stats(list(scores.values())), "members": scores}
  return out


def sampling_floors(tests, references):
  """{system: the MSNN between its test states and as many of its `references` (other data of
  the system)}: the floor a cross path into it is read against."""
  floors = {}
  for name, ref in references.items():
    floors[name] = msnn(tests[name], subsample(np.asarray(ref, np.float32), len(tests[name]), seed=1))
    # Rounding leaves a floor of about 1e-8 where the reference states are the test states.
    if not floors[name] > 1e-6 * float(np.std(tests[name])):  # NaN too
      raise UserError(f"the sampling floor of {name} is {floors[name]:.3g}: its reference states "
                      f"{'are not finite' if not np.isfinite(floors[name]) else 'are its test states'} "
                      "(the floor needs other data of the system, e.g. its training set)")
  return floors


def evaluate(run, tests, n=1000, references=None, transitions=None):
  """MSNN per path and member. tests: {system: raw states (N, d)}; references: optional
  {system: raw states of other data} for the sampling floors; transitions: optional {system:
  (raw s, raw s_next)} (the test sets' own) for the step agreements. Returns a JSON-able dict:
  paths[key] = {mean, std (population, over members), n, members: {name: value}} (cross paths
  with a floor also floor and ratio), the same statistics per member group (e.g. one
  ablation's seeds) under groups[group][key], floors[system], latent_overlap (the k-NN
  accuracy of telling the systems' test codes apart, per member; chance = 1/len(systems)), and
  with transitions step_agreement["a>b"] (agreements(): whether each cross map moves as the
  target does)."""
  spec = run.spec
  tests = {k: subsample(np.asarray(v, np.float32), n) for k, v in tests.items()}
  floors = sampling_floors(tests, references or {})
  fn = jax.jit(lambda params, s, path: model_lib.map_along(spec, params, run.scalers, path, s),
               static_argnums=2)
  enc = jax.jit(lambda params, s, name: model_lib.encode(spec, params, name, run.scalers[name].scale(s)),
                static_argnums=2)
  per_member, overlap = {}, {}
  overlap_defined = knn_defined([len(v) for v in tests.values()])
  for i, m in enumerate(run.members):
    params = rundir.member_params(run, i)
    for path in all_paths(spec.systems):
      recon = np.asarray(fn(params, tests[path[0]], path))
      if not np.isfinite(recon).all():
        bad = np.flatnonzero(~np.isfinite(recon).all(axis=1))
        raise UserError(f"member {m.name} maps {len(bad)} of {len(recon)} {path[0]} test states to "
                        f"non-finite values along {path_key(path)} (first: row {bad[0]} of the "
                        f"subsample); they lie far outside the data the model was trained on")
      per_member.setdefault(path_key(path), {})[m.name] = msnn(tests[path[-1]], recon)
    if overlap_defined:
      overlap[m.name] = knn_accuracy([np.asarray(enc(params, tests[s], s)) for s in spec.systems], k=KNN_K)

  def with_floor(key, st):
    path = key.split(">")
    if len(path) == 2 and path[0] != path[1] and path[1] in floors:
      st = {**st, "floor": floors[path[1]], "ratio": st["mean"] / floors[path[1]]}
    return st

  out = {"schema": SCHEMA, "step": run.step, "n": {k: int(len(v)) for k, v in tests.items()}, "floors": floors,
         "paths": {}, "groups": {},
         "latent_overlap": {**_stats(list(overlap.values())), "members": overlap, "k": KNN_K,
                            "chance": 1.0 / len(spec.systems)}}
  if not overlap_defined:  # each code's votes would have to include other systems': below chance
    out["latent_overlap"]["undefined"] = (f"fewer than {KNN_K + 1} test states of a system "
                                          f"({', '.join(f'{k}: {len(v)}' for k, v in tests.items())})")
  for key, vals in per_member.items():
    out["paths"][key] = with_floor(key, {**_stats(list(vals.values())), "members": vals})
  if transitions is not None:
    out["step_agreement"] = agreements(run, transitions, n, mapper=fn)
  for group in dict.fromkeys(m.group for m in run.members):
    names = [m.name for m in run.members if m.group == group]
    out["groups"][group] = {key: with_floor(key, _stats([vals[nm] for nm in names]))
                            for key, vals in per_member.items()}
    out["groups"][group]["latent_overlap"] = _stats([overlap[nm] for nm in names if nm in overlap])
  return out
