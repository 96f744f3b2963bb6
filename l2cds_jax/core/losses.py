"""The L2CDS losses (paper Sec. 3), each a pure function returning (loss, metrics).

Names follow the paper: FD is the latent forward-dynamics consistency
‖(s'_t + F(s'_t)) − s'_{t+1}‖², PV the pose–velocity relation ‖(θ'_t + θ̇'_t) − θ'_{t+1}‖².
(The original code swapped the two names.) Every expectation is a batch mean; terms over
systems are summed, as in the paper's two-system equations.

Reductions over coordinates (`reduction`): the paper writes every term as a squared norm, a sum
over coordinates ("paper"). The code that produced the paper's Table 1 took AE, FD and PV as a
mean over coordinates (PyTorch's MSELoss) and NN as a sum ("original"). The two differ in how
the terms weigh against NN: with sums, AE counts 17-21x and FD/PV 4-8x more than in the original
for walker2d/ostrich2d at latent 8.
"""

import itertools

import jax
import jax.numpy as jnp

from l2cds_jax.config.schema import LOSS_TERMS, MATCHES, REDUCTIONS, LossConfig
from l2cds_jax.core import sinkhorn
from l2cds_jax.core import model as model_lib


def squared_error(diff, over="sum"):
  """Batch mean of the squared error, summed ("sum") or averaged ("mean") over coordinates."""
  per_row = jnp.sum(diff ** 2, axis=-1) if over == "sum" else jnp.mean(diff ** 2, axis=-1)
  return jnp.mean(per_row)


def coordinate_reduction(reduction, term):
  """How `term` reduces over coordinates under a `reduction` preset (see the module doc)."""
  if reduction not in REDUCTIONS:
    raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
  return "mean" if reduction == "original" and term in ("ae", "fd", "pv") else "sum"


def ae_loss(s, s_hat, *, over="sum"):
  """Autoencoder: E‖ŝ − s‖² for one system (scaled states)."""
  loss = squared_error(s_hat - s, over)
  return loss, {"ae": loss}


def nearest_index(x, y, *, block=256):
  """For each row of x, the index of its nearest row of y (squared Euclidean); no gradient.

  Rows of x are taken `block` at a time, so the largest temporary is a (block, len(y))
  distance matrix: O(N·block) memory, not O(N²). Distances are formed as sums of squared
  differences (exact; XLA fuses them with the reductions), and the index as the smallest j
  attaining the row minimum: a plain min and an integer min, which XLA:CPU runs 2-3x faster
  than its variadic argmin reduction (measured at N = 4096, latent 8).
  """
  x, y = jax.lax.stop_gradient(x), jax.lax.stop_gradient(y)

  def one_block(xb):
    d = jnp.sum((xb[:, None, :] - y[None, :, :]) ** 2, axis=-1)
    row_min = jnp.min(d, axis=1, keepdims=True)
    j = jax.lax.broadcasted_iota(jnp.int32, d.shape, 1)
    return jnp.min(jnp.where(d == row_min, j, d.shape[1]), axis=1)

  n = x.shape[0]
  if n <= block:
    return one_block(x)
  pad = (-n) % block
  xb = jnp.pad(x, ((0, pad), (0, 0))).reshape(-1, block, x.shape[1])
  return jax.lax.map(one_block, xb).reshape(-1)[:n]


def nearest_indices(x, y, *, block=256):
  """Both directions at once: (nearest row of y for each row of x, nearest row of x for each
  row of y). One pass over (block, len(y)) distance blocks: the row side as in nearest_index,
  the column side as a running minimum carried across blocks (earlier blocks win ties, which
  is argmin's first-index rule). Half the distance work of two nearest_index calls."""
  x, y = jax.lax.stop_gradient(x), jax.lax.stop_gradient(y)
  n, m = x.shape[0], y.shape[0]
  block = min(block, n)
  pad = (-n) % block
  xb = jnp.pad(x, ((0, pad), (0, 0)), constant_values=jnp.inf).reshape(-1, block, x.shape[1])
  offsets = jnp.arange(xb.shape[0], dtype=jnp.int32) * block

  def body(carry, inp):
    col_min, col_idx = carry
    xblk, offset = inp
    d = jnp.sum((xblk[:, None, :] - y[None, :, :]) ** 2, axis=-1)  # padded rows: inf
    row_min = jnp.min(d, axis=1, keepdims=True)
    j = jax.lax.broadcasted_iota(jnp.int32, d.shape, 1)
    row_idx = jnp.min(jnp.where(d == row_min, j, m), axis=1)
    blk_min = jnp.min(d, axis=0)
    i = jax.lax.broadcasted_iota(jnp.int32, d.shape, 0)
    blk_idx = jnp.min(jnp.where(d == blk_min[None], i, block), axis=0) + offset
    better = blk_min < col_min
    return (jnp.where(better, blk_min, col_min), jnp.where(better, blk_idx, col_idx)), row_idx

  init = (jnp.full((m,), jnp.inf, x.dtype), jnp.zeros((m,), jnp.int32))
  (_, col_idx), row_idx = jax.lax.scan(body, init, (xb, offsets))
  return row_idx.reshape(-1)[:n], col_idx


