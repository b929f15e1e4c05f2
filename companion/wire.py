"""Wire formats between sim_bridge and companion, defined once; both sides import this module.

Key expressions (``<vehicle>`` is the mission's vehicle name, default ``f450``):

- ``sim/<vehicle>/camera/front``: payload raw rgb8 bytes, row-major HxWx3; attachment UTF-8 JSON
  ``{"seq", "stamp_ns", "width", "height", "encoding"}`` (stamp_ns is sim time).
- ``sim/<vehicle>/pose``: JSON ground truth ``{"stamp_ns", "seq", "pos_ned", "quat_wxyz", "vel_ned"}`` at each
  frame slot ``seq`` (whatever frame, if any, its camera delivered); logs and scoring only.
- ``sim/<vehicle>/referee``: JSON events ``{"stamp_ns", "kind", ...}``; the last one has kind ``"summary"``.
- ``sim/<vehicle>/status``: JSON bridge status ``{"stamp_ns", "kind", "text"}``: kind ``"ready"`` once the links are
  open (stamp 0), ``"vehicle"`` for the autopilot's events (text e.g. ``"armed"``, ``"mode OFFBOARD"``).
- ``companion/<vehicle>/status``: JSON daemon status ``{"stamp_ns", "kind", "text", ...}``: kind ``"phase"`` with
  ``"phase"`` (the mission pilot's phase), ``"event"`` with ``"level"`` (each WARN or ERROR the daemon prints),
  ``"error"`` (the error a run stops on: not a reaction to the flight, which a campaign counts events as),
  ``"mission_end"`` with ``"reason"`` and ``"action"``, ``"flight_log"`` with ``"path"`` and ``"complete"`` once
  the .rrd is closed.
  Processes report to each other on these topics, never through parsed console output.
- ``sim/<vehicle>/track``: JSON ground truth ``{"name", "gates": [{"center_ned", "yaw_rad", "inner_m", "outer_m"}],
  "camera": {"width", "height", "hfov_deg"}}``, the track and camera as the bridge renders them, published at start
  and again every ``TRACK_REPUBLISH_S`` of wall time for a late subscriber; logs and scoring only, never to fly by.
- ``companion/<vehicle>/ack``: JSON ``{"seq", "stamp_ns", "setpoint"}``, sent in lockstep after the setpoint
  for frame seq went out over MAVLink; ``setpoint`` is that body-velocity command [vx, vy, vz, yaw_rate] or null,
  so the bridge can wait until it has arrived.
- ``sim/<vehicle>/no_frame``: JSON ``{"seq", "stamp_ns"}``, in lockstep for a frame slot with no frame (a
  dropped-frames fault): the companion's camera timers count the gap on sim time, and it acks seq as a frame.

Every decoder is total: any payload gives a value within the bounds below or a WireError whose ``reason``
("size", "json", "depth", "type", "range", "field", "encoding") the receivers count in a ``Rejects``, which logs
at most one line per reason per few seconds. JSON messages are at most MAX_JSON_BYTES (64 kB), the track
MAX_TRACK_BYTES, frame headers MAX_HEADER_BYTES; nesting at most MAX_JSON_DEPTH levels; NaN / Infinity and
numbers beyond float range are rejected; seq and stamp_ns are integers in [0, 2**63); vectors have their length
of finite numbers; frames are 1..4096 px a side with exactly width * height * 3 payload bytes. No callback
raises on a message. The companion has no camera size in its config: its CameraFeed takes the first accepted
frame's size as the flight's and rejects frames of another size (reason "size").
"""
from __future__ import annotations

import json
import math
import re
import time
from dataclasses import dataclass
from collections import Counter
from typing import Callable, Iterable

import numpy as np

ENCODING_RGB8 = "rgb8"


def valid_vehicle_name(vehicle: str) -> bool:
    """A vehicle name is one key chunk: ASCII letters, digits, '_' or '-'."""
    return bool(re.fullmatch(r"[A-Za-z0-9_-]+", vehicle))


def key_problem(key: str) -> str:
    """'' for a plain Zenoh key expression (what a subscriber may be given), else what is wrong with it: Zenoh
    itself raises on an empty chunk (``a//b``) or a leading or trailing slash, mid-start."""
    if not key:
        return "must not be empty"
    if any(c in key for c in "*$#?"):
        return f"must be a plain Zenoh key expression without wildcards, got {key!r}"
    if key.startswith("/") or key.endswith("/") or "//" in key:
        return f"must be '/'-separated non-empty parts (no leading, trailing or double '/'), got {key!r}"
    return ""


