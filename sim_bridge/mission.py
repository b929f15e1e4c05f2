"""The bridge's sections of a mission file, validated into small dataclasses.

A mission file is shared by both processes: the bridge reads the tables below and ignores the
companion's (``[link]``, ``[model]``, ...), which the companion validates itself.
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion import wire
from companion.missionfile import (BRIDGE_TABLES, COMPANION_TABLES, MAX_SEED, MissionError, Section, VehicleEntry,
                                   check_tables, endpoint_host, exposure_warning, finite_number, load_toml,
                                   mission_name, top_level_field_error, vehicles_from_mission)

DEFAULT_MISSION = Path(__file__).resolve().parent.parent / "missions" / "default.toml"

TOP_LEVEL = ("name", "vehicle", "seed", "vehicles")
MIN_START_GAP_M = 1.0       # two vehicles' starts: two F450s (0.45 m across) side by side, with room


@dataclass(frozen=True)
class ClockConfig:
    mode: str = "realtime"          # "realtime": sim time follows wall time; "lockstep": frames wait for acks
    physics_hz: float = 250.0
    lockstep_timeout_s: float = 0.5  # wall time to wait for an ack before stepping anyway (counted)


@dataclass(frozen=True)
class MavlinkConfig:
    target: tuple[str, int] = ("127.0.0.1", 14540)
    bind: tuple[str, int] = ("127.0.0.1", 0)


@dataclass(frozen=True)
class ZenohConfig:
    enabled: bool = True
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    mode: str = "peer"                    # "client": through a Zenoh router (connect = [ROUTER], listen = [])


@dataclass(frozen=True)
class RefereeConfig:
    max_gates: int = 32
    gate_timeout_s: float = 15.0       # sim time to pass the next gate before a miss


@dataclass(frozen=True)
class BridgeMission:
    path: str
    name: str = "default"
    vehicle: str = "f450"
    seed: int = 0
    home: Any = None                 # sim_bridge.vehicle.Home
    clock: ClockConfig = ClockConfig()
    mavlink: MavlinkConfig = MavlinkConfig()
    params: dict[str, float] = field(default_factory=dict)
    zenoh: ZenohConfig = ZenohConfig()
    track: Any = None                # sim_bridge.world.Track
    camera: Any = None               # sim_bridge.camera.CameraConfig
    referee: RefereeConfig = RefereeConfig()
    faults: Any = None               # sim_bridge.faults.FaultPlan: camera, wind, gate faults by sim time from arming
    vehicles: tuple[VehicleEntry, ...] = ()   # the world's vehicles; () is the one named `vehicle`

    def __post_init__(self):
        if self.faults is None:
            from sim_bridge.faults import FaultPlan

            object.__setattr__(self, "faults", FaultPlan())
        if not self.vehicles:
            object.__setattr__(self, "vehicles", (VehicleEntry(self.vehicle, 0, self.mavlink.target[1]),))

    def vehicle_target(self, entry: VehicleEntry) -> tuple[str, int]:
        """Where this vehicle's MAVLink goes: [mavlink] target's host, the vehicle's port."""
        return self.mavlink.target[0], entry.mavlink_port

    def exposure_warnings(self) -> list[str]:
        """A warning for each address the bridge binds that is not loopback ([mavlink] bind, [zenoh] listen)."""
        host, port = self.mavlink.bind
        out = [exposure_warning(self.path, "mavlink.bind", f"{host}:{port}", host)]
        if self.zenoh.enabled:
            for e in self.zenoh.listen:
                h = endpoint_host(e)
                if h is not None:
                    out.append(exposure_warning(self.path, "zenoh.listen", e, h))
        return [w for w in out if w]


def _host_port(sec: Section, key: str, default: tuple[str, int], least_port: int = 0) -> tuple[str, int]:
    """A UDP 'host:port' that resolves (a bad one would fail every send of the flight, not the start)."""
    import socket

    text = sec.string(key, f"{default[0]}:{default[1]}")
    host, sep, port = text.rpartition(":")
    if not sep or not host or not (port.isascii() and port.isdigit()) or not least_port <= int(port) <= 65535:
        raise sec.error(key, f"must be 'host:port' with port {least_port}-65535, got {text!r}")
    try:
        socket.getaddrinfo(host, int(port), type=socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError) as e:
        raise sec.error(key, f"host {host!r} does not resolve ({e}), got {text!r}") from None
    return host, int(port)


def home_from_mission(sec: Section):
    """The [home] table: where the vehicle starts, on the ground."""
    from sim_bridge.vehicle import Home

    h = Section(sec.path, sec.name, sec.table, ["lat_deg", "lon_deg", "alt_m"])
    d = Home()
    return Home(h.number("lat_deg", d.lat_deg, -90, 90), h.number("lon_deg", d.lon_deg, -180, 180),
                h.number("alt_m", d.alt_m, -500, 9000))


