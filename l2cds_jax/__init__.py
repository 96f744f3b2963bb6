"""l2cds-jax: Learning to Correspond Dynamical Systems in JAX, on MuJoCo/MJX."""

__version__ = "0.1.0"