def camera_key(vehicle: str) -> str:
    return f"sim/{vehicle}/camera/front"


def pose_key(vehicle: str) -> str:
    return f"sim/{vehicle}/pose"


def referee_key(vehicle: str) -> str:
    return f"sim/{vehicle}/referee"


def track_key(vehicle: str) -> str:
    return f"sim/{vehicle}/track"


def ack_key(vehicle: str) -> str:
    return f"companion/{vehicle}/ack"


def no_frame_key(vehicle: str) -> str:
    return f"sim/{vehicle}/no_frame"


def lockstep_token_key(vehicle: str) -> str:
    """A Zenoh liveliness token a lockstep companion holds while it runs: the bridge's clock waits only for it."""
    return f"companion/{vehicle}/lockstep"


def bridge_status_key(vehicle: str) -> str:
    return f"sim/{vehicle}/status"


def companion_status_key(vehicle: str) -> str:
    return f"companion/{vehicle}/status"


def encode_status(stamp_ns: int, kind: str, text: str = "", **fields) -> bytes:
    """One status message (see the module doc for the kinds)."""
    return encode_json({"stamp_ns": int(stamp_ns), "kind": kind, "text": text, **fields})


ZENOH_PROTOCOLS = ("tcp", "udp", "quic", "tls", "unixsock-stream", "ws")


def endpoint_problem(endpoint: object) -> str:
    """What is wrong with a Zenoh endpoint such as 'tcp/127.0.0.1:7447' ("" when nothing is)."""
    if not isinstance(endpoint, str):
        return f"bad Zenoh endpoint {endpoint!r}: not a string"
    proto, sep, addr = endpoint.partition("/")
    if not sep or proto not in ZENOH_PROTOCOLS or not addr or '"' in endpoint or any(c.isspace() for c in endpoint):
        return (f"bad Zenoh endpoint {endpoint!r}; expected <protocol>/<address>, e.g. 'tcp/127.0.0.1:7447' "
                f"(protocols: {', '.join(ZENOH_PROTOCOLS)})")
    if proto in ("tcp", "udp", "quic", "tls", "ws"):
        host, colon, port = addr.split("?", 1)[0].split("#", 1)[0].rpartition(":")   # before metadata, config
        if not colon or not host or not (port.isascii() and port.isdigit()) or not 0 <= int(port) <= 65535:
            return f"bad Zenoh endpoint {endpoint!r}: expected HOST:PORT with a port in [0, 65535] after '{proto}/'"
    return ""


SESSION_MODES = ("peer", "client")


def session_problem(mode: str, connect: Iterable[str], listen: Iterable[str]) -> str:
    """'' when a session of this mode can open on these endpoints, else what is wrong (one rule for both
    processes' mission readers and for open_session)."""
    connect, listen = list(connect), list(listen)
    if mode not in SESSION_MODES:
        return f"mode must be one of {', '.join(SESSION_MODES)}, got {mode!r}"
    if mode == "client" and (listen or not connect):
        return ("mode 'client' (through a Zenoh router, e.g. `sim-bridge router`) listens nowhere and connects "
                f"to the router: set listen = [] and connect = [ROUTER], got listen {listen}, connect {connect}")
    if not connect and not listen:
        return "needs at least one endpoint to connect to or listen on"
    return next((endpoint_problem(e) for e in connect + listen if endpoint_problem(e)), "")


def open_session(connect: Iterable[str] = (), listen: Iterable[str] = (), mode: str = "peer"):
    """A Zenoh session on explicit endpoints only (no multicast scouting: nothing joins by accident): a peer,
    or a client of a router (peers connected to a router are not routed to each other; clients are)."""
    connect, listen = list(connect), list(listen)
    problem = session_problem(mode, connect, listen)
    if problem:
        raise ValueError(f"open_session {problem}")
    return _open(mode, connect, listen if mode == "peer" else [])


def open_router(listen: Iterable[str]):
    """A Zenoh router (the eclipse-zenoh package's own, in this process) on explicit endpoints: on several hosts
    the bridge and the companions connect to it and it routes between them (peers do not route for each other)."""
    listen = list(listen)
    if not listen:
        raise ValueError("a router needs at least one endpoint to listen on, e.g. tcp/0.0.0.0:7447")
    problem = next((endpoint_problem(e) for e in listen if endpoint_problem(e)), "")
    if problem:
        raise ValueError(problem)
    return _open("router", [], listen)


