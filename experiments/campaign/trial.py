"""One trial of a campaign: its track, its pilot (the model's networks cached per process), flying it in
this process, and its row of trials.csv.

Level L flies ``make_track(LEVELS[L], seed)`` (level 0 is the noise-free circle); trials of one track differ by
``inprocess.perturbation(seed, level, trial)``, the same for every model so that models meet the same
conditions. Every pilot is made in ``trial_pilot``.
"""
from __future__ import annotations

import math
import os
import re
import time
from pathlib import Path

import numpy as np

from companion.config import failsafe_rules
from companion.dependability import Dependability, DependabilityConfig, load_framework
from companion.dependability.risk import CRITICAL
from experiments.campaign.config import LEVELS, UNTRAINED, CampaignConfig
from experiments.inprocess import expert_pilot, flight_rules, fly_trial, model_pilot, perturbation
from sim_bridge.faults import FaultPlan, seeded
from sim_bridge.world import make_track

CSV_FIELDS = ("model", "level", "seed", "trial", "gates_passed", "laps", "time_s", "mean_speed_mps", "lap_time_s",
              "reason", "detail", "sim_time_s", "frames", "holds", "slows", "interventions", "peak_risk", "wall_s",
              "threads", "mode", "weights", "fault", "detected_by", "detect_s", "log")
KEY_FIELDS = ("model", "level", "seed", "trial")
TRAJECTORY_DIR = "trajectories"           # in the results folder: one .npy per trial, for the top views
RISK_DIR = "risk"                         # in the results folder: one .npy per in-process trial flown with the
#                                           dependability framework on, for the risk estimator's evaluation
RISK_COLUMNS = ("t_s", "p_critical", "total_risk", "intervening")

_cache: dict = {}                         # per process: networks per weights, models per (name, weights)


def networks(weights: str) -> dict:
    """{'cmvae', 'ensemble', 'probabilistic', 'deterministic'}: loaded once per process and weights
    ("" shipped, a directory, or "untrained": seeded random networks)."""
    key = ("nets", weights)
    if key not in _cache:
        import torch

        from models import networks as nw
        from models import weights as wt
        if weights == UNTRAINED:
            torch.manual_seed(0)
            _cache[key] = {"cmvae": nw.CMVAE(decoder=None), "ensemble": nw.EnsemblePolicy(5),
                           "probabilistic": nw.ProbabilisticPolicy(), "deterministic": nw.DeterministicPolicy()}
        else:
            _cache[key] = wt.load_networks(weights or None)
    return _cache[key]


def navigation_model(name: str, weights: str, seed: int = 0):
    """M0-M4 from the campaign's weights, cached per process and reseeded for each trial."""
    from models.navigation import model_from_networks

    nets = networks(weights)
    key = (name, weights)
    if key not in _cache:
        _cache[key] = model_from_networks(name, nets, seed)
    model = _cache[key]
    model.reseed(seed)
    return model


def trial_track(level: int, seed: int):

    if level not in LEVELS:
        raise ValueError(f"level must be one of {sorted(LEVELS)}, got {level!r}")
    return make_track(LEVELS[level], seed)


def trial_pilot(cfg: CampaignConfig, model: str, level: int, seed: int, trial: int):
    """The in-process pilot of a trial: the expert, or the model behind the companion's gating and rules.
    The one place a campaign makes a pilot."""

    track = trial_track(level, seed)
    rules = flight_rules(track, cfg.flight, cfg.thresholds, cfg.limits, cfg.setpoint,
                         **failsafe_rules(cfg.failsafe, cfg.camera_feed))
    if model == "expert":
        return expert_pilot(track, rules)
    pert = perturbation(seed, level, trial, cfg.start_position_m, cfg.start_yaw_deg, cfg.image_noise_std)
    return model_pilot(navigation_model(model, cfg.weights, pert.seed), rules,
                       framework(cfg.dependability, model, cfg.flight.camera.rate_hz, cfg.limits.altitude))


