"""Measures of a correspondence on plain arrays (NumPy, float64): MSNN, its sampling floor, and
how well the systems' latent codes can be told apart.

* `msnn` (paper Eq. 9): ½·[mean over real states of the distance to the nearest reconstructed
  state + mean over reconstructed states of the distance to the nearest real state], Euclidean.
* The sampling floor: two independent samples of the *same* system are not 0 apart under MSNN
  (1,000 walker2d states against 1,000 others: about 1.2), so a perfect cross map scores about
  that floor. `evaluate` reports each cross path beside its target's floor.
* `knn_accuracy`: leave-one-out k-nearest-neighbour classification of pooled codes by system.
  1/len(systems) means the codes are fused (no neighbourhood tells the systems apart), 1.0 that
  they are disjoint.
* `step_agreement`: whether a cross map's steps point where the target's own motion goes, which
  tells a run that did not find one map without phase labels.
"""

import numpy as np


def nearest(a, b, block=1024):
  """For each row of a, (the Euclidean distance to its nearest row of b (float64), that row's
  index), blockwise."""
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  b_sq = np.sum(b ** 2, axis=1)
  dist, index = np.empty(len(a)), np.empty(len(a), np.int64)
  for i in range(0, len(a), block):
    ab = a[i:i + block]
    d2 = np.sum(ab ** 2, axis=1, keepdims=True) - 2.0 * ab @ b.T + b_sq[None]
    index[i:i + block] = np.argmin(d2, axis=1)
    dist[i:i + block] = np.sqrt(np.maximum(np.take_along_axis(d2, index[i:i + block, None], 1)[:, 0], 0.0))
  return dist, index


def min_dists(a, b, block=1024):
  """For each row of a, the Euclidean distance to its nearest row of b (float64, blockwise)."""
  return nearest(a, b, block)[0]


def msnn(real, recon):
  """Mean symmetric nearest-neighbour distance between two sets of states (paper Eq. 9)."""
  return 0.5 * (min_dists(real, recon).mean() + min_dists(recon, real).mean())


def subsample(s, n, seed=0):
  """Up to n rows of s: all if there are fewer, else a fixed random subset (seeded)."""
  if len(s) <= n:
    return s
  idx = np.sort(np.random.default_rng(seed).choice(len(s), n, replace=False))
  return s[idx]


# Below this step agreement a run's cross map should not be trusted: chosen on the held-out
# training episodes of the 35 ablation members (docs/core.md), where it passed 8 of the 9
# member-directions with R >= 0.95 and none of the 61 below.
AGREEMENT_TRUST = 0.88


def step_agreement(mapped, mapped_next, own, own_next, scale):
  """Whether a cross map moves as the target does, from states alone (no phase labels): the
  mean cosine between each mapped step (a source transition s -> s' mapped on both sides) and
  the target's own step at the target state nearest the mapped s (`own`, `own_next`: the
  target's transitions), both in units of `scale` (the target's per-coordinate spread).

  1: every mapped step points where the target's own motion goes from there. A map whose phase
  offset wanders, stalls (codes collapsed onto a few points) or jumps between stretches of the
  cycle points its steps elsewhere, and scores lower; 0 is no relation. The step's length is
  left out, so systems of different tempo are not penalised."""
  sc = lambda x: np.asarray(x, np.float64) / scale
  m0, m1, t0, t1 = sc(mapped), sc(mapped_next), sc(own), sc(own_next)
  _, j = nearest(m0, t0)
  dm, dt = m1 - m0, t1[j] - t0[j]
  norms = np.linalg.norm(dm, axis=1) * np.linalg.norm(dt, axis=1)
  return float(np.mean(np.sum(dm * dt, axis=1) / np.maximum(norms, 1e-12)))


KNN_K = 5  # neighbours of the latent classifier


def knn_defined(sizes, k=KNN_K):
  """Whether knn_accuracy is defined for systems of these sizes: with k or fewer codes of its own
  system left, a code's k votes must include other systems', below chance by construction."""
  return k >= 1 and min(sizes) > k


