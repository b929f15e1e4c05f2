"""Regression ECE from the exact mixture CDF, NLL and RMSE."""
import math

import numpy as np
import pytest

from models import calibration as cal


def mixtures(seed, t=4000, c=5):
    rng = np.random.default_rng(seed)
    means = rng.normal(0, 2, (t, c, 4))
    variances = rng.uniform(0.1, 1.5, (t, c, 4))
    pick = rng.integers(0, c, (t, 4))
    mu = np.take_along_axis(means, pick[:, None, :], 1)[:, 0]
    var = np.take_along_axis(variances, pick[:, None, :], 1)[:, 0]
    y = mu + np.sqrt(var) * rng.standard_normal((t, 4))
    return y, means, variances


def test_ece_is_about_zero_on_targets_drawn_from_the_mixtures():
    y, means, variances = mixtures(0)
    u = cal.pit(y, means, variances)
    assert u.shape == (4000, 4) and (0 <= u).all() and (u <= 1).all()
    e = cal.ece(u)
    assert e.shape == (4,) and e.max() < 1e-3


@pytest.mark.parametrize("scale", [0.1, 10.0])
def test_ece_is_large_when_over_or_under_confident(scale):
    y, means, variances = mixtures(1, c=1)
    good = cal.ece(cal.pit(y, means, variances)).mean()
    bad = cal.ece(cal.pit(y, means, variances * scale)).mean()
    assert bad > 0.005 and bad > 20 * good
    # a 5-component mixture made twice too narrow (means and spreads about the mixture mean) is caught too
    y, means, variances = mixtures(1, c=5)
    centre = means.mean(1, keepdims=True)
    narrow = cal.ece(cal.pit(y, centre + (means - centre) * 0.5, variances * 0.25)).mean()
    assert narrow > 0.005


def test_point_predictions_give_the_step_cdf_error():
    rng = np.random.default_rng(2)
    y = rng.standard_normal((5000, 4))
    e = cal.ece(cal.pit(y, np.zeros((5000, 1, 4)), np.full((5000, 1, 4), 1e-12))).mean()
    assert abs(e - 1 / 12) < 0.01        # u is 0 or 1: mean over p of (p - 1/2)^2


def test_reliability_curve_and_nll_rmse():
    y, means, variances = mixtures(3, t=500)
    p, obs = cal.calibration_curve(cal.pit(y, means, variances), np.linspace(0, 1, 11))
    assert obs.shape == (11, 4) and obs[0].max() <= 0.01 and np.all(obs[-1] == 1)
    # one Gaussian: the NLL is the closed form
    y1 = np.array([[1.0, 0.0, -1.0, 2.0]])
    nll_c, joint = cal.mixture_nll(y1, np.zeros((1, 1, 4)), np.ones((1, 1, 4)))
    np.testing.assert_allclose(nll_c, 0.5 * math.log(2 * math.pi) + 0.5 * y1[0] ** 2)
    assert joint == pytest.approx(nll_c.sum())
    np.testing.assert_allclose(cal.rmse(np.ones((3, 4)), np.zeros((3, 4))), 1.0)
    m = cal.evaluate(y, means, variances)
    assert set(m) >= {"ece", "nll", "rmse_per_command", "mace"} and np.isfinite(m["nll"])


def test_bad_inputs_raise():
    y, means, variances = mixtures(4, t=10)
    with pytest.raises(ValueError, match="NaN"):
        cal.pit(np.full_like(y, np.nan), means, variances)
    with pytest.raises(ValueError, match="variances must be > 0"):
        cal.pit(y, means, np.zeros_like(variances))
    with pytest.raises(ValueError, match=r"\[T, C, D\]"):
        cal.pit(y, means[:, :, :3], variances)


def test_the_fitted_variance_scale_undoes_a_known_miscalibration():
    y, means, variances = mixtures(3, c=1)
    wrong = np.array([4.0, 0.25, 1.0, 2.0])
    scale = cal.fit_variance_scale(y, means, variances * wrong)
    np.testing.assert_allclose(scale * wrong, 1.0, rtol=0.1)
    before = cal.ece(cal.pit(y, means, variances * wrong)).mean()
    after = cal.ece(cal.pit(y, means, variances * wrong * scale)).mean()
    assert after < before / 20
