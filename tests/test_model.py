"""The scaler, the networks' shapes and squashing, latent rollouts and correspondence paths."""

import jax
import jax.numpy as jnp
import numpy as np

from l2cds_jax.core import model as model_lib


def test_scaler_roundtrip_and_constant_column():
  s = np.array([[1.0, 5.0], [3.0, 5.0]], np.float32)
  sc = model_lib.Scaler.fit(s)
  np.testing.assert_allclose(sc.mean, [2.0, 5.0])
  np.testing.assert_allclose(sc.scale(s)[:, 0], [-1.0, 1.0])
  assert np.all(np.isfinite(sc.scale(s)))  # constant column: std floored, not 0
  np.testing.assert_allclose(sc.unscale(sc.scale(s)), s, rtol=1e-6)
  again = model_lib.Scaler.from_dict(sc.to_dict())
  np.testing.assert_array_equal(again.std, sc.std)


def test_three_systems_shapes_and_squashing():
  spec = model_lib.Spec(systems=("a", "b", "c"), state_dims=(3, 5, 2), latent_dim=4, hidden=(8, 8))
  params = model_lib.init(spec, jax.random.PRNGKey(0))
  assert set(params["encoders"]) == set(params["decoders"]) == {"a", "b", "c"}
  x = 100.0 * jnp.ones((6, 5))
  z = model_lib.encode(spec, params, "b", x)
  assert z.shape == (6, 4) and float(jnp.max(jnp.abs(z))) <= 1.0  # Tanh-bounded latent
  z = 0.5 * z
  for name, d in zip(spec.systems, spec.state_dims):
    assert model_lib.decode(spec, params, name, z).shape == (6, d)
  # the decoder is linear by default: large codes give outputs beyond (-1, 1)
  big = model_lib.decode(spec, params, "a", 1000.0 * jnp.ones((1, 4)))
  assert float(jnp.max(jnp.abs(big))) > 1.0
  tanh_spec = model_lib.Spec(**{**spec.__dict__, "decoder_out": "tanh"})
  bounded = model_lib.decode(tanh_spec, params, "a", 1000.0 * jnp.ones((1, 4)))
  assert float(jnp.max(jnp.abs(bounded))) <= 1.0


def test_latent_rollout_matches_loop():
  spec = model_lib.Spec(systems=("a", "b"), state_dims=(2, 2), latent_dim=2, hidden=(8,))
  params = model_lib.init(spec, jax.random.PRNGKey(1))
  z = jnp.array([0.3, -0.2])
  zs = model_lib.latent_rollout(spec, params, z, 5)
  assert zs.shape == (6, 2)
  for t in range(5):
    z = z + model_lib.dynamics(spec, params, z)
    np.testing.assert_allclose(zs[t + 1], z, rtol=1e-5, atol=1e-6)


def test_correspond_round_trip_path():
  spec = model_lib.Spec(systems=("a", "b"), state_dims=(3, 2), latent_dim=2, hidden=(8,))
  params = model_lib.init(spec, jax.random.PRNGKey(2))
  rng = np.random.default_rng(0)
  scalers = {"a": model_lib.Scaler.fit(rng.normal(size=(10, 3))), "b": model_lib.Scaler.fit(rng.normal(size=(10, 2)))}
  s = jnp.asarray(rng.normal(size=(4, 3)), jnp.float32)
  got = model_lib.map_along(spec, params, scalers, ("a", "b", "a"), s)
  x = scalers["a"].scale(s)
  x = model_lib.decode(spec, params, "b", model_lib.encode(spec, params, "a", x))
  x = model_lib.decode(spec, params, "a", model_lib.encode(spec, params, "b", x))
  np.testing.assert_allclose(got, scalers["a"].unscale(x), rtol=1e-5)


def test_latent_rollout_runs_at_the_systems_tempo():
  spec = model_lib.Spec(systems=("a", "b"), state_dims=(2, 2), latent_dim=2, hidden=(8,), tempo=True)
  params = model_lib.init(spec, jax.random.PRNGKey(1))
  params["tempo"]["a"], params["tempo"]["b"] = jnp.log(1.1), jnp.log(0.8)
  z0 = jnp.array([0.3, -0.2])
  np.testing.assert_allclose(model_lib.latent_rollout(spec, params, z0, 3, "a"),
                             model_lib.latent_rollout(spec, params, z0, 3), rtol=1e-6)
  for name, rate in (("a", 1.1), ("b", 0.8)):
    zs, z = model_lib.latent_rollout(spec, params, z0, 3, name), z0
    for t in range(3):
      z = z + rate * model_lib.dynamics(spec, params, z)
      np.testing.assert_allclose(zs[t + 1], z, rtol=1e-5, atol=1e-6)
