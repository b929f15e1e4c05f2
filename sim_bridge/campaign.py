"""`sim-bridge campaign`: fly every (model, noise level, seed, trial) of a campaign and write a results folder.

The default config (missions/campaign.toml) is the paper's protocol: M0-M4, levels 1 and 2, 6 seeds, 3 trials
per track, at most 32 gates, a trial ends at the first miss or crash. Level L flies ``make_track("levelL",
seed)`` (level 0 is the noise-free circle); trials of one track differ by ``inprocess.perturbation(seed,
level, trial)``, the same for every model so that models meet the same conditions.

Trials run on a process pool (one per core by default), each appended to ``trials.csv`` as it finishes, so
an interrupted campaign resumes by skipping the rows already there. ``campaign.json`` records the settings
that change results; resuming into a folder written with other settings is refused. At the end the folder
gets ``results.md`` (the paper's table: ECE from a ``models evaluate`` CSV, gates passed per level as mean and
std over trials, mean speed, lap time) and ``gates.png``.

Modes (``[campaign] mode`` or ``--mode``): "inprocess" (``sim_bridge.inprocess``: world, autopilot and
pipeline in one process, no Zenoh or MAVLink) and "sitl" (``fly_trial_sitl``: ``sim-bridge run`` and
``companion run`` as processes in lockstep on free ports, the mission of each trial is ``trial_mission``: same
track, start pose, image noise, parameters). Both fly the same trial alike (tests/test_campaign_sitl.py):
the in-process flight arms on its first frame, as the companion does. SITL cannot fly the "expert"
(no companion reads ground truth) and keeps each trial's mission, logs and .rrd under out/sitl/.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import multiprocessing as mp
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Iterable

import numpy as np

from companion.missionfile import MissionError, Section, load_toml, write_toml

if TYPE_CHECKING:
    from companion.gating import Limits, Thresholds
    from sim_bridge.inprocess import FlightConfig

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "missions" / "campaign.toml"
PILOTS = ("M0", "M1", "M2", "M3", "M4", "expert")
LEVELS = {0: "circle", 1: "level1", 2: "level2"}
MODES = ("inprocess", "sitl")
UNTRAINED = "untrained"
TABLES = ("campaign", "flight", "perturbation", "model", "gating", "limits", "failsafe", "params", "camera",
          "home", "link", "camera_feed", "logging", "lockstep")
TOP_LEVEL = ("name", "vehicle", "seed")
CSV_FIELDS = ("model", "level", "seed", "trial", "gates_passed", "laps", "time_s", "mean_speed_mps", "lap_time_s",
              "reason", "detail", "sim_time_s", "frames", "holds", "slows", "wall_s", "mode", "weights")
KEY_FIELDS = ("model", "level", "seed", "trial")


@dataclass(frozen=True)
class CampaignConfig:
    path: str
    models: tuple[str, ...] = ("M0", "M1", "M2", "M3", "M4")
    levels: tuple[int, ...] = (1, 2)
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4, 5)
    trials: int = 3
    mode: str = "inprocess"
    workers: int = 0                      # 0: one per core
    weights: str = ""                     # "": shipped weights; a directory; "untrained" (seeded random)
    ece: str = ""                         # a `models evaluate` ece.csv; "": data/eval/ece.csv if present
    out: str = "runs/campaign"
    flight: "FlightConfig | None" = None
    start_position_m: float = 0.3
    start_yaw_deg: float = 5.0
    image_noise_std: float = 4.0
    setpoint: str = "mean"
    thresholds: "Thresholds | None" = None
    limits: "Limits | None" = None
    uncertain_for_s: float | None = 3.0   # companion failsafe.uncertain; None when it is "hold"

    def fingerprint(self) -> dict:
        """The settings that change a trial's result (not which trials run, nor where or how fast)."""
        f = self.flight
        return {"mode": self.mode, "weights": self.weights or "shipped", "weights_sha256": weights_digest(self.weights),
                "flight": {"physics_hz": f.physics_hz, "camera": asdict(f.camera),
                           "takeoff_altitude_m": f.takeoff_altitude_m, "offboard_after_s": f.offboard_after_s,
                           "max_gates": f.max_gates, "time_limit_s": f.time_limit_s, "params": dict(f.params),
                           "clocks_from_first_frame": True,        # in-process arms on frame 0, as in SITL
                           "home": asdict(f.home)},
                "perturbation": {"start_position_m": self.start_position_m, "start_yaw_deg": self.start_yaw_deg,
                                 "image_noise_std": self.image_noise_std},
                "pipeline": {"setpoint": self.setpoint, "thresholds": asdict(self.thresholds),
                             "limits": asdict(self.limits), "uncertain_for_s": self.uncertain_for_s}}


def _int_list(sec: Section, key: str, default: Iterable[int], lo: int, hi: int) -> tuple[int, ...]:
    v = sec.table.get(key, list(default))
    if not isinstance(v, list) or not v or not all(
            isinstance(x, int) and not isinstance(x, bool) and lo <= x <= hi for x in v):
        raise sec.error(key, f"must be a non-empty list of integers in [{lo}, {hi}], got {v!r}")
    if len(set(v)) != len(v):
        raise sec.error(key, f"has duplicates: {v!r}")
    return tuple(v)


def check_models(models: Iterable[str], where: str = "models") -> tuple[str, ...]:
    models = tuple(models)
    bad = [m for m in models if m not in PILOTS]
    if not models or bad:
        raise ValueError(f"{where}: unknown pilot {bad[0] if bad else '(none given)'!r}; known: {', '.join(PILOTS)}")
    if len(set(models)) != len(models):
        raise ValueError(f"{where}: duplicates in {list(models)}")
    return models


