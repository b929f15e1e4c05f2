"""Wire formats between sim_bridge and companion, defined once; both sides import this module.

Key expressions (``<vehicle>`` is the mission's vehicle name, default ``f450``):

- ``sim/<vehicle>/camera/front``: payload raw rgb8 bytes, row-major HxWx3; attachment UTF-8 JSON
  ``{"seq", "stamp_ns", "width", "height", "encoding"}`` (stamp_ns is sim time).
- ``sim/<vehicle>/pose``: JSON ground truth ``{"stamp_ns", "pos_ned", "quat_wxyz", "vel_ned"}``; logs and scoring only.
- ``sim/<vehicle>/referee``: JSON events ``{"stamp_ns", "kind", ...}``; the last one has kind ``"summary"``.
- ``companion/<vehicle>/ack``: JSON ``{"seq", "stamp_ns", "setpoint"}``, sent in lockstep after the setpoint
  for frame seq went out over MAVLink; ``setpoint`` is that body-velocity command [vx, vy, vz, yaw_rate] or null,
  so the bridge can wait until it has arrived.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass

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


def ack_key(vehicle: str) -> str:
    return f"companion/{vehicle}/ack"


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