def params_from_mission(sec: Section) -> dict[str, float]:
    """The [params] table: PX4 parameter overrides, checked against the parameter table."""
    from sim_bridge.params import Params

    params = {}
    for k, v in sec.table.items():
        if not finite_number(v):
            raise sec.error(k, f"must be a finite number, got {v!r}")
        params[k] = float(v)
    try:
        p = Params(params)
    except (KeyError, ValueError) as e:
        raise MissionError(sec.path, sec.name, e.args[0]) from None
    thrust = [p.get(k) for k in ("MPC_THR_MIN", "MPC_THR_HOVER", "MPC_THR_MAX")]
    if not thrust[0] < thrust[1] < thrust[2]:
        raise sec.error("MPC_THR_HOVER", f"collectives must rise: MPC_THR_MIN < MPC_THR_HOVER < MPC_THR_MAX, got "
                                         f"{' / '.join(f'{x:g}' for x in thrust)}")
    return params


def parse_bridge_mission(path: str | Path, doc: dict[str, Any]) -> BridgeMission:
    from sim_bridge.camera import camera_from_mission
    from sim_bridge.faults import FlightFaults, GateMoveError, faults_from_mission
    from sim_bridge.world import track_from_mission

    top = Section(path, "", doc)
    for key, value in doc.items():
        if not isinstance(value, dict) and key not in TOP_LEVEL:
            raise top_level_field_error(path, key, value, TOP_LEVEL, BRIDGE_TABLES + COMPANION_TABLES)
    home = home_from_mission(top.sub("home"))
    c = top.sub("clock", ["mode", "physics_hz", "lockstep_timeout_s"])
    d = ClockConfig
    clock = ClockConfig(mode=c.choice("mode", d.mode, ["realtime", "lockstep"]),
                        physics_hz=c.number("physics_hz", d.physics_hz, 250.0, 2000.0),
                        lockstep_timeout_s=c.number("lockstep_timeout_s", d.lockstep_timeout_s, 0.01, 60.0))
    m = top.sub("mavlink", ["target", "bind"])
    mav = MavlinkConfig(_host_port(m, "target", MavlinkConfig.target, least_port=1),
                        _host_port(m, "bind", MavlinkConfig.bind))
    params = params_from_mission(top.sub("params"))
    z = top.sub("zenoh", ["enabled", "listen", "connect", "mode"])
    d = ZenohConfig
    zen = ZenohConfig(enabled=z.boolean("enabled", d.enabled), listen=z.endpoints("listen", d.listen),
                      connect=z.endpoints("connect", d.connect), mode=z.choice("mode", d.mode, wire.SESSION_MODES))
    problem = wire.session_problem(zen.mode, zen.connect, zen.listen)
    if zen.enabled and problem:
        raise z.error("mode", problem)
    r = top.sub("referee", ["max_gates", "gate_timeout_s"])
    d = RefereeConfig
    referee = RefereeConfig(max_gates=r.integer("max_gates", d.max_gates, 1, 10000),
                            gate_timeout_s=r.number("gate_timeout_s", d.gate_timeout_s, 1.0, 3600.0))
    tables = {}
    for name, reader in (("track", track_from_mission), ("camera", camera_from_mission)):
        try:
            tables[name] = reader(top.sub(name))
        except MissionError:
            raise
        except ValueError as e:
            raise MissionError(path, name, str(e)) from None
    vehicles = vehicles_from_mission(path, doc, default_port=mav.target[1])
    starts = []
    for i, v in enumerate(vehicles):
        if v.first_gate >= len(tables["track"]):
            raise MissionError(path, f"vehicles[{i}].first_gate", f"must be a gate of the track (0-"
                                                                  f"{len(tables['track']) - 1}), got {v.first_gate}")
        here = tables["track"].starting_at(v.first_gate, v.start).start_ned
        for j, there in enumerate(starts):
            gap = math.dist(here[:2], there[:2])
            if gap < MIN_START_GAP_M:
                raise MissionError(path, f"vehicles[{i}]", f"starts {gap:.2f} m from {vehicles[j].name} (at least "
                                                           f"{MIN_START_GAP_M:g} m apart: give one another start)")
        starts.append(here)
    seed = top.integer("seed", 0, 0, MAX_SEED)
    faults = faults_from_mission(top.sub("faults"), seed)
    try:
        FlightFaults(faults, tables["track"])
    except GateMoveError as e:
        raise MissionError(path, f"faults.gate[{e.index}]", str(e)) from None
    return BridgeMission(
        path=str(path), name=mission_name(top), vehicle=vehicles[0].name, vehicles=vehicles,
        seed=seed, home=home, clock=clock, mavlink=mav, params=params, zenoh=zen,
        track=tables["track"], camera=tables["camera"], referee=referee,
        faults=faults)


def load_bridge_mission(path: str | Path | None = None, warn: bool = True) -> BridgeMission:
    """The bridge's mission; with `warn`, each non-loopback bind is printed to stderr (not an error)."""
    path = DEFAULT_MISSION if path is None else Path(path)
    doc = load_toml(path)
    check_tables(path, doc)
    mission = parse_bridge_mission(path, doc)
    if warn:
        for w in mission.exposure_warnings():
            print(f"sim-bridge: warning: {w}", file=sys.stderr, flush=True)
    return mission
