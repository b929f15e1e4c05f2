"""Gating: finite, clamped setpoints; slow / hold on uncertainty with the reason; thresholds from data."""
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest

from companion.gating import (
    GatingError,
    Limits,
    Thresholds,
    calibrate_thresholds,
    command_from_prediction,
    gate_command,
    gate_prediction,
    latent_dispersion,
    mixture_mode,
)

T = Thresholds(std=(1.0, 1.0, 1.0, 0.5), latent_dispersion=1.0, action="slow", slow_factor=0.5, hold_factor=2.0)
L = Limits(low=(-1.0, -3.0, -3.0, -1.0), high=(7.0, 3.0, 3.0, 1.0), altitude=(0.5, 10.0))
LOW_STD = np.array([0.1, 0.1, 0.1, 0.05])


def test_confident_command_passes_unchanged():
    d = gate_command([3.0, 0.5, -0.2, 0.3], LOW_STD, 0.1, T, L)
    assert d.verdict == "pass" and d.reasons == ()
    np.testing.assert_allclose(d.setpoint, [3.0, 0.5, -0.2, 0.3])


def test_out_of_limits_is_clamped_with_reason():
    d = gate_command([12.0, -5.0, 0.0, 2.0], LOW_STD, 0.1, T, L)
    assert d.verdict == "pass"
    np.testing.assert_allclose(d.setpoint, [7.0, -3.0, 0.0, 1.0])
    assert any(r.startswith("vx 12 clamped") for r in d.reasons)
    assert any(r.startswith("yaw_rate 2 clamped") for r in d.reasons)


def test_uncertain_command_slows_and_names_the_command():
    d = gate_command([4.0, 1.0, 0.0, 0.4], [1.5, 0.1, 0.1, 0.05], 0.1, T, L)
    assert d.verdict == "slow"
    np.testing.assert_allclose(d.setpoint, [2.0, 0.5, 0.0, 0.2])
    assert d.reasons == ("vx std 1.5 > 1",)
    assert d.text == "slow: vx std 1.5 > 1"


def test_far_over_threshold_holds_even_under_slow():
    d = gate_command([4.0, 1.0, 0.0, 0.4], [0.1, 0.1, 0.1, 1.2], 0.1, T, L)     # 2.4x the yaw_rate limit
    assert d.verdict == "hold" and np.all(d.setpoint == 0)
    assert d.reasons == ("yaw_rate std 1.2 > 0.5",)


def test_latent_dispersion_is_gated():
    d = gate_command([4.0, 0, 0, 0], LOW_STD, 1.5, T, L)
    assert d.verdict == "slow" and d.reasons == ("latent dispersion 1.5 > 1",)


def test_action_log_passes_the_command_and_reports_what_exceeded():
    th = Thresholds(action="log")
    d = gate_command(np.array([2.0, 0.5, 0.0, 0.1]), np.array([5.0, 0.1, 0.1, 0.1]), 9.0, th, Limits())
    assert d.verdict == "pass" and np.allclose(d.setpoint, [2.0, 0.5, 0.0, 0.1])
    assert any("vx std" in r for r in d.reasons) and any("latent dispersion" in r for r in d.reasons)


def test_action_hold_holds_on_any_exceed():
    th = Thresholds(action="hold")
    d = gate_command([4.0, 0, 0, 0], [1.01, 0.1, 0.1, 0.1], 0.1, th, L)
    assert d.verdict == "hold" and np.all(d.setpoint == 0)


def test_epistemic_source_ignores_aleatoric_spread():
    th = Thresholds(source="epistemic")
    d = gate_command([4.0, 0, 0, 0], [3.0, 0.1, 0.1, 0.1], 0.1, th, L, epistemic_std=LOW_STD)
    assert d.verdict == "pass"
    d = gate_command([4.0, 0, 0, 0], LOW_STD, 0.1, th, L, epistemic_std=[1.2, 0.1, 0.1, 0.1])
    assert d.verdict == "slow" and d.reasons == ("vx std 1.2 > 1",)


@pytest.mark.parametrize("cmd, std, disp, needle", [
    ([np.nan, 0, 0, 0], LOW_STD, 0.1, "command is not finite: vx"),
    ([1.0, 0, np.inf, 0], LOW_STD, 0.1, "command is not finite: vz"),
    ([1.0, 0, 0], LOW_STD, 0.1, "expected 4 values"),
    ([1.0, 0, 0, 0], [0.1, np.nan, 0.1, 0.1], 0.1, "std is not finite"),
    ([1.0, 0, 0, 0], [0.1, -1, 0.1, 0.1], 0.1, "std is not finite"),
    ([1.0, 0, 0, 0], LOW_STD, float("nan"), "latent dispersion"),
])
def test_non_finite_input_holds_with_reason(cmd, std, disp, needle):
    d = gate_command(cmd, std, disp, T, L)
    assert d.verdict == "hold"
    assert np.all(np.isfinite(d.setpoint)) and np.all(d.setpoint == 0)
    assert any(needle in r for r in d.reasons), d.reasons


