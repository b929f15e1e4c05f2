"""The companion's sections of a mission file, validated into frozen dataclasses.

Both processes read the same mission file. The companion owns the tables in COMPANION_TABLES, and reads
the shared top-level fields `name`, `vehicle` and `seed` (the bridge validates those). From the bridge's
[clock] it reads only `mode`, as the default of lockstep.enabled. Every other table is the bridge's
([home], [clock], [mavlink], [params], [zenoh], [track], [camera], [referee]) and is ignored here.
"""
from __future__ import annotations

import ipaddress
import os
import string
import time
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING

from companion import wire
from companion.dependability import DependabilityConfig, DependabilityError, missing_files
from companion.gating import SETPOINTS, GatingError, Limits, Thresholds
from companion.missionfile import (MAX_SEED, MissionError, Section, VehicleEntry, check_tables, endpoint_host,
                                   exposure_warning, load_toml, mission_name, vehicles_from_mission)
from companion.pilot import END_ACTIONS, PilotRules
from models.catalog import MODEL_NAMES

if TYPE_CHECKING:
    from companion.dependability import Dependability

PATH_FIELDS = ("mission", "time", "vehicle", "model")
DEFAULT_WEIGHTS = Path(__file__).resolve().parent.parent / "models" / "weights"


@dataclass(frozen=True)
class LinkConfig:
    url: str = "udpin://127.0.0.1:14540"
    connect_timeout_s: float = 30.0
    health_timeout_s: float = 30.0
    takeoff_altitude_m: float = 2.5
    telemetry_hz: float = 10.0      # position and attitude streams asked of the autopilot; 0: keep its rates


@dataclass(frozen=True)
class CameraFeedConfig:
    key: str = wire.camera_key("f450")
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    listen: tuple[str, ...] = ()
    stale_after_s: float = PilotRules.camera_stale_s    # no new frame for this long: stale, commands hover
    hold_after_s: float = PilotRules.camera_lost_s      # stale for this long: the camera-loss failsafe fires
    mode: str = "peer"              # "client": through a Zenoh router (connect = [ROUTER], listen = [])


@dataclass(frozen=True)
class PilotModelConfig:
    """The [model] table: the network the pilot flies on (models.catalog.ModelConfig is its architecture)."""
    name: str = "M0"
    weights: Path = DEFAULT_WEIGHTS
    seed: int = 0
    setpoint: str = "mean"          # "mean" (the paper) | "mode"
    threads: int = 1                # torch threads: the same in SITL and in-process, so both fly alike


@dataclass(frozen=True)
class MissionLimits:
    max_gates: int = PilotRules.max_gates
    max_duration_s: float = PilotRules.max_duration_s
    command: Limits = field(default_factory=Limits)


@dataclass(frozen=True)
class FailsafeConfig:
    camera_lost: str = PilotRules.camera_lost_action    # camera stale for camera_feed.hold_after_s
    uncertain: str = PilotRules.uncertain_action        # gating says hold for uncertain_for_s in a row
    uncertain_for_s: float = PilotRules.uncertain_for_s
    mission_end: str = PilotRules.mission_end_action    # max gates or max duration reached
    pipeline_hover_s: float = 0.3   # offboard and no decision for this long (a hung pipeline): hover
    pipeline_hold_s: float = 0.8    # ... for this long: stop offboard (Hold), before PX4's COM_OF_LOSS_T (1 s)


@dataclass(frozen=True)
class LoggingConfig:
    rrd: str = "runs/{mission}-{time}.rrd"     # "" turns the file log off
    live_url: str = ""                          # e.g. "rerun+http://127.0.0.1:9876/proxy"; "" is off
    app_id: str = "gatepilot-companion"
    jpeg_quality: int = 80


@dataclass(frozen=True)
class LockstepConfig:
    enabled: bool = False
    ack_key: str = wire.ack_key("f450")