def load_campaign(path: str | Path | None = None) -> CampaignConfig:
    """Read and validate a campaign file (missions/campaign.toml by default); errors name file and field.

    Its [model] setpoint, [gating], [limits], [failsafe], [params], [camera] and [home] tables are the mission
    file's own (read by the companion's and the bridge's readers), so a trial's SITL mission is made from them.
    """
    from companion.config import load_config as load_companion
    from sim_bridge.camera import camera_from_mission
    from sim_bridge.inprocess import FlightConfig
    from sim_bridge.mission import home_from_mission, params_from_mission

    path = Path(path) if path else DEFAULT_CONFIG
    doc = load_toml(path)
    for key, value in doc.items():
        if isinstance(value, dict) and key not in TABLES:
            raise MissionError(path, key, f"unknown table; allowed: {', '.join(TABLES)}")
        if not isinstance(value, dict) and key not in TOP_LEVEL:
            raise MissionError(path, key, f"unknown top-level field; allowed: {', '.join(TOP_LEVEL)}")
    top = Section(path, "", doc)
    c = top.sub("campaign", ("models", "levels", "seeds", "trials", "mode", "workers", "weights", "ece", "out"))
    models = c.table.get("models", list(CampaignConfig.models))
    if not isinstance(models, list):
        raise c.error("models", f"must be a list of names from {', '.join(PILOTS)}, got {models!r}")
    try:
        models = check_models(models)
    except ValueError as e:
        raise c.error("models", str(e).split(": ", 1)[1]) from None
    levels = _int_list(c, "levels", CampaignConfig.levels, 0, 2)
    seeds = _int_list(c, "seeds", CampaignConfig.seeds, 0, 2**31 - 1)
    trials = c.integer("trials", 3, 1, 1000)
    mode = c.choice("mode", "inprocess", MODES)
    workers = c.integer("workers", 0, 0, 256)
    weights = c.string("weights", "")
    if weights and weights != UNTRAINED:
        wp = Path(weights)
        wp = wp if wp.is_absolute() else (path.parent / wp).resolve()
        if not wp.is_dir():
            raise c.error("weights", f"directory {str(wp)!r} does not exist; give a weights directory, "
                                     f"\"{UNTRAINED}\" or \"\" for the shipped weights")
        weights = str(wp)
    ece = c.string("ece", "")
    out = c.string("out", CampaignConfig.out)

    comp = load_companion(path, TABLES)                      # [model] [gating] [limits] [failsafe], validated
    f = top.sub("flight", ("takeoff_altitude_m", "offboard_after_s", "physics_hz", "time_limit_s"))
    takeoff = f.number("takeoff_altitude_m", 0.0, 0.0, 100.0)
    if 0.0 < takeoff < 0.5:
        raise f.error("takeoff_altitude_m", f"must be 0 (the first gate's height) or in [0.5, 100] m, got {takeoff}")
    offboard_after = f.number("offboard_after_s", 6.0, 1.0, 60.0)
    time_limit = f.number("time_limit_s", offboard_after + comp.limits.max_duration_s, offboard_after + 1.0, 86400.0)
    params = params_from_mission(top.sub("params"))
    camera = camera_from_mission(top.sub("camera"))
    if camera.randomization is not None:
        raise MissionError(path, "camera.randomization", "is not used by a campaign: its image noise is "
                                                         "[perturbation] image_noise_std")
    home = home_from_mission(top.sub("home"))
    flight = FlightConfig(f.number("physics_hz", 250.0, 250.0, 2000.0), camera, takeoff or None,
                          offboard_after, comp.limits.max_gates, time_limit, params, home)
    pt = top.sub("perturbation", ("start_position_m", "start_yaw_deg", "image_noise_std"))
    return CampaignConfig(
        str(path), models, levels, seeds, trials, mode, workers, weights, ece, out, flight,
        pt.number("start_position_m", 0.3, 0.0, 2.0), pt.number("start_yaw_deg", 5.0, 0.0, 45.0),
        pt.number("image_noise_std", 4.0, 0.0, 100.0), comp.model.setpoint, comp.gating, comp.limits.command,
        comp.failsafe.uncertain_for_s if comp.failsafe.uncertain != "hold" else None)


# -- one trial --------------------------------------------------------------------------------------

_worker_models: dict = {}


def _networks(weights: str) -> dict:
    """{'cmvae', 'ensemble', 'probabilistic', 'deterministic'}: loaded once per process and weights."""
    key = ("nets", weights)
    if key not in _worker_models:
        import torch

        from models import networks as nw
        from models import weights as wt
        if weights == UNTRAINED:
            torch.manual_seed(0)
            _worker_models[key] = {"cmvae": nw.CMVAE(decoder=None), "ensemble": nw.EnsemblePolicy(5),
                                      "probabilistic": nw.ProbabilisticPolicy(),
                                      "deterministic": nw.DeterministicPolicy()}
        else:
            _worker_models[key] = wt.load_networks(weights or None)
    return _worker_models[key]


def weights_digest(weights: str) -> dict[str, str]:
    """{weights file: sha256 from its card}: a results folder is only resumed with the same weights."""
    if weights == UNTRAINED:
        return {}
    from models import weights as wt
    folder = Path(weights) if weights else wt.DEFAULT_DIR
    out = {}
    for card in sorted(folder.glob("*.json")):
        try:
            out[card.stem] = json.loads(card.read_text()).get("sha256", "")
        except (OSError, ValueError):
            out[card.stem] = "unreadable"
    return out


def navigation_model(name: str, weights: str, seed: int = 0):
    """M0-M4 from the campaign's weights ("" shipped, a directory, or "untrained"), cached per process."""
    from models.navigation import build_model

    nets = _networks(weights)
    key = (name, weights)
    if key not in _worker_models:
        _worker_models[key] = build_model(name, nets["cmvae"], nets.get("ensemble"), nets.get("probabilistic"),
                                          nets.get("deterministic"), seed)
    model = _worker_models[key]
    model.reseed(seed)
    return model


