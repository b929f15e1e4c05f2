"""A campaign's settings: the campaign file (missions/campaign.toml) read and validated, and the command
line's overrides; errors name the file, the field and what is allowed.

The file's [model] setpoint, [gating], [limits], [failsafe], [camera_feed] stale_after_s and hold_after_s,
[params], [camera] and [home] tables are a mission file's own (read by the companion's and the bridge's readers),
so a trial's SITL mission is made from them and its in-process pilot flies by them. What a campaign sets per
trial itself (the companion's [link], [logging] and [lockstep], the model's name, weights and seed, the Zenoh
endpoints), or its trials never use, is refused in a campaign file, naming why (NOT_READ).
"""
from __future__ import annotations

import argparse
import hashlib
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Iterable

from companion.config import CameraFeedConfig, FailsafeConfig, load_config as load_companion
from companion.dependability import DependabilityConfig, framework_files, missing_files
from companion.gating import Limits, Thresholds
from companion.missionfile import (BRIDGE_TABLES, COMPANION_TABLES, MissionError, Section, load_toml,
                                   top_level_field_error)
from experiments.inprocess import FlightConfig, takeoff_altitude
from experiments.pool import ENGINES, check_engine
from models.catalog import MODEL_NAMES, SAMPLER_VERSION
from sim_bridge.camera import camera_from_mission
from sim_bridge.faults import FaultPlan, FlightFaults, GateMoveError, faults_from_mission, faults_table
from sim_bridge.mission import home_from_mission, params_from_mission
from sim_bridge.world import make_track

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "missions" / "campaign.toml"
PILOTS = MODEL_NAMES + ("expert",)
LEVELS = {0: "circle", 1: "level1", 2: "level2"}
MODES = ("inprocess", "sitl")
UNTRAINED = "untrained"
MAX_THREADS = 64
MAX_TRACK_SEED, MAX_TRIALS, MAX_WORKERS = 2**31 - 1, 1000, 256    # the file's bounds and the command line's
TABLES = ("campaign", "flight", "perturbation", "model", "gating", "limits", "failsafe", "params", "camera",
          "home", "camera_feed", "dependability", "faults")
NOT_READ = {      # mission-file fields a campaign sets itself for each trial, or its trials never use: refused
    "link": "a trial's MAVLink link is set by the campaign (the take-off altitude is [flight] takeoff_altitude_m)",
    "logging": "a SITL trial's flight log is kept in the results folder",
    "lockstep": "SITL trials always fly in lockstep",
    "model.name": "the models flown are [campaign] models",
    "model.weights": "the weights are [campaign] weights",
    "model.seed": "each trial's model seed comes from its track seed, level and trial",
    "model.threads": "torch threads are [campaign] threads",
    "camera_feed.key": "a trial's Zenoh keys are its vehicle's",
    "camera_feed.connect": "a trial's Zenoh endpoints are chosen per trial",
    "camera_feed.listen": "a trial's Zenoh endpoints are chosen per trial",
    "camera_feed.mode": "a trial's companion is a Zenoh peer of its bridge",
    "failsafe.pipeline_hover_s": "the hung-pipeline deadline runs only off lockstep: no trial uses it",
    "failsafe.pipeline_hold_s": "the hung-pipeline deadline runs only off lockstep: no trial uses it",
}
NO_FAULT = "none"                         # a fault campaign's baseline: the same trials without a fault
TOP_LEVEL = ("name", "vehicle", "seed")


