"""Monitoring functions: each frame's arrays turned into the probability that a property is violated.

Every monitor is a function of its frame (the system monitor's frame interval, the shorter of the last two, is
kept by ``Dependability``). Its output is soft evidence for the risk network (risk.py): p in [0, 1],
the probability that its property is violated on this frame, and a verdict (p >= 0.5). The parameters are fitted
on data by ``experiments/dependability.py`` (in-process flights on validation tracks only) and saved with a card
beside the weights (``MonitorParams``); nothing here is tuned by hand except the system monitor's rules, which
come from the mission (camera rate, altitude band).

| monitor | property violated | score |
|---|---|---|
| ood | the frame is in the training distribution | Mahalanobis d^2 of the latent mean to the fitted latents |
| latent | the perception's latent spread is as in training | MC-dropout latent entropy (LaREx: sum of 0.5 log var per dim), distance from its nominal median (a blacked-out frame gives a too-sure latent) |
| no_gate | a gate is in view | gate-context classifier on the latent mean and epistemic std |
| several_gates | at most one gate is in view | the same classifier |
| aleatoric | the policy is sure of the command | max over commands of the calibrated aleatoric std |
| epistemic | the ensemble agrees | max over commands of the calibrated epistemic std |
| mutual_info | the ensemble agrees | 0.5 sum log(total / aleatoric variance), the Gaussian MI bound |
| multimodal | the mixture is unimodal (its mean is a command one member would give) | max over commands of the mixture's bimodality coefficient |
| system | frames arrive, the link is up, the altitude is in its band | rules on the frame interval, link, altitude |

A scalar score s becomes p = sigmoid((s - centre) / width), with centre a percentile of s on nominal frames
(no image shift, no crash or miss within the next second; the fit's ``centre_quantile``) and width from the spread
of its upper tail. Apart from these, ``CameraCheck`` checks the image itself (black; frozen or partly stuck while
moving): rules with a yes/no answer, which the behaviour tree acts on directly ("blind") rather than through the
network.
"""
from __future__ import annotations

import functools
import json
import math
import os
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from companion import wire
from companion.gating import Limits
from models.catalog import COMMANDS, LATENT_DIM

if TYPE_CHECKING:
    from models.navigation import Prediction

MONITORS = ("ood", "latent", "no_gate", "several_gates", "aleatoric", "epistemic", "mutual_info", "multimodal",
            "system")
CALIBRATED = ("ood", "latent", "aleatoric", "epistemic", "mutual_info", "multimodal")   # sigmoid of a score
VIEWS = ("none", "one", "several")           # the gate-context classes (the paper's validation sub-sets)
N_COMMANDS = len(COMMANDS)
_VAR_FLOOR = 1e-8

# The raw per-frame features: what data collection stores and the monitors read (one flat float vector).
FEATURES = (tuple(f"latent_mean_{i}" for i in range(LATENT_DIM)) + ("latent_entropy",)
            + tuple(f"aleatoric_std_{i}" for i in range(N_COMMANDS))
            + tuple(f"epistemic_std_{i}" for i in range(N_COMMANDS))
            + tuple(f"multimodal_{i}" for i in range(N_COMMANDS)) + ("mutual_info",))


def _columns(prefix: str, n: int) -> slice:
    """Where FEATURES keeps prefix_0 .. prefix_{n-1}: found by name, so a feature added anywhere moves nothing."""
    start = FEATURES.index(f"{prefix}_0")
    return slice(start, start + n)


_LATENT = _columns("latent_mean", LATENT_DIM)
_ENTROPY = FEATURES.index("latent_entropy")
_ALEATORIC = _columns("aleatoric_std", N_COMMANDS)
_EPISTEMIC = _columns("epistemic_std", N_COMMANDS)
_MULTIMODAL = _columns("multimodal", N_COMMANDS)
_MI = FEATURES.index("mutual_info")


class MonitorError(ValueError):
    """Monitor parameters that cannot be used; the message names the file and the field."""


def multimodality(means: np.ndarray, variances: np.ndarray, mean: np.ndarray | None = None) -> np.ndarray:
    """Per command, Sarle's bimodality coefficient (skewness^2 + 1) / kurtosis of the equal-weight mixture, from
    its exact moments: 1/3 for a Gaussian, 5/9 for a uniform, towards 1 for two separated modes (the paper's RQ3:
    with several gates in view the mixture's mean steers between them). ``mean``: the mixture mean, if known."""
    k = 1.0 / len(means)                 # sums, not np.mean: its overhead dominates at these sizes
    d = means - (means.sum(axis=0) * k if mean is None else mean)
    d2 = d * d
    m2 = np.maximum((variances + d2).sum(axis=0) * k, _VAR_FLOOR)
    m3 = (d * (3.0 * variances + d2)).sum(axis=0) * k
    m4 = (variances * (3.0 * variances + 6.0 * d2) + d2 * d2).sum(axis=0) * k
    return (m3 * m3 / (m2 * m2 * m2) + 1.0) / (m4 / (m2 * m2))