def trial_track(level: int, seed: int):
    from sim_bridge.world import make_track

    if level not in LEVELS:
        raise ValueError(f"level must be one of {sorted(LEVELS)}, got {level!r}")
    return make_track(LEVELS[level], seed)


def trial_pilot(cfg: CampaignConfig, model: str, level: int, seed: int, trial: int):
    """The in-process pilot of a trial: the expert, or the model behind the companion's gating."""
    from sim_bridge.inprocess import ExpertReference, ModelPilot, perturbation

    if model == "expert":
        return ExpertReference(trial_track(level, seed))
    pert = perturbation(seed, level, trial, cfg.start_position_m, cfg.start_yaw_deg, cfg.image_noise_std)
    return ModelPilot(navigation_model(model, cfg.weights, pert.seed), cfg.thresholds, cfg.limits,
                      cfg.setpoint, cfg.uncertain_for_s)


def fly_trial_inprocess(cfg: CampaignConfig, model: str, level: int, seed: int, trial: int):
    """(TrialResult, pilot) of one trial flown in this process."""
    from sim_bridge.inprocess import fly_trial, perturbation

    pert = perturbation(seed, level, trial, cfg.start_position_m, cfg.start_yaw_deg, cfg.image_noise_std)
    pilot = trial_pilot(cfg, model, level, seed, trial)
    return fly_trial(trial_track(level, seed), pilot, cfg.flight, pert), pilot


def sitl_workdir(cfg: CampaignConfig, model: str, level: int, seed: int, trial: int) -> Path:
    """Where a SITL trial keeps its mission, process logs and .rrd (under the results folder)."""
    return Path(cfg.out) / "sitl" / f"{model}-L{level}-s{seed}-t{trial}"


def run_trial(cfg: CampaignConfig, model: str, level: int, seed: int, trial: int) -> dict:
    """Fly one trial (in the configured mode) and return its trials.csv row."""
    t0 = time.perf_counter()
    if cfg.mode == "sitl":
        r = fly_trial_sitl(cfg, model, level, seed, trial, sitl_workdir(cfg, model, level, seed, trial))
        verdicts: dict = {}                       # the companion's verdicts are in its .rrd, not counted here
    else:
        r, pilot = fly_trial_inprocess(cfg, model, level, seed, trial)
        verdicts = getattr(pilot, "verdicts", {})
    return {"model": model, "level": level, "seed": seed, "trial": trial, "gates_passed": r.gates_passed,
            "laps": r.laps, "time_s": f"{r.time_s:.3f}", "mean_speed_mps": f"{r.mean_speed_mps:.3f}",
            "lap_time_s": "" if math.isnan(r.lap_time_s) else f"{r.lap_time_s:.3f}", "reason": r.reason,
            "detail": r.detail, "sim_time_s": f"{r.sim_time_s:.3f}", "frames": r.frames,
            "holds": verdicts.get("hold", ""), "slows": verdicts.get("slow", ""),
            "wall_s": f"{time.perf_counter() - t0:.2f}", "mode": cfg.mode, "weights": cfg.weights or "shipped"}


# -- SITL mode --------------------------------------------------------------------------------------

SITL_VEHICLE = "f450"
SITL_LOCKSTEP_TIMEOUT_S = 10.0    # wall s per ack: generous, since a timeout steps without the setpoint
SITL_START_TIMEOUT_S = 60.0       # wall s for the bridge to listen and the companion to take off


def trial_mission(cfg: CampaignConfig, model: str, level: int, seed: int, trial: int,
                  mavlink_target: str = "127.0.0.1:14540", zenoh_listen: str = "tcp/127.0.0.1:7447") -> dict:
    """The mission-file tables that make the SITL processes fly this trial as ``fly_trial`` does: the same
    track, perturbed start pose, image-noise seed and std, parameters, camera, takeoff altitude and limits.

    The companion's ``max_duration_s`` counts from its take-off command (= arming), as the in-process
    ``time_limit_s`` does, so it is the time limit itself."""
    from sim_bridge.inprocess import perturbation, start_pose

    track = trial_track(level, seed)
    pert = perturbation(seed, level, trial, cfg.start_position_m, cfg.start_yaw_deg, cfg.image_noise_std)
    (n, e, _), yaw = start_pose(track, pert)
    f = cfg.flight
    cam = {"width": f.camera.width, "height": f.camera.height, "hfov_deg": f.camera.hfov_deg,
           "rate_hz": f.camera.rate_hz}
    if pert.image_noise_std > 0:
        cam["randomization"] = {"enabled": True, "ground_colors": False, "sky_colors": False, "lighting": False,
                                "gate_jitter": False, "blur": False, "noise": True, "per_frame": True,
                                "noise_std": pert.image_noise_std}
    t = cfg.thresholds
    lim = cfg.limits
    alt = f.takeoff_altitude_m if f.takeoff_altitude_m is not None else track.gates[0].height_m
    doc = {
        "name": f"campaign-{model}-L{level}-s{seed}-t{trial}", "vehicle": SITL_VEHICLE, "seed": pert.seed,
        "home": asdict(f.home),
        "clock": {"mode": "lockstep", "physics_hz": f.physics_hz, "lockstep_timeout_s": SITL_LOCKSTEP_TIMEOUT_S},
        "mavlink": {"target": mavlink_target},
        "params": dict(f.params),
        "zenoh": {"listen": [zenoh_listen]},
        "track": {"preset": LEVELS[level], "seed": seed,
                  "start": {"north": n, "east": e, "height": 0.0, "yaw_deg": math.degrees(yaw)}},
        "camera": cam,
        "referee": {"max_gates": f.max_gates},
        "link": {"takeoff_altitude_m": alt},
        "camera_feed": {"connect": [zenoh_listen]},
        "model": {"name": model if model != "expert" else "M0", "seed": pert.seed, "setpoint": cfg.setpoint},
        "gating": {"std": list(t.std), "latent_dispersion": t.latent_dispersion, "action": t.action,
                   "slow_factor": t.slow_factor, "hold_factor": t.hold_factor, "source": t.source},
        "limits": {"max_gates": f.max_gates, "max_duration_s": f.time_limit_s,
                   "vx": [lim.low[0], lim.high[0]], "vy": [lim.low[1], lim.high[1]],
                   "vz": [lim.low[2], lim.high[2]], "yaw_rate": [lim.low[3], lim.high[3]],
                   "altitude_m": list(lim.altitude)},
        "failsafe": {"uncertain": "land" if cfg.uncertain_for_s is not None else "hold",
                     "uncertain_for_s": cfg.uncertain_for_s if cfg.uncertain_for_s is not None else 3.0},
        "lockstep": {"enabled": True},
    }
    if cfg.weights and cfg.weights != UNTRAINED:
        doc["model"]["weights"] = cfg.weights
    return doc


