"""The runtime dependability framework the mission pilot runs on every commanded frame: monitors -> risk network
-> behaviour tree (the seed paper's "runtime risk assessment & management" figure, built).

``DependabilityConfig`` is the mission file's ``[dependability]`` table; ``load_framework`` finds the fitted
monitor parameters and risk network for the mission's model (``models/weights/dependability/`` by default, made
by ``python -m models dependability``); ``Dependability.tick`` is the per-frame call.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from companion.dependability.behaviours import Arbiter, FrameInputs, TreeParams
from companion.dependability.monitors import (CameraCheck, MonitorError, MonitorParams, Monitors, Readout,
                                              SystemState)
from companion.dependability.risk import Risk, RiskError, RiskModel
from companion.gating import Decision
from companion.missionfile import finite_number
from companion.pilot import END_ACTIONS

if TYPE_CHECKING:
    from models.navigation import Prediction

FAILSAFE_ACTIONS = END_ACTIONS
STOPPED = ("blind", "hover", "search")   # behaviours that stop the flight; lasting failsafe_after_s ends it
MOVING_MPS, MOVING_RAD_S = 0.3, 0.1   # a setpoint this fast moves the view: the next frame cannot be the same
RECOVERED_AFTER_S = 1.0               # flying this long without a stop ends a stop episode (no flicker resets it)
DEFAULT_DIR = Path(__file__).resolve().parents[2] / "models" / "weights" / "dependability"


class DependabilityError(ValueError):
    """The framework cannot run as configured; the message names the file or the field (``field``, if one)."""

    def __init__(self, message: str, field: str = ""):
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class DependabilityConfig:
    """The ``[dependability]`` table (every threshold is a risk = P x severity, or a probability).

    The defaults were chosen on validation tracks (seeds 300-305, levels 1 and 2, M0; README): slowing down hurt
    these imitation-trained policies there (x0.6 everywhere: 20.3 -> 12.6 gates at level 1), so cautious_risk =
    hover_risk and "cautious" never engages by default. Searching once no gate has been in view for 1 s and failing
    safe after 3 s crashed least when re-checked for the current weights there (README "What it does" has the
    table)."""
    enabled: bool = False
    params_dir: str = ""               # "": models/weights/dependability
    cautious_risk: float = 0.07
    cautious_factor: float = 0.8
    hover_risk: float = 0.07
    search_p: float = 0.6              # P(no gate in view) that, held for search_after_s, starts a search
    search_after_s: float = 1.0        # chosen on validation tracks for the shipped weights (README; 0 crashed more)
    search_yaw_rate: float = 0.5       # rad/s
    failsafe_after_s: float = 3.0      # a stop episode (hover / search, until RECOVERED_AFTER_S of flight) this
    #                                    long ends the flight with failsafe_action
    failsafe_action: str = "land"
    unresponsive_p: float = 0.5

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise DependabilityError(f"enabled must be true or false, got {self.enabled!r}", "enabled")
        for k, lo, hi in (("cautious_risk", 0.0, 1.0), ("hover_risk", 0.0, 1.0), ("search_p", 0.0, 1.0),
                          ("unresponsive_p", 0.0, 1.0), ("cautious_factor", 0.0, 1.0),
                          ("search_yaw_rate", 0.0, 1.0), ("failsafe_after_s", 0.0, 60.0)):
            v = getattr(self, k)
            if not finite_number(v) or not lo < v <= hi:
                raise DependabilityError(f"{k} must be a number in ({lo:g}, {hi:g}], got {v!r}", k)
        v = self.search_after_s
        if not finite_number(v) or not 0.0 <= v <= 10.0:
            raise DependabilityError(f"search_after_s must be a number in [0, 10], got {v!r}", "search_after_s")
        if self.hover_risk < self.cautious_risk:
            raise DependabilityError(f"hover_risk ({self.hover_risk}) must be >= cautious_risk "
                                     f"({self.cautious_risk})", "hover_risk")
        if self.failsafe_action not in FAILSAFE_ACTIONS:
            raise DependabilityError(f"failsafe_action must be one of {FAILSAFE_ACTIONS}, "
                                     f"got {self.failsafe_action!r}", "failsafe_action")

    def tree_params(self) -> TreeParams:
        return TreeParams(**{f.name: getattr(self, f.name) for f in fields(TreeParams)})


def missing_files(config: DependabilityConfig, model: str) -> str:
    """"" when ``model``'s fitted files are there, else what is missing and how to make it (one sentence)."""
    missing = [p for p in framework_files(config, model) if not p.is_file()]
    if not missing:
        return ""
    return (f"no fitted {' and '.join(p.name for p in missing)} for model {model} in {missing[0].parent} (fit it "
            f"with `{fit_command(model)}`)")