@dataclass(frozen=True)
class CompanionConfig:
    path: Path
    mission: str = "default"
    vehicle: str = "f450"
    link: LinkConfig = field(default_factory=LinkConfig)
    camera_feed: CameraFeedConfig = field(default_factory=CameraFeedConfig)
    model: PilotModelConfig = field(default_factory=PilotModelConfig)
    gating: Thresholds = field(default_factory=Thresholds)
    limits: MissionLimits = field(default_factory=MissionLimits)
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    lockstep: LockstepConfig = field(default_factory=LockstepConfig)
    dependability: DependabilityConfig = field(default_factory=DependabilityConfig)
    frame_period_s: float = 1.0 / wire.CAMERA_RATE_HZ   # from the bridge's [camera] rate_hz: the system monitor's

    def rrd_path(self, now: float | None = None) -> Path | None:
        """The .rrd file for a flight starting now (relative paths are relative to the working directory)."""
        if not self.logging.rrd:
            return None
        stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(time.time() if now is None else now))
        return Path(self.logging.rrd.format(mission=self.mission, time=stamp, vehicle=self.vehicle,
                                            model=self.model.name))

    def log_problem(self) -> str:
        """'' when the flight log's file can be made, else why not (run then flies without a log: a passenger)."""
        path = self.rrd_path(0.0)
        if path is None:
            return ""
        try:
            if path.is_dir():
                return f"flight log {path}: is a directory"
        except OSError as e:                           # a name too long for the file system, ...
            return f"flight log {str(path)[:200]}: {e.strerror or e}"
        problem = folder_problem(path.parent)          # run makes the missing folders
        return f"flight log {str(path)[:200]}: {problem}" if problem else ""

    def exposure_warnings(self) -> list[str]:
        """A warning for each address this mission listens on that is not loopback ([link] url, camera_feed.listen)."""
        out = []
        scheme, host, _ = mavlink_url_parts(self.link.url)
        if scheme in ("udpin", "tcpin"):
            out.append(exposure_warning(self.path, "link.url", self.link.url, host))
        for e in self.camera_feed.listen:
            host = endpoint_host(e)
            if host is not None:
                out.append(exposure_warning(self.path, "camera_feed.listen", e, host))
        return [w for w in out if w]

    def pilot_rules(self) -> PilotRules:
        """What the mission pilot (companion/pilot.py) decides by, from this mission's tables."""
        lim = self.limits
        return PilotRules(self.gating, lim.command, self.model.setpoint, self.link.takeoff_altitude_m,
                          max_duration_s=lim.max_duration_s, max_gates=lim.max_gates,
                          **failsafe_rules(self.failsafe, self.camera_feed))

    def framework(self) -> Dependability | None:
        """The dependability framework for one flight (companion/dependability/), or None when it is off."""
        if not self.dependability.enabled:
            return None
        from companion.dependability import load_framework
        return load_framework(self.dependability, self.model.name, self.frame_period_s, self.limits.command.altitude)

    def describe(self) -> str:
        """The resolved configuration, one `section.field = value` per line, for `companion check`."""
        lines = [f"# companion configuration from {self.path}", f"name = {self.mission!r}",
                 f"vehicle = {self.vehicle!r}"]
        sections = [("link", self.link), ("camera_feed", self.camera_feed), ("model", self.model),
                    ("gating", self.gating), ("failsafe", self.failsafe), ("logging", self.logging),
                    ("lockstep", self.lockstep), ("dependability", self.dependability)]
        for name, obj in sections:
            for k, v in vars(obj).items():
                lines.append(f"{name}.{k} = {_show(v)}")
        lim = self.limits
        lines += [f"limits.max_gates = {lim.max_gates}", f"limits.max_duration_s = {lim.max_duration_s}"]
        for i, c in enumerate(("vx", "vy", "vz", "yaw_rate")):
            lines.append(f"limits.{c} = [{lim.command.low[i]}, {lim.command.high[i]}]")
        lines.append(f"limits.altitude_m = [{lim.command.altitude[0]}, {lim.command.altitude[1]}]")
        return "\n".join(lines)


