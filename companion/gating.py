"""Uncertainty gating: turn a predictive mixture into one safe body-velocity setpoint.

The pipeline gives a mixture over [vx, vy, vz, yaw_rate]; the vehicle must get four finite numbers inside
the mission limits. When the mixture is too wide (per-command std, or latent samples spread out, which is
the perception being unsure) the command is slowed down or replaced by a hover.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from companion.missionfile import finite_number
from models.catalog import COMMANDS

if TYPE_CHECKING:
    from models.navigation import Prediction

VERDICTS = ("pass", "slow", "hold")
ACTIONS = ("slow", "hold", "log")   # "log": pass the command, only report what exceeded
SOURCES = ("total", "epistemic")
SETPOINTS = ("mean", "mode")


class GatingError(ValueError):
    """Thresholds that cannot gate: ``field`` (a mission's [gating] key) and what is wrong with it (``problem``)."""

    def __init__(self, field: str, problem: str):
        super().__init__(f"{field} {problem}")
        self.field, self.problem = field, problem


@dataclass(frozen=True)
class Thresholds:
    """Where the gate closes. std is per command in command units (m/s, rad/s). Each rule on the values is here
    once: the mission's [gating] table is read into these fields and checked by them."""
    std: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 0.5)
    latent_dispersion: float = 1.0
    action: str = "slow"            # what exceeding a threshold does: "slow" | "hold" | "log" (nothing)
    slow_factor: float = 0.5        # setpoint scale under "slow"
    hold_factor: float = 2.0        # exceeding a threshold by this factor holds even under "slow"
    source: str = "total"           # which std is compared: "total" | "epistemic"

    RANGES: ClassVar[dict[str, tuple[float, float]]] = {
        "latent_dispersion": (1e-6, 1e6), "slow_factor": (0.01, 1.0), "hold_factor": (1.0, 100.0)}
    CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {"action": ACTIONS, "source": SOURCES}

    def __post_init__(self) -> None:
        if len(self.std) != 4 or not all(finite_number(s) and s > 0 for s in self.std):
            raise GatingError("std", f"must be 4 finite numbers > 0 (vx, vy, vz, yaw_rate), got {self.std!r}")
        for k, (lo, hi) in self.RANGES.items():
            v = getattr(self, k)
            if not (finite_number(v) and lo <= v <= hi):
                raise GatingError(k, f"must be a finite number in [{lo:g}, {hi:g}], got {v!r}")
        for k, allowed in self.CHOICES.items():
            if getattr(self, k) not in allowed:
                raise GatingError(k, f"must be one of {', '.join(allowed)}; got {getattr(self, k)!r}")


@dataclass(frozen=True)
class Limits:
    """Per-command box [low, high] and an altitude band (m above home) that vz may not leave."""
    low: tuple[float, float, float, float] = (-1.0, -3.0, -3.0, -1.0)
    high: tuple[float, float, float, float] = (7.0, 3.0, 3.0, 1.0)
    altitude: tuple[float, float] = (0.5, 10.0)

    def __post_init__(self) -> None:
        for name, v in (("low", self.low), ("high", self.high)):
            if len(v) != 4 or not all(math.isfinite(x) for x in v):
                raise ValueError(f"limits {name} must be 4 finite numbers, got {v!r}")
        if any(lo > 0 or hi < 0 for lo, hi in zip(self.low, self.high)):
            raise ValueError(f"limits must contain zero (hover): low {self.low!r}, high {self.high!r}")
        lo, hi = self.altitude
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"altitude band must be finite with low < high, got {self.altitude!r}")


@dataclass(frozen=True)
class Decision:
    setpoint: np.ndarray                  # [vx, vy, vz, yaw_rate], finite, inside limits
    verdict: str                          # one of VERDICTS; "hold": no flight along the track (a hover, or the
                                          # framework's search turn in place): the mission pilot's UNCERTAIN;
                                          # the demo's square: flight_view.SCRIPTED
    reasons: tuple[str, ...] = field(default=())

    @property
    def text(self) -> str:
        return self.verdict if not self.reasons else f"{self.verdict}: {'; '.join(self.reasons)}"