def test_altitude_band_stops_descent_and_climb():
    d = gate_command([1.0, 0, 1.0, 0], LOW_STD, 0.1, T, L, altitude_m=0.3)     # vz > 0 is down
    assert d.setpoint[2] == 0 and "below" in d.reasons[-1]
    d = gate_command([1.0, 0, -1.0, 0], LOW_STD, 0.1, T, L, altitude_m=0.3)    # climbing out is fine
    assert d.setpoint[2] == -1.0
    d = gate_command([1.0, 0, -1.0, 0], LOW_STD, 0.1, T, L, altitude_m=11.0)
    assert d.setpoint[2] == 0 and "above" in d.reasons[-1]
    d = gate_command([1.0, 0, 0, 0], LOW_STD, 0.1, T, L, altitude_m=float("nan"))
    assert d.verdict == "hold" and "altitude is not finite" in d.reasons[-1]


def test_latent_dispersion_and_mode():
    assert latent_dispersion(np.ones((1, 10))) == 0.0
    z = np.random.default_rng(0).normal(0, 2.0, (4000, 10))
    assert latent_dispersion(z) == pytest.approx(2.0, rel=0.05)
    with pytest.raises(ValueError, match=r"\[M, D\]"):
        latent_dispersion(np.ones(10))
    # two clusters of components: the mean sits between them, the mode inside the bigger one
    means = np.array([[-2.0, 0, 0, 0]] * 3 + [[2.0, 0, 0, 0]] * 5)
    mode = mixture_mode(means, np.full_like(means, 0.1))
    assert mode[0] == 2.0
    # the mission's [model] setpoint picks which of the two it flies on
    p = SimpleNamespace(means=means, variances=np.full_like(means, 0.1), mean=means.mean(0))
    assert command_from_prediction(p, "mode")[0] == 2.0 and command_from_prediction(p, "mean")[0] == 0.5


@dataclass
class P:
    latent: np.ndarray
    means: np.ndarray
    variances: np.ndarray
    mean: np.ndarray
    variance: np.ndarray
    epistemic: np.ndarray


def test_gate_prediction_end_to_end():
    rng = np.random.default_rng(1)
    means = np.array([2.0, 0.0, 0.0, 0.1]) + rng.normal(0, 0.05, (160, 4))
    var = np.full((160, 4), 0.01)
    p = P(rng.normal(0, 0.1, (32, 10)), means, var, means.mean(0), var.mean(0) + means.var(0), means.var(0))
    d = gate_prediction(p, T, L)
    assert d.verdict == "pass"
    np.testing.assert_allclose(d.setpoint, means.mean(0))
    assert command_from_prediction(p, "mode").shape == (4,)
    broken = P(p.latent, means, var, np.array([np.nan, 0, 0, 0]), p.variance, p.epistemic)
    assert gate_prediction(broken, T, L).verdict == "hold"
    assert gate_prediction(object(), T, L).verdict == "hold"


def test_calibrate_thresholds():
    rng = np.random.default_rng(2)
    stds = np.abs(rng.normal(0, [0.2, 0.4, 0.1, 0.05], (5000, 4)))
    t = calibrate_thresholds(stds, 0.9)
    assert t.shape == (4,)
    frac_over = (stds > t).mean(0)
    np.testing.assert_allclose(frac_over, 0.1, atol=0.01)
    assert np.all(calibrate_thresholds(np.zeros((3, 4)), 0.5) > 0), "never a zero threshold"
    for bad, msg in [(np.ones(4), r"\[K, C\]"), (np.full((2, 4), np.nan), "finite"), (stds, "quantile")]:
        with pytest.raises(ValueError, match=msg):
            calibrate_thresholds(bad, 0.9 if msg != "quantile" else 1.5)


@pytest.mark.parametrize("field, bad", [("std", (1.0, 1.0, 0.0, 1.0)), ("slow_factor", 0.0), ("hold_factor", 0.5),
                                        ("latent_dispersion", float("nan")), ("action", "panic"), ("source", "x")])
def test_thresholds_made_in_code_keep_the_rules_a_mission_file_is_read_by(field, bad):
    """One rule per [gating] field, in gating.Thresholds: a campaign's or a test's own thresholds are refused as
    the same value in a file is (tests/companion/test_companion_config.py; the reader had its own ranges)."""
    with pytest.raises(GatingError) as e:
        Thresholds(**{field: bad})
    assert e.value.field == field


def test_bad_limits_are_refused():
    with pytest.raises(ValueError, match="contain zero"):
        Limits(low=(1.0, -1, -1, -1), high=(2.0, 1, 1, 1))