def _show(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, Path):
        return repr(str(v))
    if isinstance(v, tuple):
        return "[" + ", ".join(_show(x) for x in v) + "]"
    return repr(v)


def _band(sec: Section, key: str, default: tuple[float, float], lo: float, hi: float) -> tuple[float, float]:
    a, b = sec.numbers(key, list(default), length=2)
    if not (lo <= a < b <= hi):
        raise sec.error(key, f"must be [low, high] with {lo} <= low < high <= {hi}, got {[a, b]!r}")
    return a, b


def _rrd_pattern(sec: Section, key: str, default: str) -> str:
    v = sec.string(key, default)
    try:
        names = {f for _, f, _, _ in string.Formatter().parse(v) if f is not None}
    except ValueError as e:
        raise sec.error(key, f"bad path pattern {v!r}: {e}") from None
    extra = sorted(names - set(PATH_FIELDS))
    if extra:
        raise sec.error(key, f"unknown placeholder {{{extra[0]}}}; allowed: "
                             + ", ".join("{" + f + "}" for f in PATH_FIELDS))
    if v and not v.endswith(".rrd"):
        raise sec.error(key, f"must end in .rrd (or be \"\" for no file log), got {v!r}")
    return v


def _bad_placeholder(pattern: str) -> str:
    """'{time:x}: ' for the first placeholder of pattern that cannot be formatted with a string ('' if none)."""
    for _, name, spec, conv in string.Formatter().parse(pattern):
        if name is None:
            continue
        one = "{" + name + ("!" + conv if conv else "") + (":" + spec if spec else "") + "}"
        try:
            one.format(**{f: "x" for f in PATH_FIELDS})
        except (ValueError, KeyError, IndexError, AttributeError, TypeError):
            return f"placeholder {one}: "
    return ""


def _pick_vehicle(path: Path, doc: dict, vehicle: str | None) -> VehicleEntry:
    entries = vehicles_from_mission(path, doc)
    names = [e.name for e in entries]
    if vehicle is None:
        if len(entries) > 1:
            raise MissionError(path, "vehicles", f"this mission lists {len(entries)} vehicles ({', '.join(names)}): "
                                                 "choose one with --vehicle NAME")
        return entries[0]
    if vehicle not in names:
        raise MissionError(path, "vehicles" if "vehicles" in doc else "vehicle",
                           f"no vehicle {vehicle!r} in this mission (it has {', '.join(names)})")
    return entries[names.index(vehicle)]