def framework(config: DependabilityConfig, model: str, rate_hz: float,
              altitude_band: tuple[float, float]) -> Dependability | None:
    """A fresh dependability framework for one trial (its fitted parts loaded once per process), or None."""
    if not config.enabled:
        return None
    key = ("framework", config.params_dir, model, rate_hz, tuple(altitude_band))
    if key not in _cache:
        _cache[key] = load_framework(config, model, 1.0 / rate_hz, tuple(altitude_band))
    loaded = _cache[key]
    return Dependability(config, loaded.monitors, loaded.risk)


def trial_faults(cfg: CampaignConfig, pert_seed: int) -> FaultPlan:
    """The fault plan a trial flies (none outside a fault campaign), seeded as the SITL bridge seeds its
    mission's: from the trial's seed."""
    return seeded(cfg.fault[1], pert_seed) if cfg.fault is not None else FaultPlan()


def fly_trial_inprocess(cfg: CampaignConfig, model: str, level: int, seed: int, trial: int, on_frame=None):
    """(TrialResult, pilot) of one trial flown in this process; ``on_frame`` as ``inprocess.fly_trial``'s."""

    pert = perturbation(seed, level, trial, cfg.start_position_m, cfg.start_yaw_deg, cfg.image_noise_std)
    pilot = trial_pilot(cfg, model, level, seed, trial)
    return fly_trial(trial_track(level, seed), pilot, cfg.flight, pert, on_frame=on_frame,
                     faults=trial_faults(cfg, pert.seed)), pilot


class RiskRecorder:
    """``fly_trial``'s on_frame: one row per commanded frame the framework ticked on, columns RISK_COLUMNS
    (t in sim s from arming, P(critical), total risk, 1 while a behaviour other than "fly" runs)."""

    def __init__(self):
        self.rows: list[tuple[float, float, float, float]] = []

    def __call__(self, t: float, state, step) -> None:
        tick = getattr(step, "dependability", None)
        if tick is None:
            return
        self.rows.append((float(t), float(tick.risk.p[CRITICAL]), float(tick.risk.total),
                          0.0 if tick.behaviour == "fly" else 1.0))

    def array(self) -> np.ndarray:
        return np.asarray(self.rows, dtype=np.float32).reshape(-1, len(RISK_COLUMNS))


def detection(r, nominal_start_s: float | None = None) -> tuple[str, str]:
    """(what reacted first, seconds after the fault began) from a TrialResult's fault events and reactions
    (the companion's, the autopilot's failsafes); ("", "") without a reaction after it. Without a fault
    (a fault campaign's baseline) from ``nominal_start_s`` after arming: a reaction then is a false alarm."""
    start = next((e["stamp_s"] for e in r.fault_events if e.get("state") == "start"), None)
    if start is None and nominal_start_s is not None and len(r.trajectory):
        start = float(r.trajectory[0, 0]) + nominal_start_s       # the first frame: arming
    if start is None:
        return "", ""
    failsafes = [(t, text) for t, text in r.vehicle_events if text.startswith("failsafe")]
    after = sorted((t, text) for t, text in r.reactions + failsafes if t >= start - 1e-9)
    if not after:
        return "", ""
    t, text = after[0]
    return _reaction_name(text), f"{t - start:.3f}"


def _reaction_name(text: str) -> str:
    """"camera stale: no valid frame for 0.53 s -> hover" -> "camera stale"; numbers and details dropped."""
    head = re.split(r":| \(| for | -> ", text, maxsplit=1)[0].strip()
    return head or text


def trajectory_path(out: str | Path, model: str, level: int, seed: int, trial: int) -> Path:
    """Where a trial's trajectory is kept in a results folder."""
    return Path(out) / TRAJECTORY_DIR / f"{model}_L{int(level)}_s{int(seed)}_t{int(trial)}.npy"


