"""Camera faults: seeded, time-windowed changes to the rendered frame (the shifts an out-of-distribution monitor
must notice, and what fault campaigns inject).

| kind | what the frame becomes |
|---|---|
| blackout | black |
| noise_burst | strong additive Gaussian noise (std 40) |
| brightness | overexposed: pixels x 1.8 |
| contrast | washed out: pulled 70 % toward mid-grey |
| occlusion | a grey block over 40 % of the frame (a soiled or blocked lens) |
| freeze | the frame of the fault's start, repeated |

A mission lists them in its [faults] table; the bridge applies them to the frames it publishes, by sim time
from arming, and reports each start and end on the referee topic (``faults_from_mission``):

    [[faults.camera]]
    kind = "blackout"      # one of IMAGE_FAULTS
    start_s = 12.0         # sim s from arming
    duration_s = 1.5
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.missionfile import Section

IMAGE_FAULTS = ("blackout", "noise_burst", "brightness", "contrast", "occlusion", "freeze")


@dataclass(frozen=True)
class ImageFault:
    kind: str
    start_s: float          # sim time from arming
    duration_s: float
    seed: int = 0

    def __post_init__(self) -> None:
        if self.kind not in IMAGE_FAULTS:
            raise ValueError(f"image fault kind must be one of {IMAGE_FAULTS}, got {self.kind!r}")
        for k in ("start_s", "duration_s"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"image fault {k} must be a finite number >= 0, got {v!r}")

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.start_s + self.duration_s


def apply_image_fault(image: np.ndarray, kind: str, rng: np.random.Generator,
                      frozen: np.ndarray | None = None) -> np.ndarray:
    """The faulty version of one uint8 HxWx3 frame (a new array)."""
    img = np.asarray(image)
    if kind == "blackout":
        return np.zeros_like(img)
    if kind == "noise_burst":
        return np.clip(img + rng.normal(0.0, 40.0, img.shape), 0, 255).astype(np.uint8)
    if kind == "brightness":
        return np.clip(img.astype(np.float32) * 1.8, 0, 255).astype(np.uint8)
    if kind == "contrast":
        return np.clip(128.0 + (img.astype(np.float32) - 128.0) * 0.3, 0, 255).astype(np.uint8)
    if kind == "occlusion":
        out = img.copy()
        h, w = img.shape[:2]
        bh, bw = int(round(h * 0.63)), int(round(w * 0.63))         # 0.63^2 = 40 % of the frame
        y, x = int(rng.integers(0, h - bh + 1)), int(rng.integers(0, w - bw + 1))
        out[y:y + bh, x:x + bw] = 110
        return out
    if kind == "freeze":
        return (frozen if frozen is not None else img).copy()
    raise ValueError(f"image fault kind must be one of {IMAGE_FAULTS}, got {kind!r}")


class ImageFaults:
    """The frame filter of one flight: ``__call__(image, t)`` applies whichever fault is active at ``t``
    (sim s from arming). Seeded per fault, so a flight's faulty frames are the same on every run."""

    def __init__(self, faults: tuple[ImageFault, ...] | list[ImageFault]):
        self.faults = tuple(faults)
        self._rngs = [np.random.default_rng([f.seed, 11]) for f in self.faults]
        self._frozen: dict[int, np.ndarray] = {}
        self._occlusion: dict[int, np.ndarray] = {}

    def active(self, t: float) -> ImageFault | None:
        for f in self.faults:
            if f.active(t):
                return f
        return None

    def __call__(self, image: np.ndarray, t: float) -> np.ndarray:
        for i, f in enumerate(self.faults):
            if not f.active(t):
                continue
            if f.kind == "freeze":
                frozen = self._frozen.setdefault(i, np.array(image, copy=True))
                return apply_image_fault(image, "freeze", self._rngs[i], frozen)
            if f.kind == "occlusion":                # the same block for the whole fault
                if i not in self._occlusion:
                    self._occlusion[i] = apply_image_fault(np.zeros_like(image), "occlusion", self._rngs[i]) == 110
                out = np.array(image, copy=True)
                out[self._occlusion[i]] = 110
                return out
            return apply_image_fault(image, f.kind, self._rngs[i])
        return image


def faults_from_mission(sec: Section, seed: int) -> tuple[ImageFault, ...]:
    """The [faults] table: ``[[faults.camera]]`` windows, each seeded from the mission's seed and its index."""
    Section(sec.path, sec.name, sec.table, ("camera",))
    raw = sec.table.get("camera", [])
    if not isinstance(raw, list) or not all(isinstance(t, dict) for t in raw):
        raise sec.error("camera", "must be a list of tables [[faults.camera]]")
    out = []
    for i, t in enumerate(raw):
        f = Section(sec.path, sec._field(f"camera[{i}]"), t, ("kind", "start_s", "duration_s"))
        out.append(ImageFault(f.choice("kind", "", IMAGE_FAULTS), f.number("start_s", 0.0, 0.0, 1e6),
                              f.number("duration_s", 1.0, 1e-3, 1e6), seed=int(seed) * 1000 + i))
    return tuple(out)
