"""The match term's Sinkhorn divergence (sinkhorn.py) against ott-jax's, solved to convergence."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from ott.tools import sinkhorn_divergence as ott_divergence

from l2cds_jax.core import losses, sinkhorn

BLUR = 0.3  # the default loss.match_blur: ε = 0.09


def cycle_codes(n, seed, warp=0.0, dim=8):
  """Codes as a trained model's lie: along one closed curve in the encoder's (-1, 1) box, in a
  thin tube, the phase density warped by `warp` (two systems visit the cycle unevenly)."""
  rng = np.random.default_rng(seed)
  mix = np.random.default_rng(0).normal(size=(4, dim)) * 0.6
  t = rng.uniform(0, 2 * np.pi, n)
  t = t + warp * np.sin(t)
  basis = np.stack([np.cos(t), np.sin(t), np.cos(2 * t), np.sin(2 * t)], 1)
  return jnp.asarray(np.tanh(basis @ mix + 0.05 * rng.normal(size=(n, dim))), jnp.float32)


def _converged_ott(x, y):
  """ott-jax's debiased divergence at a tolerance 1000x tighter than the term's."""
  kw = dict(threshold=1e-6, max_iterations=20000)
  return ott_divergence.sinkdiv(x, y, epsilon=BLUR ** 2, solve_kwargs=kw)[0]


def _flat(grads):
  return np.concatenate([np.ravel(g) for g in grads])


def test_value_and_gradient_equal_a_converged_ott_solve_on_trained_looking_codes():
  # ott's own solver at its default tolerance needs over 300 iterations on these (the regime in
  # which the step used to slow down); tolerances: value 1e-5 relative, gradient 2e-3 (L2).
  x, y = cycle_codes(512, 1), cycle_codes(512, 2, warp=0.5)
  want, want_grad = jax.value_and_grad(_converged_ott, argnums=(0, 1))(x, y)
  (got, iterations), got_grad = jax.value_and_grad(
      lambda a, b: sinkhorn.divergence(a, b, blur=BLUR), argnums=(0, 1), has_aux=True)(x, y)
  assert float(got) == pytest.approx(float(want), rel=1e-5)
  g, w = _flat(got_grad), _flat(want_grad)
  assert np.linalg.norm(g - w) / np.linalg.norm(w) < 2e-3
  assert int(iterations) < 200  # converged, far below the 500 cap (three solves together)


def test_far_apart_clouds_stay_finite_and_exact():
  # exp(-C/ε) underflows to 0 for every pair here (C/ε > 1000): a plain scaling-domain solver
  # divides by zero; the log-stabilised one does not. The exact value comes from the same clouds
  # near each other, where any solver converges fast: with the squared Euclidean cost, moving x
  # by a changes every cost by ‖a‖² + 2a·(x_i − y_j), so OT_ε (and S_ε, whose self terms do not
  # move) grows by exactly ‖a‖² + 2a·(mean x − mean y).
  k1, k2 = jax.random.split(jax.random.PRNGKey(0))
  x0 = 0.3 * jnp.tanh(jax.random.normal(k1, (256, 8)))
  y0 = 0.3 * jnp.tanh(jax.random.normal(k2, (256, 8)))
  shift = jnp.full((8,), 6.0)
  (value, _), grads = jax.value_and_grad(lambda a, b: sinkhorn.divergence(a, b, blur=BLUR),
                                         argnums=(0, 1), has_aux=True)(x0 + shift / 2, y0 - shift / 2)
  assert np.isfinite(_flat(grads)).all()
  exact = float(_converged_ott(x0, y0)) + float(shift @ shift + 2.0 * shift @ (x0.mean(0) - y0.mean(0)))
  assert float(value) == pytest.approx(exact, rel=1e-5)


def test_wide_clouds_apart_do_not_overshoot():
  # Clouds wide against ε (spread 0.9 a coordinate, C/ε up to ~1000) and a unit and a half apart:
  # an over-relaxed block overshoots there (without the undo the marginals' error grew to 1e3
  # and S_ε came out at about −60). The exact value is the same clouds' on top of each other (a
  # solve that converges at ω 1.8) plus the shift identity, as in the test above.
  k1, k2 = jax.random.split(jax.random.PRNGKey(0))
  x = 0.9 * jax.random.normal(k1, (512, 8))
  y0 = 0.9 * jax.random.normal(k2, (512, 8))
  shift = jnp.full((8,), 1.5)
  near, _ = sinkhorn.divergence(x, y0, blur=BLUR)
  (value, iterations), grads = jax.value_and_grad(lambda a, b: sinkhorn.divergence(a, b, blur=BLUR),
                                                  argnums=(0, 1), has_aux=True)(x, y0 + shift)
  exact = float(near) + float(shift @ shift - 2.0 * shift @ (x.mean(0) - y0.mean(0)))
  assert float(value) == pytest.approx(exact, rel=1e-4)
  assert float(value) > 0 and np.isfinite(_flat(grads)).all()
  assert int(iterations) < 500  # converged, not stopped at the cap


def test_vmapped_solves_equal_lone_ones():
  # Under vmap the convergence loop runs until every member converged; a member that converged
  # earlier keeps its own result.
  xs = jnp.stack([cycle_codes(128, s) for s in (1, 2, 3)])
  ys = jnp.stack([cycle_codes(128, s + 10, warp=w) for s, w in ((1, 0.0), (2, 0.5), (3, 0.9))])
  f = lambda a, b: sinkhorn.divergence(a, b, blur=BLUR)
  values, iterations = jax.vmap(f)(xs, ys)
  for i in range(3):
    value, n = f(xs[i], ys[i])
    assert float(values[i]) == pytest.approx(float(value), rel=1e-6, abs=1e-7)
    assert int(iterations[i]) == int(n)


def test_two_single_points_are_their_squared_distance_apart():
  # One point each: the only coupling is the point mass, its entropy term is 0 and the self
  # terms are 0, so S_ε = ‖x − y‖² for every ε.
  x, y = jnp.array([[0.0, 0.0]]), jnp.array([[0.3, 0.4]])
  assert float(sinkhorn.divergence(x, y, blur=BLUR)[0]) == pytest.approx(0.25, rel=1e-4)


def test_iterations_cap_the_solver():
  # Capped early the value is another; from some cap on it no longer moves (converged).
  x, y = cycle_codes(64, 1), cycle_codes(64, 2, warp=0.5) + jnp.array([0.5] + [0.0] * 7)
  value = {n: float(losses.match_loss(x, y, kind="sinkhorn", blur=BLUR, iterations=n)[0]) for n in (1, 500, 1000)}
  assert value[500] == pytest.approx(value[1000], rel=1e-5)
  assert abs(value[1] - value[500]) > 1e-3 * abs(value[500])


def test_an_inactive_member_is_skipped_and_holds_back_no_one():
  # A member that weighs the term 0 gets 0 without iterating; vmapped beside it, an active
  # member takes the iterations and the value it takes alone.
  x, y = cycle_codes(128, 1), cycle_codes(128, 2, warp=0.5)
  f = lambda a, b, on: sinkhorn.divergence(a, b, blur=BLUR, active=on)
  value, iterations = f(x, y, True)
  off, off_iterations = f(x, y, False)
  assert float(off) == 0.0 and int(off_iterations) == 3  # the three solves' exact first updates
  values, counts = jax.vmap(f)(jnp.stack([x, y]), jnp.stack([y, x + 1.0]), jnp.array([True, False]))
  assert float(values[0]) == pytest.approx(float(value), rel=1e-6) and int(counts[0]) == int(iterations)
  assert float(values[1]) == 0.0 and int(counts[1]) == 3