def _open(mode: str, connect: list[str], listen: list[str]):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    return zenoh.open(conf)


class WireError(ValueError):
    """A message that does not follow its format; the message says which part is wrong, ``reason`` which kind
    of fault it is (a counter key): "size", "json", "depth", "type", "range", "field", "encoding"."""

    def __init__(self, message: str, reason: str = "format"):
        super().__init__(message)
        self.reason = reason


# -- bounds every decoder checks before it trusts a message -------------------------------------------------
MAX_JSON_BYTES = 64 * 1024          # a JSON message (ack, status, pose, referee)
MAX_TRACK_BYTES = 1024 * 1024       # the track message (up to MAX_GATES gates)
MAX_HEADER_BYTES = 4096             # a frame's attachment header
MAX_JSON_DEPTH = 16                 # nesting of arrays / objects in any JSON message
MAX_FRAME_SIDE = 4096               # px, width and height of a frame
MAX_STRING = 4096                   # characters of a status text or a referee detail
MAX_GATES = 10000                   # gates in a track message
CAMERA_RATE_HZ = 15.0               # frames per second of sim time where a mission's [camera] rate_hz is not given
CAMERA_RATE_RANGE_HZ = (0.1, 240.0)  # the rates a mission may give (the bridge refuses others)
INT_RANGE = (0, 2**63)              # seq and stamp_ns: [0, 2**63)


def _reject_constant(name: str):
    raise WireError(f"non-finite number {name} in JSON", "range")


def _finite_float(text: str) -> float:
    x = float(text)
    if not math.isfinite(x):
        raise WireError(f"number {text[:32]} out of float range", "range")
    return x


def _int_literal(text: str) -> int:
    if len(text) > 40:             # far beyond 2**63; also never reaches Python's 4300-digit guard
        raise WireError(f"integer of {len(text)} digits", "range")
    return int(text)


def _depth_ok(obj, limit: int) -> bool:
    stack = [(obj, 1)]
    while stack:
        o, d = stack.pop()
        if isinstance(o, (list, dict)):
            if d > limit:
                return False
            stack.extend((v, d + 1) for v in (o.values() if isinstance(o, dict) else o))
    return True


def _loads(data, max_bytes: int, what: str):
    """JSON text of at most ``max_bytes`` bytes and MAX_JSON_DEPTH levels, finite numbers only."""
    try:
        data = bytes(data)
    except (TypeError, ValueError) as e:
        raise WireError(f"{what}: payload is not bytes: {e}", "type") from None
    if len(data) > max_bytes:
        raise WireError(f"{what} of {len(data)} bytes, at most {max_bytes}", "size")
    try:
        obj = json.loads(data.decode("utf-8"), parse_constant=_reject_constant, parse_float=_finite_float,
                         parse_int=_int_literal)
    except WireError as e:
        raise WireError(f"{what}: {e}", e.reason) from None
    except RecursionError:
        raise WireError(f"{what}: nested deeper than {MAX_JSON_DEPTH}", "depth") from None
    except (ValueError, TypeError, OverflowError, MemoryError) as e:      # UnicodeDecodeError is a ValueError
        raise WireError(f"{what}: not JSON: {str(e)[:200]}", "json") from None
    if not _depth_ok(obj, MAX_JSON_DEPTH):
        raise WireError(f"{what}: nested deeper than {MAX_JSON_DEPTH}", "depth")
    return obj


def _field(d: dict, key: str, what: str):
    if key not in d:
        raise WireError(f"{what}: missing {key!r}", "field")
    return d[key]


def _int(d: dict, key: str, what: str, lo: int = INT_RANGE[0], hi: int = INT_RANGE[1]) -> int:
    """An integer field in [lo, hi) (an integral float such as 3.0 counts)."""
    v = _field(d, key, what)
    if isinstance(v, float) and v.is_integer():
        v = int(v)
    if isinstance(v, bool) or not isinstance(v, int):
        raise WireError(f"{what}: {key} must be an integer, got {type(v).__name__}", "type")
    if not lo <= v < hi:
        raise WireError(f"{what}: {key} {v} out of [{lo}, {hi})", "range")
    return v


def _str(d: dict, key: str, what: str, default: str | None = None, max_len: int = MAX_STRING) -> str:
    v = d.get(key, default) if default is not None else _field(d, key, what)
    if not isinstance(v, str):
        raise WireError(f"{what}: {key} must be a string, got {type(v).__name__}", "type")
    if len(v) > max_len:
        raise WireError(f"{what}: {key} of {len(v)} characters, at most {max_len}", "size")
    return v


