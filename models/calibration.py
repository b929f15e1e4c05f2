"""Calibration of a predictive mixture: regression ECE (Kuleshov et al. 2018), mixture NLL, RMSE.

Each frame's prediction is an equal-weight mixture of C Gaussians per command. The PIT value is the exact mixture
CDF at the label, u = mean_c Phi((y - mu_c) / sigma_c). For confidence levels p_j the observed level is
p^_j = fraction of frames with u <= p_j; calibrated forecasts give p^_j = p_j. ECE is Kuleshov's calibration
error with equal weights, mean_j (p_j - p^_j)^2, per command, then averaged over the four commands (the paper's
table reports this number). MACE (mean |p_j - p^_j|) is given too.
"""
from __future__ import annotations

import math

import numpy as np
import torch

DEFAULT_LEVELS = np.linspace(0.01, 0.99, 99)


def _check(y: np.ndarray, means: np.ndarray, variances: np.ndarray) -> tuple[torch.Tensor, ...]:
    y, means, variances = (np.asarray(a, dtype=np.float64) for a in (y, means, variances))
    if y.ndim != 2 or means.ndim != 3 or means.shape != variances.shape or means.shape[::2] != y.shape:
        raise ValueError(f"need y [T, D], means and variances [T, C, D]; got {y.shape}, {means.shape}, "
                         f"{variances.shape}")
    for name, a in (("y", y), ("means", means), ("variances", variances)):
        if not np.isfinite(a).all():
            raise ValueError(f"{name} contains NaN or infinite values")
    if (variances <= 0).any():
        raise ValueError("variances must be > 0")
    return torch.from_numpy(y), torch.from_numpy(means), torch.from_numpy(variances)


def pit(y: np.ndarray, means: np.ndarray, variances: np.ndarray) -> np.ndarray:
    """Mixture CDF at the labels: [T, D]."""
    yt, mu, var = _check(y, means, variances)
    return torch.special.ndtr((yt[:, None, :] - mu) / var.sqrt()).mean(1).numpy()


def calibration_curve(u: np.ndarray, levels: np.ndarray = DEFAULT_LEVELS) -> tuple[np.ndarray, np.ndarray]:
    """Reliability-diagram data: (expected levels [K], observed levels [K, D])."""
    u = np.asarray(u, dtype=np.float64)
    if u.ndim != 2 or not len(u):
        raise ValueError(f"u must be [T, D] with T > 0, got shape {u.shape}")
    levels = np.asarray(levels, dtype=np.float64)
    observed = (u[None, :, :] <= levels[:, None, None]).mean(1)
    return levels, observed


def ece(u: np.ndarray, levels: np.ndarray = DEFAULT_LEVELS) -> np.ndarray:
    """Kuleshov's calibration error per command [D]."""
    p, obs = calibration_curve(u, levels)
    return ((obs - p[:, None]) ** 2).mean(0)


def mace(u: np.ndarray, levels: np.ndarray = DEFAULT_LEVELS) -> np.ndarray:
    p, obs = calibration_curve(u, levels)
    return np.abs(obs - p[:, None]).mean(0)


def mixture_nll(y: np.ndarray, means: np.ndarray, variances: np.ndarray) -> tuple[np.ndarray, float]:
    """(marginal NLL per command [D], joint NLL per frame) of the equal-weight mixture, averaged over frames."""
    yt, mu, var = _check(y, means, variances)
    logp = -0.5 * (torch.log(2 * math.pi * var) + (yt[:, None, :] - mu) ** 2 / var)   # [T, C, D]
    logc = math.log(mu.shape[1])
    marginal = -(torch.logsumexp(logp, 1) - logc).mean(0)
    joint = -(torch.logsumexp(logp.sum(2), 1) - logc).mean()
    return marginal.numpy(), float(joint)


def rmse(y: np.ndarray, mean: np.ndarray) -> np.ndarray:
    y, mean = np.asarray(y, dtype=np.float64), np.asarray(mean, dtype=np.float64)
    if y.shape != mean.shape:
        raise ValueError(f"y and mean shapes differ: {y.shape} vs {mean.shape}")
    return np.sqrt(((y - mean) ** 2).mean(0))


def evaluate(y: np.ndarray, means: np.ndarray, variances: np.ndarray) -> dict:
    """All metrics of one model on one data set (plain floats and lists, JSON-ready)."""
    u = pit(y, means, variances)
    e, m = ece(u), mace(u)
    nll_c, nll_joint = mixture_nll(y, means, variances)
    r = rmse(y, np.asarray(means).mean(1))
    return {"ece": float(e.mean()), "ece_per_command": e.tolist(), "mace": float(m.mean()),
            "nll": nll_joint, "nll_per_command": nll_c.tolist(), "rmse_per_command": r.tolist(),
            "frames": int(len(y))}


VARIANCE_SCALES = np.exp(np.linspace(-3.0, 3.0, 161))   # fit_variance_scale's grid: 0.05-20, 1.0 at its centre


def fit_variance_scale(y: np.ndarray, means: np.ndarray, variances: np.ndarray,
                       grid: np.ndarray = VARIANCE_SCALES) -> np.ndarray:
    """Per command, the factor on every component's variance that gives the least ECE on these frames
    (recalibration on held-out flights, Kuleshov et al. 2018, here with one parameter per command so the
    predictive stays a Gaussian mixture the pilot and the monitors read as before): [D]."""
    _check(y, means, variances)
    errors = np.stack([ece(pit(y, means, variances * s)) for s in grid])     # [G, D]
    return np.asarray(grid, np.float64)[errors.argmin(0)]
