"""The evaluation figures: each is a matplotlib Figure with the axes, lines and legends a reader needs, and the
report writes them as PNG files (synthetic predictions, no networks)."""
from __future__ import annotations

import numpy as np
import pytest
from matplotlib.figure import Figure

from models import evaluate, plots
from models.catalog import COMMANDS

rng = np.random.default_rng(0)


def results_of(models=("M0", "M4"), levels=21):
    p = np.linspace(0, 1, levels)
    out = {}
    for k, name in enumerate(models):
        obs = np.clip(p[:, None] + 0.05 * (k + 1) * np.sin(np.pi * p)[:, None] * np.ones(4), 0, 1)
        m = {"reliability": obs.tolist(), "ece_per_command": [0.01 * (k + 1) + 0.001 * c for c in range(4)],
             "ece": 0.01 * (k + 1), "mace": 0.1, "nll": 1.0, "rmse_per_command": [0.1] * 4, "frames": 50,
             "std_mean": [0.5] * 4}
        out[name] = {"val": m, "one": dict(m)}
    return out


def dump_of(models=("M0", "M4"), n=12):
    """evaluate_models' dump layout: {model}/{subset}/{key} and {subset}/labels."""
    d = {}
    for s in evaluate.SUBSETS:
        for m, k in zip(models, (32, 1)):
            d[f"{m}/{s}/means"] = rng.normal(0, 1, (n, k, 4)).astype(np.float32)
            d[f"{m}/{s}/variances"] = rng.uniform(0.1, 0.5, (n, k, 4)).astype(np.float32)
            d[f"{m}/{s}/variance"] = rng.uniform(0.1, 1.0, (n, 4)).astype(np.float32)
        d[f"{s}/labels"] = rng.normal(0, 1, (n, 4)).astype(np.float32)
    return d


def frame_prediction():
    return {"latent": rng.normal(size=(32, 10)), "means": rng.normal(size=(160, 4)),
            "variances": rng.uniform(0.05, 0.3, (160, 4)), "image": rng.integers(0, 255, (64, 64, 3), np.uint8)}


def lines_labelled(ax, text):
    return [ln for ln in ax.get_lines() if text in ln.get_label()]


def test_reliability_figure_has_labelled_axes_the_diagonal_and_ece_in_legends():
    fig = plots.reliability_figure(results_of())
    assert isinstance(fig, Figure)
    axes = fig.get_axes()
    assert len(axes) == len(COMMANDS)
    for ax, cname in zip(axes, COMMANDS):
        assert ax.get_xlabel() == "expected confidence level" and ax.get_ylabel() == "observed confidence level"
        assert ax.get_title() == plots.COMMAND_LABELS[cname]
        assert ax.get_xlim() == (0.0, 1.0) and ax.get_ylim() == (0.0, 1.0) and len(ax.get_xticks()) == 6
        diagonal = [ln for ln in ax.get_lines() if len(ln.get_xdata()) == 2
                    and np.allclose(ln.get_xdata(), [0, 1]) and np.allclose(ln.get_ydata(), [0, 1])]
        assert len(diagonal) == 1
        texts = [t.get_text() for t in ax.get_legend().get_texts()]
        assert sum("ECE" in t for t in texts) == 2
        assert any(t.startswith("M0") for t in texts) and any(t.startswith("M4") for t in texts)
        assert len(lines_labelled(ax, "M0")[0].get_xdata()) == 21
    # each model's ECE on that command, as evaluate_models computed it
    assert "M4  ECE 0.0220" in [t.get_text() for t in axes[2].get_legend().get_texts()]
    assert "D_c validation (50 frames)" in fig.get_suptitle()


def test_frame_density_figure_shows_the_frame_and_three_densities():
    fig = plots.frame_density_figure(frame_prediction(), "M0 on one frame")
    image_ax, z_ax, mu_ax, sigma_ax = fig.get_axes()
    assert image_ax.get_images() and "frame" in image_ax.get_title()
    assert len(z_ax.get_lines()) == 10 and z_ax.get_xlabel() == "z"
    for ax in (mu_ax, sigma_ax):
        assert len(ax.get_lines()) == len(COMMANDS) and ax.get_ylabel() == "density"
    assert all(np.all(np.asarray(ln.get_ydata()) >= 0) for ln in mu_ax.get_lines())
    assert fig.get_suptitle() == "M0 on one frame"


