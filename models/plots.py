"""Evaluation figures, drawn with matplotlib and no display (``matplotlib.figure.Figure``, never pyplot, so no
backend or global state is touched; PNGs are rendered by Agg).

Each ``*_figure`` function builds and returns a Figure from plain arrays and dicts, so tests can read its axes;
``save_png`` writes a figure atomically (a temporary file in the same folder, then ``os.replace``).

- ``reliability_figure``: observed against expected confidence level per command, one line per model, the
  diagonal, each model's ECE on that command in the legend (Kuleshov et al.).
- ``frame_density_figure``: the paper's RQ3 figure for one frame and M0: the frame, the density of the latent
  samples z, of the components' means mu and of their standard deviations sigma.
- ``predictive_density_figure``: the predictive density p(y | x) of each command for one frame of each sub-set
  (one gate, no gate, several gates), models side by side (M0 against M4), the expert's label marked.
- ``sigma_density_figure``: the paper's sigma comparison: the density over a sub-set's frames of each command's
  predicted standard deviation, per model.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure

from models.catalog import COMMANDS, MODEL_NAMES

COMMAND_LABELS = {"vx": "$v_x$ (m/s)", "vy": "$v_y$ (m/s)", "vz": "$v_z$ (m/s)", "yaw_rate": "yaw rate (rad/s)"}
SUBSET_TITLES = {"one": "one gate visible", "none": "no gate visible", "several": "several gates visible"}
DPI = 100


def model_color(name: str) -> str:
    """The same colour for a model in every figure (matplotlib's default cycle, M0 blue ... M4 purple)."""
    order = list(MODEL_NAMES) + ["expert"]
    return f"C{order.index(name) % 10}" if name in order else "C7"


def save_png(fig: Figure, path: str | Path, dpi: int = DPI) -> Path:
    """Write ``fig`` as a PNG at ``path`` atomically; returns the path."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        fig.savefig(tmp, format="png", dpi=dpi)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def kde(values: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Gaussian kernel density of ``values`` on ``grid`` (Silverman's bandwidth; a tiny one for constant data)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    grid = np.asarray(grid, dtype=np.float64)
    if not len(v):
        return np.zeros_like(grid)
    spread = float(np.std(v))
    iqr = float(np.subtract(*np.percentile(v, [75, 25])))
    scale = min(spread, iqr / 1.34) if iqr > 0 else spread
    span = float(grid.max() - grid.min()) if len(grid) > 1 else 1.0
    bw = max(0.9 * scale * len(v) ** -0.2, 1e-3 * max(span, 1e-9))
    z = (grid[:, None] - v[None, :]) / bw
    return np.exp(-0.5 * z * z).sum(1) / (len(v) * bw * np.sqrt(2 * np.pi))


def mixture_pdf(means: np.ndarray, variances: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Density on ``grid`` of the equal-weight Gaussian mixture with component ``means`` and ``variances`` [K]."""
    mu = np.asarray(means, dtype=np.float64).ravel()
    var = np.maximum(np.asarray(variances, dtype=np.float64).ravel(), 1e-12)
    z = (np.asarray(grid, dtype=np.float64)[:, None] - mu[None, :]) ** 2 / var[None, :]
    return (np.exp(-0.5 * z) / np.sqrt(2 * np.pi * var[None, :])).mean(1)


def _grid(*arrays, pad: float = 0.1, n: int = 300) -> np.ndarray:
    v = np.concatenate([np.asarray(a, dtype=np.float64).ravel() for a in arrays])
    v = v[np.isfinite(v)]
    lo, hi = (float(v.min()), float(v.max())) if len(v) else (0.0, 1.0)
    if hi - lo < 1e-9:
        lo, hi = lo - 0.5, hi + 0.5
    d = pad * (hi - lo)
    return np.linspace(lo - d, hi + d, n)


def reliability_figure(results: Mapping[str, Mapping], set_name: str = "val", title: str | None = None) -> Figure:
    """One panel per command: observed confidence level against expected, per model, with the diagonal.

    ``results`` is ``evaluate_models``'s: {model: {set: {"reliability": [K][4], "ece_per_command": [4],
    "ece": float, "frames": int}}}; the legend gives each model's ECE on that command."""
    fig = Figure(figsize=(9.0, 8.4), layout="constrained")
    axes = fig.subplots(2, 2).ravel()
    frames = 0
    for c, (ax, cname) in enumerate(zip(axes, COMMANDS)):
        ax.plot([0, 1], [0, 1], ls="--", color="0.55", lw=1, label="ideal (calibrated)")
        for name, res in results.items():
            m = res.get(set_name)
            if not m:
                continue
            obs = np.asarray(m["reliability"], dtype=float)[:, c]
            p = np.linspace(0, 1, len(obs))
            ece = m.get("ece_per_command", [np.nan] * len(COMMANDS))[c]
            ax.plot(p, obs, marker="o", ms=2.5, lw=1.4, color=model_color(name), label=f"{name}  ECE {ece:.4f}")
            frames = max(frames, int(m.get("frames", 0)))
        ax.set_title(COMMAND_LABELS[cname])
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.set_aspect("equal")
        ax.set_xticks(np.linspace(0, 1, 6))
        ax.set_yticks(np.linspace(0, 1, 6))
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper left", fontsize=8, framealpha=0.9)
        ax.set_xlabel("expected confidence level")
        ax.set_ylabel("observed confidence level")
    where = "D_c validation" if set_name == "val" else f"the {SUBSET_TITLES.get(set_name, set_name)} sub-set"
    fig.suptitle(title or f"Reliability on {where} ({frames} frames): fraction of labels below each predicted "
                          "quantile")
    fig.supxlabel("Under the diagonal at low levels and over it at high ones: intervals too wide (under-confident); "
                  "the reverse: too narrow (over-confident).", fontsize=9, color="0.3")
    return fig


def frame_density_figure(pred: Mapping[str, np.ndarray], title: str) -> Figure:
    """The paper's RQ3 figure for one frame: the image (when given), and densities of the latent samples z (one
    line per dimension), of the components' means mu and of their standard deviations sigma (one per command).

    ``pred``: one frame's prediction as arrays: "latent" [M, 10], "means" [K, 4], "variances" [K, 4], "image"."""
    has_image = "image" in pred and pred["image"] is not None
    fig = Figure(figsize=(15.0 if has_image else 12.5, 3.6), layout="constrained")
    axes = fig.subplots(1, 4 if has_image else 3, width_ratios=[0.7, 1, 1, 1] if has_image else None)
    if has_image:
        axes[0].imshow(np.asarray(pred["image"]), interpolation="nearest")
        axes[0].set_title("camera frame (64x64)")
        axes[0].set_xticks([])
        axes[0].set_yticks([])
        axes = axes[1:]
    latent = np.asarray(pred["latent"], dtype=float)
    grid = _grid(latent)
    for d in range(latent.shape[1]):
        axes[0].plot(grid, kde(latent[:, d], grid), lw=1, color=f"C{d % 10}", label=f"$z_{{{d}}}$")
    axes[0].set_title(f"perception: latent samples z ({latent.shape[0]})")
    axes[0].set_xlabel("z")
    axes[0].legend(fontsize=7, ncol=2, loc="upper right")
    for ax, values, what in ((axes[1], np.asarray(pred["means"], dtype=float), r"$\hat\mu$"),
                             (axes[2], np.sqrt(np.asarray(pred["variances"], dtype=float)), r"$\hat\sigma$")):
        grid = _grid(values)
        for c, cname in enumerate(COMMANDS):
            ax.plot(grid, kde(values[:, c], grid), lw=1.4, color=f"C{c}", label=COMMAND_LABELS[cname])
        ax.set_title(f"control: predicted {what} ({values.shape[0]} components)")
        ax.set_xlabel(f"{what} (m/s, rad/s)")
        ax.legend(fontsize=7, loc="upper right")
    for ax in axes:
        ax.set_ylabel("density")
        ax.grid(True, alpha=0.3)
    fig.suptitle(title)
    return fig


def _subset_grid(n_rows: int, title: str, image_column: bool = False) -> tuple[Figure, np.ndarray]:
    cols = len(COMMANDS) + image_column
    fig = Figure(figsize=(14.0 + 2.4 * image_column, 2.9 * n_rows + 0.6), layout="constrained")
    axes = fig.subplots(n_rows, cols, squeeze=False,
                        width_ratios=[0.6] + [1] * len(COMMANDS) if image_column else None)
    fig.suptitle(title)
    return fig, axes


def predictive_density_figure(frames: Mapping[str, Mapping[str, Mapping[str, np.ndarray]]],
                              labels: Mapping[str, Sequence[float]] | None = None,
                              models: Sequence[str] | None = None, title: str | None = None,
                              images: Mapping[str, np.ndarray] | None = None) -> Figure:
    """Rows: sub-sets; columns: the frame (when ``images`` has it), then the commands. Each command's panel: the
    predictive (mixture) density of each model for that sub-set's example frame, the expert's label as a line.

    ``frames``: {subset: {model: {"means": [K, 4], "variances": [K, 4]}}}; ``labels``: {subset: [4]};
    ``images``: {subset: HxWx3 uint8}."""
    subsets = list(frames)
    models = list(models or dict.fromkeys(m for s in subsets for m in frames[s]))
    fig, axes = _subset_grid(len(subsets), title or "Predictive density of each command for one frame per "
                                                     "sub-set (" + " against ".join(models) + ")",
                             image_column=bool(images))
    if images:
        for r, s in enumerate(subsets):
            ax = axes[r, 0]
            if s in images:
                ax.imshow(np.asarray(images[s]), interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(SUBSET_TITLES.get(s, s), fontsize=10)
        axes = axes[:, 1:]
    for r, s in enumerate(subsets):
        label = None if labels is None or s not in labels else np.asarray(labels[s], dtype=float)
        for c, cname in enumerate(COMMANDS):
            ax = axes[r, c]
            parts = [label[c:c + 1]] if label is not None else []
            for m in models:
                if m in frames[s]:
                    mu = np.asarray(frames[s][m]["means"], dtype=float)[:, c]
                    sd = np.sqrt(np.asarray(frames[s][m]["variances"], dtype=float)[:, c])
                    parts += [mu - 3 * sd, mu + 3 * sd]
            grid = _grid(*parts, pad=0.05, n=400)
            for m in models:
                if m in frames[s]:
                    p = frames[s][m]
                    dens = mixture_pdf(np.asarray(p["means"])[:, c], np.asarray(p["variances"])[:, c], grid)
                    ax.plot(grid, dens, lw=1.6, color=model_color(m), label=m)
                    ax.fill_between(grid, dens, color=model_color(m), alpha=0.12)
            if label is not None:
                ax.axvline(label[c], color="k", ls="--", lw=1, label="expert label")
            ax.set_xlabel(COMMAND_LABELS[cname])
            ax.grid(True, alpha=0.3)
            if c == 0:
                ax.set_ylabel("density" if images else f"{SUBSET_TITLES.get(s, s)}\ndensity")
            if r == 0 and c == len(COMMANDS) - 1:
                ax.legend(fontsize=8, loc="upper right")
    return fig


def sigma_density_figure(sigmas: Mapping[str, Mapping[str, np.ndarray]], models: Sequence[str] | None = None,
                         title: str | None = None) -> Figure:
    """Rows: sub-sets; columns: commands. Each panel: the density, over the sub-set's frames, of the predicted
    standard deviation sigma of each model (the paper's sigma comparison).

    ``sigmas``: {subset: {model: [N, 4] predicted std per frame}}."""
    subsets = list(sigmas)
    models = list(models or dict.fromkeys(m for s in subsets for m in sigmas[s]))
    fig, axes = _subset_grid(len(subsets), title or "Predicted standard deviation over each sub-set's frames ("
                                                     + " against ".join(models) + ")")
    for r, s in enumerate(subsets):
        for c, cname in enumerate(COMMANDS):
            ax = axes[r, c]
            vals = {m: np.asarray(sigmas[s][m], dtype=float)[:, c] for m in models if m in sigmas[s]}
            grid = _grid(*vals.values(), n=400)
            grid = grid[grid >= 0] if (grid >= 0).sum() > 10 else grid
            for m, v in vals.items():
                ax.plot(grid, kde(v, grid), lw=1.6, color=model_color(m), label=f"{m} ({len(v)} frames)")
            ax.set_xlabel(r"$\hat\sigma$ " + COMMAND_LABELS[cname])
            ax.grid(True, alpha=0.3)
            if c == 0:
                ax.set_ylabel(f"{SUBSET_TITLES.get(s, s)}\ndensity")
            if r == 0 and c == len(COMMANDS) - 1:
                ax.legend(fontsize=8, loc="upper right")
    return fig
