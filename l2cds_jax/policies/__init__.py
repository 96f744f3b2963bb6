"""Walking policies for the bipeds: a brax env on MJX, PPO training, inference, evaluation."""

# brax imports mujoco.mjx, which prints "Failed to import warp" when that optional GPU backend is
# absent; our mjx_system imports it first with the print swallowed, so every brax-using module
# here finds it already loaded.
from l2cds_jax.systems import mjx_system  # noqa: F401