def _floats(v, n: int, what: str, key: str) -> list[float]:
    """Exactly n finite numbers."""
    if not isinstance(v, list) or len(v) != n:
        raise WireError(f"{what}: {key} must be a list of {n} numbers", "type")
    out = []
    for x in v:
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise WireError(f"{what}: {key} must hold numbers, got {type(x).__name__}", "type")
        try:
            f = float(x)
        except OverflowError:
            raise WireError(f"{what}: {key} value out of float range", "range") from None
        if not math.isfinite(f):
            raise WireError(f"{what}: {key} values must be finite", "range")
        out.append(f)
    return out


def _number(d: dict, key: str, what: str) -> float:
    return _floats([_field(d, key, what)], 1, what, key)[0]


@dataclass(frozen=True)
class FrameHeader:
    seq: int
    stamp_ns: int
    width: int
    height: int
    encoding: str = ENCODING_RGB8

    def to_json(self) -> bytes:
        return json.dumps({"seq": self.seq, "stamp_ns": self.stamp_ns, "width": self.width,
                           "height": self.height, "encoding": self.encoding}).encode()


def encode_frame(seq: int, stamp_ns: int, image: np.ndarray) -> tuple[bytes, bytes]:
    """(payload, attachment) for one HxWx3 uint8 RGB image."""
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise WireError(f"frame must be HxWx3 uint8, got {image.shape} {image.dtype}")
    h, w, _ = image.shape
    return np.ascontiguousarray(image).tobytes(), FrameHeader(seq, stamp_ns, w, h).to_json()


# FrameHeader.to_json's own spelling, read without the JSON parser (18 -> 4 us back to back, 141 -> 97 us after an
# idle gap, on every frame's path); a header spelled any other way, or out of bounds, goes through the parser,
# which says what is wrong.
_BRIDGE_HEADER = re.compile(rb'\{"seq": (0|[1-9][0-9]{0,18}), "stamp_ns": (0|[1-9][0-9]{0,18}), '
                            rb'"width": ([1-9][0-9]{0,3}), "height": ([1-9][0-9]{0,3}), "encoding": "rgb8"\}')


def decode_frame(payload: bytes, attachment: bytes | None) -> tuple[FrameHeader, np.ndarray]:
    """Validate header and size; the image is a read-only view of the payload.

    Bounds: header at most MAX_HEADER_BYTES of JSON; seq and stamp_ns integers in [0, 2**63); width and height
    in [1, MAX_FRAME_SIDE]; encoding "rgb8"; payload exactly width * height * 3 bytes."""
    m = _BRIDGE_HEADER.fullmatch(attachment) if type(attachment) is bytes else None
    if m is not None:
        seq, stamp_ns, width, height = map(int, m.groups())
        if seq < INT_RANGE[1] and stamp_ns < INT_RANGE[1] and width <= MAX_FRAME_SIDE and height <= MAX_FRAME_SIDE:
            return _frame_image(FrameHeader(seq, stamp_ns, width, height), payload)
    return _frame_image(decode_frame_header(attachment), payload)


def decode_frame_header(attachment: bytes | None) -> FrameHeader:
    """A frame's attachment through the JSON parser (decode_frame's bounds)."""
    if attachment is None:
        raise WireError("frame has no attachment header", "field")
    d = _loads(attachment, MAX_HEADER_BYTES, "frame header")
    if not isinstance(d, dict):
        raise WireError("frame header must be a JSON object", "type")
    what = "frame header"
    header = FrameHeader(_int(d, "seq", what), _int(d, "stamp_ns", what),
                         _int(d, "width", what, 1, MAX_FRAME_SIDE + 1), _int(d, "height", what, 1, MAX_FRAME_SIDE + 1),
                         _str(d, "encoding", what, max_len=32))
    if header.encoding != ENCODING_RGB8:
        raise WireError(f"unsupported encoding {header.encoding!r}, expected {ENCODING_RGB8!r}", "encoding")
    return header


def _frame_image(header: FrameHeader, payload: bytes) -> tuple[FrameHeader, np.ndarray]:
    expected = header.width * header.height * 3
    try:
        payload = bytes(payload)
    except (TypeError, ValueError) as e:
        raise WireError(f"frame payload is not bytes: {e}", "type") from None
    if len(payload) != expected:
        raise WireError(f"payload is {len(payload)} bytes, header says {expected}", "size")
    image = np.frombuffer(payload, np.uint8).reshape(header.height, header.width, 3)
    return header, image


