"""The debiased Sinkhorn divergence between two point clouds, as the match term needs it in
every training step (losses.match_loss):

  S_ε(x, y) = OT_ε(x, y) − ½ OT_ε(x, x) − ½ OT_ε(y, y),

uniform weights, squared Euclidean cost, OT_ε the entropic transport cost (ott-jax's
`reg_ot_cost`). Its value and gradient are those of ott-jax's `sinkdiv` solved to convergence
(tests/test_sinkhorn.py checks both against ott at a tight tolerance).

Why not ott-jax's solver inside the step (measured on the project's 2-core CPU, 512 codes a
side, latent 8, ε = 0.09; docs/benchmarks.md): its log-domain iteration costs 0.44 ms, the codes
of a trained model take 100–300 of them to its default tolerance, and under `jax.vmap` its
convergence loop runs every member until the slowest one converges (five members: 1.1 s
vmapped against 0.63 s one after another). Here, for the same tolerance:
- the iterations run in the scaling domain, a matrix-vector product each (about a seventh of a
  log-domain iteration), on a kernel whose scale is kept in log potentials: one exact
  log-domain update of each potential first, so no entry overflows and no row vanishes, and
  the scalings absorbed into the potentials every BLOCK iterations (Schmitzer's stabilisation,
  which ott's scaling mode lacks: far-apart clouds underflow its kernel);
- they are over-relaxed (ω = RELAXATION): trained codes converge in about 40 iterations
  instead of 130–260. Over-relaxation can overshoot where the clouds are wide against ε and
  apart (spread 0.6–0.9 and a unit apart: the old loop's marginal error grew to 10^3 and the value
  fell to −60, the negative match values a chunk of training could log); a block that leaves the
  marginals far worse is undone and the solve goes on at ω = 1 (plain Sinkhorn, which converges);
- the gradient is Danskin's, which ott's default (`use_danskin`) also takes: with the couplings
  held fixed, ∂OT_ε/∂x_i = Σ_j P_ij ∂C_ij/∂x_i, through a surrogate Σ_ij P_ij C_ij(x, y).
"""

import jax
import jax.numpy as jnp

RELAXATION = 1.8  # ω; 1.5 took 60-130 iterations on trained codes, 1.9 was less stable
BLOCK = 10        # iterations between convergence checks (and absorptions)
THRESHOLD = 1e-3  # L1 error of the coupling's marginals at which a solve stops (ott's default)
# An over-relaxed block whose marginal error grows past this factor is undone (then ω = 1). A
# converging solve may double its error in its first block (cycle-like codes: 0.30 -> 0.63, then
# 0.09, 0.008, ...); one that overshoots grows it 150-600 times and never comes back.
OVERSHOOT = 4.0
_LOG_CLIP = 60.0  # bound on a block's log scalings, so exp() stays finite in float32
_TINY = 1e-30     # floor of a marginal before its log


def _lse_rows(m):
  """log Σ_j exp(m_ij) for each row, stable."""
  top = jnp.max(m, axis=1)
  top = jnp.where(jnp.isfinite(top), top, 0.0)
  return top + jnp.log(jnp.sum(jnp.exp(m - top[:, None]), axis=1))


def squared_distances(x, y):
  return jnp.maximum(jnp.sum(x * x, 1)[:, None] + jnp.sum(y * y, 1)[None, :] - 2.0 * x @ y.T, 0.0)


def _start(ce, symmetric):
  """Log potentials (φ, ψ) = (f/ε, g/ε) after one exact log-domain update of each from zero (ψ
  from φ = 0, then φ from ψ; one φ for a symmetric cost), and the coupling they give: its rows
  sum to 1/n, so no entry overflows and no row vanishes before the scaling iterations."""
  n, m = ce.shape
  psi = jnp.zeros(m) if symmetric else -jnp.log(m) - _lse_rows(-ce.T)
  shifted = psi[None, :] - ce
  top = jnp.max(shifted, axis=1)
  e = jnp.exp(shifted - top[:, None])
  rows = jnp.sum(e, axis=1)
  phi = -jnp.log(n) - top - jnp.log(rows)
  if symmetric:  # φ ≤ −log n (C_ii = 0), so _plan's cap changes nothing here
    return phi, phi, _plan(phi, phi, ce)
  return phi, psi, e / (n * rows)[:, None]