def check_sitl(cfg: CampaignConfig) -> None:
    """Refuse, before flying, what the SITL companion cannot fly as the in-process loop does."""
    from companion.daemon import OFFBOARD_AFTER_S

    if "expert" in cfg.models:
        raise ValueError("campaign mode 'sitl': the 'expert' pilot reads the true state and has no companion "
                         "daemon to fly it; fly it with mode 'inprocess'")
    if not math.isclose(cfg.flight.offboard_after_s, OFFBOARD_AFTER_S):
        raise ValueError(f"campaign mode 'sitl': [flight] offboard_after_s must be the companion's "
                         f"{OFFBOARD_AFTER_S:g} s, got {cfg.flight.offboard_after_s:g}")


def _free_port(kind: int) -> int:
    import socket

    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def untrained_weights(workdir: Path) -> str:
    """The campaign's "untrained" networks written out as weights files, for the companion to load: the same
    seeded networks as in-process, so both modes fly one pilot."""
    from models import weights as wt

    d = workdir / "weights"
    if (d / "cmvae.pt").is_file():
        return str(d)
    d.mkdir(parents=True, exist_ok=True)
    nets = _networks(UNTRAINED)
    enc = nets["cmvae"].encoder.config
    configs = {"cmvae": {"dropout_rate": enc.dropout_rate, "dropout_at": list(enc.dropout_at)},
               "ensemble": {"members": nets["ensemble"].members}, "probabilistic": {}, "deterministic": {}}
    for kind, net in nets.items():
        state = wt.cmvae_state(net) if kind == "cmvae" else net.state_dict()
        wt.save_weights(state, d / f"{kind}.pt", {"kind": kind, "config": configs[kind], "seed": 0})
    return str(d)


class _Process:
    """`python -m <args>` with its output in a file; stopped (SIGTERM, then SIGKILL) by ``stop``."""

    def __init__(self, args: list[str], log_path: Path):
        import subprocess

        self.log_path = log_path
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        with open(log_path, "w") as log:
            self.proc = subprocess.Popen([sys.executable, "-m", *args], stdout=log, stderr=subprocess.STDOUT,
                                         env=env, cwd=Path(__file__).resolve().parent.parent)

    def output(self) -> str:
        return self.log_path.read_text(errors="replace")

    def running(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 10.0) -> int:
        from sim_bridge.fly import stop_process

        return stop_process(self.proc, timeout)


class _Recorder:
    """The campaign's own Zenoh peer: every pose and ack of the flight, keyed by frame stamp."""

    def __init__(self, bridge_endpoint: str, listen_endpoint: str, vehicle: str):
        import threading

        from companion import wire
        from companion.camera_feed import open_session

        self._wire = wire
        self._lock = threading.Lock()
        self.poses: dict[int, dict] = {}
        self.setpoints: dict[int, list[float]] = {}
        # Peers do not forward for each other: the companion, which only connects, must connect here too.
        self.session = open_session((bridge_endpoint,), (listen_endpoint,))
        self._subs = [self.session.declare_subscriber(wire.pose_key(vehicle), self._on_pose),
                      self.session.declare_subscriber(wire.ack_key(vehicle), self._on_ack)]

    def _on_pose(self, sample) -> None:
        try:
            d = self._wire.decode_json(sample.payload.to_bytes())
            stamp = int(d["stamp_ns"])
        except (self._wire.WireError, KeyError, TypeError, ValueError):
            return                                   # a malformed message is not part of the trajectory
        with self._lock:
            self.poses[stamp] = d

    def _on_ack(self, sample) -> None:
        try:
            d = self._wire.decode_json(sample.payload.to_bytes())
            stamp = int(d["stamp_ns"])
            setpoint = None if d.get("setpoint") is None else [float(x) for x in d["setpoint"]]
        except (self._wire.WireError, KeyError, TypeError, ValueError):
            return
        if setpoint is not None:
            with self._lock:
                self.setpoints[stamp] = setpoint

    def trajectory(self) -> np.ndarray:
        """[K, 9] rows as ``inprocess.TRAJECTORY_COLUMNS``: pose of every frame, the setpoint acked for it."""
        with self._lock:
            poses, sps = dict(self.poses), dict(self.setpoints)
        rows = []
        for ns in sorted(poses):
            p = poses[ns]
            w, x, y, z = p["quat_wxyz"]
            yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
            rows.append((ns / 1e9, *p["pos_ned"], yaw, *sps.get(ns, (math.nan,) * 4)))
        return np.array(rows, dtype=float).reshape(-1, 9)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


def _vehicle_events(bridge_out: str) -> list[tuple[float, str]]:
    """The bridge's sim-stamped vehicle events, e.g. (0.004, "armed"), (6.068, "mode OFFBOARD")."""
    import re

    return [(float(m.group(1)), m.group(2)) for m in re.finditer(r"^\[\s*([0-9.]+)\] (.*)$", bridge_out, re.M)]