def load_config(path: str | Path, other_tables: tuple[str, ...] = (), vehicle: str | None = None,
                own_takeoff: bool = True) -> CompanionConfig:
    """Read and validate the companion's tables; raises MissionError naming file, field and what is allowed.
    ``own_takeoff`` False: the take-off altitude comes from elsewhere (a campaign's trials), so [link]'s is not
    checked against the altitude band.

    ``vehicle`` picks one of a [[vehicles]] mission's vehicles (required there): its name keys the Zenoh
    topics and its mavlink_port replaces the port of [link] url."""
    path = Path(path)
    doc = load_toml(path)
    check_tables(path, doc, other_tables)
    root = Section(path, "", doc)

    entry = _pick_vehicle(path, doc, vehicle)       # shared with the bridge: names the Zenoh keys
    vehicle = entry.name
    mission = mission_name(root)
    seed = root.integer("seed", 0, 0, MAX_SEED)

    s = root.sub("link", ["url", "connect_timeout_s", "health_timeout_s", "takeoff_altitude_m", "telemetry_hz"])
    written = url = s.string("url", LinkConfig.url)
    if "vehicles" in doc:
        if url.startswith("serial:"):
            raise s.error("url", "a [[vehicles]] mission gives each vehicle a MAVLink port: use a udp or tcp URL")
        scheme, host, _ = mavlink_url_parts(url)
        url = f"{scheme}://{host}:{entry.mavlink_port}"       # the port replaced, or added (README)
    if problem := mavlink_url_problem(url, written):
        raise s.error("url", problem)
    d = LinkConfig
    link = LinkConfig(url=url, connect_timeout_s=s.number("connect_timeout_s", d.connect_timeout_s, 0.1, 3600.0),
                      health_timeout_s=s.number("health_timeout_s", d.health_timeout_s, 0.1, 3600.0),
                      takeoff_altitude_m=s.number("takeoff_altitude_m", d.takeoff_altitude_m, 0.5, 50.0),
                      telemetry_hz=s.number("telemetry_hz", d.telemetry_hz, 0.0, 250.0))

    s = root.sub("camera_feed", ["key", "connect", "listen", "stale_after_s", "hold_after_s", "mode"])
    key = s.string("key", wire.camera_key(vehicle))
    if problem := wire.key_problem(key):
        raise s.error("key", problem)
    connect = s.endpoints("connect", CameraFeedConfig.connect)
    listen = s.endpoints("listen", ())
    if not connect and not listen:
        raise s.error("connect", "needs at least one endpoint in camera_feed.connect or camera_feed.listen")
    d = CameraFeedConfig
    mode = s.choice("mode", d.mode, wire.SESSION_MODES)
    problem = wire.session_problem(mode, connect, listen)
    if problem:
        raise s.error("mode", problem)
    stale = s.number("stale_after_s", d.stale_after_s, 0.01, 60.0)
    hold_after = s.number("hold_after_s", d.hold_after_s, 0.01, 600.0)
    if hold_after < stale:
        raise s.error("hold_after_s", f"must be >= stale_after_s ({stale}), got {hold_after}")
    camera = CameraFeedConfig(key=key, connect=connect, listen=listen, stale_after_s=stale, hold_after_s=hold_after,
                              mode=mode)

    s = root.sub("model", ["name", "weights", "seed", "setpoint", "threads"])
    weights = s.string("weights", "")
    wpath = DEFAULT_WEIGHTS if not weights else Path(weights)
    if not wpath.is_absolute():
        wpath = (path.parent / wpath).resolve()
    if weights and not wpath.is_dir():
        raise s.error("weights", f"directory {str(wpath)!r} does not exist; give a directory of weights "
                                 "or leave it out for the shipped ones")
    d = PilotModelConfig
    model = PilotModelConfig(name=s.choice("name", d.name, MODEL_NAMES), weights=wpath,
                             seed=s.integer("seed", seed, 0, MAX_SEED),
                             setpoint=s.choice("setpoint", d.setpoint, SETPOINTS),
                             threads=s.integer("threads", d.threads, 1, 64))

    s = root.sub("gating", GATING_FIELDS)
    d = Thresholds()
    kw = {k: s.choice(k, getattr(d, k), allowed) for k, allowed in Thresholds.CHOICES.items()}
    kw |= {k: s.number(k, getattr(d, k)) for k in Thresholds.RANGES}
    try:
        gating = Thresholds(std=tuple(s.numbers("std", list(d.std), length=4)), **kw)
    except GatingError as e:
        raise s.error(e.field, e.problem) from None

    s = root.sub("limits", ["max_gates", "max_duration_s", "vx", "vy", "vz", "yaw_rate", "altitude_m"])
    d = Limits()
    bands = [_band(s, c, (d.low[i], d.high[i]), -20.0, 20.0) for i, c in enumerate(("vx", "vy", "vz"))]
    bands.append(_band(s, "yaw_rate", (d.low[3], d.high[3]), -6.3, 6.3))
    for c, (a, b) in zip(("vx", "vy", "vz", "yaw_rate"), bands):
        if a > 0 or b < 0:
            raise s.error(c, f"must contain 0 so that the vehicle can hover, got {[a, b]!r}")
    limits = MissionLimits(max_gates=s.integer("max_gates", MissionLimits.max_gates, 1, 10000),
                           max_duration_s=s.number("max_duration_s", MissionLimits.max_duration_s, 1.0, 86400.0),
                           command=Limits(low=tuple(b[0] for b in bands), high=tuple(b[1] for b in bands),
                                          altitude=_band(s, "altitude_m", d.altitude, 0.0, 500.0)))
    low, high = limits.command.altitude
    if own_takeoff and not low <= link.takeoff_altitude_m <= high:
        raise root.sub("link").error("takeoff_altitude_m", f"must lie in [limits] altitude_m [{low}, {high}] "
                                                           f"(the band offboard flight keeps), "
                                                           f"got {link.takeoff_altitude_m}")

    s = root.sub("failsafe", ["camera_lost", "uncertain", "uncertain_for_s", "mission_end", "pipeline_hover_s",
                              "pipeline_hold_s"])
    d = FailsafeConfig
    failsafe = FailsafeConfig(camera_lost=s.choice("camera_lost", d.camera_lost, END_ACTIONS),
                              uncertain=s.choice("uncertain", d.uncertain, END_ACTIONS),
                              uncertain_for_s=s.number("uncertain_for_s", d.uncertain_for_s, 0.01, 600.0),
                              mission_end=s.choice("mission_end", d.mission_end, END_ACTIONS),
                              pipeline_hover_s=s.number("pipeline_hover_s", d.pipeline_hover_s, 0.05, 60.0),
                              pipeline_hold_s=s.number("pipeline_hold_s", d.pipeline_hold_s, 0.1, 60.0))
    if failsafe.pipeline_hold_s <= failsafe.pipeline_hover_s:
        raise s.error("pipeline_hold_s", f"must be > pipeline_hover_s ({failsafe.pipeline_hover_s}), "
                                         f"got {failsafe.pipeline_hold_s}")

    s = root.sub("logging", ["rrd", "live_url", "app_id", "jpeg_quality"])
    live = s.string("live_url", LoggingConfig.live_url)
    if live and "://" not in live:
        raise s.error("live_url", f"must be a viewer URL like 'rerun+http://127.0.0.1:9876/proxy' or \"\", got {live!r}")
    app_id = s.string("app_id", LoggingConfig.app_id)
    if not app_id:
        raise s.error("app_id", "must not be empty")
    rrd = _rrd_pattern(s, "rrd", LoggingConfig.rrd)
    if rrd and len(doc.get("vehicles") or ()) > 1 and "{vehicle}" not in rrd:
        raise s.error("rrd", f"must contain {{vehicle}} in a mission of several vehicles (each companion writes its "
                             f"own log), got {rrd!r}")
    logging_ = LoggingConfig(rrd=rrd, live_url=live, app_id=app_id,
                             jpeg_quality=s.integer("jpeg_quality", LoggingConfig.jpeg_quality, 1, 100))

    s = root.sub("lockstep", ["enabled", "ack_key"])
    clock = doc.get("clock", {})
    bridge_lockstep = isinstance(clock, dict) and clock.get("mode") == "lockstep"
    lockstep = LockstepConfig(enabled=s.boolean("enabled", bridge_lockstep),
                              ack_key=s.string("ack_key", wire.ack_key(vehicle)))
    if problem := wire.key_problem(lockstep.ack_key):
        raise s.error("ack_key", problem)

    dependability = dependability_from(root.sub("dependability", DEPENDABILITY_FIELDS), path, model.name)
    yaw_limit = min(-limits.command.low[3], limits.command.high[3])
    if dependability.enabled and dependability.search_yaw_rate > yaw_limit:
        raise root.sub("dependability").error(
            "search_yaw_rate", f"must be within [limits] yaw_rate (+-{yaw_limit} rad/s: the search turns either "
                               f"way), got {dependability.search_yaw_rate}")

    cam = doc.get("camera", {})            # the bridge's table (it validates it): the frame period we expect
    rate = cam.get("rate_hz", wire.CAMERA_RATE_HZ) if isinstance(cam, dict) else wire.CAMERA_RATE_HZ
    lo, hi = wire.CAMERA_RATE_RANGE_HZ
    ok = isinstance(rate, (int, float)) and not isinstance(rate, bool) and lo <= rate <= hi
    period = 1.0 / (rate if ok else wire.CAMERA_RATE_HZ)      # a bad rate_hz: the bridge refuses the file
    config = CompanionConfig(path=path, mission=mission, vehicle=vehicle, link=link, camera_feed=camera, model=model,
                             gating=gating, limits=limits, failsafe=failsafe, logging=logging_, lockstep=lockstep,
                             dependability=dependability, frame_period_s=period)
    try:                    # format the pattern as run does, with every field: '{time:x}' fails here, not in flight
        config.rrd_path(0.0)
    except (ValueError, KeyError, IndexError, AttributeError, TypeError) as e:
        raise root.sub("logging").error("rrd", f"bad path pattern {logging_.rrd!r}: {_bad_placeholder(logging_.rrd)}"
                                               f"{e} (each of {', '.join('{' + f + '}' for f in PATH_FIELDS)} "
                                               "is a string)") from None
    return config


