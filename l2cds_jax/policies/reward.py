"""The DeepMimic-style walking reward of the original implementation, as a pure function.

r = w_v exp(-((v_x - 1) / width)^2) + w_o exp(-theta_root^2) + w_p exp(-10 sum_j c_j (q_ref_j - q_j)^2)

with c normalised to sum 1 and width 1 in the original. The maximum, at the reference pose
moving at 1 m/s upright, is w_v + w_o + w_p = 1. A narrower velocity width makes the term pay
for speed between 0.5 and 1 m/s, where the original's is nearly flat (0.78 at 0.5 m/s).
"""

import jax.numpy as jnp
from flax import struct

from l2cds_jax.systems.gaits import TARGET_SPEED


@struct.dataclass
class RewardWeights:
  velocity: float
  orientation: float
  pose: float
  joint: tuple  # c_j per actuated joint, right leg then left leg, before normalisation
  velocity_width: float = 1.0  # m/s


# (w_o, w_p) and c from the original; w_v = 0.05 for both.
WEIGHTS = {
    "walker2d": RewardWeights(0.05, 0.05, 0.90, (0.3, 0.1, 0.1) * 2),
    "ostrich2d": RewardWeights(0.05, 0.15, 0.80, (0.3, 0.1, 0.1, 0.01) * 2),
}


def imitation_reward(qpos, qvel, ref_qpos, w: RewardWeights, speed=TARGET_SPEED):
  """Reward for a physics state (qpos, qvel) against the reference pose of its phase and the
  reference's root speed (v* = 1 m/s for the built references; a retargeted one's own).

  Returns (reward, terms) with each weighted-out term in [0, 1] for logging."""
  c = jnp.asarray(w.joint, jnp.float32)
  c = c / jnp.sum(c)
  pose = jnp.exp(-10.0 * jnp.sum(c * (ref_qpos[3:] - qpos[3:]) ** 2))
  orient = jnp.exp(-qpos[2] ** 2)
  vel = jnp.exp(-((qvel[0] - speed) / w.velocity_width) ** 2)
  r = w.velocity * vel + w.orientation * orient + w.pose * pose
  return r, {"r_pose": pose, "r_orient": orient, "r_vel": vel}