def encode_json(obj: dict) -> bytes:
    return json.dumps(obj, separators=(",", ":")).encode()


def decode_json(payload: bytes, max_bytes: int = MAX_JSON_BYTES) -> dict:
    """A JSON object of at most ``max_bytes`` bytes, MAX_JSON_DEPTH levels and finite numbers, or WireError."""
    d = _loads(payload, max_bytes, "JSON message")
    if not isinstance(d, dict):
        raise WireError("message must be a JSON object", "type")
    return d


def encode_ack(seq: int, stamp_ns: int, setpoint: list[float] | None = None) -> bytes:
    return encode_json({"seq": int(seq), "stamp_ns": int(stamp_ns),
                        "setpoint": None if setpoint is None else [float(x) for x in setpoint]})


@dataclass(frozen=True)
class Ack:
    seq: int
    stamp_ns: int
    setpoint: list[float] | None      # [vx, vy, vz, yaw_rate], finite


def decode_ack_message(payload: bytes) -> Ack:
    """A lockstep ack: seq and stamp_ns in [0, 2**63), setpoint null or 4 finite numbers."""
    d = decode_json(payload)
    sp = d.get("setpoint")
    return Ack(_int(d, "seq", "ack"), _int(d, "stamp_ns", "ack"),
               None if sp is None else _floats(sp, 4, "ack", "setpoint"))


def decode_ack(payload: bytes) -> tuple[int, list[float] | None]:
    """(seq, setpoint or None) of a lockstep ack (see decode_ack_message)."""
    a = decode_ack_message(payload)
    return a.seq, a.setpoint


def encode_no_frame(seq: int, stamp_ns: int) -> bytes:
    return encode_json({"seq": int(seq), "stamp_ns": int(stamp_ns)})


def decode_no_frame(payload: bytes) -> tuple[int, int]:
    """(seq, stamp_ns) of a lockstep frame slot with no frame, each in [0, 2**63)."""
    d = decode_json(payload)
    return _int(d, "seq", "no_frame"), _int(d, "stamp_ns", "no_frame")


def decode_status(payload: bytes) -> dict:
    """A bridge or companion status: stamp_ns in [0, 2**63), kind and text strings (text may be absent);
    other fields are passed on as decoded (bounded by decode_json)."""
    d = decode_json(payload)
    d["stamp_ns"] = _int(d, "stamp_ns", "status")
    d["kind"] = _str(d, "kind", "status", max_len=64)
    d["text"] = _str(d, "text", "status", default="")
    return d


def decode_pose(payload: bytes) -> dict:
    """A ground-truth pose: stamp_ns and seq (None when absent) in [0, 2**63), pos_ned and vel_ned 3, quat_wxyz 4
    finite numbers."""
    d = decode_json(payload)
    return {"stamp_ns": _int(d, "stamp_ns", "pose"), "seq": _int(d, "seq", "pose") if "seq" in d else None,
            "pos_ned": _floats(_field(d, "pos_ned", "pose"), 3, "pose", "pos_ned"),
            "quat_wxyz": _floats(_field(d, "quat_wxyz", "pose"), 4, "pose", "quat_wxyz"),
            "vel_ned": _floats(_field(d, "vel_ned", "pose"), 3, "pose", "vel_ned")}


def decode_referee(payload: bytes) -> dict:
    """A referee event: stamp_ns in [0, 2**63), kind a string, detail (if any) a string; other fields as decoded."""
    d = decode_json(payload)
    d["stamp_ns"] = _int(d, "stamp_ns", "referee event")
    d["kind"] = _str(d, "kind", "referee event", max_len=64)
    if "detail" in d:
        d["detail"] = "" if d["detail"] is None else _str(d, "detail", "referee event")
    return d


def referee_text(event: dict) -> str:
    """A referee event for people, as the bridge's console, the companion's and its flight log say it
    ("gate_passed: gate 0 offset 0.16 m (lap 1)"); an event without a detail lists its fields. Programs read the
    JSON."""
    kind = str(event.get("kind", "?"))
    detail = event.get("detail") or ", ".join(f"{k}={v}" for k, v in event.items()
                                              if k not in ("kind", "stamp_s", "stamp_ns", "detail"))
    lap = f" (lap {event['lap']})" if kind == "gate_passed" and "lap" in event else ""
    return f"{kind}: {detail}{lap}" if detail else f"{kind}{lap}"