def _wait_for(proc: _Process, text: str, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while text not in proc.output():
        if not proc.running() or time.monotonic() > deadline:
            raise RuntimeError(f"SITL trial: {what} ({'exited' if not proc.running() else 'timed out'}):\n"
                               f"{proc.output()[-3000:]}")
        time.sleep(0.05)


def _fly_processes(mission: Path, workdir: Path, endpoints: tuple[str, str], timeout_s: float):
    """Run bridge and companion on ``mission`` until the trial is decided; both always stopped.
    ``endpoints``: (the bridge's Zenoh listen endpoint, the recorder's). Returns (bridge output, companion
    output, trajectory)."""
    from sim_bridge.fly import referee_events

    bridge = _Process(["sim_bridge", "run", "--mission", str(mission)], workdir / "bridge.log")
    companion = recorder = None
    try:
        _wait_for(bridge, "sim-bridge: mission", SITL_START_TIMEOUT_S, "sim-bridge did not start")
        recorder = _Recorder(*endpoints, SITL_VEHICLE)       # before the first ack: the flight waits for it
        companion = _Process(["companion", "run", "--mission", str(mission)], workdir / "companion.log")
        deadline = time.monotonic() + timeout_s
        while companion.running():
            # The trial is decided once the companion ends its mission or the referee ends the trial; landing
            # afterwards changes nothing that is scored.
            if "mission end (" in companion.output() or any(
                    e.get("kind") == "summary" for e in referee_events(bridge.output().splitlines())):
                break
            if time.monotonic() > deadline or not bridge.running():
                why = "bridge exited" if not bridge.running() else f"not done after {timeout_s:.0f} s"
                raise RuntimeError(f"SITL trial: {why}:\n{bridge.output()[-2000:]}\n{companion.output()[-2000:]}")
            time.sleep(0.1)
        time.sleep(0.3)                                      # the last pose and ack reach the recorder
        return bridge.output(), companion.output(), recorder.trajectory()
    finally:
        if companion is not None:
            companion.stop(20.0)
        bridge.stop()
        if recorder is not None:
            recorder.close()


def _sitl_end(comp_out: str, summary: dict | None, t_stop: float | None,
              t_limit: float) -> tuple[float, str, str]:
    """(end time, reason, detail) as ``fly_trial`` names them, from the referee or the companion's end."""
    import re

    if summary is not None and summary["stamp_s"] < t_limit:
        return float(summary["stamp_s"]), str(summary["reason"]), str(summary.get("reason_detail", ""))
    m = re.search(r"mission end \(([^)]*)\)", comp_out)
    why = m.group(1) if m else ""
    if why.startswith("max_duration_s") or t_stop is None or t_stop >= t_limit:
        return t_limit, "time_limit", ""
    if why == "uncertain":
        return t_stop, "uncertain", ""
    raise RuntimeError(f"SITL trial: the companion ended for {why or 'no stated reason'!r}:\n{comp_out[-3000:]}")


def fly_trial_sitl(cfg: CampaignConfig, model: str, level: int, seed: int, trial: int,
                   workdir: str | Path, timeout_s: float = 900.0):
    """Fly one trial with the real processes: ``sim-bridge run`` and ``companion run`` on ``trial_mission``
    in lockstep, on free ports (parallel workers never share one), both always stopped. Returns the
    in-process ``TrialResult``: the trajectory is the bridge's pose topic (every frame, recorded here over
    Zenoh) with the setpoints the companion acked, cut at the trial's end; the score is the bridge referee's
    summary or, when the companion ends first (time limit, uncertain), the referee replayed on that
    trajectory (its time and path are then at frame rate, not physics rate)."""
    import socket
    from dataclasses import replace

    from sim_bridge.fly import referee_events
    from sim_bridge.inprocess import TrialResult, _lap_time

    check_sitl(replace(cfg, models=(model,)))
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    mav = _free_port(socket.SOCK_DGRAM)
    endpoint = f"tcp/127.0.0.1:{_free_port(socket.SOCK_STREAM)}"
    recorder = f"tcp/127.0.0.1:{_free_port(socket.SOCK_STREAM)}"
    doc = trial_mission(cfg, model, level, seed, trial, f"127.0.0.1:{mav}", endpoint)
    doc["camera_feed"]["connect"].append(recorder)
    if cfg.weights == UNTRAINED:
        doc["model"]["weights"] = untrained_weights(workdir)
    doc["link"].update({"url": f"udpin://127.0.0.1:{mav}", "connect_timeout_s": SITL_START_TIMEOUT_S,
                        "health_timeout_s": SITL_START_TIMEOUT_S})
    doc["logging"] = {"rrd": str(workdir / "{mission}-{model}.rrd")}
    mission = write_toml(workdir / "trial.toml", doc)
    bridge_out, comp_out, traj = _fly_processes(mission, workdir, (endpoint, recorder), timeout_s)

    events = _vehicle_events(bridge_out)
    t_arm = next((t for t, e in events if e == "armed"), None)
    if t_arm is None:
        raise RuntimeError(f"SITL trial: the vehicle was never armed:\n{comp_out[-3000:]}")
    t_off = next((t for t, e in events if e == "mode OFFBOARD"), None)
    t_stop = next((t for t, e in events if t_off is not None and t > t_off and e.startswith("mode ")), None)
    ref = referee_events(bridge_out.splitlines())
    summary = next((e for e in ref if e.get("kind") == "summary"), None)
    t_end, reason, detail = _sitl_end(comp_out, summary, t_stop, t_arm + cfg.flight.time_limit_s)
    traj = traj[traj[:, 0] < t_end - 1e-9]          # as in-process: the frame of the ending tick is not flown
    gate_times = [float(e["stamp_s"]) for e in ref if e.get("kind") == "gate_passed" and e["stamp_s"] <= t_end]
    track = trial_track(level, seed)
    if summary is None or summary["stamp_s"] > t_end + 1e-9:
        summary = _replayed_summary(track, cfg.flight.max_gates, traj, t_end, reason)
    t_start = t_end - float(summary["time_s"])
    return TrialResult(
        gates_passed=len(gate_times), laps=len(gate_times) // len(track.gates), time_s=float(summary["time_s"]),
        mean_speed_mps=float(summary["mean_speed_mps"]),
        lap_time_s=_lap_time(gate_times, t_start, len(track.gates)), reason=reason,
        detail=detail or str(summary.get("reason_detail", "")), sim_time_s=t_end - t_arm,
        frames=int(np.isfinite(traj[:, 5]).sum()), gate_times_s=gate_times, trajectory=traj)


def _replayed_summary(track, max_gates: int, traj: np.ndarray, t_end: float, reason: str) -> dict:
    from sim_bridge.referee import Referee

    ref = Referee(track, max_gates=max_gates)
    for row in traj:
        ref.update(float(row[0]), tuple(row[1:4]))
    ref.finish(t_end, reason)
    return ref.summary(t_end).data


# -- the campaign -----------------------------------------------------------------------------------

def trial_keys(cfg: CampaignConfig) -> list[tuple[str, int, int, int]]:
    return [(m, lv, s, t) for lv in cfg.levels for s in cfg.seeds for t in range(cfg.trials) for m in cfg.models]


def _row_key(row: dict) -> tuple[str, int, int, int]:
    return row["model"], int(row["level"]), int(row["seed"]), int(row["trial"])


def read_trials(path: Path) -> list[dict]:
    """Complete rows of a trials.csv (a row cut short by an interruption is dropped)."""
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames is None:
            return []
        if tuple(reader.fieldnames) != CSV_FIELDS:
            raise ValueError(f"{path}: columns {reader.fieldnames} are not a campaign's ({', '.join(CSV_FIELDS)})")
        rows = []
        for row in reader:
            if None in row.values() or None in row:
                continue
            try:
                _row_key(row)
                int(row["gates_passed"])
            except (TypeError, ValueError):
                continue
            rows.append(row)
    return rows


def _write_rows(path: Path, rows: list[dict]) -> None:
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, CSV_FIELDS)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def _check_fingerprint(out: Path, cfg: CampaignConfig) -> None:
    fp_path = out / "campaign.json"
    fp = cfg.fingerprint()
    if fp_path.is_file():
        old = json.loads(fp_path.read_text())
        if old != json.loads(json.dumps(fp)):
            diff = [k for k in fp if json.dumps(fp[k], sort_keys=True) != json.dumps(old.get(k), sort_keys=True)]
            raise ValueError(f"{out}: written by a campaign with other settings ({', '.join(diff)}); "
                             "resume with the same config or choose another --out")
    else:
        fp_path.write_text(json.dumps(fp, indent=1, sort_keys=True) + "\n")


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


