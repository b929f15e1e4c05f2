"""Reading field-style TOML mission files with errors a person can act on.

Both sides read the same mission file, each its own sections; this module is the one place that knows
how to say "file, field, what is allowed". It imports nothing from either side's machinery.
"""
from __future__ import annotations

import ipaddress
import json
import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

from companion import wire

# One mission file, two readers: each validates its own tables, and a table neither knows is a typo.
BRIDGE_TABLES = ("home", "clock", "mavlink", "params", "zenoh", "track", "camera", "referee", "faults")
COMPANION_TABLES = ("link", "camera_feed", "model", "gating", "limits", "failsafe", "logging", "lockstep",
                    "dependability")


class MissionError(ValueError):
    """A mission file that cannot be used; the message names the file, the field and what is allowed."""

    def __init__(self, path: str | Path, field: str, problem: str):
        self.path, self.field, self.problem = str(path), field, problem
        super().__init__(f"{path}: [{field}] {problem}")


def check_tables(path: str | Path, doc: dict[str, Any], other_tables: tuple[str, ...] = ()) -> None:
    """Refuse a table that neither the bridge nor the companion (nor the caller) reads (e.g. [gatting])."""
    known = BRIDGE_TABLES + COMPANION_TABLES + tuple(other_tables)
    for key, value in doc.items():
        if isinstance(value, dict) and key == "campaign" and key not in other_tables:
            raise MissionError(path, key, f"is a campaign file's table: run it with `sim-bridge campaign --config "
                                          f"{path}` (`sim-bridge check --mission {path}` reads it as a campaign)")
        if isinstance(value, dict) and key not in known:
            raise MissionError(path, key, f"unknown table; allowed: {', '.join(known)}")