class Rejects:
    """Counts rejected messages by reason and logs at most one line per reason per ``period_s``: a flood of
    malformed messages costs a counter, never the log or the process. Safe to call from Zenoh's threads."""

    def __init__(self, what: str, log: Callable[[str], None], period_s: float = 5.0):
        import threading

        self.what, self.log, self.period_s = what, log, period_s
        self.counts: Counter[str] = Counter()
        self._next_log: dict[str, float] = {}
        self._lock = threading.Lock()

    def __call__(self, reason: str, detail: str) -> None:
        now = time.monotonic()
        with self._lock:
            self.counts[reason] += 1
            n = self.counts[reason]
            if now < self._next_log.get(reason, 0.0):
                return
            self._next_log[reason] = now + self.period_s
        try:
            self.log(f"{self.what} rejected ({reason}, {n} so far): {detail[:300]}")
        except Exception:                  # noqa: BLE001 - a log sink must not turn a reject into a crash
            pass

    def error(self, e: WireError) -> None:
        self(e.reason, str(e))

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())


TRACK_REPUBLISH_S = 2.0     # wall time between the bridge's track messages


@dataclass(frozen=True)
class TrackInfo:
    """The track message decoded: gate i is row i. Ground truth for logs and scoring only."""
    name: str
    centers_ned: np.ndarray       # (G, 3) m, centre of each opening
    yaws_rad: np.ndarray          # (G,) direction of travel through each gate, NED heading
    inner_m: np.ndarray           # (G,) side of the square opening
    outer_m: np.ndarray           # (G,) outer side of the frame
    camera_hfov_deg: float | None = None
    camera_size: tuple[int, int] | None = None     # (width, height) px


def encode_track(name: str, gates: Iterable[tuple[Iterable[float], float]], inner_m: float, outer_m: float,
                 camera: dict | None = None) -> bytes:
    """The track message from (center_ned, yaw_rad) pairs; ``camera`` e.g. {"width", "height", "hfov_deg"}."""
    out = {"name": str(name), "gates": [{"center_ned": [float(x) for x in c], "yaw_rad": float(y),
                                         "inner_m": float(inner_m), "outer_m": float(outer_m)} for c, y in gates]}
    if camera is not None:
        out["camera"] = {k: float(v) if k == "hfov_deg" else int(v) for k, v in camera.items()}
    return encode_json(out)


def decode_track(payload: bytes) -> TrackInfo:
    """Validate a track message: at most MAX_GATES gates, each a 3-vector centre and finite yaw, 0 < inner < outer;
    camera (if any) with 0 < hfov_deg < 180 and width, height in [1, MAX_FRAME_SIDE]; at most MAX_TRACK_BYTES."""
    d = decode_json(payload, MAX_TRACK_BYTES)
    gates = _field(d, "gates", "bad track")
    if not isinstance(gates, list) or len(gates) > MAX_GATES:
        raise WireError(f"bad track: gates must be a list of at most {MAX_GATES}", "type")
    if not all(isinstance(g, dict) for g in gates):
        raise WireError("bad track: each gate must be an object", "type")
    what = "bad track"
    centers = np.array([_floats(_field(g, "center_ned", what), 3, what, "center_ned") for g in gates],
                       dtype=float).reshape(len(gates), 3)
    yaws = np.array([_number(g, "yaw_rad", what) for g in gates], dtype=float).reshape(len(gates))
    inner = np.array([_number(g, "inner_m", what) for g in gates], dtype=float).reshape(len(gates))
    outer = np.array([_number(g, "outer_m", what) for g in gates], dtype=float).reshape(len(gates))
    camera = d.get("camera")
    hfov = size = None
    if camera is not None:
        if not isinstance(camera, dict):
            raise WireError("bad track: camera must be an object", "type")
        hfov = _number(camera, "hfov_deg", what)
        size = (_int(camera, "width", what, 1, MAX_FRAME_SIDE + 1), _int(camera, "height", what, 1, MAX_FRAME_SIDE + 1))
        if not 0.0 < hfov < 180.0:
            raise WireError(f"bad track: bad camera hfov_deg {hfov}", "range")
    if np.any(inner <= 0) or np.any(outer <= inner):
        raise WireError("bad track: need 0 < inner_m < outer_m", "range")
    return TrackInfo(_str(d, "name", what, default="", max_len=256), centers, yaws, inner, outer, hfov, size)
