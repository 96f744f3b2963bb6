"""The analyses beyond MSNN: the gait of a decoded latent rollout."""

import numpy as np
import pytest

from l2cds_jax import analysis

NAMES = ("q_root_z", "q_thigh_r", "q_thigh_l", "v_root_x")


def _walk(steps=200, period=20, amplitude=0.5):
  t = np.arange(steps)[:, None]
  phase = 2 * np.pi * t / period
  return np.concatenate([np.zeros_like(t) - 0.05, amplitude * np.sin(phase),
                         amplitude * np.sin(phase + np.pi), np.ones_like(t) * 0.8], axis=1)


def test_dominant_period():
  assert analysis.dominant_period(_walk(160)[:, 1:3]) == pytest.approx(20.0)
  assert analysis.dominant_period(_walk(160, period=10)[:, 1:3]) == pytest.approx(10.0)
  assert analysis.dominant_period(np.ones((50, 2))) == float("inf")


def test_rollout_gait_walking_and_settled():
  data = _walk(400)
  walking = analysis.rollout_gait(_walk(201), NAMES, data)
  assert walking["period"] == pytest.approx(20.0) and walking["steps"] % 20 == 0
  assert walking["amplitude"] == pytest.approx(1.0, abs=0.05)
  assert walking["mean_vx"] == pytest.approx(0.8) and walking["min_height"] == pytest.approx(-0.05)
  settled = np.repeat(_walk(1)[:1], 201, axis=0)  # a rollout that sank into a fixed point
  assert analysis.rollout_gait(settled, NAMES, data)["amplitude"] == 0.0