def knn_accuracy(codes, k=KNN_K, block=1024):
  """Leave-one-out k-NN accuracy of telling the systems apart from their codes.

  codes: list of (n_i, latent) arrays, one per system. Each system is cut to the smallest n_i
  (a fixed subset), so chance is exactly 1/len(codes). Each code votes with its k nearest other
  codes (squared Euclidean); a tie goes to the tied label with the closest voter. Distances are
  formed `block` rows at a time (memory O(block * N)).
  """
  if len(codes) < 2:
    raise ValueError("knn_accuracy needs codes of at least two systems")
  n = min(len(c) for c in codes)
  if not knn_defined([n], k):
    raise ValueError(f"knn_accuracy needs k >= 1 and more than k codes per system (n={n}, k={k})")
  x = np.concatenate([subsample(np.asarray(c, np.float64), n) for c in codes])
  labels = np.repeat(np.arange(len(codes)), n)
  sq = np.sum(x ** 2, axis=1)
  rank_bonus = 1e-3 * 0.5 ** np.arange(k)  # sums < 1 that order tied labels by closest voter
  right = 0
  for i in range(0, len(x), block):
    rows = np.arange(i, min(i + block, len(x)))
    d2 = sq[rows, None] - 2.0 * x[rows] @ x.T + sq[None]
    d2[np.arange(len(rows)), rows] = np.inf  # leave each code out of its own vote
    nearest = np.argpartition(d2, k - 1, axis=1)[:, :k]
    order = np.argsort(np.take_along_axis(d2, nearest, axis=1), axis=1)
    nearest = np.take_along_axis(nearest, order, axis=1)  # (rows, k), closest first
    votes = np.zeros((len(rows), len(codes)))
    np.add.at(votes, (np.arange(len(rows))[:, None], labels[nearest]), 1.0 + rank_bonus[None])
    right += int(np.sum(np.argmax(votes, axis=1) == labels[rows]))
  return right / len(x)


def cycle_period(s, episode, peak_fraction=0.9, min_peak=0.2):
  """The period, in rows, of the cycle that `s` (N, d) repeats within each episode (rows of one
  `episode` id in time order), measured from the states alone; None where they show no cycle.

  The columns are standardised and their autocorrelations summed, pooled over the episodes
  (each lag averaged over the row pairs it has). The period is the first local peak past the
  first negative lag to reach `peak_fraction` of the highest one (a multiple of the period
  peaks nearly as high, and a walker's half-cycle, one step of two, lower), refined between
  lags by a parabola through the peak and its neighbours. A highest peak under `min_peak` (of
  the autocorrelation at lag 0) is noise, not a cycle."""
  s, episode = np.asarray(s, np.float64), np.asarray(episode)
  std = s.std(axis=0)
  varying = std > 1e-12
  x = (s[:, varying] - s.mean(axis=0)[varying]) / std[varying]
  ids, lengths = np.unique(episode, return_counts=True)
  max_lag = int(np.median(lengths)) // 2 if len(lengths) else 0
  if x.shape[1] == 0 or max_lag < 3:
    return None
  total, count = np.zeros(max_lag + 1), np.zeros(max_lag + 1)
  for e in ids:
    xe = x[episode == e]
    xe = xe - xe.mean(axis=0)
    n = len(xe)
    if n < 2:
      continue
    size = 1 << int(np.ceil(np.log2(2 * n)))  # zero-padded: a linear, not circular, correlation
    f = np.fft.rfft(xe, size, axis=0)
    ac = np.fft.irfft(np.sum(np.abs(f) ** 2, axis=1), size)[:min(n, max_lag + 1)]
    total[:len(ac)] += ac
    count[:len(ac)] += n - np.arange(len(ac))
  ac = total / np.maximum(count, 1) / max(total[0] / count[0], 1e-300)
  negative = np.flatnonzero(ac < 0)
  if not len(negative):
    return None
  lags = np.arange(negative[0], max_lag)
  peaks = lags[(ac[lags] > 0) & (ac[lags] >= ac[lags - 1]) & (ac[lags] >= ac[lags + 1])]
  if not len(peaks) or ac[peaks].max() < min_peak:
    return None
  lag = int(peaks[np.argmax(ac[peaks] >= peak_fraction * ac[peaks].max())])
  a, b, c = ac[lag - 1], ac[lag], ac[lag + 1]
  curvature = a - 2 * b + c
  return float(lag + (0.5 * (a - c) / curvature if curvature < 0 else 0.0))