def _run_key(args: tuple) -> dict:
    cfg, key = args
    return run_trial(cfg, *key)


def workers_for(cfg: CampaignConfig, todo: int) -> int:
    n = cfg.workers or (os.cpu_count() or 1)
    return max(1, min(n, todo))


class _FolderLock:
    """One campaign per results folder: out/.lock holds the owner's pid; a dead owner's lock is taken over."""

    def __init__(self, out: Path):
        self.path = out / ".lock"

    def __enter__(self) -> "_FolderLock":
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                try:
                    pid = int(self.path.read_text().strip() or 0)
                    os.kill(pid, 0)
                except (ValueError, ProcessLookupError):
                    self.path.unlink(missing_ok=True)         # stale: its campaign was killed
                    continue
                except PermissionError:
                    pass
                raise ValueError(f"{self.path.parent}: another campaign (pid {pid}) is writing here; "
                                 "wait for it or choose another --out") from None
            with os.fdopen(fd, "w") as f:
                f.write(str(os.getpid()))
            return self
        raise ValueError(f"{self.path}: cannot take the folder lock")

    def __exit__(self, *exc) -> None:
        self.path.unlink(missing_ok=True)


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def run_campaign(cfg: CampaignConfig, out: str | Path, progress: bool = True) -> dict:
    """Fly the trials not yet in out/trials.csv, then write results.md and gates.png. Returns counts and paths.

    SIGTERM is taken like Ctrl-C: workers are stopped and the rows written so far stay for a resume."""
    if cfg.mode == "sitl":
        check_sitl(cfg)                             # what SITL cannot fly is refused before flying
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    import signal
    import threading

    main_thread = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGTERM, _raise_interrupt) if main_thread else None
    try:
        with _FolderLock(out):
            return _run_campaign(cfg, out, progress)
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, old)


def _run_campaign(cfg: CampaignConfig, out: Path, progress: bool) -> dict:
    _check_fingerprint(out, cfg)
    csv_path = out / "trials.csv"
    rows = read_trials(csv_path)
    _write_rows(csv_path, rows)                     # drops a cut-off last row, writes the header when new
    done = {_row_key(r) for r in rows}
    keys = trial_keys(cfg)
    todo = [k for k in keys if k not in done]
    for m in {k[0] for k in todo} - {"expert"}:
        navigation_model(m, cfg.weights)            # fail here, in one clear line, when weights are missing
    n_workers = workers_for(cfg, len(todo))
    from tqdm import tqdm

    bar = tqdm(total=len(todo), desc="campaign", unit="trial", disable=not progress or not todo,
               file=sys.stderr, dynamic_ncols=True)
    t0 = time.perf_counter()
    with open(csv_path, "a", newline="") as f:
        writer = csv.DictWriter(f, CSV_FIELDS)

        def record(row: dict) -> None:
            writer.writerow(row)
            f.flush()
            bar.set_postfix_str(f"{row['model']} L{row['level']} s{row['seed']} t{row['trial']}: "
                                f"{row['gates_passed']} gates ({row['reason']})")
            bar.update(1)

        if n_workers == 1:
            _init_worker()
            for k in todo:
                record(run_trial(cfg, *k))
        else:
            ctx = mp.get_context("spawn")
            with ctx.Pool(n_workers, initializer=_init_worker) as pool:
                try:
                    for row in pool.imap_unordered(_run_key, [(cfg, k) for k in todo]):
                        record(row)
                except BaseException:
                    pool.terminate()
                    raise
    bar.close()
    wall = time.perf_counter() - t0
    rows = read_trials(csv_path)
    paths = write_results(rows, out, cfg)
    return {"flown": len(todo), "skipped": len(keys) - len(todo), "rows": len(rows), "workers": n_workers, "wall_s": wall,
            "paths": paths}