def _scalings(plan, symmetric, omega=RELAXATION):
  """BLOCK Sinkhorn iterations on `plan` in the scaling domain: log scalings (lu, lv) that move
  it towards uniform marginals. Alternating and over-relaxed by `omega` (may be traced), or for
  a symmetric plan ott's averaged update of one scaling, u ← (u · a / Pu)^½."""
  n, m = plan.shape
  log_a, log_b = -jnp.log(n), -jnp.log(m)
  clip = lambda l: jnp.clip(l, -_LOG_CLIP, _LOG_CLIP)
  log_of = lambda s: jnp.log(jnp.maximum(s, _TINY))

  def alternating(_, s):
    lu, lv = s
    w = omega
    lv = clip((1 - w) * lv + w * (log_b - log_of(jnp.exp(lu) @ plan)))
    lu = clip((1 - w) * lu + w * (log_a - log_of(plan @ jnp.exp(lv))))
    return lu, lv

  def averaged(_, lu):
    return clip(0.5 * lu + 0.5 * (log_a - log_of(plan @ jnp.exp(lu))))

  if symmetric:
    lu = jax.lax.fori_loop(0, BLOCK, averaged, jnp.zeros(n))
    return lu, lu
  return jax.lax.fori_loop(0, BLOCK, alternating, (jnp.zeros(n), jnp.zeros(m)))


def _marginal_error(plan):
  n, m = plan.shape
  return jnp.sum(jnp.abs(jnp.sum(plan, 1) - 1.0 / n)) + jnp.sum(jnp.abs(jnp.sum(plan, 0) - 1.0 / m))


def _plan(phi, psi, ce):
  """The coupling exp(φ_i + ψ_j − C_ij/ε), its exponents capped at 0: no true coupling entry
  exceeds 1, and the cap keeps one transiently overshot by an over-relaxed block finite."""
  return jnp.exp(jnp.minimum(phi[:, None] + psi[None, :] - ce, 0.0))


def _solve(cost, eps, max_blocks, symmetric):
  """Entropic OT between uniform weights on the rows and columns of `cost`: (f, g, P, iterations),
  f and g the dual potentials (ott's convention: P_ij = exp((f_i + g_j − C_ij) / ε)) and P the
  coupling. Blocks of iterations run until the marginals' L1 error is at most THRESHOLD or
  `max_blocks` blocks ran; after each, the scalings are absorbed into the potentials and the plan
  is made anew from them (so an entry that underflowed can grow back). An over-relaxed block
  that leaves the marginals' error OVERSHOOT times higher (or not finite) is undone, and the
  solve goes on at ω = 1; the undone block counts towards `max_blocks`."""
  ce = cost / eps
  phi, psi, plan = _start(ce, symmetric)

  def block(carry):
    phi, psi, plan, blocks, error, omega = carry
    lu, lv = _scalings(plan, symmetric, omega)
    new_phi, new_psi = phi + lu, psi + lv
    new_plan = _plan(new_phi, new_psi, ce)
    new_error = _marginal_error(new_plan)
    undo = (omega > 1.0) & ~(new_error <= OVERSHOOT * error)
    keep = lambda old, new: jnp.where(undo, old, new)
    return (keep(phi, new_phi), keep(psi, new_psi), keep(plan, new_plan), blocks + 1,
            keep(error, new_error), jnp.where(undo, 1.0, omega))

  phi, psi, plan, blocks, _, _ = jax.lax.while_loop(
      lambda c: (c[3] < max_blocks) & ~(c[4] <= THRESHOLD), block,
      (phi, psi, plan, jnp.int32(0), _marginal_error(plan), jnp.float32(RELAXATION)))
  return eps * phi, eps * psi, plan, 1 + blocks * BLOCK


def _transport_cost(x, y, eps, max_blocks, symmetric=False):
  """OT_ε(x, y) with Danskin's gradient, and the solver's iterations."""
  sx, sy = jax.lax.stop_gradient(x), jax.lax.stop_gradient(y)
  f, g, plan, iterations = _solve(squared_distances(sx, sy), eps, max_blocks, symmetric)
  n, m = plan.shape
  value = jnp.sum(f) / n + jnp.sum(g) / m + eps * (1.0 - jnp.sum(plan))
  # Σ_ij P_ij ‖x_i − y_j‖² with P fixed: its gradient is Danskin's; its value is taken away again.
  surrogate = (jnp.sum(jnp.sum(plan, 1) * jnp.sum(x * x, 1)) + jnp.sum(jnp.sum(plan, 0) * jnp.sum(y * y, 1))
               - 2.0 * jnp.sum(x * (plan @ y)))
  return value + surrogate - jax.lax.stop_gradient(surrogate), iterations


def divergence(x, y, *, blur, iterations=500, active=True):
  """S_ε(x, y), ε = blur², each of its three transport problems solved to THRESHOLD or for at most
  about `iterations` iterations. Returns (value, the iterations of the three solves together).
  `active` (may be traced: one per vmapped member): False runs no iterations and gives 0, so a
  member that does not weigh the term neither pays for its solves nor holds back the
  convergence loop of the members it is batched with."""
  eps = blur ** 2
  max_blocks = jnp.where(active, max(1, -(-(int(iterations) - 1) // BLOCK)), 0)
  xy, n_xy = _transport_cost(x, y, eps, max_blocks)
  xx, n_xx = _transport_cost(x, x, eps, max_blocks, symmetric=True)
  yy, n_yy = _transport_cost(y, y, eps, max_blocks, symmetric=True)
  return jnp.where(active, xy - 0.5 * (xx + yy), 0.0), n_xy + n_xx + n_yy
