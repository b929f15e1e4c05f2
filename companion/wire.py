"""Wire formats between sim_bridge and companion, defined once; both sides import this module.

Key expressions (``<vehicle>`` is the mission's vehicle name, default ``f450``):

- ``sim/<vehicle>/camera/front``: payload raw rgb8 bytes, row-major HxWx3; attachment UTF-8 JSON
  ``{"seq", "stamp_ns", "width", "height", "encoding"}`` (stamp_ns is sim time).
- ``sim/<vehicle>/pose``: JSON ground truth ``{"stamp_ns", "pos_ned", "quat_wxyz", "vel_ned"}``; logs and scoring only.
- ``sim/<vehicle>/referee``: JSON events ``{"stamp_ns", "kind", ...}``; the last one has kind ``"summary"``.
- ``sim/<vehicle>/status``: JSON bridge status ``{"stamp_ns", "kind", "text"}``: kind ``"ready"`` once the links are
  open (stamp 0), ``"vehicle"`` for the autopilot's events (text e.g. ``"armed"``, ``"mode OFFBOARD"``).
- ``companion/<vehicle>/status``: JSON daemon status ``{"stamp_ns", "kind", "text", ...}``: kind ``"phase"`` with
  ``"phase"`` (the mission pilot's phase), ``"mission_end"`` with ``"reason"`` and ``"action"``, ``"flight_log"``
  with ``"path"`` and ``"complete"`` once the .rrd is closed.
  Processes report to each other on these topics, never through parsed console output.
- ``sim/<vehicle>/track``: JSON ground truth ``{"name", "gates": [{"center_ned", "yaw_rad", "inner_m", "outer_m"}],
  "camera": {"width", "height", "hfov_deg"}}``, the track and camera as the bridge renders them, published at start
  and again every ``TRACK_REPUBLISH_S`` of wall time for a late subscriber; logs and scoring only, never to fly by.
- ``companion/<vehicle>/ack``: JSON ``{"seq", "stamp_ns", "setpoint"}``, sent in lockstep after the setpoint
  for frame seq went out over MAVLink; ``setpoint`` is that body-velocity command [vx, vy, vz, yaw_rate] or null,
  so the bridge can wait until it has arrived.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass
from typing import Iterable

import numpy as np

ENCODING_RGB8 = "rgb8"


def valid_vehicle_name(vehicle: str) -> bool:
    """A vehicle name is one key chunk: ASCII letters, digits, '_' or '-'."""
    return bool(re.fullmatch(r"[A-Za-z0-9_-]+", vehicle))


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
    return ""


def open_session(connect: Iterable[str] = (), listen: Iterable[str] = ()):
    """A Zenoh peer session on explicit endpoints only (no multicast scouting: nothing joins by accident)."""
    import zenoh

    connect, listen = list(connect), list(listen)
    if not connect and not listen:
        raise ValueError("open_session needs at least one endpoint to connect to or listen on")
    for e in connect + listen:
        if endpoint_problem(e):
            raise ValueError(endpoint_problem(e))
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    return zenoh.open(conf)


class WireError(ValueError):
    """A message that does not follow its format; the message says which part is wrong."""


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


def decode_frame(payload: bytes, attachment: bytes | None) -> tuple[FrameHeader, np.ndarray]:
    """Validate header and size; the image is a read-only view of the payload."""
    if attachment is None:
        raise WireError("frame has no attachment header")
    try:
        d = json.loads(bytes(attachment).decode())
        header = FrameHeader(int(d["seq"]), int(d["stamp_ns"]), int(d["width"]), int(d["height"]),
                             str(d["encoding"]))
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as e:
        raise WireError(f"bad frame header: {e}") from None
    if header.encoding != ENCODING_RGB8:
        raise WireError(f"unsupported encoding {header.encoding!r}, expected {ENCODING_RGB8!r}")
    if not (0 < header.width <= 4096 and 0 < header.height <= 4096):
        raise WireError(f"bad frame size {header.width}x{header.height}")
    expected = header.width * header.height * 3
    if len(payload) != expected:
        raise WireError(f"payload is {len(payload)} bytes, header says {expected}")
    image = np.frombuffer(payload, np.uint8).reshape(header.height, header.width, 3)
    return header, image


def encode_json(obj: dict) -> bytes:
    return json.dumps(obj, separators=(",", ":")).encode()


def decode_json(payload: bytes) -> dict:
    try:
        d = json.loads(bytes(payload).decode())
    except (ValueError, UnicodeDecodeError) as e:
        raise WireError(f"not a JSON message: {e}") from None
    if not isinstance(d, dict):
        raise WireError("message must be a JSON object")
    return d


def encode_ack(seq: int, stamp_ns: int, setpoint: list[float] | None = None) -> bytes:
    return encode_json({"seq": int(seq), "stamp_ns": int(stamp_ns),
                        "setpoint": None if setpoint is None else [float(x) for x in setpoint]})


def decode_ack(payload: bytes) -> tuple[int, list[float] | None]:
    """(seq, setpoint or None) of a lockstep ack."""
    d = decode_json(payload)
    try:
        seq = int(d["seq"])
        sp = d.get("setpoint")
        if sp is not None:
            sp = [float(x) for x in sp]
            if len(sp) != 4:
                raise ValueError("setpoint must have 4 values")
    except (KeyError, TypeError, ValueError) as e:
        raise WireError(f"bad ack: {e}") from None
    return seq, sp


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
    """Validate a track message: finite numbers, 3-vector centres, 0 < inner < outer."""
    d = decode_json(payload)
    try:
        gates = d["gates"]
        if not isinstance(gates, list):
            raise TypeError("gates must be a list")
        centers = np.array([g["center_ned"] for g in gates], dtype=float).reshape(len(gates), 3)
        yaws = np.array([g["yaw_rad"] for g in gates], dtype=float).reshape(len(gates))
        inner = np.array([g["inner_m"] for g in gates], dtype=float).reshape(len(gates))
        outer = np.array([g["outer_m"] for g in gates], dtype=float).reshape(len(gates))
        camera = d.get("camera")
        hfov = size = None
        if camera is not None:
            hfov = float(camera["hfov_deg"])
            size = (int(camera["width"]), int(camera["height"]))
            if not (0.0 < hfov < 180.0 and size[0] > 0 and size[1] > 0):
                raise ValueError(f"bad camera {camera}")
    except (KeyError, TypeError, ValueError) as e:
        raise WireError(f"bad track: {e}") from None
    if not all(np.all(np.isfinite(a)) for a in (centers, yaws, inner, outer)):
        raise WireError("bad track: gate values must be finite")
    if np.any(inner <= 0) or np.any(outer <= inner):
        raise WireError("bad track: need 0 < inner_m < outer_m")
    return TrackInfo(str(d.get("name", "")), centers, yaws, inner, outer, hfov, size)
