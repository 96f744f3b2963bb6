"""The analyses beyond MSNN: the gait of a decoded latent rollout, the perturbation regression's
statistics against closed-form OLS and hand values."""

import numpy as np
import pytest
from scipy import stats

from l2cds_jax.io import render
from l2cds_jax.evaluation import analysis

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


def _perturbed(n_states=40, draws=10, slope=0.7, noise=0.3, seed=0):
  """x, y with `draws` consecutive rows per state: y = state offset + slope * x + noise."""
  rng = np.random.default_rng(seed)
  base = np.repeat(rng.normal(size=n_states), draws)
  x = base + rng.uniform(-1, 1, n_states * draws)
  y = 2.0 * np.repeat(rng.normal(size=n_states), draws) + slope * x + noise * rng.normal(size=len(x))
  return x, y


def test_regression_statistics_match_closed_form_ols():
  x, y = _perturbed()
  n, draws = len(x), 10
  got = analysis.regression_statistics(x, y, draws)
  assert got["n"] == n and got["within_state"]["n_states"] == 40

  def ols(design):
    """Coefficients, their standard errors and two-sided p-values: sigma² (X'X)^-1, n - k dof."""
    coef, rss = np.linalg.lstsq(design, y, rcond=None)[:2]
    dof = n - design.shape[1]
    se = np.sqrt(np.diag(rss[0] / dof * np.linalg.inv(design.T @ design)))
    return coef, se, 2 * stats.t.sf(np.abs(coef / se), dof)

  coef, se, p = ols(x[:, None])  # through the origin
  assert got["no_intercept"]["beta"] == pytest.approx(coef[0], rel=1e-9)
  assert got["no_intercept"]["se"] == pytest.approx(se[0], rel=1e-9)
  assert got["no_intercept"]["p"] == pytest.approx(p[0], rel=1e-6)
  coef, se, p = ols(np.stack([np.ones(n), x], axis=1))  # with an intercept
  fit = got["intercept"]
  assert (fit["beta0"], fit["beta1"], fit["se1"]) == pytest.approx((coef[0], coef[1], se[1]), rel=1e-9)
  assert fit["p"] == pytest.approx(p[1], rel=1e-6)
  assert fit["r"] == pytest.approx(np.corrcoef(x, y)[0, 1], rel=1e-9)
  # within-state slope: OLS with one intercept per state (fixed effects)
  dummies = np.repeat(np.eye(40), draws, axis=0)
  coef, _, _ = ols(np.concatenate([x[:, None], dummies], axis=1))
  assert got["within_state"]["beta"] == pytest.approx(coef[0], rel=1e-9)
  assert got["within_state"]["beta"] == pytest.approx(0.7, abs=0.05)  # the slope put in
  # its p-value: a one-sample t-test of the 40 per-state slopes, by hand
  slopes = np.array([np.polyfit(x[i * draws:(i + 1) * draws], y[i * draws:(i + 1) * draws], 1)[0]
                     for i in range(40)])
  t = slopes.mean() / (slopes.std(ddof=1) / np.sqrt(40))
  assert got["within_state"]["p"] == pytest.approx(2 * stats.t.sf(abs(t), 39), rel=1e-6)


# An exact line gives equal per-state slopes, whose t-test scipy warns about: expected here.
@pytest.mark.filterwarnings("ignore:Precision loss:RuntimeWarning")
def test_regression_statistics_hand_values():
  # Two states of two draws, on the line y = 2x exactly: every slope 2, intercept 0, r 1.
  x = np.array([1.0, 2.0, -1.0, 3.0])
  got = analysis.regression_statistics(x, 2 * x, draws=2)
  assert got["no_intercept"]["beta"] == pytest.approx(2.0) and got["no_intercept"]["se"] == pytest.approx(0.0)
  assert np.isnan(got["no_intercept"]["p"])  # no residual: no t statistic
  assert got["intercept"]["beta1"] == pytest.approx(2.0) and got["intercept"]["beta0"] == pytest.approx(0.0, abs=1e-12)
  assert got["intercept"]["r"] == pytest.approx(1.0)
  assert got["within_state"]["beta"] == pytest.approx(2.0)
  # y = x + (1, -1, 1, -1), by hand
  y = x + np.array([1.0, -1.0, 1.0, -1.0])
  got = analysis.regression_statistics(x, y, draws=2)
  sxx, sxy = 1 + 4 + 1 + 9, (1 * 2) + (2 * 1) + (-1 * 0) + (3 * 2)
  assert got["no_intercept"]["beta"] == pytest.approx(sxy / sxx)  # 10 / 15
  # within: state 1 goes (1, 2) -> (2, 1), slope -1; state 2 (-1, 3) -> (0, 2), slope 0.5;
  # pooled, centred per state: Σxc·yc = -0.5 + 4, Σxc² = 0.5 + 8
  assert got["within_state"]["beta"] == pytest.approx(3.5 / 8.5)