HOVER = np.zeros(4)


def latent_dispersion(latent: np.ndarray) -> float:
    """Mean over latent dimensions of the std across MC samples; 0 for a single sample."""
    z = np.asarray(latent, dtype=float)
    if z.ndim != 2 or z.shape[0] < 1:
        raise ValueError(f"latent must be [M, D] with M >= 1, got shape {z.shape}")
    if z.shape[0] == 1:
        return 0.0
    # np.mean(np.std(z, axis=0)) spelled out: the same operations (so the same bits) without the wrappers,
    # which cost 3x the arithmetic on a [32, 10] array, every frame, before the setpoint
    m, d = z.shape
    dev = z - z.sum(axis=0) / m
    return float(np.sqrt((dev * dev).sum(axis=0) / m).sum() / d)


def mixture_mode(means: np.ndarray, variances: np.ndarray) -> np.ndarray:
    """Per command, the component mean where the 1-D mixture density is highest.

    Cheap stand-in for a mode search: for a multimodal mixture the mean can sit between two modes
    (e.g. left or right of an obstacle); a component mean is always inside one of them.
    """
    mu = np.asarray(means, dtype=float)
    var = np.asarray(variances, dtype=float)
    if mu.ndim != 2 or mu.shape != var.shape or mu.shape[0] < 1:
        raise ValueError(f"means and variances must be equal [K, C] arrays, got {mu.shape} and {var.shape}")
    var = np.maximum(var, 1e-12)
    # density of the mixture at every component mean: [K_eval, K, C] summed over K
    d = mu[:, None, :] - mu[None, :, :]
    dens = np.mean(np.exp(-0.5 * d * d / var[None]) / np.sqrt(2 * np.pi * var[None]), axis=1)
    best = np.argmax(dens, axis=0)
    return mu[best, np.arange(mu.shape[1])]


def command_from_prediction(prediction, setpoint: str = "mean") -> np.ndarray:
    """The command the mission flies on: the mixture mean (the paper) or its mode (its follow-up)."""
    if setpoint == "mean":
        return np.asarray(prediction.mean, dtype=float)
    if setpoint == "mode":
        return mixture_mode(prediction.means, prediction.variances)
    raise ValueError(f"setpoint must be one of {SETPOINTS}, got {setpoint!r}")