@dataclass(frozen=True)
class CampaignConfig:
    path: str
    models: tuple[str, ...] = MODEL_NAMES
    levels: tuple[int, ...] = (1, 2)
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4, 5)
    trials: int = 3
    mode: str = "inprocess"
    workers: int = 0                      # 0: one per core
    weights: str = ""                     # "": shipped weights; a directory; "untrained" (seeded random)
    ece: str = ""                         # a `models evaluate` ece.csv; "": data/eval/ece.csv if present
    out: str = "runs/campaign"
    flight: FlightConfig | None = None
    start_position_m: float = 0.3
    start_yaw_deg: float = 5.0
    image_noise_std: float = 4.0
    setpoint: str = "mean"
    thresholds: Thresholds | None = None
    limits: Limits | None = None
    failsafe: FailsafeConfig = FailsafeConfig()        # the mission file's [failsafe] table
    camera_feed: CameraFeedConfig = CameraFeedConfig()  # its [camera_feed] (only the stale and hold times used)
    threads: int = 1                      # torch threads per trial (the torch backend's samples differ with it)
    dependability: DependabilityConfig = DependabilityConfig()   # the mission file's [dependability] table
    engine: str = "local"                 # where trials run (experiments/pool.py ENGINES): not in the fingerprint
    address: str = ""                     # engine "ray": a cluster's head; "": Ray started on this machine
    faults: tuple[tuple[str, FaultPlan], ...] = ()   # [faults.NAME] tables: a fault campaign, one folder each
    fault: tuple[str, FaultPlan] | None = None       # the fault every trial of this (sub-)campaign flies
    fault_start_s: float | None = None    # a fault campaign's first fault start: the baseline's reactions after
    #                                       it are its false alarms

    def for_fault(self, name: str, plan: FaultPlan, out: str) -> "CampaignConfig":
        """One fault's campaign of a fault campaign: every trial flies ``plan``, results in ``out``."""
        starts = [p.start_s for _, p in self.faults if p]
        return replace(self, faults=(), fault=(name, plan), out=out, fault_start_s=min(starts, default=None))

    def fingerprint(self) -> dict:
        """The settings that change a trial's result (not which trials run, nor where, on which engine or how
        fast)."""
        f = self.flight
        return {"mode": self.mode, "weights": self.weights or "shipped", "weights_sha256": weights_digest(self.weights),
                "threads": self.threads, "sampler": SAMPLER_VERSION,
                "flight": {"physics_hz": f.physics_hz, "camera": asdict(f.camera),
                           "takeoff_altitude_m": f.takeoff_altitude_m, "offboard_after_s": f.offboard_after_s,
                           "max_gates": f.max_gates, "time_limit_s": f.time_limit_s, "params": dict(f.params),
                           "clocks_from_first_frame": True,        # in-process arms on frame 0, as in SITL
                           "home": asdict(f.home)},
                "perturbation": {"start_position_m": self.start_position_m, "start_yaw_deg": self.start_yaw_deg,
                                 "image_noise_std": self.image_noise_std},
                "pipeline": {"setpoint": self.setpoint, "thresholds": asdict(self.thresholds),
                             "limits": asdict(self.limits), "failsafe": asdict(self.failsafe),
                             "camera_stale_s": self.camera_feed.stale_after_s,
                             "camera_lost_s": self.camera_feed.hold_after_s,
                             "dependability": dependability_fingerprint(self.dependability)},
                "fault": None if self.fault is None else {"name": self.fault[0], "start_s": self.fault_start_s,
                                                           **faults_table(self.fault[1])}}


def dependability_fingerprint(d: DependabilityConfig) -> dict:
    """The framework's settings and the sha256 of every fitted file (``{"enabled": False}`` when off); every
    model's, not only the flown ones', since which trials run is not a setting of their results."""
    if not d.enabled:
        return {"enabled": False}
    out = asdict(d)
    for model in MODEL_NAMES:
        for f in framework_files(d, model):
            if f.is_file():
                out[f.name] = hashlib.sha256(f.read_bytes()).hexdigest()
    return out


def check_dependability(cfg: "CampaignConfig") -> None:
    """With the framework on, every model flown needs its fitted files; ValueError naming the first missing."""
    if not cfg.dependability.enabled:
        return
    for model in cfg.models:
        missing = missing_files(cfg.dependability, model) if model != "expert" else ""
        if missing:
            raise ValueError(f"dependability on: {missing}, or fly --models with fitted ones")


def weights_digest(weights: str) -> dict[str, str]:
    """{weights file: sha256 from its card, or of the file for one without (calibration.json)}: a results
    folder is only resumed with the same weights."""
    if weights == UNTRAINED:
        return {}
    from models import weights as wt

    return wt.folder_digest(Path(weights) if weights else wt.DEFAULT_DIR)


def _int_list(sec: Section, key: str, default: Iterable[int], lo: int, hi: int) -> tuple[int, ...]:
    v = sec.table.get(key, list(default))
    if not isinstance(v, list) or not v or not all(
            isinstance(x, int) and not isinstance(x, bool) and lo <= x <= hi for x in v):
        raise sec.error(key, f"must be a non-empty list of integers in [{lo}, {hi}], got {v!r}")
    if len(set(v)) != len(v):
        raise sec.error(key, f"has duplicates: {v!r}")
    return tuple(v)


def check_models(models: Iterable[str], where: str = "models") -> tuple[str, ...]:
    """The pilots named, each known and given once; ValueError naming ``where`` otherwise."""
    models = tuple(models)
    bad = [m for m in models if m not in PILOTS]
    if not models or bad:
        raise ValueError(f"{where}: unknown pilot {bad[0] if bad else '(none given)'!r}; known: {', '.join(PILOTS)}")
    if len(set(models)) != len(models):
        raise ValueError(f"{where}: duplicates in {list(models)}")
    return models