def frame_features(prediction: Prediction) -> np.ndarray:
    """The raw features (``FEATURES``) of one models ``Prediction``; float64, finite for a finite prediction."""
    z, means = prediction.latent, prediction.means
    if z.ndim != 2 or z.shape[1] != LATENT_DIM or means.ndim != 2 or means.shape[1] != N_COMMANDS:
        raise ValueError(f"prediction has latent {z.shape} and means {means.shape}, expected [M, {LATENT_DIM}] "
                         f"and [K, {N_COMMANDS}]")
    out = np.empty(len(FEATURES))
    zm = z.sum(axis=0, dtype=np.float64) / z.shape[0]
    out[_LATENT] = zm
    if z.shape[0] > 1:
        dz = z - zm
        out[_ENTROPY] = 0.5 * np.log((dz * dz).sum(axis=0) / z.shape[0] + 1e-6).sum()
    else:
        out[_ENTROPY] = LATENT_DIM * 0.5 * math.log(1e-6)
    ale = np.maximum(prediction.aleatoric, _VAR_FLOOR)
    out[_ALEATORIC] = np.sqrt(ale)
    out[_EPISTEMIC] = np.sqrt(np.maximum(prediction.epistemic, 0.0))
    out[_MULTIMODAL] = multimodality(means, np.maximum(prediction.variances, 0.0), prediction.mean)
    out[_MI] = max(float(0.5 * np.log(np.maximum(prediction.variance, _VAR_FLOOR) / ale).sum()), 0.0)
    return out


BLACK_MEAN = 8.0        # mean pixel value (0-255) below which a frame is black: no light reaches the sensor
STUCK_FRACTION = 0.25   # of the frame's pixels: a part this large that stopped changing at once is stuck
STUCK_KEPT = 0.5        # of that part still unchanged: it stays stuck


class CameraCheck:
    """How the camera failed, checked on each frame itself before any network, so a failed frame never reads as a
    view: "black" (no light reaches the sensor); "frozen" (exactly the previous frame while the vehicle moves: a
    hung driver repeats its buffer, a working sensor's noise and a moving view never do); "stuck": a part of the
    frame (at least STUCK_FRACTION of its pixels) that changed from one frame to the next and then, while the view
    moves, stopped changing all at once, for as long as it stays so (STUCK_KEPT): an occluder on the lens moves
    with the camera, a half-updated frame buffer repeats its old part. A part that never changed (a flat sky on a
    noise-free render) never counts, nor does a view that stands still while the vehicle hovers."""

    def __init__(self):
        self._previous: np.ndarray | None = None
        self._changed: np.ndarray | None = None     # [H, W]: pixels that differ between the last two frames
        self._stuck: np.ndarray | None = None       # [H, W]: the part that stopped, while it stays stopped

    def __call__(self, image: np.ndarray, moving: bool) -> str | None:
        """The fault on this uint8 frame, None if none; ``moving``: the setpoint flown moves the view."""
        changed = None
        if self._previous is not None and self._previous.shape == image.shape:
            diff = image ^ self._previous
            if diff.ndim == 3:          # a pixel changed if a channel did (the planes OR-ed: 5x .any(axis=-1))
                diff = functools.reduce(np.bitwise_or, [diff[..., c] for c in range(diff.shape[-1])])
            changed = diff != 0
        fault = None
        if float(image.mean()) < BLACK_MEAN:
            fault = "black"
        elif changed is not None and self._stuck is not None:
            kept = 1.0 - np.count_nonzero(self._stuck & changed) / np.count_nonzero(self._stuck)
            fault = "stuck" if kept >= STUCK_KEPT else None
        elif changed is not None and moving:
            if not changed.any():
                fault = "frozen"
            elif self._changed is not None:
                stopped = self._changed & ~changed
                if np.count_nonzero(stopped) >= STUCK_FRACTION * stopped.size:
                    self._stuck, fault = stopped, "stuck"
        if fault != "stuck":
            self._stuck = None
        self._changed = changed
        self._previous = image.copy()                  # a copy: the caller may reuse its buffer
        return fault