def folder_problem(folder: str | Path) -> str:
    """'' when ``folder`` is, or can be made as, a writable folder (its nearest existing parent is one), else why
    not: the checks of a flight log's and a campaign's or an evaluation's output, before the work."""
    there = Path(folder)
    try:
        while not there.exists() and there != there.parent:
            there = there.parent
        if there.is_dir() and os.access(there, os.W_OK | os.X_OK):
            return ""
    except OSError as e:                               # a name too long for the file system, ...
        return f"{e.strerror or e}"
    return f"{there} is not a writable folder"


MAVLINK_SCHEMES = ("udpin", "udpout", "tcpin", "tcpout", "serial")


def mavlink_url_parts(url: str) -> tuple[str, str, str]:
    """(scheme, host or serial device, port or baud rate) of a MAVSDK connection URL, split as MAVSDK splits it:
    at '://', then at the first ':'."""
    scheme, _, rest = url.partition("://")
    where, _, port = rest.partition(":")
    return scheme, where, port


def mavlink_url_problem(url: str, written: str | None = None) -> str:
    """'' for a connection URL MAVSDK opens, else what is wrong with it (MAVSDK only says CONNECTION_URL_INVALID,
    once the daemon has started): udpin / tcpin on a local IPv4 address, udpout / tcpout to a host, each with a
    port; serial with a device and a baud rate. ``written``: the URL as the mission file has it, for the message."""
    shown = written if written is not None else url
    example = "like 'udpin://127.0.0.1:14540', 'tcpout://HOST:5760' or 'serial:///dev/ttyACM0:57600'"
    scheme, where, port = mavlink_url_parts(url)
    if "://" not in url or scheme not in MAVLINK_SCHEMES:
        return f"must be a MAVSDK connection URL {example}, got {shown!r}"
    if where.startswith("["):
        return f"MAVSDK takes no IPv6 address in a connection URL, got {shown!r}"
    number = int(port) if port.isascii() and port.isdigit() else 0
    if scheme == "serial":
        if not where.startswith("/") or not 0 < number <= 4_000_000:
            return (f"must be 'serial://DEVICE:BAUD', the device's path (without ':') and a baud rate (e.g. 57600), "
                    f"got {shown!r}")
        return ""
    if not 0 < number <= 65535:
        return f"needs a port in [1, 65535] after the host ({scheme}://HOST:PORT), got {shown!r}"
    if not where:
        return f"needs a host before the port ({scheme}://HOST:PORT; 0.0.0.0 listens on every interface), got {shown!r}"
    if scheme.endswith("in"):
        try:
            ipaddress.IPv4Address(where)
        except ValueError:
            return (f"{scheme} listens on a local IPv4 address (127.0.0.1, or 0.0.0.0 for every interface), "
                    f"not {where!r}")
    return ""