def gate_command(command: np.ndarray, std: np.ndarray, dispersion: float, thresholds: Thresholds,
                 limits: Limits, altitude_m: float | None = None,
                 epistemic_std: np.ndarray | None = None) -> Decision:
    """Decide pass / slow / hold and return a clamped, finite setpoint with the reasons.

    std is the total predictive std per command; when thresholds.source is "epistemic", epistemic_std is
    compared instead. Any non-finite input holds (hover) and says which input was bad.
    """
    cmd = np.asarray(command, dtype=float).reshape(-1)
    checked = np.asarray(epistemic_std if thresholds.source == "epistemic" else std, dtype=float).reshape(-1)
    # Four numbers: Python floats (the same IEEE doubles) cost a tenth of numpy's per-call overhead here.
    cmd_f, checked_f = cmd.tolist(), checked.tolist()
    bad = []
    if cmd.shape != (4,):
        bad.append(f"command has shape {cmd.shape}, expected 4 values")
    elif not all(map(math.isfinite, cmd_f)):
        bad.append("command is not finite: " + ", ".join(COMMANDS[i] for i in np.flatnonzero(~np.isfinite(cmd))))
    if checked.shape != (4,):
        bad.append(f"{thresholds.source} std has shape {checked.shape}, expected 4 values")
    elif not all(math.isfinite(x) and x >= 0 for x in checked_f):
        bad.append(f"{thresholds.source} std is not finite and >= 0")
    if dispersion is None or not math.isfinite(dispersion) or dispersion < 0:
        bad.append(f"latent dispersion is not finite and >= 0: {dispersion!r}")
    if bad:
        return Decision(HOVER.copy(), "hold", tuple(bad))

    reasons = []
    worst = 0.0                                   # largest ratio value / threshold among exceeded ones
    for name, x, limit in zip(COMMANDS, checked_f, thresholds.std):
        if x > limit:
            reasons.append(f"{name} std {x:.3g} > {limit:.3g}")
            worst = max(worst, x / limit)
    if dispersion > thresholds.latent_dispersion:
        reasons.append(f"latent dispersion {dispersion:.3g} > {thresholds.latent_dispersion:.3g}")
        worst = max(worst, dispersion / thresholds.latent_dispersion)

    if not reasons or thresholds.action == "log":
        verdict = "pass"
    elif thresholds.action == "hold" or worst > thresholds.hold_factor:
        verdict = "hold"
    else:
        verdict = "slow"

    out = [0.0] * 4
    if verdict != "hold":
        factor = thresholds.slow_factor if verdict == "slow" else 1.0
        for i, (c, lo, hi) in enumerate(zip(cmd_f, limits.low, limits.high)):
            v = c * factor
            out[i] = min(max(v, lo), hi)
            if out[i] != v:
                reasons.append(f"{COMMANDS[i]} {v:.3g} clamped to [{lo:.3g}, {hi:.3g}]")
    if altitude_m is not None:
        if not math.isfinite(altitude_m):
            return Decision(HOVER.copy(), "hold", tuple(reasons) + (f"altitude is not finite: {altitude_m!r}",))
        lo, hi = limits.altitude
        # NED: vz > 0 is down. Below the band, do not descend; above it, do not climb.
        if altitude_m < lo and out[2] > 0:
            reasons.append(f"altitude {altitude_m:.2f} m below {lo:.2f} m: no descent")
            out[2] = 0.0
        elif altitude_m > hi and out[2] < 0:
            reasons.append(f"altitude {altitude_m:.2f} m above {hi:.2f} m: no climb")
            out[2] = 0.0
    return Decision(np.array(out), verdict, tuple(reasons))


def gate_prediction(prediction: Prediction, thresholds: Thresholds, limits: Limits, setpoint: str = "mean",
                    altitude_m: float | None = None) -> Decision:
    """gate_command on a models Prediction (mean, variance, epistemic, latent, means, variances)."""
    try:
        cmd = command_from_prediction(prediction, setpoint)
        std = np.sqrt(np.asarray(prediction.variance, dtype=float))
        epi = np.sqrt(np.asarray(prediction.epistemic, dtype=float))
        disp = latent_dispersion(prediction.latent)
    except (ValueError, TypeError, AttributeError, FloatingPointError) as e:
        return Decision(HOVER.copy(), "hold", (f"unusable prediction: {e}",))
    return gate_command(cmd, std, disp, thresholds, limits, altitude_m, epistemic_std=epi)


def calibrate_thresholds(stds: np.ndarray, quantile: float = 0.95) -> np.ndarray:
    """Per-command thresholds as the given quantile of stds [K, C] seen on validation data.

    With in-distribution validation frames, a quantile of 0.95 lets about 5% of ordinary frames be slowed.
    """
    s = np.asarray(stds, dtype=float)
    if s.ndim != 2 or s.shape[0] < 1:
        raise ValueError(f"stds must be a [K, C] array with K >= 1, got shape {s.shape}")
    if not np.all(np.isfinite(s)) or np.any(s < 0):
        raise ValueError("stds must be finite and >= 0")
    if not (isinstance(quantile, (int, float)) and 0.0 < quantile <= 1.0):
        raise ValueError(f"quantile must be in (0, 1], got {quantile!r}")
    t = np.quantile(s, quantile, axis=0)
    return np.maximum(t, 1e-6)                     # a threshold of 0 would hold on every frame