def load_campaign(path: str | Path | None = None) -> CampaignConfig:
    """Read and validate a campaign file (missions/campaign.toml by default); errors name file and field."""

    path = DEFAULT_CONFIG if path is None else Path(path)
    doc = load_toml(path)
    foreign = [k for k in doc if k not in TABLES and k in (*BRIDGE_TABLES, *COMPANION_TABLES, "vehicles")]
    if "campaign" not in doc and foreign:        # [clock], [[vehicles]], [link]...: what a mission file has
        raise MissionError(path, foreign[0], f"is not read from a campaign file, and this one has no [campaign] "
                                             f"table: a mission file? fly it with `sim-bridge fly --mission {path}`")
    for key, value in doc.items():
        for name in (key, *(f"{key}.{field}" for field in (value if isinstance(value, dict) else ()))):
            if name in NOT_READ:
                raise MissionError(path, name, f"is not read from a campaign file: {NOT_READ[name]}")
        if isinstance(value, dict) and key not in TABLES:
            raise MissionError(path, key, f"unknown table; allowed: {', '.join(TABLES)}")
        if not isinstance(value, dict) and key not in TOP_LEVEL:
            raise top_level_field_error(path, key, value, TOP_LEVEL, TABLES)
    top = Section(path, "", doc)
    c = top.sub("campaign", ("models", "levels", "seeds", "trials", "mode", "workers", "threads", "weights", "ece",
                             "out", "engine", "address"))
    models = c.table.get("models", list(CampaignConfig.models))
    if not isinstance(models, list):
        raise c.error("models", f"must be a list of names from {', '.join(PILOTS)}, got {models!r}")
    try:
        models = check_models(models)
    except ValueError as e:
        raise c.error("models", str(e).split(": ", 1)[1]) from None
    levels = _int_list(c, "levels", CampaignConfig.levels, 0, 2)
    seeds = _int_list(c, "seeds", CampaignConfig.seeds, 0, MAX_TRACK_SEED)
    trials = c.integer("trials", CampaignConfig.trials, 1, MAX_TRIALS)
    mode = c.choice("mode", CampaignConfig.mode, MODES)
    workers = c.integer("workers", CampaignConfig.workers, 0, MAX_WORKERS)
    threads = c.integer("threads", CampaignConfig.threads, 1, MAX_THREADS)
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
    if not out.strip():
        raise c.error("out", "must name a results folder")
    engine = c.choice("engine", CampaignConfig.engine, ENGINES)
    address = c.string("address", CampaignConfig.address)
    try:
        check_engine(engine, address)
    except ValueError as e:
        raise c.error(*str(e).split(": ", 1)) from None

    comp = load_companion(path, TABLES, own_takeoff=False)   # [model] [gating] [limits] [failsafe] [camera_feed]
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
    faults = _fault_cases(top.sub("faults"), time_limit)
    d = CampaignConfig
    cfg = CampaignConfig(
        path=str(path), models=models, levels=levels, seeds=seeds, trials=trials, mode=mode, workers=workers,
        weights=weights, ece=ece, out=out, flight=flight,
        start_position_m=pt.number("start_position_m", d.start_position_m, 0.0, 2.0),
        start_yaw_deg=pt.number("start_yaw_deg", d.start_yaw_deg, 0.0, 45.0),
        image_noise_std=pt.number("image_noise_std", d.image_noise_std, 0.0, 100.0),
        setpoint=comp.model.setpoint, thresholds=comp.gating, limits=comp.limits.command, failsafe=comp.failsafe,
        camera_feed=comp.camera_feed, threads=threads, dependability=comp.dependability, engine=engine,
        address=address, faults=faults)
    if problem := takeoff_problem(cfg):
        raise f.error("takeoff_altitude_m", problem)
    return cfg


def takeoff_problem(cfg: CampaignConfig) -> str:
    """'' when every trial takes off inside the altitude band offboard flight keeps, else the first that does not
    ([flight] takeoff_altitude_m, or 0: each track's first gate height)."""
    low, high = cfg.limits.altitude
    for level in cfg.levels:
        for seed in cfg.seeds:
            alt = takeoff_altitude(make_track(LEVELS[level], seed), cfg.flight)
            if not low <= alt <= high:
                where = "" if cfg.flight.takeoff_altitude_m else f" (level {level} seed {seed}'s first gate height)"
                return f"the take-off altitude {alt:.2f} m{where} must lie in [limits] altitude_m [{low}, {high}]"
    return ""


