"""Simple evaluation figures drawn with OpenCV (matplotlib is not a dependency)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from models.calibration import COMMANDS

COLORS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189)]  # RGB


def _panel(w: int, h: int, title: str) -> np.ndarray:
    img = np.full((h, w, 3), 255, np.uint8)
    cv2.putText(img, title, (6, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def _save(img_rgb: np.ndarray, path: Path) -> Path:
    cv2.imwrite(str(path), cv2.cvtColor(img_rgb, cv2.COLOR_RGB2BGR))
    return path


def reliability_png(results: dict, path: Path, size: int = 220) -> Path:
    """Observed vs expected confidence per command on D_c validation, one curve per model."""
    m = 24
    panels = []
    for c, cname in enumerate(COMMANDS):
        img = _panel(size, size, f"reliability {cname}")
        x0, y0, s = m, size - m, size - 2 * m
        cv2.rectangle(img, (x0, y0 - s), (x0 + s, y0), (0, 0, 0), 1)
        cv2.line(img, (x0, y0), (x0 + s, y0 - s), (150, 150, 150), 1, cv2.LINE_AA)
        for k, (name, res) in enumerate(results.items()):
            obs = np.asarray(res["val"]["reliability"])[:, c]
            p = np.linspace(0, 1, len(obs))
            pts = np.stack([x0 + p * s, y0 - obs * s], 1).astype(np.int32)
            cv2.polylines(img, [pts], False, COLORS[k % len(COLORS)], 1, cv2.LINE_AA)
            cv2.putText(img, name, (x0 + 4, y0 - s + 14 + 12 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                        COLORS[k % len(COLORS)], 1, cv2.LINE_AA)
        panels.append(img)
    return _save(np.hstack(panels), path)


def _hist(values: np.ndarray, title: str, w: int = 160, h: int = 110, bins: int = 24) -> np.ndarray:
    img = _panel(w, h, title)
    v = np.asarray(values, dtype=np.float64).ravel()
    lo, hi = float(v.min()), float(v.max())
    if hi - lo < 1e-9:
        lo, hi = lo - 0.5, hi + 0.5
    counts, _ = np.histogram(v, bins=bins, range=(lo, hi))
    x0, y0, bw, top = 8, h - 18, (w - 16) / bins, h - 40
    for i, cnt in enumerate(counts):
        bh = int(round(top * cnt / max(counts.max(), 1)))
        cv2.rectangle(img, (int(x0 + i * bw), y0 - bh), (int(x0 + (i + 1) * bw) - 1, y0), COLORS[0], -1)
    cv2.putText(img, f"{lo:.2f}", (2, h - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"{hi:.2f}", (w - 40, h - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def density_png(pred: dict, path: Path, title: str) -> Path:
    """RQ3 figure for one frame: latent sample densities (10), component mean (4) and sigma (4) densities."""
    rows = [[_hist(pred["latent"][:, d], f"z{d}") for d in range(pred["latent"].shape[1])]]
    rows.append([_hist(pred["means"][:, c], f"mu {n}") for c, n in enumerate(COMMANDS)])
    rows.append([_hist(np.sqrt(pred["variances"][:, c]), f"sigma {n}") for c, n in enumerate(COMMANDS)])
    width = max(len(r) for r in rows) * 160
    out = [np.hstack(r + [np.full((110, width - 160 * len(r), 3), 255, np.uint8)] if len(r) * 160 < width else r)
           for r in rows]
    head = _panel(width, 24, title)
    if "image" in pred:
        im = cv2.resize(pred["image"], (48, 48), interpolation=cv2.INTER_NEAREST)
        canvas = np.full((48, width, 3), 255, np.uint8)
        canvas[:, :48] = im
        out.insert(0, canvas)
    return _save(np.vstack([head, *out]), path)