DEPENDABILITY_FIELDS = tuple(f.name for f in fields(DependabilityConfig))     # the table's keys: read and written
GATING_FIELDS = tuple(f.name for f in fields(Thresholds))


def dependability_from(s: Section, path: Path, model: str) -> DependabilityConfig:
    """The [dependability] table; when enabled, the fitted files for the mission's model must exist."""
    d = DependabilityConfig()
    params_dir = s.string("params_dir", "")
    if params_dir and not Path(params_dir).is_absolute():
        params_dir = str((path.parent / params_dir).resolve())
    kw = {"enabled": s.boolean("enabled", d.enabled), "params_dir": params_dir,
          "failsafe_action": s.choice("failsafe_action", d.failsafe_action, END_ACTIONS)}
    for k in DEPENDABILITY_FIELDS:
        if k not in kw:
            kw[k] = s.number(k, getattr(d, k))
    try:
        config = DependabilityConfig(**kw)
    except DependabilityError as e:
        raise s.error(e.field or "enabled", str(e)) from None
    missing = missing_files(config, model) if config.enabled else ""
    if missing:
        raise s.error("params_dir", missing)
    return config


# -- writers: the tables load_config reads back into the same values (missions made by programs) ---------

def failsafe_rules(f: FailsafeConfig, feed: CameraFeedConfig) -> dict:
    """The mission pilot's failsafe rules (PilotRules' keywords) from a mission's [failsafe] and [camera_feed]:
    the daemon's and a campaign's in-process trials'."""
    return {"uncertain_action": f.uncertain, "uncertain_for_s": f.uncertain_for_s,
            "camera_stale_s": feed.stale_after_s, "camera_lost_s": feed.hold_after_s,
            "camera_lost_action": f.camera_lost, "mission_end_action": f.mission_end}


