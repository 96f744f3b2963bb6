"""Label-free figures of a training run's held-out episodes, per member: what the training log
records every train.eval_every steps, and what restarts are chosen by (train.candidates).

* `knn`: how well the systems' held-out codes can be told apart (metrics.knn_accuracy).
* `ratio/a>b`: the cross map a -> b of a's held-out states, MSNN to b's held-out states over b's
  sampling floor there (b's held-out states against as many of its training states).
* `agreement/a>b`: metrics.step_agreement of that map on a's held-out transitions against b's.

None of them needs phase labels or the test states, so a choice made by them is made on
training data alone.
"""

import itertools

import jax
import numpy as np

from l2cds_jax.runtime import sharding
from l2cds_jax.core import metrics
from l2cds_jax.core import model as model_lib

N_STATES = 1000  # held-out states per system the figures use (a fixed subset)


def _held_arrays(held):
  """{system: (s, s_next)} of up to N_STATES held-out transitions (a fixed subset)."""
  out = {}
  for n, d in held.items():
    both = metrics.subsample(np.concatenate([d.s, d.s_next], axis=1).astype(np.float32), N_STATES)
    out[n] = np.split(both, 2, axis=1)
  return out


def monitor(spec, scalers, held, trained):
  """A function of the stacked params giving, per member, {figure: value} (the module's
  figures); None when any system has no held-out part or too few states for the k-NN.
  held / trained: {system: Dataset}, the parts held out and trained on. The states enter the
  compiled map as constants (as outliers.member_encoder does), so it is compiled once."""
  if any(h is None for h in held.values()) or not metrics.knn_defined([len(h) for h in held.values()]):
    return None
  pairs = _held_arrays(held)
  floors = {n: metrics.msnn(pairs[n][0], metrics.subsample(np.asarray(trained[n].s, np.float32), len(pairs[n][0]), seed=1))
            for n in spec.systems}
  cross = list(itertools.permutations(spec.systems, 2))

  def one(p):
    codes = {n: model_lib.encode(spec, p, n, scalers[n].scale(pairs[n][0])) for n in spec.systems}
    maps = {f"{a}>{b}": tuple(model_lib.map_along(spec, p, scalers, (a, b), x) for x in pairs[a]) for a, b in cross}
    return codes, maps

  fn = jax.jit(jax.vmap(one))

  def figures(params):
    codes, maps = sharding.to_host(fn(params))
    out = []
    for i in range(np.asarray(codes[spec.systems[0]]).shape[0]):
      row = {"knn": metrics.knn_accuracy([np.asarray(codes[n][i]) for n in spec.systems])}
      for a, b in cross:
        key = f"{a}>{b}"
        mapped, mapped_next = (np.asarray(x[i]) for x in maps[key])
        row[f"ratio/{key}"] = metrics.msnn(pairs[b][0], mapped) / floors[b]
        row[f"agreement/{key}"] = metrics.step_agreement(mapped, mapped_next, *pairs[b],
                                                         scale=np.asarray(scalers[b].std))
      out.append(row)
    return out
  return figures