def is_array_of_tables(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def not_one_table(path: str | Path, name: str) -> MissionError:
    return MissionError(path, name, f"is one table: write [{name}], not [[{name}]] (an array of tables)")


def top_level_field_error(path: str | Path, key: str, value: Any, top_level: tuple[str, ...],
                          tables: tuple[str, ...]) -> MissionError:
    """A top-level ``key`` that is no field of ``top_level``: a table written as an array of tables ([[home]]),
    or an unknown field."""
    if key in tables and is_array_of_tables(value):
        return not_one_table(path, key)
    return MissionError(path, key, f"unknown top-level field; allowed: {', '.join(top_level)}")


def load_toml(path: str | Path) -> dict[str, Any]:
    if str(path) in ("", "."):                   # e.g. --mission "$UNSET": never the default in its place
        raise MissionError(repr(str(path)) if str(path) else '""', "-", "an empty path names no mission file")
    path = Path(path)
    try:
        data = path.read_bytes()
        return tomllib.loads(data.removeprefix(b"\xef\xbb\xbf").decode("utf-8"))   # a BOM: some editors write one
    except FileNotFoundError:
        raise MissionError(path, "-", "file not found") from None
    except IsADirectoryError:
        raise MissionError(path, "-", "is a directory, not a mission file") from None
    except UnicodeDecodeError as e:
        raise MissionError(path, "-", f"not UTF-8 text (byte {e.start}): a mission file is UTF-8 TOML") from None
    except tomllib.TOMLDecodeError as e:
        raise MissionError(path, "-", f"not valid TOML: {e}") from None
    except OSError as e:
        raise MissionError(path, "-", f"cannot read: {e.strerror or e}") from None


def is_loopback_host(host: str) -> bool:
    """True for 'localhost', 127.0.0.0/8 and ::1 (brackets allowed); anything else is reachable from outside."""
    host = host.strip().strip("[]")
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def endpoint_host(endpoint: str) -> str | None:
    """The host of a Zenoh endpoint such as 'tcp/127.0.0.1:7447' (None: no network address, e.g. unixsock)."""
    proto, _, addr = endpoint.partition("/")
    if proto.startswith("unixsock"):
        return None
    addr = addr.split("#", 1)[0].split("?", 1)[0]
    host, sep, _port = addr.rpartition(":")
    return host if sep else addr


def exposure_warning(path: str | Path, field: str, address: str, host: str) -> str:
    """'' when host is loopback, else a warning naming the field and the address it opens to the network."""
    if is_loopback_host(host):
        return ""
    return (f"{path}: [{field}] binds {address!r}, which is not loopback: it can be reached from other hosts "
            f"(use 127.0.0.1 unless that is intended)")


def finite_number(v: Any) -> bool:
    """A number (not a bool) that a float holds finitely: TOML integers are unbounded (1 and 400 zeros)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


class Section:
    """Typed access to one table of a mission file; unknown keys are errors (typos must not pass silently)."""

    def __init__(self, path: str | Path, name: str, table: Any, known: Iterable[str] | None = None):
        if is_array_of_tables(table):
            raise not_one_table(path, name)
        if not isinstance(table, dict):
            raise MissionError(path, name, f"must be a table, got {type(table).__name__}")
        self.path, self.name, self.table = str(path), name, table
        if known is not None:
            extra = sorted(set(table) - set(known))
            if extra:
                raise MissionError(path, f"{name}.{extra[0]}", f"unknown field; allowed: {', '.join(sorted(known))}")

    def field_name(self, key: str) -> str:
        """The dotted name errors give (``faults.camera[1]``), for a section of a table's entries."""
        return f"{self.name}.{key}" if self.name else key

    def error(self, key: str, problem: str) -> MissionError:
        return MissionError(self.path, self.field_name(key), problem)

    def sub(self, key: str, known: Iterable[str] | None = None) -> "Section":
        return Section(self.path, self.field_name(key), self.table.get(key, {}), known)

    def number(self, key: str, default: float, lo: float = -math.inf, hi: float = math.inf) -> float:
        v = self.table.get(key, default)
        if not finite_number(v):
            bounds = f" in [{lo}, {hi}]" if (lo, hi) != (-math.inf, math.inf) else ""
            raise self.error(key, f"must be a finite number{bounds}, got {v!r}")
        if not lo <= v <= hi:
            raise self.error(key, f"must be in [{lo}, {hi}], got {v!r}")
        return float(v)

    def integer(self, key: str, default: int, lo: int = -(2**63), hi: int = 2**63 - 1) -> int:
        v = self.table.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise self.error(key, f"must be an integer in [{lo}, {hi}], got {v!r}")
        return int(v)

    def boolean(self, key: str, default: bool) -> bool:
        v = self.table.get(key, default)
        if not isinstance(v, bool):
            raise self.error(key, f"must be true or false, got {v!r}")
        return v

    def string(self, key: str, default: str) -> str:
        v = self.table.get(key, default)
        if not isinstance(v, str):
            raise self.error(key, f"must be a string, got {v!r}")
        return v

    def choice(self, key: str, default: str, allowed: Iterable[str]) -> str:
        allowed = list(allowed)
        v = self.table.get(key, default)
        if v not in allowed:
            raise self.error(key, f"must be one of {', '.join(map(str, allowed))}; got {v!r}")
        return v

    def endpoints(self, key: str, default: tuple[str, ...]) -> tuple[str, ...]:
        """A list of Zenoh endpoints, each checked by the one rule in companion.wire."""
        v = self.table.get(key, list(default))
        if not isinstance(v, list):
            raise self.error(key, f"must be a list of Zenoh endpoints like 'tcp/127.0.0.1:7447', got {v!r}")
        for e in v:
            if wire.endpoint_problem(e):
                raise self.error(key, wire.endpoint_problem(e))
        return tuple(v)

    def numbers(self, key: str, default: list[float], length: int | None = None) -> list[float]:
        v = self.table.get(key, default)
        ok = isinstance(v, list) and all(map(finite_number, v))
        if not ok or (length is not None and len(v) != length):
            n = f"{length} " if length is not None else ""
            raise self.error(key, f"must be a list of {n}finite numbers, got {v!r}")
        return [float(x) for x in v]


MAX_SEED = 2**32 - 1             # the top-level seed both processes read (numpy's SeedSequence takes any)
MAVLINK_BASE_PORT = 14540       # PX4 SITL: instance i's offboard API port is 14540 + i
MAX_VEHICLES = 16


@dataclass(frozen=True)
class VehicleEntry:
    """One vehicle of a mission's world: its name (the Zenoh keys sim/<name>/..., companion/<name>/...), the
    track's gate it flies first (it starts before that gate, as a one-vehicle mission starts before gate 0),
    and its MAVLink port (the bridge's [mavlink] target and the companion's [link] url, on their hosts)."""
    name: str
    first_gate: int = 0
    mavlink_port: int = MAVLINK_BASE_PORT
    start: tuple[float, float, float] | None = None     # (north m, east m, yaw deg) on the ground; None: before
    #                                                     its first gate


def vehicles_from_mission(path: str | Path, doc: dict[str, Any], default_port: int = MAVLINK_BASE_PORT
                          ) -> tuple[VehicleEntry, ...]:
    """The mission's vehicles: its [[vehicles]] list, or the one top-level ``vehicle`` (default "f450") on
    ``default_port``. Both processes read this, so that both agree on names and ports."""
    root = Section(path, "", doc)
    raw = doc.get("vehicles")
    if raw is None:
        name = root.string("vehicle", "f450")
        if not wire.valid_vehicle_name(name):
            raise root.error("vehicle", f"must be a non-empty name of letters, digits, '_' or '-' (it names Zenoh "
                                        f"keys), got {name!r}")
        return (VehicleEntry(name, 0, default_port),)
    if "vehicle" in doc:
        raise root.error("vehicle", "give either vehicle or a [[vehicles]] list, not both")
    if not isinstance(raw, list) or not raw or not all(isinstance(t, dict) for t in raw):
        raise root.error("vehicles", "must be a non-empty list of tables [[vehicles]] (name, first_gate, "
                                     "mavlink_port)")
    if len(raw) > MAX_VEHICLES:
        raise root.error("vehicles", f"at most {MAX_VEHICLES} vehicles, got {len(raw)}")
    out: list[VehicleEntry] = []
    for i, t in enumerate(raw):
        s = Section(path, f"vehicles[{i}]", t, ("name", "first_gate", "mavlink_port", "start"))
        if "name" not in t:
            raise s.error("name", "is required")
        name = s.string("name", "")
        if not wire.valid_vehicle_name(name):
            raise s.error("name", f"must be a non-empty name of letters, digits, '_' or '-', got {name!r}")
        start = None
        if "start" in t:
            st = s.sub("start", ("north", "east", "yaw_deg"))
            if not {"north", "east"} <= set(st.table):
                raise st.error("north", "a start needs north and east (m; yaw_deg optional, 0 = north)")
            start = (st.number("north", 0.0, -1e4, 1e4), st.number("east", 0.0, -1e4, 1e4),
                     st.number("yaw_deg", 0.0, -360.0, 360.0))
        entry = VehicleEntry(name, s.integer("first_gate", 0, 0, 10000),
                             s.integer("mavlink_port", MAVLINK_BASE_PORT + i, 1, 65535), start)
        for other in out:
            if other.name == entry.name:
                raise s.error("name", f"{name!r} is already vehicles[{out.index(other)}]'s name")
            if other.mavlink_port == entry.mavlink_port:
                raise s.error("mavlink_port", f"{entry.mavlink_port} is already {other.name}'s port")
            if other.first_gate == entry.first_gate and other.start == entry.start:
                raise s.error("first_gate", f"{entry.first_gate} is already {other.name}'s: both would start at "
                                            "the same place (give one a start)")
        out.append(entry)
    return tuple(out)


def mission_name(root: Section) -> str:
    """The top-level ``name`` (default: the file's name without .toml). It names files (``{mission}`` in [logging]
    rrd, a campaign's trial missions), so it is one path component: a name '../x' put the flight log elsewhere."""
    name = root.string("name", Path(root.path).stem)
    if not 0 < len(name) <= 100 or name in (".", "..") or "/" in name or "\\" in name or not name.isprintable():
        raise root.error("name", "must be 1 to 100 printable characters without '/' or '\\' (it names the flight "
                                 f"log), got {name[:120]!r}")
    return name


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):                   # an inline table (inside an array of tables)
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {v!r} as TOML")