# -- results ----------------------------------------------------------------------------------------

def find_ece(cfg: CampaignConfig, explicit: str = "") -> dict[str, float]:
    """{model: ECE on D_c validation} from a `models evaluate` ece.csv (explicit, config, or data/eval)."""
    path = explicit or cfg.ece
    p = Path(path) if path else Path("data") / "eval" / "ece.csv"
    if not p.is_file():
        if path:
            raise ValueError(f"ECE file {str(p)!r} not found (write it with `python -m models evaluate`)")
        return {}
    out: dict[str, float] = {}
    with open(p, newline="") as f:
        for row in csv.DictReader(f):
            if row.get("set") == "val" and row.get("model"):
                try:
                    out[row["model"]] = float(row["ece"])
                except (KeyError, TypeError, ValueError):
                    raise ValueError(f"{p}: row for {row.get('model')} has no numeric 'ece'") from None
    return out


def summarize(rows: list[dict]) -> dict:
    """{model: {"levels": {level: (mean, std, n)}, "speed": mean, "lap": (mean, n_laps_trials), "reasons": {}}}."""
    out: dict = {}
    for r in rows:
        m = out.setdefault(r["model"], {"gates": {}, "speed": [], "lap": [], "reasons": {}})
        m["gates"].setdefault(int(r["level"]), []).append(int(r["gates_passed"]))
        if float(r["time_s"]) > 0:
            m["speed"].append(float(r["mean_speed_mps"]))
        if r["lap_time_s"]:
            m["lap"].append(float(r["lap_time_s"]))
        m["reasons"][r["reason"]] = m["reasons"].get(r["reason"], 0) + 1
    res = {}
    for name, m in out.items():
        res[name] = {"levels": {lv: (float(np.mean(g)), float(np.std(g)), len(g)) for lv, g in sorted(m["gates"].items())},
                     "speed": float(np.mean(m["speed"])) if m["speed"] else math.nan,
                     "lap": (float(np.mean(m["lap"])) if m["lap"] else math.nan, len(m["lap"])),
                     "reasons": dict(sorted(m["reasons"].items()))}
    return res


def _order(names: Iterable[str]) -> list[str]:
    rank = {n: i for i, n in enumerate(PILOTS)}
    return sorted(names, key=lambda n: (rank.get(n, len(rank)), n))


def results_markdown(rows: list[dict], ece: dict[str, float], cfg: CampaignConfig | None = None) -> str:
    s = summarize(rows)
    levels = sorted({lv for m in s.values() for lv in m["levels"]})
    lines = ["# Campaign results", ""]
    if cfg is not None:
        f = cfg.flight
        lines += [f"Mode {cfg.mode}; weights {cfg.weights or 'shipped'}; at most {f.max_gates} gates, a trial ends at "
                  f"the first miss or crash (or {f.time_limit_s:g} s of sim time); perturbation: start within "
                  f"{cfg.start_position_m:g} m and {cfg.start_yaw_deg:g} deg, image noise std "
                  f"{cfg.image_noise_std:g}; setpoint {cfg.setpoint}.", ""]
    lines += ["Gates passed: mean ± std (population) over the trials of a level, n trials in brackets. "
              "Mean speed: path length / trial time, over trials that flew. Lap time: mean over completed laps, "
              "over the trials with at least one (their count in brackets). ECE: regression ECE on D_c "
              "validation from `models evaluate` (- when not found).", ""]
    head = ["model", "ECE"] + [f"gates L{lv}" for lv in levels] + ["mean speed m/s", "lap time s", "trials"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in _order(s):
        m = s[name]
        cells = [name, f"{ece[name]:.5f}" if name in ece else "-"]
        for lv in levels:
            if lv in m["levels"]:
                mean, std, n = m["levels"][lv]
                cells.append(f"{mean:.2f} ± {std:.2f} ({n})")
            else:
                cells.append("-")
        lap, nl = m["lap"]
        cells += ["-" if math.isnan(m["speed"]) else f"{m['speed']:.2f}",
                  "-" if math.isnan(lap) else f"{lap:.1f} ({nl})",
                  str(sum(n for _, _, n in m["levels"].values()))]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "How trials ended:", "", "| model | " + " | ".join(["reasons"]) + " |", "|---|---|"]
    for name in _order(s):
        lines.append(f"| {name} | " + ", ".join(f"{k} {v}" for k, v in s[name]["reasons"].items()) + " |")
    return "\n".join(lines) + "\n"


_LEVEL_BGR = [(90, 90, 90), (200, 130, 40), (40, 90, 220)]