def fit_command(model: str) -> str:
    """What makes ``model``'s fitted files (experiments/dependability.py flies validation tracks and fits them)."""
    return f"python -m models dependability fit --model {model}"


def framework_files(config: DependabilityConfig, model: str) -> tuple[Path, Path]:
    """(monitor parameters, risk network) for ``model``."""
    folder = Path(config.params_dir) if config.params_dir else DEFAULT_DIR
    return folder / f"monitors_{model}.json", folder / f"risk_{model}.bifxml"


@dataclass(frozen=True)
class Tick:
    """One frame through the framework."""
    behaviour: str
    decision: Decision
    readout: Readout
    risk: Risk
    end: str | None = None          # the failsafe action when the framework ends the flight
    started: bool = False           # this frame started an intervention (fly -> anything else)


class Dependability:
    """Monitors, risk network and behaviour tree of one flight (the tree's timers and counters are per flight)."""

    def __init__(self, config: DependabilityConfig, monitors: Monitors, risk: RiskModel):
        self.config = config
        self.monitors = monitors
        self.risk = risk
        self.arbiter = Arbiter(config.tree_params())
        self._t_prev: float | None = None
        self._interval_prev: float | None = None
        self._stopped_since: float | None = None   # since when the vehicle hovers or searches
        self._behaviour = "fly"
        self._last_stop = -math.inf
        self._side = 1.0                       # tracks are flown clockwise: turn right until a gate was seen
        self._camera = CameraCheck()
        self._camera_since: float | None = None    # since when the camera has failed
        self._moving = False                       # the setpoint flown on the last sound frame moves the view
        self.interventions = 0
        self.peak_risk = 0.0
        self.frames: dict[str, int] = {}

    def tick(self, t: float, decision: Decision, prediction: Prediction | None, connected: bool = True,
             altitude_m: float | None = None, image: np.ndarray | None = None) -> Tick:
        """One frame: the pipeline's decision and prediction on it, the link, the altitude, and the image (None:
        no camera check)."""
        camera = None
        if image is not None:
            camera = self._camera(image, self._moving)
        self._camera_since = None if camera is None else (t if self._camera_since is None else self._camera_since)
        interval = None if self._t_prev is None else t - self._t_prev
        late = interval if self._interval_prev is None else min(interval, self._interval_prev)
        self._t_prev, self._interval_prev = t, interval
        readout = self.monitors.read(prediction, SystemState(late, connected, altitude_m))
        risk = self.risk.assess(readout)
        sp = np.asarray(decision.setpoint, dtype=float)
        if readout.p["no_gate"] < 0.5 and abs(sp[3]) > 0.05:
            self._side = 1.0 if sp[3] > 0 else -1.0
        name, out = self.arbiter.tick(FrameInputs(t, sp, risk.total, risk.p["unresponsive"], readout.p["no_gate"],
                                                  self._side, self._stopped_since, camera, self._camera_since))
        started = name != "fly" and self._behaviour == "fly"
        self.interventions += started
        self._behaviour = name
        if name in STOPPED:
            self._stopped_since = t if self._stopped_since is None else self._stopped_since
            self._last_stop = t
        elif self._stopped_since is not None and t - self._last_stop >= RECOVERED_AFTER_S:
            self._stopped_since = None
        self.peak_risk = max(self.peak_risk, risk.total)
        self.frames[name] = self.frames.get(name, 0) + 1
        if name == "fly":
            chosen = decision
        else:
            chosen = Decision(out.setpoint, out.verdict, (out.text,) + decision.reasons)
        if camera is None:              # kept while blind: the hover must not make a frozen camera look sound
            flown = np.asarray(chosen.setpoint, dtype=float)
            self._moving = float(np.linalg.norm(flown[:3])) >= MOVING_MPS or abs(float(flown[3])) >= MOVING_RAD_S
        return Tick(name, chosen, readout, risk, self.config.failsafe_action if out.end else None, started)


def load_framework(config: DependabilityConfig, model: str, camera_period_s: float,
                   altitude_band: tuple[float, float]) -> Dependability:
    """The framework for one flight of ``model``; a clear error when its fitted files are missing or broken."""
    missing = missing_files(config, model)
    if missing:
        raise DependabilityError(f"dependability: {missing}")
    monitors_path, risk_path = framework_files(config, model)
    try:
        params = MonitorParams.load(monitors_path)
        risk = RiskModel.load(risk_path)
    except (MonitorError, RiskError) as e:     # broken, or fitted for other monitors or another network
        raise DependabilityError(f"dependability: {e} (fit them again with `{fit_command(model)}`)") from None
    if params.model != model:
        raise DependabilityError(f"dependability: {monitors_path} was fitted for {params.model}, not {model}")
    return Dependability(config, Monitors(params, camera_period_s, altitude_band), risk)