@dataclass(frozen=True)
class SystemState:
    """What the system monitor reads, from the pilot's own clock and telemetry."""
    frame_interval_s: float | None      # the shorter of the last two frame intervals (sim s); None for the first
    #                                     frame. One late frame is a stream that came back (the pilot's own
    #                                     no-frame rules held the vehicle through the gap); late twice running,
    #                                     a stream that stays slow.
    connected: bool = True              # the MAVLink link is up
    altitude_m: float | None = None     # above home, None when unknown


@dataclass(frozen=True)
class Calibration:
    centre: float
    width: float

    def p(self, score: np.ndarray) -> np.ndarray:
        x = np.clip((np.asarray(score, dtype=float) - self.centre) / self.width, -50.0, 50.0)
        return 1.0 / (1.0 + np.exp(-x))

    def p_scalar(self, score: float) -> float:
        """``p`` for one float (the per-frame path: no array round trip)."""
        x = min(max((score - self.centre) / self.width, -50.0), 50.0)
        return 1.0 / (1.0 + math.exp(-x))


@dataclass(frozen=True)
class MonitorParams:
    """Everything the monitors were fitted to; saved as JSON with a card (``save`` / ``load``)."""
    model: str                                   # the navigation model whose predictions were fitted
    latent_mean: tuple[float, ...]               # [10] mean of nominal latent means
    latent_precision: tuple[tuple[float, ...], ...]   # [10, 10] inverse covariance
    latent_entropy_median: float                 # of nominal frames
    command_scale: tuple[float, ...]             # [4] per-command std scale (nominal median) for the max scores
    calibration: dict[str, Calibration]          # per CALIBRATED monitor
    view_mean: tuple[float, ...]                 # standardisation of the gate-context inputs
    view_std: tuple[float, ...]
    view_weights: tuple[tuple[float, ...], ...]  # [inputs + 1, 3] softmax regression (last row: bias)
    card: dict = field(default_factory=dict)     # data, seeds, metrics (written by the fitting script)

    def __post_init__(self) -> None:
        shapes = {"latent_mean": (LATENT_DIM,), "latent_precision": (LATENT_DIM, LATENT_DIM),
                  "command_scale": (N_COMMANDS,), "view_mean": (VIEW_INPUTS,), "view_std": (VIEW_INPUTS,),
                  "view_weights": (VIEW_INPUTS + 1, len(VIEWS))}
        for k, shape in shapes.items():
            a = np.asarray(getattr(self, k), dtype=float)
            if a.shape != shape or not np.all(np.isfinite(a)):
                raise MonitorError(f"monitor parameter {k} must be {shape} finite numbers, got shape {a.shape}")
        if not math.isfinite(self.latent_entropy_median):
            raise MonitorError(f"monitor parameter latent_entropy_median must be finite, got {self.latent_entropy_median!r}")
        if np.any(np.asarray(self.command_scale) <= 0) or np.any(np.asarray(self.view_std) <= 0):
            raise MonitorError("monitor parameters command_scale and view_std must be > 0")
        missing = set(CALIBRATED) - set(self.calibration)
        if missing:
            raise MonitorError(f"monitor calibration lacks {sorted(missing)}")
        for k, c in self.calibration.items():
            if not (math.isfinite(c.centre) and math.isfinite(c.width) and c.width > 0):
                raise MonitorError(f"monitor calibration {k} must have a finite centre and width > 0, got {c}")

    def to_json(self) -> dict:
        d = asdict(self)
        d["calibration"] = {k: asdict(c) for k, c in self.calibration.items()}
        return d

    @classmethod
    def from_json(cls, d: dict, source: str = "monitor parameters") -> "MonitorParams":
        try:
            cal = {k: Calibration(float(v["centre"]), float(v["width"])) for k, v in d["calibration"].items()}
            return cls(model=str(d["model"]), latent_mean=tuple(d["latent_mean"]),
                       latent_precision=tuple(tuple(r) for r in d["latent_precision"]),
                       latent_entropy_median=float(d["latent_entropy_median"]),
                       command_scale=tuple(d["command_scale"]), calibration=cal, view_mean=tuple(d["view_mean"]),
                       view_std=tuple(d["view_std"]), view_weights=tuple(tuple(r) for r in d["view_weights"]),
                       card=dict(d.get("card", {})))
        except MonitorError as e:
            raise MonitorError(f"{source}: {e}") from None
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise MonitorError(f"{source}: missing or malformed field ({type(e).__name__}: {e})") from None

    def save(self, path: str | Path) -> None:
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.to_json(), indent=1, sort_keys=True) + "\n", encoding="utf-8")
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | Path) -> "MonitorParams":
        path = Path(path)
        try:
            d = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise MonitorError(f"{path}: cannot read monitor parameters: {e}") from None
        if not isinstance(d, dict):
            raise MonitorError(f"{path}: monitor parameters must be a JSON object")
        return cls.from_json(d, str(path))