def trimmed_mean(d, trim=0.0, factor=0.0, on=None):
  """Mean of the rows of `d` (N,) squared distances, less those left out:
    trim    the floor(trim·N) largest. The count is static (from the static N) and the rows are
            chosen by top_k on stop-gradient values, so the shapes stay fixed under jit;
    factor  (> 0) every row whose distance exceeds `factor` × the median distance of the rows,
            a count that follows the batch: none where no row stands out.
  A left-out row gets exactly zero gradient. trim 0 and factor 0 is jnp.mean(d) itself. `on`: a
  traced boolean, False for a step that leaves nothing out (loss.nn_trim_start); None: always on."""
  n = d.shape[0]
  if factor > 0:
    # On squared distances: √d > c·median(√d) ⟺ d > c²·median(d) (exact for odd N; for even N
    # jnp.median averages the middle two). The median row always stays.
    sq = jax.lax.stop_gradient(d)
    keep = (sq <= factor ** 2 * jnp.median(sq)).astype(d.dtype)
  else:
    k = min(int(trim * n + 1e-9), n - 1)  # floor (0.29 · 100 = 28.999... leaves out 29); one row stays
    if k == 0:
      return jnp.mean(d)
    _, worst = jax.lax.top_k(jax.lax.stop_gradient(d), k)
    keep = jnp.ones((n,), d.dtype).at[worst].set(0.0)
  if on is not None:
    keep = jnp.where(on, keep, 1.0)
  return jnp.sum(d * keep) / jnp.sum(keep)


def nn_loss(z_a, z_b, *, block=256, trim=0.0, trim_factor=0.0, trim_on=None):
  """Symmetric nearest neighbour between two latent batches:
  E_a min_b ‖z_a − z_b‖² + E_b min_a ‖z_a − z_b‖².

  The argmins are found without gradient (blockwise, both directions in one pass); the loss is
  then the distance to the chosen neighbour, whose gradient equals that of the min almost
  everywhere. `trim` (loss.nn_trim) leaves the fraction of each direction's rows farthest from
  their neighbour out of that direction's mean, `trim_factor` (loss.nn_trim_factor) the rows
  farther than that factor × the direction's median distance: a state with no counterpart in
  the other system then stops pulling the codes (trimmed_mean; `trim_on` its `on`).
  """
  a_to_b, b_to_a = nearest_indices(z_a, z_b, block=block)
  to_b, to_a = z_b[a_to_b], z_a[b_to_a]
  loss = (trimmed_mean(jnp.sum((z_a - to_b) ** 2, axis=-1), trim, trim_factor, trim_on)
          + trimmed_mean(jnp.sum((z_b - to_a) ** 2, axis=-1), trim, trim_factor, trim_on))
  return loss, {"nn": loss}


def mmd(x, y, *, blur):
  """The squared maximum mean discrepancy between two point clouds (the biased V-statistic)
  under a sum of Gaussian kernels of widths blur × (1/2, 1, 2): zero when the clouds are
  equal, positive otherwise. One pass over the pairwise distances, cheaper than Sinkhorn."""
  def mean_kernel(a, b):
    d = jnp.sum((a[:, None, :] - b[None, :, :]) ** 2, axis=-1)
    return sum(jnp.mean(jnp.exp(-d / (2 * (blur * w) ** 2))) for w in (0.5, 1.0, 2.0))
  return mean_kernel(x, x) + mean_kernel(y, y) - 2 * mean_kernel(x, y)


def match_loss(z_a, z_b, *, kind="sinkhorn", blur=0.3, points=0, iterations=500, active=True):
  """The distribution-matching term between two systems' codes (loss.weights.match): `kind`
  "sinkhorn", the debiased Sinkhorn divergence with ε = blur² (sinkhorn.py; its solves stop at
  convergence or after about `iterations`), or "mmd", on the first `points` rows of each batch
  (rows are sampled at random, so these are a random subset; 0: every row). Its metrics hold
  `match_iterations`, the Sinkhorn iterations it took (0 for MMD). `active` False (may be
  traced): a member that weighs the term 0, whose Sinkhorn solves are skipped (value 0)."""
  if kind not in MATCHES:
    raise ValueError(f"match must be one of {MATCHES}, got {kind!r}")
  if points:
    z_a, z_b = z_a[:points], z_b[:points]
  if kind == "sinkhorn":
    loss, n_iterations = sinkhorn.divergence(z_a, z_b, blur=blur, iterations=iterations, active=active)
  else:
    loss, n_iterations = mmd(z_a, z_b, blur=blur), 0
  return loss, {"match": loss, "match_iterations": jnp.asarray(n_iterations, jnp.float32)}


def fd_loss(z, dz, z_next, *, over="sum"):
  """Latent forward dynamics: E‖(s'_t + F(s'_t)) − s'_{t+1}‖², with dz = F(s'_t) (τ·F(s'_t)
  with the per-system tempo)."""
  loss = squared_error(z + dz - z_next, over)
  return loss, {"fd": loss}