def test_subset_density_figures_put_m0_against_m4_per_subset_and_command():
    frames, labels, sigmas = evaluate.subset_figure_data(dump_of())
    assert list(frames) == list(evaluate.SUBSETS) and frames["one"]["M0"]["means"].shape == (32, 4)
    assert sigmas["none"]["M4"].shape == (12, 4) and labels["several"].shape == (4,)

    fig = plots.predictive_density_figure(frames, labels)
    axes = np.array(fig.get_axes()).reshape(3, 4)
    for r, s in enumerate(evaluate.SUBSETS):
        assert plots.SUBSET_TITLES[s] in axes[r, 0].get_ylabel()
        for c, cname in enumerate(COMMANDS):
            ax = axes[r, c]
            assert lines_labelled(ax, "M0") and lines_labelled(ax, "M4")
            assert ax.get_xlabel() == plots.COMMAND_LABELS[cname]
            label_line = lines_labelled(ax, "expert label")[0]
            assert np.isclose(label_line.get_xdata()[0], labels[s][c])
            grid, dens = lines_labelled(ax, "M0")[0].get_data()
            assert np.isclose(np.trapezoid(dens, grid), 1.0, atol=0.02)     # a density, most of its mass shown
    with_images = plots.predictive_density_figure(frames, labels, images={s: np.zeros((64, 64, 3), np.uint8)
                                                                          for s in frames})
    assert len(with_images.get_axes()) == 3 * 5 and with_images.get_axes()[0].get_images()

    fig = plots.sigma_density_figure(sigmas)
    axes = np.array(fig.get_axes()).reshape(3, 4)
    for ax in axes.ravel():
        assert {ln.get_label() for ln in ax.get_lines()} == {"M0 (12 frames)", "M4 (12 frames)"}
        assert ax.get_xlabel().startswith(r"$\hat\sigma$")
    assert axes[0, 3].get_legend() is not None


def test_kde_and_mixture_are_densities():
    grid = np.linspace(-6, 6, 2001)
    for values in (rng.normal(size=200), np.full(5, 1.0)):
        assert np.isclose(np.trapezoid(plots.kde(values, grid), grid), 1.0, atol=1e-3)
    pdf = plots.mixture_pdf(np.array([-1.0, 1.0]), np.array([0.1, 0.1]), grid)
    assert np.isclose(np.trapezoid(pdf, grid), 1.0, atol=1e-6)
    assert np.interp(0.0, grid, pdf) < 0.1 * np.interp(1.0, grid, pdf)                        # two modes
    assert not plots.kde(np.array([np.nan]), grid).any()


def test_report_writes_every_figure(tmp_path, monkeypatch):
    saved = {}

    def fake_save(fig, path, dpi=plots.DPI):          # rendering 6 PNGs takes seconds: save_png is tested below
        saved[path.name] = fig
        path.write_bytes(b"png")
        return path
    monkeypatch.setattr(plots, "save_png", fake_save)
    examples = {s: frame_prediction() for s in evaluate.SUBSETS}
    paths = evaluate.write_report(results_of(), tmp_path, None, examples, dump_of())
    figures = ("reliability.png", "m0_density_one.png", "m0_density_none.png", "m0_density_several.png",
               "predictive_density.png", "sigma_density.png")
    assert [p.name for p in paths] == ["ece.md", "ece.csv", "metrics.json", *figures]
    assert set(saved) == set(figures) and all(isinstance(f, Figure) for f in saved.values())
    assert len(saved["predictive_density.png"].get_axes()) == 3 * 5      # with the example frames
    assert "several gates visible" in saved["m0_density_several.png"].get_suptitle()
    # without predictions (no dump), the sub-set figures are left out, the rest is written
    names = [p.name for p in evaluate.write_report(results_of(), tmp_path / "plain")]
    assert "reliability.png" in names and "predictive_density.png" not in names


def test_save_png_writes_a_png_atomically(tmp_path):
    fig = plots.reliability_figure(results_of())
    path = plots.save_png(fig, tmp_path / "reliability.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in tmp_path.iterdir()] == ["reliability.png"]


def test_a_failed_save_leaves_neither_the_file_nor_a_temporary(tmp_path, monkeypatch):
    fig = plots.reliability_figure(results_of())

    def broken(*args, **kwargs):
        raise OSError("disk full")
    monkeypatch.setattr(fig, "savefig", broken)
    with pytest.raises(OSError, match="disk full"):
        plots.save_png(fig, tmp_path / "reliability.png")
    assert list(tmp_path.iterdir()) == []
    assert plots.model_color("M0") != plots.model_color("M4") and plots.model_color("unknown") == "C7"
