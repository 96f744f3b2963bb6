"""Each loss against a hand-computed value; the blockwise NN loss against a NumPy loop."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from l2cds_jax.config.schema import LossConfig
from l2cds_jax.core import losses
from l2cds_jax.core import model as model_lib


def test_ae_hand_value():
  s = jnp.array([[0.0, 0.0], [1.0, 1.0]])
  s_hat = jnp.array([[1.0, 0.0], [1.0, 3.0]])
  loss, metrics = losses.ae_loss(s, s_hat)
  assert float(loss) == pytest.approx((1.0 + 4.0) / 2)
  assert float(metrics["ae"]) == float(loss)


def test_fd_hand_value():
  z = jnp.array([[0.0, 0.0], [1.0, 1.0]])
  dz = jnp.array([[1.0, 1.0], [0.0, 0.5]])
  z_next = jnp.array([[1.0, 0.0], [1.0, 1.0]])
  # row 0: (1,1)-(1,0) -> 1; row 1: (1,1.5)-(1,1) -> 0.25
  assert float(losses.fd_loss(z, dz, z_next)[0]) == pytest.approx((1.0 + 0.25) / 2)


def test_pv_hand_value():
  # latent (θ1, θ2, θ̇1, θ̇2): θ + θ̇ = (1+2, 0+1) = (3, 1) vs θ_next (2, 1) -> 1
  z = jnp.array([[1.0, 0.0, 2.0, 1.0]])
  z_next = jnp.array([[2.0, 1.0, 9.0, 9.0]])  # the velocity half of z_next plays no part
  assert float(losses.pv_loss(z, z_next)[0]) == pytest.approx(1.0)


def test_pv_odd_latent_refused():
  with pytest.raises(ValueError, match="even"):
    losses.pv_loss(jnp.zeros((2, 3)), jnp.zeros((2, 3)))


def test_speed_hand_value():
  dz = jnp.array([[3.0, 4.0], [0.0, 0.0]])  # norms 5 and 0: mean 2.5
  assert float(losses.speed_loss(dz)[0]) == pytest.approx(1.5 ** 2)
  assert float(losses.speed_loss(dz, target=0.25)[0]) == pytest.approx(2.25 ** 2)


def test_nn_hand_value():
  z_a = jnp.array([[0.0, 0.0], [2.0, 0.0]])
  z_b = jnp.array([[0.0, 1.0]])
  # a -> b: 1 and 5 (mean 3); b -> a: min(1, 5) = 1
  assert float(losses.nn_loss(z_a, z_b)[0]) == pytest.approx(4.0)


def _nn_numpy_loop(a, b):
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  def one_way(x, y):
    total = 0.0
    for p in x:
      total += min(float(np.sum((p - q) ** 2)) for q in y)
    return total / len(x)
  return one_way(a, b) + one_way(b, a)


@pytest.mark.parametrize("block", [7, 64, 1024])
def test_nn_matches_numpy_loop(block):
  rng = np.random.default_rng(0)
  a = rng.normal(size=(50, 3)).astype(np.float32)
  b = rng.normal(size=(37, 3)).astype(np.float32)
  loss = losses.nn_loss(jnp.asarray(a), jnp.asarray(b), block=block)[0]
  assert float(loss) == pytest.approx(_nn_numpy_loop(a, b), rel=1e-5)


def test_nn_gradient_matches_dense_min():
  """The stop-gradient argmin gives the gradient of the true min formulation."""
  rng = np.random.default_rng(1)
  a = jnp.asarray(rng.normal(size=(40, 4)), jnp.float32)
  b = jnp.asarray(rng.normal(size=(30, 4)), jnp.float32)

  def dense(a, b):
    d = jnp.sum((a[:, None] - b[None]) ** 2, axis=-1)
    return jnp.mean(d.min(axis=1)) + jnp.mean(d.min(axis=0))

  g_block = jax.grad(lambda a, b: losses.nn_loss(a, b, block=16)[0], argnums=(0, 1))(a, b)
  g_dense = jax.grad(dense, argnums=(0, 1))(a, b)
  for x, y in zip(g_block, g_dense):
    np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)


def _nn_16384():
  n, k, block = 16384, 8, 256
  rng = np.random.default_rng(2)
  a = jnp.asarray(rng.normal(size=(n, k)), jnp.float32)
  b = jnp.asarray(rng.normal(size=(n, k)), jnp.float32)
  fn = jax.jit(jax.value_and_grad(lambda a, b: losses.nn_loss(a, b, block=block)[0]))
  return n, block, a, b, fn.lower(a, b).compile()


def test_nn_at_batch_16384_stays_blockwise():
  """At N = 16384 the dense (N, N) float32 distance matrix would be 1 GiB. Blockwise with
  block 256 a block's distances are (256, 16384) float32 = 16 MiB; XLA's buffer plan for the
  loss and its gradient measured 32.3 MiB of temporaries here (the distances and the masked
  index of one block). Assert at most two blocks and a little slack."""
  n, block, _, _, compiled = _nn_16384()
  temp = compiled.memory_analysis().temp_size_in_bytes
  assert temp <= 2 * block * n * 4 + (1 << 20), temp
  assert temp < n * n * 4 // 16


@pytest.mark.slow
def test_nn_at_batch_16384_value():
  n, _, a, b, compiled = _nn_16384()
  loss, grad = compiled(a, b)
  a64, b64 = np.asarray(a, np.float64), np.asarray(b, np.float64)

  def mean_min(x, y):
    out = [((x[i:i + 2048] ** 2).sum(1)[:, None] - 2 * x[i:i + 2048] @ y.T + (y ** 2).sum(1)[None]).min(1)
           for i in range(0, n, 2048)]
    return np.concatenate(out).mean()

  assert grad.shape == (n, 8)
  assert float(loss) == pytest.approx(mean_min(a64, b64) + mean_min(b64, a64), rel=1e-4)


def _spec_params(latent=2, systems=("p", "q", "r"), dims=(3, 2, 4)):
  spec = model_lib.Spec(systems=systems, state_dims=dims, latent_dim=latent, hidden=(8,))
  return spec, model_lib.init(spec, jax.random.PRNGKey(0))


def _batch(spec, n=16, seed=0):
  rng = np.random.default_rng(seed)
  return {name: (jnp.asarray(rng.normal(size=(n, d)), jnp.float32),
                 jnp.asarray(rng.normal(size=(n, d)), jnp.float32))
          for name, d in zip(spec.systems, spec.state_dims)}


def test_total_is_weighted_sum_over_three_systems():
  spec, params = _spec_params()
  batch = _batch(spec)
  w = dict(ae=1.0, nn=2.0, fd=3.0, pv=4.0, speed=5.0)
  loss_fn = jax.jit(functools.partial(losses.l2cds_loss, spec=spec, weights=w, noise=0.0))
  total, m = loss_fn(params, batch, jax.random.PRNGKey(1))
  assert float(total) == pytest.approx(sum(w[k] * float(m[k]) for k in w), rel=1e-6)
  # with σ = 0, the AE term is the plain autoencoder error summed over the systems
  ae = 0.0
  for name in spec.systems:
    s = batch[name][0]
    ae += float(losses.ae_loss(s, model_lib.decode(spec, params, name, model_lib.encode(spec, params, name, s)))[0])
  assert float(m["ae"]) == pytest.approx(ae, rel=1e-5)
  # three systems: NN over the three pairs
  z = {n: model_lib.encode(spec, params, n, batch[n][0]) for n in spec.systems}
  nn = sum(float(losses.nn_loss(z[a], z[b])[0]) for a, b in (("p", "q"), ("p", "r"), ("q", "r")))
  assert float(m["nn"]) == pytest.approx(nn, rel=1e-5)


def test_noise_only_on_decoder_and_dynamics_inputs():
  spec, params = _spec_params(systems=("p", "q"), dims=(3, 2))
  batch = _batch(spec)
  w = dict(ae=1.0, nn=1.0, fd=1.0, pv=1.0, speed=1.0)
  f = jax.jit(lambda noise: losses.l2cds_loss(params, batch, jax.random.PRNGKey(3), spec=spec,
                                               weights=w, noise=noise))
  _, clean = f(0.0)
  _, noisy = f(0.5)
  for k in ("nn", "pv"):  # the encoders see clean states
    assert float(noisy[k]) == float(clean[k])
  for k in ("ae", "fd", "speed"):  # decoders and F see noisy codes
    assert float(noisy[k]) != float(clean[k])


@pytest.mark.parametrize("n,m,block", [(50, 37, 7), (37, 50, 64), (256, 100, 256)])
def test_one_pass_indices_match_two_single_direction_searches(n, m, block):
  rng = np.random.default_rng(n)
  x = jnp.asarray(rng.normal(size=(n, 3)), jnp.float32)
  y = jnp.asarray(rng.normal(size=(m, 3)), jnp.float32)
  x_to_y, y_to_x = losses.nearest_indices(x, y, block=block)
  np.testing.assert_array_equal(x_to_y, losses.nearest_index(x, y, block=block))
  np.testing.assert_array_equal(y_to_x, losses.nearest_index(y, x, block=block))
  # ties go to the first index, as argmin's do
  dup = jnp.concatenate([y[:1], y[:1]])
  assert int(losses.nearest_indices(x[:1], dup, block=block)[0][0]) == 0
  assert int(losses.nearest_indices(dup, x, block=block)[1][0]) == 0


def test_reductions_over_coordinates():
  s = jnp.array([[0.0, 0.0], [1.0, 1.0]])
  s_hat = jnp.array([[1.0, 0.0], [1.0, 3.0]])
  # per row: sums 1 and 4, means 0.5 and 2
  assert float(losses.ae_loss(s, s_hat, over="mean")[0]) == pytest.approx((0.5 + 2.0) / 2)
  z = jnp.array([[1.0, 0.0, 2.0, 1.0]])
  z_next = jnp.array([[2.0, 1.0, 9.0, 9.0]])
  assert float(losses.pv_loss(z, z_next, over="mean")[0]) == pytest.approx(0.5)
  assert losses.coordinate_reduction("original", "ae") == "mean"
  assert losses.coordinate_reduction("original", "nn") == "sum"
  assert losses.coordinate_reduction("paper", "fd") == "sum"
  with pytest.raises(ValueError, match="reduction"):
    losses.coordinate_reduction("median", "ae")


def test_original_reduction_divides_by_each_term_width():
  """Under "original", AE is each system's paper-sum divided by its state size, FD by the latent
  size and PV by half of it; NN and the speed term are unchanged."""
  spec, params = _spec_params(latent=4, systems=("p", "q"), dims=(3, 2))
  batch = _batch(spec)
  w = dict(ae=1.0, nn=1.0, fd=1.0, pv=1.0, speed=1.0)
  f = lambda red: jax.jit(functools.partial(losses.l2cds_loss, spec=spec, weights=w, noise=0.0,
                                            config=LossConfig(reduction=red)))(params, batch, jax.random.PRNGKey(0))[1]
  paper, original = f("paper"), f("original")
  ae_paper = {}
  for name, d in zip(spec.systems, spec.state_dims):
    s = batch[name][0]
    recon = model_lib.decode(spec, params, name, model_lib.encode(spec, params, name, s))
    ae_paper[name] = float(losses.ae_loss(s, recon)[0])
  assert float(paper["ae"]) == pytest.approx(sum(ae_paper.values()), rel=1e-5)
  assert float(original["ae"]) == pytest.approx(ae_paper["p"] / 3 + ae_paper["q"] / 2, rel=1e-5)
  assert float(original["fd"]) == pytest.approx(float(paper["fd"]) / 4, rel=1e-5)
  assert float(original["pv"]) == pytest.approx(float(paper["pv"]) / 2, rel=1e-5)
  for k in ("nn", "speed"):
    assert float(original[k]) == pytest.approx(float(paper[k]), rel=1e-6)


def test_speed_term_is_summed_over_systems():
  spec, params = _spec_params(systems=("p", "q"), dims=(3, 2))
  batch = _batch(spec)
  w = dict(ae=0.0, nn=0.0, fd=0.0, pv=0.0, speed=1.0)
  _, m = losses.l2cds_loss(params, batch, jax.random.PRNGKey(0), spec=spec, weights=w, noise=0.0)
  per_system = [float(losses.speed_loss(model_lib.dynamics(
      spec, params, model_lib.encode(spec, params, n, batch[n][0])))[0]) for n in spec.systems]
  assert float(m["speed"]) == pytest.approx(sum(per_system), rel=1e-5)


def test_nn_trim_zero_is_the_plain_loss():
  rng = np.random.default_rng(3)
  a = jnp.asarray(rng.normal(size=(40, 3)), jnp.float32)
  b = jnp.asarray(rng.normal(size=(30, 3)), jnp.float32)
  assert float(losses.nn_loss(a, b, trim=0.0)[0]) == float(losses.nn_loss(a, b)[0])
  # a trim below one row of either batch leaves nothing out
  assert float(losses.nn_loss(a, b, trim=0.02)[0]) == float(losses.nn_loss(a, b)[0])
  spec, params = _spec_params(systems=("p", "q"), dims=(3, 2))
  batch = _batch(spec)
  w = dict(ae=1.0, nn=1.0, fd=1.0, pv=1.0, speed=1.0)
  f = lambda **kw: jax.jit(functools.partial(losses.l2cds_loss, spec=spec, weights=w, noise=0.1, **kw))(
      params, batch, jax.random.PRNGKey(0))[1]
  plain, trim0 = f(), f(config=LossConfig(nn_trim=0.0))
  for k in plain:
    assert float(trim0[k]) == float(plain[k]), k


def test_trimmed_mean_leaves_out_the_largest():
  d = jnp.asarray(np.random.default_rng(4).permutation(np.arange(1.0, 101.0)), jnp.float32)
  assert float(losses.trimmed_mean(d, 0.1)) == pytest.approx(np.mean(np.arange(1.0, 91.0)))
  assert float(jax.jit(lambda d: losses.trimmed_mean(d, 0.29))(d)) == pytest.approx(np.mean(np.arange(1.0, 72.0)))
  assert float(losses.trimmed_mean(d, 0.0)) == float(jnp.mean(d))


def _outlier_pair():
  # a's last row lies far from every b; b's last row is the farthest b from a (distance 2).
  z_a = jnp.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [50.0, 50.0]])
  z_b = jnp.array([[0.0, 1.0], [1.0, 1.0], [2.0, 1.0], [3.0, 1.0]])
  return z_a, z_b


def test_nn_trim_hand_value():
  z_a, z_b = _outlier_pair()
  far = 47.0 ** 2 + 49.0 ** 2  # a's outlier to its nearest b, (3, 1)
  # a -> b: 1, 1, 1, far; b -> a: 1, 1, 1, 2 (from (3, 1) to (2, 0))
  assert float(losses.nn_loss(z_a, z_b)[0]) == pytest.approx((3 + far) / 4 + 5 / 4)
  # a quarter trimmed: each direction leaves out its one farthest row, the mean of the rest is 1
  assert float(losses.nn_loss(z_a, z_b, trim=0.25)[0]) == pytest.approx(2.0)
  assert float(jax.jit(lambda a, b: losses.nn_loss(a, b, trim=0.25)[0])(z_a, z_b)) == pytest.approx(2.0)


def test_nn_trim_gives_the_trimmed_rows_no_gradient():
  z_a, z_b = _outlier_pair()
  g_a, g_b = jax.jit(jax.grad(lambda a, b: losses.nn_loss(a, b, trim=0.25)[0], argnums=(0, 1)))(z_a, z_b)
  assert np.all(np.asarray(g_a[3]) == 0.0) and np.all(np.asarray(g_b[3]) == 0.0)
  assert np.all(np.linalg.norm(g_a[:3], axis=1) > 0) and np.all(np.linalg.norm(g_b[:3], axis=1) > 0)
  # untrimmed, the outlier is pulled
  g_a0, _ = jax.grad(lambda a, b: losses.nn_loss(a, b)[0], argnums=(0, 1))(z_a, z_b)
  assert np.linalg.norm(g_a0[3]) > 0


def test_nn_trim_factor_leaves_out_rows_beyond_the_factor_times_the_median():
  """With trim_factor c, a direction leaves out its rows farther than c × its median distance,
  as many as there are: a's outlier (far) in a -> b; none of b -> a's squared distances (1, 1, 1,
  2), since √2 <= 2 × 1; and no row at all of a batch in which none stands out."""
  z_a, z_b = _outlier_pair()
  # a -> b keeps 1, 1, 1 (mean 1); b -> a keeps all four (mean 5/4)
  assert float(losses.nn_loss(z_a, z_b, trim_factor=2.0)[0]) == pytest.approx(1.0 + 5 / 4)
  assert float(jax.jit(lambda a, b: losses.nn_loss(a, b, trim_factor=2.0)[0])(z_a, z_b)) == pytest.approx(2.25)
  # at c = 1.2 (squared 1.44 < 2), b's farthest row (squared distance 2) goes too
  assert float(losses.nn_loss(z_a, z_b, trim_factor=1.2)[0]) == pytest.approx(2.0)
  d = jnp.asarray(np.random.default_rng(5).uniform(1.0, 2.0, 64), jnp.float32)
  assert float(losses.trimmed_mean(d, factor=1.5)) == pytest.approx(float(jnp.mean(d)))
  g_a, g_b = jax.jit(jax.grad(lambda a, b: losses.nn_loss(a, b, trim_factor=2.0)[0], argnums=(0, 1)))(z_a, z_b)
  assert np.all(np.asarray(g_a[3]) == 0.0)           # the outlier is not pulled
  assert np.linalg.norm(g_b[3]) > 0                  # b's farthest row is, within 2 × the median
  assert np.all(np.linalg.norm(g_a[:3], axis=1) > 0)


def test_trimmed_mean_off_is_the_plain_mean():
  """`on` (loss.nn_trim_start): a traced False leaves nothing out, True trims as always."""
  d = jnp.asarray(np.random.default_rng(6).permutation(np.arange(1.0, 101.0)), jnp.float32)
  f = jax.jit(lambda d, on: (losses.trimmed_mean(d, 0.1, on=on), losses.trimmed_mean(d, factor=1.2, on=on)))
  off, on = f(d, jnp.asarray(False)), f(d, jnp.asarray(True))
  assert float(off[0]) == pytest.approx(50.5) and float(off[1]) == pytest.approx(50.5)
  assert float(on[0]) == pytest.approx(np.mean(np.arange(1.0, 91.0)))
  assert float(on[1]) == pytest.approx(np.mean(np.arange(1.0, 73.0)))  # d <= 1.2² × median 50.5


def test_trimmed_mean_keeps_one_row_at_a_trim_just_below_one():
  d = jnp.arange(64, dtype=jnp.float32)
  assert float(losses.trimmed_mean(d, 1 - 1e-13)) == 0.0  # the smallest row alone, not 0/0


def test_pv_with_a_tempo_advances_the_pose_by_rate_times_velocity():
  z = jnp.array([[1.0, 0.0, 2.0, 1.0]])
  z_next = jnp.array([[3.5, 1.25, 0.0, 0.0]])  # θ + 1.25·θ̇ exactly
  assert float(losses.pv_loss(z, z_next, rate=1.25)[0]) == pytest.approx(0.0, abs=1e-12)
  assert float(losses.pv_loss(z, z_next)[0]) == pytest.approx(0.5 ** 2 + 0.25 ** 2)  # summed over θ


def test_tempo_at_equal_rates_is_the_plain_model_and_its_rate_gets_a_gradient():
  """model.tempo with every log τ at 0 gives today's loss to the bit; the rates are learnt
  (a gradient on every system's log τ)."""
  spec, params = _spec_params(latent=4, systems=("p", "q", "r"))
  tspec = model_lib.Spec(**{**spec.__dict__, "tempo": True})
  tparams = model_lib.init(tspec, jax.random.PRNGKey(0))
  assert set(tparams["tempo"]) == {"p", "q", "r"}
  batch = _batch(spec)
  w = dict(ae=1.0, nn=1.0, fd=1.0, pv=1.0, speed=1.0)
  f = lambda sp, p: losses.l2cds_loss(p, batch, jax.random.PRNGKey(2), spec=sp, weights=w, noise=0.1)
  plain, _ = jax.jit(functools.partial(f, spec))(params)
  same, _ = jax.jit(functools.partial(f, tspec))(tparams)
  assert float(same) == float(plain)
  grads = jax.grad(lambda p: f(tspec, p)[0])(tparams)
  assert all(abs(float(g)) > 0 for g in grads["tempo"].values())


def test_fd_with_a_tempo_fits_a_system_that_steps_faster():
  """Two systems on one latent cycle, the second stepping 1.25x as far per step: F fits the
  first, and only τ = 1.25 for the second makes its FD and PV terms zero."""
  spec = model_lib.Spec(systems=("p", "q"), state_dims=(2, 2), latent_dim=2, hidden=(8,), tempo=True)
  params = model_lib.init(spec, jax.random.PRNGKey(0))
  z = jnp.array([[0.1, 0.2], [-0.3, 0.4]])
  dz = model_lib.dynamics(spec, params, z)
  fd = lambda log_tau: losses.fd_loss(
      z, model_lib.tempo(spec, {**params, "tempo": {"p": 0.0, "q": log_tau}}, "q") * dz, z + 1.25 * dz)[0]
  assert float(fd(jnp.log(1.25))) == pytest.approx(0.0, abs=1e-10)
  assert float(fd(0.0)) > 0 and float(jax.grad(fd)(0.0)) < 0  # τ = 1 is too slow: raise it
  assert float(model_lib.tempo(spec, params, "p")) == 1.0  # log τ 0 at the start
  # The ratio to the first system's τ is what the tables report: it ignores a common scale.
  both = {**params, "tempo": {"p": jnp.log(0.5), "q": jnp.log(0.625)}}
  assert float(model_lib.tempo_ratio(spec, both, "q")) == pytest.approx(1.25, rel=1e-6)
  assert float(model_lib.tempo_ratio(spec, both, "p")) == pytest.approx(1.0)


def test_decoder_noise_scale_changes_only_the_decoders_noise():
  """Factors 0 give every decoder clean codes (the AE term of σ 0) and leave F's noisy input
  (the FD term of σ); factors 1 are the plain loss."""
  spec, params = _spec_params(systems=("p", "q"), dims=(3, 2))
  batch = _batch(spec)
  w = dict(ae=1.0, nn=1.0, fd=1.0, pv=1.0, speed=1.0)
  f = lambda noise, **kw: losses.l2cds_loss(params, batch, jax.random.PRNGKey(0), spec=spec, weights=w,
                                            noise=noise, **kw)[1]
  noisy, clean = f(0.3), f(0.0)
  quiet = f(0.3, config=LossConfig(decoder_noise_scale={"p": 0.0, "q": 0.0}))
  assert float(quiet["ae"]) == pytest.approx(float(clean["ae"]), rel=1e-6)
  assert float(quiet["fd"]) == pytest.approx(float(noisy["fd"]), rel=1e-6)
  assert float(noisy["ae"]) != pytest.approx(float(clean["ae"]), rel=1e-3)  # so the test can fail
  ones = f(0.3, config=LossConfig(decoder_noise_scale={"p": 1.0, "q": 1.0}))
  for k in noisy:
    assert float(ones[k]) == float(noisy[k]), k


MATCH_KINDS = ("sinkhorn", "mmd")


def _clouds(n=64, dim=3, seed=0):
  k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
  return 0.3 * jax.random.normal(k1, (n, dim)), 0.3 * jax.random.normal(k2, (n, dim))


@pytest.mark.parametrize("kind", MATCH_KINDS)
def test_match_is_zero_for_equal_batches(kind):
  x, _ = _clouds()
  assert abs(float(losses.match_loss(x, x, kind=kind)[0])) < 1e-4


@pytest.mark.parametrize("kind", MATCH_KINDS)
def test_match_is_positive_and_falls_as_two_clouds_are_moved_together(kind):
  x, y = _clouds()
  values = [float(losses.match_loss(x, y + shift, kind=kind)[0]) for shift in (1.5, 1.0, 0.5, 0.0)]
  assert all(v > 1e-3 for v in values[:-1]), values
  assert values == sorted(values, reverse=True), values
  assert values[-1] >= -1e-4  # the two draws differ a little; the divergence stays nonnegative


@pytest.mark.parametrize("kind", MATCH_KINDS)
def test_match_gradient_moves_codes_towards_the_other_cloud(kind):
  x, y = _clouds()
  y = y + jnp.array([1.0, 0.0, 0.0])
  grad = jax.grad(lambda a: losses.match_loss(a, y, kind=kind)[0])(x)
  step = -grad.mean(axis=0)  # a descent step moves the cloud's centre this way
  assert float(step[0]) > 0 and float(step[0]) > 5 * float(jnp.abs(step[1:]).max())


def test_mmd_hand_value():
  # x = {0}, y = {d} on a line: Σ_w [k_w(0) + k_w(0) − 2 k_w(d)], k_w(d) = exp(−d² / 2(w·blur)²).
  d, blur = 0.5, 0.3
  want = sum(2 - 2 * np.exp(-d ** 2 / (2 * (w * blur) ** 2)) for w in (0.5, 1.0, 2.0))
  value = losses.mmd(jnp.array([[0.0]]), jnp.array([[d]]), blur=blur)
  assert float(value) == pytest.approx(want, rel=1e-5)


def test_match_points_compares_only_the_first_rows():
  x, y = _clouds()
  far = y.at[16:].add(5.0)  # rows past the first 16 moved away: unseen at points=16
  assert float(losses.match_loss(x, far, kind="mmd", points=16)[0]) == pytest.approx(
      float(losses.match_loss(x[:16], y[:16], kind="mmd")[0]), rel=1e-6)


def test_match_term_is_in_the_total_only_when_asked():
  spec, params = _spec_params()
  batch = _batch(spec)
  w = dict(ae=1.0, nn=1.0, fd=1.0, pv=1.0, speed=0.0, match=2.0)
  off = losses.l2cds_loss(params, batch, jax.random.PRNGKey(1), spec=spec, weights=w, noise=0.0)
  on = losses.l2cds_loss(params, batch, jax.random.PRNGKey(1), spec=spec, weights=w, noise=0.0,
                         config=LossConfig(match="mmd", match_blur=0.3), with_match=True)
  assert float(off[1]["match"]) == 0.0
  z = {n: model_lib.encode(spec, params, n, batch[n][0]) for n in spec.systems}
  pairs = (("p", "q"), ("p", "r"), ("q", "r"))
  want = sum(float(losses.mmd(z[a], z[b], blur=0.3)) for a, b in pairs)
  assert float(on[1]["match"]) == pytest.approx(want, rel=1e-5)
  assert float(on[0]) == pytest.approx(float(off[0]) + 2.0 * want, rel=1e-5)