def dump_toml(doc: dict[str, Any]) -> str:
    """TOML text of scalars, lists, tables and arrays of tables: missions written by campaigns and tests."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in doc.items()
             if not isinstance(v, dict) and not is_array_of_tables(v)]
    for k, v in doc.items():
        if is_array_of_tables(v):
            for x in v:
                lines.append(f"[[{k}]]")
                lines.extend(f"{kk} = {_toml_value(vv)}" for kk, vv in x.items())

    def table(name: str, t: dict) -> None:
        lines.append(f"[{name}]")
        subs = []
        for k, v in t.items():
            if isinstance(v, dict):
                subs.append((f"{name}.{k}", v, False))
            elif is_array_of_tables(v):
                subs.extend((f"{name}.{k}", x, True) for x in v)
            else:
                lines.append(f"{k} = {_toml_value(v)}")
        for sub_name, sub, array in subs:
            if array:
                lines.append(f"[[{sub_name}]]")
                lines.extend(f"{k} = {_toml_value(v)}" for k, v in sub.items())
            else:
                table(sub_name, sub)

    for k, v in doc.items():
        if isinstance(v, dict):
            table(k, v)
    return "\n".join(lines) + "\n"


def write_toml(path: str | Path, doc: dict[str, Any]) -> Path:
    """dump_toml to a file, atomically (a reader never sees half a mission)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(dump_toml(doc))
    os.replace(tmp, path)
    return path