def gating_table(t: Thresholds) -> dict:
    """The [gating] table of ``t``."""
    return {k: list(getattr(t, k)) if k == "std" else getattr(t, k) for k in GATING_FIELDS}


def limits_table(lim: MissionLimits) -> dict:
    """The [limits] table of ``lim`` (command bands as [low, high])."""
    c = lim.command
    bands = {k: [c.low[i], c.high[i]] for i, k in enumerate(("vx", "vy", "vz", "yaw_rate"))}
    return {"max_gates": lim.max_gates, "max_duration_s": lim.max_duration_s, **bands,
            "altitude_m": list(c.altitude)}


def failsafe_table(f: FailsafeConfig) -> dict:
    """The [failsafe] table of ``f``."""
    return {"camera_lost": f.camera_lost, "uncertain": f.uncertain, "uncertain_for_s": f.uncertain_for_s,
            "mission_end": f.mission_end, "pipeline_hover_s": f.pipeline_hover_s, "pipeline_hold_s": f.pipeline_hold_s}


def dependability_table(d: DependabilityConfig) -> dict:
    """The [dependability] table of ``d``."""
    return {k: getattr(d, k) for k in DEPENDABILITY_FIELDS}


def with_model(config: CompanionConfig, name: str | None) -> CompanionConfig:
    """The config with `--model` applied (None: unchanged)."""
    if name is None:
        return config
    if name not in MODEL_NAMES:
        raise ValueError(f"--model must be one of {', '.join(MODEL_NAMES)}, got {name!r}")
    missing = missing_files(config.dependability, name) if config.dependability.enabled else ""
    if missing:       # the file's table and the argument together: a MissionError, which every command reports
        raise MissionError(config.path, "dependability", f"enabled, and --model {name} has {missing}")
    return replace(config, model=replace(config.model, name=name))
