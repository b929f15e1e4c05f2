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
        if isinstance(value, dict) and key not in known:
            raise MissionError(path, key, f"unknown table; allowed: {', '.join(known)}")


def load_toml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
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


class Section:
    """Typed access to one table of a mission file; unknown keys are errors (typos must not pass silently)."""

    def __init__(self, path: str | Path, name: str, table: Any, known: Iterable[str] | None = None):
        if not isinstance(table, dict):
            raise MissionError(path, name, f"must be a table, got {type(table).__name__}")
        self.path, self.name, self.table = str(path), name, table
        if known is not None:
            extra = sorted(set(table) - set(known))
            if extra:
                raise MissionError(path, f"{name}.{extra[0]}", f"unknown field; allowed: {', '.join(sorted(known))}")

    def _field(self, key: str) -> str:
        return f"{self.name}.{key}" if self.name else key

    def error(self, key: str, problem: str) -> MissionError:
        return MissionError(self.path, self._field(key), problem)

    def sub(self, key: str, known: Iterable[str] | None = None) -> "Section":
        return Section(self.path, self._field(key), self.table.get(key, {}), known)

    def number(self, key: str, default: float, lo: float = -math.inf, hi: float = math.inf) -> float:
        v = self.table.get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.error(key, f"must be a finite number in [{lo}, {hi}], got {v!r}")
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
        ok = isinstance(v, list) and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)
        if not ok or (length is not None and len(v) != length):
            n = f"{length} " if length is not None else ""
            raise self.error(key, f"must be a list of {n}finite numbers, got {v!r}")
        return [float(x) for x in v]


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def dump_toml(doc: dict[str, Any]) -> str:
    """TOML text of scalars, lists, tables and arrays of tables: missions written by campaigns and tests."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in doc.items() if not isinstance(v, dict)]

    def table(name: str, t: dict) -> None:
        lines.append(f"[{name}]")
        subs = []
        for k, v in t.items():
            if isinstance(v, dict):
                subs.append((f"{name}.{k}", v, False))
            elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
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