VIEW_INPUTS = LATENT_DIM + N_COMMANDS        # the gate-context classifier reads latent mean + epistemic std


def view_inputs(features: np.ndarray) -> np.ndarray:
    """[..., VIEW_INPUTS] from [..., FEATURES]."""
    f = np.asarray(features, dtype=float)
    return np.concatenate([f[..., _LATENT], f[..., _EPISTEMIC]], axis=-1)


def softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - np.max(x, axis=-1, keepdims=True))
    return e / np.sum(e, axis=-1, keepdims=True)


@dataclass(frozen=True)
class Readout:
    """One frame's monitors: p (violation probability) per MONITORS name, and the raw scores behind them."""
    p: dict[str, float]
    scores: dict[str, float]

    @property
    def violated(self) -> tuple[str, ...]:
        return tuple(k for k in MONITORS if self.p[k] >= 0.5)


class Monitors:
    """The fitted monitors; ``scores`` and ``probabilities`` also work on [N, FEATURES] arrays (fitting,
    evaluation), ``read`` is the per-frame call."""

    def __init__(self, params: MonitorParams, camera_period_s: float = 1.0 / wire.CAMERA_RATE_HZ,
                 altitude_band: tuple[float, float] = Limits.altitude):
        self.params = params
        self.camera_period_s = float(camera_period_s)
        self.altitude_band = altitude_band
        p = params
        self._mu = np.asarray(p.latent_mean)
        self._prec = np.asarray(p.latent_precision)
        self._scale = np.asarray(p.command_scale)
        self._vm, self._vs = np.asarray(p.view_mean), np.asarray(p.view_std)
        self._vw = np.asarray(p.view_weights)

    def scores(self, features: np.ndarray) -> dict[str, np.ndarray]:
        f = np.asarray(features, dtype=float)
        d = f[..., _LATENT] - self._mu
        return {"ood": np.sum((d @ self._prec) * d, axis=-1),
                "latent": np.abs(f[..., _ENTROPY] - self.params.latent_entropy_median),
                "aleatoric": np.max(f[..., _ALEATORIC] / self._scale, axis=-1),
                "epistemic": np.max(f[..., _EPISTEMIC] / self._scale, axis=-1),
                "mutual_info": f[..., _MI],
                "multimodal": np.max(f[..., _MULTIMODAL], axis=-1)}

    def view_probabilities(self, features: np.ndarray) -> np.ndarray:
        """[..., 3] P(none, one, several gates in view)."""
        x = (view_inputs(features) - self._vm) / self._vs
        return softmax(x @ self._vw[:-1] + self._vw[-1])

    def probabilities(self, features: np.ndarray) -> dict[str, np.ndarray]:
        """Every monitor but "system" (which needs the system state)."""
        s = self.scores(features)
        out = {k: self.params.calibration[k].p(s[k]) for k in CALIBRATED}
        view = self.view_probabilities(features)
        out["no_gate"], out["several_gates"] = view[..., 0], view[..., 2]
        return out

    def system_p(self, system: SystemState) -> tuple[float, float]:
        """(p, score): 1 with the link down; frames late by more than 2.5 periods; 0.9 with the altitude out of its
        band (weak evidence: alone it leaves P(unresponsive) at 0.079, since the gating keeps the band itself, no
        descent below it and no climb above; docs/hazard_analysis.md)."""
        if not system.connected:
            return 1.0, math.inf
        late = 0.0 if system.frame_interval_s is None else system.frame_interval_s / self.camera_period_s
        p = float(Calibration(2.5, 0.25).p(late))
        alt = system.altitude_m
        lo, hi = self.altitude_band
        if alt is not None and not lo <= alt <= hi:
            p = max(p, 0.9)
        return p, late

    def read(self, prediction: Prediction | None, system: SystemState) -> Readout:
        """One frame. A prediction that cannot be read (None, wrong shapes, NaN) violates every calibrated monitor."""
        try:
            f = frame_features(prediction)
            if not np.all(np.isfinite(f)):
                raise ValueError("non-finite prediction")
        except (ValueError, TypeError, AttributeError):
            f = None
        ps, score = self.system_p(system)
        if f is None:        # violated, and the gate context unknown: a dead pipeline hovers, it does not search
            p = {k: 1.0 for k in CALIBRATED} | {"no_gate": 0.5, "several_gates": 0.5}
            s = {k: math.nan for k in CALIBRATED}
        else:
            s = {k: float(v) for k, v in self.scores(f).items()}
            cal = self.params.calibration
            p = {k: cal[k].p_scalar(s[k]) for k in CALIBRATED}
            view = self.view_probabilities(f)
            p["no_gate"], p["several_gates"] = float(view[0]), float(view[2])
        p["system"], s["system"] = ps, score
        return Readout({k: p[k] for k in MONITORS}, s)