def test_perturbation_regression_perturbs_the_push_index_and_fits(monkeypatch):
  # A stand-in correspondence: target velocity (column 0) = 3 x source velocity (column 1) + 1.
  monkeypatch.setattr(analysis, "correspond",
                      lambda run, source, target, s, member=0: np.stack([3 * s[:, 1] + 1, s[:, 0]], axis=1))
  states = np.array([[0.0, 1.0], [5.0, -2.0], [1.0, 0.5]])
  got = analysis.perturbation_regression(None, "a", "b", states, push_index_source=1, push_index_target=0,
                                         width=0.25, draws=4, seed=3)
  x = got["x"]
  assert x.shape == (12,) and np.all(np.abs(x - np.repeat(states[:, 1], 4)) <= 0.25)
  np.testing.assert_allclose(got["y"], 3 * x.astype(np.float32) + 1, rtol=1e-6)
  assert got["within_state"]["beta"] == pytest.approx(3.0, rel=1e-5)
  assert got["intercept"]["beta1"] == pytest.approx(3.0, rel=1e-5)
  assert got["intercept"]["beta0"] == pytest.approx(1.0, rel=1e-5)
  assert {k: v for k, v in got.items() if k not in ("x", "y", "along_motion")} == \
      analysis.regression_statistics(x, got["y"], 4)
  assert got["along_motion"] == {"source": False, "target": False}


def test_a_swinging_target_is_read_along_its_motion(monkeypatch):
  # A stand-in pendulum whose swing speed grows with the source's velocity: |θ̇| = 2 + v, its
  # sign the half of the swing (column 1 of the source). Read raw, half the states slope +1 and
  # half −1 (the within-state slope cancels to 0); read along the swing, every state slopes +1.
  monkeypatch.setattr(analysis, "correspond", lambda run, source, target, s, member=0:
                      np.stack([np.sign(s[:, 1]) * (2 + s[:, 0]), s[:, 1]], axis=1))
  states = np.array([[1.0, 1.0], [1.2, -1.0], [0.8, 1.0], [1.1, -1.0]] * 5)
  kw = dict(push_index_source=0, push_index_target=0, width=0.3, draws=6, seed=1)
  raw = analysis.perturbation_regression(None, "a", "p", states, **kw)
  along = analysis.perturbation_regression(None, "a", "p", states, swings_target=True, **kw)
  assert abs(raw["within_state"]["beta"]) < 0.2
  assert along["within_state"]["beta"] == pytest.approx(1.0, rel=1e-5)
  assert along["within_state"]["p"] < 1e-6 and along["along_motion"] == {"source": False, "target": True}
  # A swinging source: its push read along its own motion, the same slope with the sides swapped.
  monkeypatch.setattr(analysis, "correspond", lambda run, source, target, s, member=0:
                      np.stack([np.sign(s[:, 1]) * s[:, 0] + 3, s[:, 1]], axis=1))
  pend = np.array([[2.0, 1.0], [-2.5, -1.0]] * 10)
  got = analysis.perturbation_regression(None, "p", "a", pend, swings_source=True, **kw)
  assert got["within_state"]["beta"] == pytest.approx(1.0, rel=1e-5)


def test_phase_offsets_are_cycle_fractions_of_each_systems_own_cycle(monkeypatch):
  """walker2d (20 steps) -> pendulum25 (25 steps): a map that keeps the cycle fraction gives
  the offset 0, though the phase clocks differ. (Source phases 0, 4, ..., 16: fractions that
  the target's clock also holds, at phases 0, 5, ..., 20.)"""
  monkeypatch.setattr(analysis, "correspond", lambda run, source, target, s, member=0: s)
  phase = np.arange(100) * 4 % 20
  s_source = (phase / 20)[:, None].astype(np.float32)
  s_target = (np.arange(25) / 25)[:, None].astype(np.float32)
  off = analysis.phase_offsets(None, "walker2d", "pendulum25", s_source, phase, s_target, np.arange(25))
  np.testing.assert_allclose(off, 0.0, atol=1e-6)
  # The same states labelled a quarter cycle (5 steps) later: the target lags by 0.25.
  late = analysis.phase_offsets(None, "walker2d", "pendulum25", s_source, (phase + 5) % 20,
                                s_target, np.arange(25))
  np.testing.assert_allclose(late, 0.75, atol=1e-6)
  assert analysis.phase_consistency(late)["R"] == pytest.approx(1.0)


def test_a_caption_sits_above_the_frames_and_says_something():
  frames = np.full((4, 60, 200, 3), 90, np.uint8)
  out = render.caption(frames, "walker2d (source)", height=20)
  assert out.shape == (4, 80, 200, 3) and out.dtype == np.uint8
  assert (out[:, 20:] == frames).all()  # the frames below are untouched
  band = out[0, :20]
  assert (band == 255).mean() > 0.8 and (band < 128).any()  # white, with dark text in it
  assert (out[0, :20] == out[3, :20]).all()