def pv_loss(z, z_next, *, over="sum", rate=1.0):
  """Pose–velocity: the latent's first half is pose θ', the second its velocity θ̇';
  E‖(θ'_t + τ·θ̇'_t) − θ'_{t+1}‖², τ = `rate` the system's tempo (1: the paper's), so the
  velocity half is per unit of the shared clock. Needs an even latent size (config.validate checks)."""
  k = z.shape[-1] // 2
  if 2 * k != z.shape[-1]:
    raise ValueError(f"pv_loss needs an even latent size, got {z.shape[-1]}")
  loss = squared_error(z[..., :k] + rate * z[..., k:] - z_next[..., :k], over)
  return loss, {"pv": loss}


def speed_loss(dz, target=1.0):
  """The original code's extra term for one system, (mean ‖F(z)‖ − 1)²: it keeps the latent
  steps from shrinking towards a fixed point (which FD and PV alone would reward).

  `target` replaces the 1. A smooth cycle of T steps and radius r has steps of about 2πr/T;
  in the encoder's (-1, 1) box a period-20 gait cannot take steps of length 1 smoothly, and
  codes that jump back and forth between far-apart points satisfy FD instead."""
  loss = (jnp.mean(jnp.linalg.norm(dz, axis=-1)) - target) ** 2
  return loss, {"speed": loss}


def l2cds_loss(params, batch, key, *, spec, weights, noise, config=LossConfig(), trim_on=None,
               with_match=False, match_blur=None):
  """The weighted total over all systems: λ_AE·AE + λ_NN·NN + λ_FD·FD + λ_PV·PV + λ_s·speed
  + λ_match·match.

  batch: {system: (s, s_next)} in scaled space. weights: {term: scalar}; weights and noise
  may be traced (one value per vmapped member). Gaussian noise σ goes on the inputs of the
  decoders and of F only; the encoders and the NN/PV terms see clean codes. Every term is
  summed over systems (the speed term too: one (mean‖F‖ − 1)² per system, as the original).
  config: the LossConfig whose reduction, NN block and trim, speed target, decoder noise
  factors and match settings apply (config/schema.py says what each does); its weights, noise and
  schedule are the caller's (train_step.member_step), as they vary per member and step.
  trim_on: a traced boolean, whether this step trims (None: it does). with_match: whether the
  match term is computed (its weight may be traced, so the choice is made here, statically);
  with it the metrics hold `match_iterations`, its Sinkhorn iterations summed over the pairs.
  match_blur: the match term's blur at this step (may be traced; None: config.match_blur).
  """
  reduction, noise_factors = config.reduction, config.decoder_noise_factors(spec.systems)
  over = {k: coordinate_reduction(reduction, k) for k in ("ae", "fd", "pv")}
  terms = dict.fromkeys(LOSS_TERMS, 0.0)
  codes = {}
  for i, name in enumerate(spec.systems):
    s, s_next = batch[name]
    k_dec, k_dyn = jax.random.split(jax.random.fold_in(key, i))
    n = s.shape[0]
    z_both = model_lib.encode(spec, params, name, jnp.concatenate([s, s_next], axis=0))
    z, z_next = z_both[:n], z_both[n:]
    codes[name] = z
    dec_noise = noise if noise_factors is None else noise * noise_factors[i]
    s_hat = model_lib.decode(spec, params, name, z + dec_noise * jax.random.normal(k_dec, z.shape))
    dz = model_lib.dynamics(spec, params, z + noise * jax.random.normal(k_dyn, z.shape))
    rate = model_lib.tempo(spec, params, name)
    terms["ae"] += ae_loss(s, s_hat, over=over["ae"])[0]
    terms["fd"] += fd_loss(z, rate * dz, z_next, over=over["fd"])[0]
    terms["pv"] += pv_loss(z, z_next, over=over["pv"], rate=rate)[0] if spec.latent_dim % 2 == 0 else 0.0
    terms["speed"] += speed_loss(dz, config.speed_target)[0]
  iterations = 0.0  # the match term's Sinkhorn iterations, over every pair
  blur = config.match_blur if match_blur is None else match_blur
  match_on = jnp.asarray(weights.get("match", 1.0)) > 0
  for a, b in itertools.combinations(spec.systems, 2):
    terms["nn"] += nn_loss(codes[a], codes[b], block=config.nn_block, trim=config.nn_trim,
                           trim_factor=config.nn_trim_factor, trim_on=trim_on)[0]
    if with_match:
      value, match_metrics = match_loss(codes[a], codes[b], kind=config.match, blur=blur,
                                        points=config.match_points, iterations=config.match_iterations,
                                        active=match_on)
      terms["match"] += value
      iterations += match_metrics["match_iterations"]
  total = sum(w * terms[k] for k, w in weights.items())
  metrics = {"loss": total, **{k: jnp.asarray(v) for k, v in terms.items()}}
  if with_match:
    metrics["match_iterations"] = iterations
  return total, metrics