def gates_png(rows: list[dict], path: str | Path, max_gates: int = 32) -> Path:
    """Bar chart (cv2): per model, one bar per level at the mean gates passed, with a ±std whisker."""
    import cv2

    s = summarize(rows)
    names = _order(s)
    levels = sorted({lv for m in s.values() for lv in m["levels"]})
    w, h, left, bottom, top = max(480, 90 * len(names) + 120), 400, 60, 50, 40
    img = np.full((h, w, 3), 255, np.uint8)
    top_val = max([max_gates] + [m + sd for v in s.values() for m, sd, _ in v["levels"].values()])
    y = lambda v: int(round(h - bottom - (h - bottom - top) * v / top_val))   # noqa: E731
    font = cv2.FONT_HERSHEY_SIMPLEX
    for k in range(0, int(top_val) + 1, max(1, int(top_val) // 8)):
        cv2.line(img, (left, y(k)), (w - 10, y(k)), (225, 225, 225), 1)
        cv2.putText(img, str(k), (left - 32, y(k) + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.line(img, (left, y(0)), (w - 10, y(0)), (0, 0, 0), 1)
    group = (w - left - 20) / max(1, len(names))
    bw = max(6, min(40, int(group * 0.7 / max(1, len(levels)))))
    for i, name in enumerate(names):
        x0 = int(left + 10 + i * group)
        for j, lv in enumerate(levels):
            if lv not in s[name]["levels"]:
                continue
            mean, std, _ = s[name]["levels"][lv]
            xa = x0 + j * bw
            color = _LEVEL_BGR[lv % len(_LEVEL_BGR)]
            cv2.rectangle(img, (xa, y(mean)), (xa + bw - 2, y(0)), color, -1)
            xc = xa + bw // 2
            cv2.line(img, (xc, y(max(0.0, mean - std))), (xc, y(mean + std)), (0, 0, 0), 1)
            cv2.line(img, (xc - 3, y(mean + std)), (xc + 3, y(mean + std)), (0, 0, 0), 1)
        cv2.putText(img, name, (x0, h - bottom + 20), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "gates passed (mean, +-std)", (left, 22), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    for j, lv in enumerate(levels):
        xl, yl = w - 110, 14 + 16 * j
        cv2.rectangle(img, (xl, yl), (xl + 12, yl + 10), _LEVEL_BGR[lv % len(_LEVEL_BGR)], -1)
        cv2.putText(img, f"level {lv}", (xl + 18, yl + 10), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    path = Path(path)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")
    return path


def write_results(rows: list[dict], out: Path, cfg: CampaignConfig, ece_path: str = "") -> list[Path]:
    md = out / "results.md"
    md.write_text(results_markdown(rows, find_ece(cfg, ece_path), cfg))
    return [out / "trials.csv", md, gates_png(rows, out / "gates.png", cfg.flight.max_gates)]


# -- command line -----------------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=None, help="campaign TOML (default missions/campaign.toml)")
    parser.add_argument("--models", nargs="+", default=None, help=f"pilots to fly, from {' '.join(PILOTS)}")
    parser.add_argument("--levels", nargs="+", type=int, default=None, help="noise levels (0 circle, 1, 2)")
    parser.add_argument("--seeds", nargs="+", type=int, default=None, help="track seeds")
    parser.add_argument("--trials", type=int, default=None, help="trials per track")
    parser.add_argument("--out", default=None, help="results folder (default from the config)")
    parser.add_argument("--mode", choices=MODES, default=None,
                        help="inprocess (one process per trial, fast) or sitl (bridge and companion processes "
                             "in lockstep); default from the config")
    parser.add_argument("--workers", type=int, default=None, help="processes (default: one per core)")
    parser.add_argument("--weights", default=None, help=f"weights directory, or '{UNTRAINED}'")
    parser.add_argument("--ece", default=None, help="a `models evaluate` ece.csv for the table")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def config_from_args(args: argparse.Namespace) -> CampaignConfig:
    """The config file with the command line's overrides, validated."""
    from dataclasses import replace

    cfg = load_campaign(args.config)
    kw: dict = {}
    if args.models is not None:
        kw["models"] = check_models(args.models, "--models")
    if args.levels is not None:
        if not args.levels or any(lv not in LEVELS for lv in args.levels) or len(set(args.levels)) != len(args.levels):
            raise ValueError(f"--levels: each of {sorted(LEVELS)} at most once, got {args.levels}")
        kw["levels"] = tuple(args.levels)
    if args.seeds is not None:
        if any(s < 0 for s in args.seeds) or len(set(args.seeds)) != len(args.seeds):
            raise ValueError(f"--seeds: distinct non-negative integers, got {args.seeds}")
        kw["seeds"] = tuple(args.seeds)
    if args.trials is not None:
        if args.trials < 1:
            raise ValueError(f"--trials must be >= 1, got {args.trials}")
        kw["trials"] = args.trials
    if args.mode is not None:
        kw["mode"] = args.mode
    if args.workers is not None:
        if args.workers < 0:
            raise ValueError(f"--workers must be >= 0 (0: one per core), got {args.workers}")
        kw["workers"] = args.workers
    if args.weights is not None:
        if args.weights and args.weights != UNTRAINED and not Path(args.weights).is_dir():
            raise ValueError(f"--weights: directory {args.weights!r} does not exist (or give '{UNTRAINED}')")
        kw["weights"] = str(Path(args.weights).resolve()) if args.weights not in ("", UNTRAINED) else args.weights
    if args.ece is not None:
        kw["ece"] = args.ece
    if args.out is not None:
        kw["out"] = args.out
    return replace(cfg, **kw)


def run(args: argparse.Namespace) -> int:
    try:
        cfg = config_from_args(args)
        find_ece(cfg)                                 # a wrong --ece fails before hours of flying
        res = run_campaign(cfg, cfg.out, progress=not args.no_progress)
    except MissionError as e:
        print(f"sim-bridge campaign: {e}", file=sys.stderr)
        return 2
    except (ValueError, OSError, RuntimeError) as e:
        print(f"sim-bridge campaign: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("sim-bridge campaign: interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    print(f"sim-bridge campaign: {res['flown']} trials flown, {res['skipped']} already done, "
          f"{res['workers']} workers, {res['wall_s']:.1f} s; results in {cfg.out}: "
          + ", ".join(p.name for p in res["paths"]))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="sim-bridge campaign", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