def _fault_cases(sec: Section, time_limit_s: float) -> tuple[tuple[str, FaultPlan], ...]:
    """[faults.NAME] tables, each a mission's [faults] table (camera, wind, gate, link lists): a fault campaign
    flies every trial once per case; [faults.none] (empty) is the baseline. Seeded per trial when flown. A fault
    that starts after the trials' time limit would never fire and read as survived: refused."""
    cases = []
    track = make_track(LEVELS[0])                  # every level's tracks have as many gates
    for name, table in sec.table.items():
        if not isinstance(table, dict):
            raise sec.error(name, "must be a table [faults.NAME] of camera / wind / gate / link lists")
        if not name.replace("_", "").replace("-", "").isalnum():
            raise sec.error(name, "a fault case's name must be letters, digits, '_' or '-' (it names a folder)")
        plan = faults_from_mission(sec.sub(name), 0)
        try:
            FlightFaults(plan, track)                # the bridge's own check of its moves
        except GateMoveError as e:
            raise sec.error(f"{name}.gate[{e.index}]", str(e)) from None
        if name == NO_FAULT and plan:
            raise sec.error(name, f"[faults.{NO_FAULT}] is the baseline: it must be empty")
        groups = {"camera": plan.camera, "wind": plan.wind, "gate": plan.gates, "link": plan.link}
        late = [f"{kind}[{i}]" for kind, group in groups.items() for i, f in enumerate(group)
                if f.start_s >= time_limit_s]
        if late:
            raise sec.error(f"{name}.{late[0]}", f"starts at or after the trials' time limit ({time_limit_s:g} s "
                                                 "from arming, [flight] time_limit_s): it would never fire")
        cases.append((name, plan))
    return tuple(cases)


def config_from_args(args: argparse.Namespace) -> CampaignConfig:
    """The config file with the command line's overrides (experiments/campaign/cli.py), validated."""
    cfg = load_campaign(args.config)
    kw: dict = {}
    if args.models is not None:
        kw["models"] = check_models(args.models, "--models")
    if args.levels is not None:
        if not args.levels or any(lv not in LEVELS for lv in args.levels) or len(set(args.levels)) != len(args.levels):
            raise ValueError(f"--levels: each of {sorted(LEVELS)} at most once, got {args.levels}")
        kw["levels"] = tuple(args.levels)
    if args.seeds is not None:
        if any(not 0 <= s <= MAX_TRACK_SEED for s in args.seeds) or len(set(args.seeds)) != len(args.seeds):
            raise ValueError(f"--seeds: distinct integers in [0, {MAX_TRACK_SEED}], got {args.seeds}")
        kw["seeds"] = tuple(args.seeds)
    if args.trials is not None:
        if not 1 <= args.trials <= MAX_TRIALS:
            raise ValueError(f"--trials must be in [1, {MAX_TRIALS}], got {args.trials}")
        kw["trials"] = args.trials
    if args.mode is not None:
        kw["mode"] = args.mode
    if args.workers is not None:
        if not 0 <= args.workers <= MAX_WORKERS:
            raise ValueError(f"--workers must be in [0, {MAX_WORKERS}] (0: one per core), got {args.workers}")
        kw["workers"] = args.workers
    if args.weights is not None:
        if args.weights and args.weights != UNTRAINED and not Path(args.weights).is_dir():
            raise ValueError(f"--weights: directory {args.weights!r} does not exist (or give '{UNTRAINED}')")
        kw["weights"] = str(Path(args.weights).resolve()) if args.weights not in ("", UNTRAINED) else args.weights
    if args.ece is not None:
        kw["ece"] = args.ece
    if args.out is not None:
        if not args.out.strip():
            raise ValueError("--out must name a results folder, got ''")
        kw["out"] = args.out
    if getattr(args, "dependability", None) is not None:
        kw["dependability"] = replace(cfg.dependability, enabled=args.dependability == "on")
    if getattr(args, "engine", None) is not None:
        kw["engine"], kw["address"] = args.engine, ""          # the file's address goes with the file's engine
    if getattr(args, "address", None) is not None:
        kw["address"] = args.address
    cfg = replace(cfg, **kw)
    check_engine(cfg.engine, cfg.address, ("--engine", "--address"))   # the file's own were checked on reading
    if problem := takeoff_problem(cfg):                                # other --levels or --seeds
        raise ValueError(problem)
    check_dependability(cfg)
    return cfg