def _save_npy(path: Path, a) -> Path:
    """np.save as float32, atomically (a temporary file beside it, then os.replace)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        np.save(f, np.asarray(a, dtype=np.float32))
    os.replace(tmp, path)
    return path


def risk_path(out: str | Path, model: str, level: int, seed: int, trial: int) -> Path:
    """Where a trial's per-frame risk (framework on, in-process) is kept in a results folder."""
    return Path(out) / RISK_DIR / f"{model}_L{int(level)}_s{int(seed)}_t{int(trial)}.npy"


def keep_risk(out: str | Path, model: str, level: int, seed: int, trial: int, risk) -> Path:
    """Write a trial's per-frame risk ([K, 4] float32, columns RISK_COLUMNS) atomically."""
    return _save_npy(risk_path(out, model, level, seed, trial), np.asarray(risk).reshape(-1, len(RISK_COLUMNS)))


def fly_campaign_trial(cfg: CampaignConfig, model: str, level: int, seed: int,
                       trial: int) -> tuple[dict, dict[Path, np.ndarray]]:
    """Fly one trial (in the configured mode): its trials.csv row and the arrays to keep in the results folder
    by path (its trajectory; in-process with the dependability framework on, its per-frame risk), which the
    campaign writes where it runs, whichever process or host flew the trial. SITL trials keep no risk file:
    the companion's .rrd has the framework's every frame."""
    t0 = time.perf_counter()
    files: dict[Path, np.ndarray] = {}
    if cfg.mode == "sitl":
        from experiments.campaign.sitl import fly_trial_sitl, sitl_workdir

        r = fly_trial_sitl(cfg, model, level, seed, trial, sitl_workdir(cfg, model, level, seed, trial))
        verdicts: dict = {}                       # the companion's verdicts are in its .rrd, not counted here
        fw = None
        threads = cfg.threads                     # the companion's, from the trial mission's [model] threads
    else:
        recorder = RiskRecorder()
        r, pilot = fly_trial_inprocess(cfg, model, level, seed, trial, recorder)
        verdicts = getattr(pilot, "verdicts", {})
        fw = pilot.dependability
        import torch

        threads = torch.get_num_threads()         # as set by the runner: cfg.threads
        if fw is not None:
            files[risk_path(cfg.out, model, level, seed, trial)] = recorder.array()
    files[trajectory_path(cfg.out, model, level, seed, trial)] = r.trajectory   # [K, 9], inprocess.TRAJECTORY_COLUMNS
    detected_by, detect_s = detection(r, cfg.fault_start_s) if cfg.fault is not None else ("", "")
    log = r.log if cfg.mode == "sitl" else ""
    row = {"model": model, "level": level, "seed": seed, "trial": trial, "gates_passed": r.gates_passed,
           "laps": r.laps, "time_s": f"{r.time_s:.3f}", "mean_speed_mps": f"{r.mean_speed_mps:.3f}",
           "lap_time_s": "" if math.isnan(r.lap_time_s) else f"{r.lap_time_s:.3f}", "reason": r.reason,
           "detail": r.detail, "sim_time_s": f"{r.sim_time_s:.3f}", "frames": r.frames,
           "holds": verdicts.get("hold", ""), "slows": verdicts.get("slow", ""),
           "interventions": "" if fw is None else fw.interventions,
           "peak_risk": "" if fw is None else f"{fw.peak_risk:.4f}",
           "wall_s": f"{time.perf_counter() - t0:.2f}", "threads": threads, "mode": cfg.mode,
           "weights": cfg.weights or "shipped", "fault": cfg.fault[0] if cfg.fault is not None else "",
           "detected_by": detected_by, "detect_s": detect_s, "log": log}
    return row, files


def keep_files(files: dict[Path, np.ndarray]) -> None:
    """Write a trial's arrays (``fly_campaign_trial``'s) atomically."""
    for path, a in files.items():
        _save_npy(path, a)


def run_trial(cfg: CampaignConfig, model: str, level: int, seed: int, trial: int) -> dict:
    """Fly one trial, keep its arrays in cfg.out (``fly_campaign_trial``) and return its trials.csv row."""
    row, files = fly_campaign_trial(cfg, model, level, seed, trial)
    keep_files(files)
    return row