# -- fitting (run by experiments/dependability.py on validation flights) ---------------------------------------

def fit_calibration(nominal_scores: np.ndarray, quantile: float = 0.95) -> Calibration:
    """Centre at the ``quantile`` of nominal frames (p = 0.5 there); width so that the 99.5th percentile reads
    p = 0.8."""
    s = np.asarray(nominal_scores, dtype=float)
    s = s[np.isfinite(s)]
    if s.size < 20:
        raise ValueError(f"need at least 20 nominal scores to calibrate a monitor, got {s.size}")
    if not 0.5 <= quantile < 0.995:
        raise ValueError(f"centre quantile must be in [0.5, 0.995), got {quantile!r}")
    qc, qt, q50 = np.quantile(s, [quantile, 0.995, 0.5])
    width = max((qt - qc) / math.log(4.0), 1e-3 * max(abs(q50), 1e-3), 1e-6)
    return Calibration(float(qc), float(width))


def fit_view_classifier(inputs: np.ndarray, views: np.ndarray, l2: float = 1e-3, steps: int = 500,
                        lr: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Softmax regression of the gate context (0 none, 1 one, 2 several) with class-balanced weights:
    (mean, std, weights [inputs + 1, 3]); full-batch gradient descent, deterministic."""
    x = np.asarray(inputs, dtype=float)
    y = np.asarray(views, dtype=int)
    mean, std = x.mean(axis=0), np.maximum(x.std(axis=0), 1e-6)
    xs = np.hstack([(x - mean) / std, np.ones((len(x), 1))])
    onehot = np.eye(len(VIEWS))[y]
    counts = np.maximum(onehot.sum(axis=0), 1.0)
    w_row = (len(y) / (len(VIEWS) * counts))[y][:, None]
    w = np.zeros((xs.shape[1], len(VIEWS)))
    for _ in range(steps):
        g = xs.T @ ((softmax(xs @ w) - onehot) * w_row) / len(y) + l2 * w
        w -= lr * g
    return mean, std, w


def fit_monitors(features: np.ndarray, nominal: np.ndarray, views: np.ndarray, model: str,
                 card: dict | None = None, centre_quantile: float = 0.95) -> MonitorParams:
    """Fit every monitor on [N, FEATURES] frames; ``nominal`` marks frames with no image shift and no crash or miss
    within the next second, ``views`` the number of gates in view (0, 1, 2+) from the simulator's ground truth."""
    f = np.asarray(features, dtype=float)
    nominal = np.asarray(nominal, dtype=bool)
    if f.ndim != 2 or f.shape[1] != len(FEATURES) or len(f) != len(nominal) or len(f) != len(views):
        raise ValueError(f"features must be [N, {len(FEATURES)}] with N labels, got {f.shape}")
    nom = f[nominal]
    z = nom[:, _LATENT]
    mu = z.mean(axis=0)
    cov = np.cov(z, rowvar=False) + 1e-6 * np.eye(LATENT_DIM)
    scale = np.maximum(np.median(np.hstack([nom[:, _ALEATORIC], nom[:, _EPISTEMIC]]).reshape(len(nom), 2, -1),
                                 axis=(0, 1)), 1e-4)
    vm, vs, vw = fit_view_classifier(view_inputs(f), np.minimum(np.asarray(views, dtype=int), 2))
    partial = MonitorParams(model, tuple(mu), tuple(map(tuple, np.linalg.inv(cov))),
                            float(np.median(nom[:, _ENTROPY])), tuple(scale),
                            {k: Calibration(0.0, 1.0) for k in CALIBRATED}, tuple(vm), tuple(vs),
                            tuple(map(tuple, vw)))
    scores = Monitors(partial).scores(nom)
    cal = {k: fit_calibration(scores[k], centre_quantile) for k in CALIBRATED}
    return replace(partial, calibration=cal, card=dict(card or {}, centre_quantile=centre_quantile))
