"""The vehicle's MAVLink endpoint: PX4 SITL's offboard link, as far as MAVSDK and ground stations rely on it.

One plain UDP socket. Everything we send goes to ``target`` (PX4 SITL's companion port 14540 by default);
peers answer to our socket. MAVLink 2 through pymavlink's encoder. Inbound datagrams are parsed one at a time,
so a truncated packet never swallows the next one. Bad input is dropped with one rate-limited log line per kind;
``poll()`` never raises. SET_POSITION_TARGET_LOCAL_NED becomes the named setpoints of ``setpoints.py`` here
(the only place MAVLink frame numbers and type masks appear); the telemetry encoders are ``mavlink_telemetry.py``.

Timing: HEARTBEAT at 1 Hz of wall time (links stay alive while the clock is paused in lockstep), plus one
immediately on every change of mode, armed state or system status, so a mode switch is seen at once. The other
streams run on sim time, so in lockstep they keep their rate per simulated second, each on the multiples of its
interval: streams of one rate share a datagram however MAVSDK set their rates (one by one, ticks apart).
"""
from __future__ import annotations

import math
import socket
import struct
import time
from functools import partial
from typing import Callable, Collection

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.autopilot import Autopilot
from sim_bridge.faults import DelayLine
from sim_bridge.mavlink_telemetry import Telemetry
from sim_bridge.offboard import setpoint_body
from sim_bridge.setpoints import Frame, OffboardSetpoint, PositionNed, TrajectorySetpoint, VelocityBody, VelocityNed

Log = Callable[[str], None]

# Streams and their default intervals in seconds of sim time (PX4 SITL's onboard link sends 50 Hz attitude
# and position). Changed by MAV_CMD_SET_MESSAGE_INTERVAL; None means off.
DEFAULT_INTERVALS: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 0.2,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 0.02,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 0.02,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.02,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.02,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 1.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.2,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 0.2,
    mavlink.MAVLINK_MSG_ID_ALTITUDE: 0.1,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
}
HEARTBEAT_PERIOD_S = 1.0
# A stream falls due at the multiples of its interval, so the streams of one rate (and of rates that divide each
# other) go out at the same tick in one datagram, whenever each was started or changed: one send and one wake-up
# of the receiver instead of several. A tick a rounding error short of a multiple counts as on it.
GRID_SLACK_S = 1e-6
MIN_INTERVAL_S = 0.001          # faster requests are clamped; we send at most once per update() anyway
LOG_EVERY_S = 5.0               # one line per kind of bad input in this period
MAX_DATAGRAMS_PER_POLL = 512    # a flood cannot starve the physics loop

FORCE_MAGIC = 21196                                           # MAV_CMD_COMPONENT_ARM_DISARM param2: force
PARAM_TYPE_REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
PARAM_TYPE_INT32 = mavlink.MAV_PARAM_TYPE_INT32
# Bytewise integer encodings (PX4): the integer's bytes sit in the float's bytes, little endian.
_INT_FORMATS = {mavlink.MAV_PARAM_TYPE_UINT8: "<B", mavlink.MAV_PARAM_TYPE_INT8: "<b",
                mavlink.MAV_PARAM_TYPE_UINT16: "<H", mavlink.MAV_PARAM_TYPE_INT16: "<h",
                mavlink.MAV_PARAM_TYPE_UINT32: "<I", mavlink.MAV_PARAM_TYPE_INT32: "<i"}
_TYPE_MASK_FIELDS = (("x", 0x1), ("y", 0x2), ("z", 0x4), ("vx", 0x8), ("vy", 0x10), ("vz", 0x20),
                     ("afx", 0x40), ("afy", 0x80), ("afz", 0x100), ("yaw", 0x400), ("yaw_rate", 0x800))
_IGNORE_POS, _IGNORE_VEL, _IGNORE_ACC, _IGNORE_YAW, _IGNORE_YAW_RATE = 0x7, 0x38, 0x1C0, 0x400, 0x800
_FIELD_BITS = _IGNORE_POS | _IGNORE_VEL | _IGNORE_ACC | _IGNORE_YAW | _IGNORE_YAW_RATE    # the rest mean nothing here
_VELOCITY_YAW_RATE = _IGNORE_POS | _IGNORE_ACC | _IGNORE_YAW         # 1479: MAVSDK set_velocity_body
_POSITION_YAW = _IGNORE_VEL | _IGNORE_ACC | _IGNORE_YAW_RATE          # 2552: MAVSDK set_position_ned
_FRAMES = {mavlink.MAV_FRAME_LOCAL_NED: Frame.NED, mavlink.MAV_FRAME_BODY_NED: Frame.BODY}


def int_to_param_float(value: int) -> float:
    """PX4's bytewise encoding of an INT32 parameter in PARAM_VALUE.param_value."""
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def param_float_to_int(value: float, param_type: int = PARAM_TYPE_INT32) -> int:
    """Inverse of the bytewise encoding, for any MAVLink integer parameter type."""
    fmt = _INT_FORMATS[param_type]
    raw = struct.pack("<f", value)
    return struct.unpack(fmt, raw[:struct.calcsize(fmt)])[0]


def setpoint_from_mavlink(msg) -> tuple[OffboardSetpoint | None, str]:
    """SET_POSITION_TARGET_LOCAL_NED as a named setpoint, or None and why not (the autopilot checks the values).

    Frames LOCAL_NED and BODY_NED; a set type_mask bit ignores that field, and an ignored component of a used
    vector reads 0, as in PX4. MAVSDK's velocity + yaw rate and position + yaw masks become VelocityBody /
    VelocityNed / PositionNed, any other mix a TrajectorySetpoint.
    """
    frame, mask = _FRAMES.get(msg.coordinate_frame), msg.type_mask
    if frame is None:
        return None, f"setpoint refused: frame {msg.coordinate_frame!r} not supported (1 LOCAL_NED, 8 BODY_NED)"
    if isinstance(mask, bool) or not isinstance(mask, (int, np.integer)) or not 0 <= mask <= 0xFFFF:
        return None, f"setpoint refused: type_mask must be an integer in [0, 65535], got {mask!r}"
    no_pos, no_vel, no_acc = (mask & bits == bits for bits in (_IGNORE_POS, _IGNORE_VEL, _IGNORE_ACC))
    if no_pos and no_vel and no_acc:
        return None, "setpoint refused: type_mask must use position, velocity or acceleration"
    f = {name: 0.0 if mask & bit else float(getattr(msg, name)) for name, bit in _TYPE_MASK_FIELDS}
    used = mask & _FIELD_BITS
    if used == _VELOCITY_YAW_RATE:
        named = VelocityBody if frame is Frame.BODY else VelocityNed
        return named(f["vx"], f["vy"], f["vz"], f["yaw_rate"]), "ok"
    if used == _POSITION_YAW and frame is Frame.NED:
        return PositionNed(f["x"], f["y"], f["z"], f["yaw"]), "ok"
    return TrajectorySetpoint(None if no_pos else (f["x"], f["y"], f["z"]),
                              None if no_vel else (f["vx"], f["vy"], f["vz"]),
                              None if no_acc else (f["afx"], f["afy"], f["afz"]),
                              None if mask & _IGNORE_YAW else f["yaw"],
                              None if mask & _IGNORE_YAW_RATE else f["yaw_rate"], frame), "ok"


_SETPOINT = mavlink.MAVLink_set_position_target_local_ned_message
_SETPOINT_CRC_EXTRA = bytes((_SETPOINT.crc_extra,))
_SETPOINT_SIZE = _SETPOINT.unpacker.size


def one_setpoint(data: bytes):
    """The datagram as the one unsigned MAVLink 2 SET_POSITION_TARGET_LOCAL_NED it holds (a pymavlink message),
    else None.

    That is MAVSDK's offboard stream, one message per datagram, and the one message on a frame's path to the
    vehicle: read here with pymavlink's own layout, field order and CRC but without its byte-stream parser,
    which costs three times as much back to back. Anything else, or anything off (signed, cut short, more than
    one message, a bad CRC), is None and goes through the parser, which says what was wrong.
    """
    n = len(data)
    if (n < 12 or data[0] != mavlink.PROTOCOL_MARKER_V2 or data[2] != 0 or data[1] + 12 != n
            or data[1] > _SETPOINT_SIZE or data[7] != _SETPOINT.id or data[8] or data[9]):
        return None
    crc = mavlink.x25crc(data[1:n - 2])
    crc.accumulate(_SETPOINT_CRC_EXTRA)
    if crc.crc != data[n - 2] | data[n - 1] << 8:
        return None
    fields = _SETPOINT.unpacker.unpack(data[10:n - 2] + bytes(_SETPOINT_SIZE - data[1]))   # MAVLink 2 trims zeros
    msg = _SETPOINT(*(fields[i] for i in _SETPOINT.orders))
    msg._header = mavlink.MAVLink_header(_SETPOINT.id, 0, data[3], data[1], data[4], data[5], data[6])
    return msg


def bind_udp(bind: tuple[str, int], avoid: Collection[int]) -> socket.socket:
    """A non-blocking UDP socket bound to ``bind``; on port 0, never one of ``avoid`` (the ports the mission's
    companions listen on: a launcher that probed a free port for a companion releases it before the companion
    binds it, and the kernel may give it to us meanwhile; the companion could then not bind it, and its frame
    would be waited for at t = 0)."""
    held: list[socket.socket] = []     # rejected ports stay bound until we have one: at most len(avoid) tries
    try:
        while True:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                s.bind(bind)
            except OSError:
                s.close()
                raise
            if bind[1] != 0 or s.getsockname()[1] not in avoid:
                s.setblocking(False)
                return s
            held.append(s)
    finally:
        for s in held:
            s.close()


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


class _UdpWriter:
    """The ``file`` pymavlink's encoder writes to: one datagram per message, except that between ``hold()``
    and ``flush()`` (a tick's due streams) the messages share datagrams, as PX4 packs its UDP stream (MAVSDK
    and pymavlink parse every message of a datagram): a send call costs more than the packing."""

    MAX_DATAGRAM = 1200          # bytes held before they go: under any Ethernet MTU

    def __init__(self, endpoint: "MavlinkEndpoint"):
        self.endpoint = endpoint
        self._held: list[bytes] | None = None
        self._size = 0

    def hold(self) -> None:
        self._held, self._size = [], 0

    def flush(self) -> None:
        held, self._held = self._held, None
        if held:
            self._send(b"".join(held))

    def write(self, buf: bytes) -> None:
        if self._held is None:
            self._send(buf)
            return
        self._held.append(buf)
        self._size += len(buf)
        if self._size >= self.MAX_DATAGRAM:
            self.flush()
            self.hold()

    def _send(self, buf: bytes) -> None:
        ep = self.endpoint
        if ep.link_faults is None:
            ep._sendto(buf)
            return
        t, drop, delay = ep.link_faults("down")
        for b in ep._down.send(t, buf, drop, delay):
            ep._sendto(b)


class MavlinkEndpoint:
    """Maps MAVLink from the companion or a ground station onto Autopilot calls, and state onto telemetry."""

    def __init__(self, autopilot: Autopilot, target: tuple[str, int] = ("127.0.0.1", 14540),
                 bind: tuple[str, int] = ("127.0.0.1", 0), sysid: int = 1, compid: int = 1,
                 log: Callable[[str], None] | None = None, avoid_ports: Collection[int] = ()):
        if not (1 <= sysid <= 254 and 1 <= compid <= 255):
            raise ValueError(f"sysid must be 1-254 and compid 1-255, got {sysid}/{compid}")
        self.autopilot = autopilot
        self.target = (str(target[0]), int(target[1]))
        self.sysid, self.compid = sysid, compid
        self.log: Log = log or (lambda s: None)
        # [faults.link]: direction -> (sim s, drop, delay_s), set by the bridge; None: a perfect link
        self.link_faults: Callable[[str], tuple[float, bool, float]] | None = None
        self._up, self._down = DelayLine(), DelayLine()
        self._heard: tuple | None = None     # the newest setpoint come in (last_setpoint)
        self.setpoints_heard = 0               # setpoints come in and checked, all told
        self._sock = bind_udp((str(bind[0]), int(bind[1])), {int(target[1]), *avoid_ports})
        self.local_port: int = self._sock.getsockname()[1]
        self._writer = _UdpWriter(self)
        self._mav = mavlink.MAVLink(self._writer, srcSystem=sysid, srcComponent=compid)
        self._telemetry = tm = Telemetry(self._mav, autopilot, sysid)
        self._parser = self._new_parser()
        self.setpoints_received = 0
        self._intervals: dict[int, float | None] = dict(DEFAULT_INTERVALS)
        self._next_due: dict[int, float] = {mid: 0.0 for mid in self._intervals}
        self._earliest_due = 0.0
        self._last_sim_t = -math.inf
        self._last_raw_sim_t = -math.inf
        self._last_wall = 0.0
        self._paused_s = 0.0                       # wall seconds the sim stood still, added to the stream clock
        self._next_heartbeat = -math.inf
        self._announced: tuple[int, bool, int] | None = None
        self._events_sent = len(getattr(autopilot, "events", ()))
        self._last_log: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._peers: set[tuple[int, int]] = set()
        self._after_ack: list[Callable] = []
        self._text_id = 0
        self._param_names = autopilot.params.names()
        self._param_index = {n: i for i, n in enumerate(self._param_names)}
        self._commands = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink.MAV_CMD_NAV_LAND: lambda p, f: self.autopilot.land(),
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda p, f: self.autopilot.return_to_launch(),
            mavlink.MAV_CMD_NAV_LOITER_UNLIM: lambda p, f: self.autopilot.hold(),
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_message_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: lambda p, f: self._send_after_ack(tm.autopilot_version),
            mavlink.MAV_CMD_GET_HOME_POSITION: lambda p, f: self._send_after_ack(tm.home_position),
        }
        self._producers: dict[int, Callable] = {
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: tm.sys_status,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: tm.attitude,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: tm.attitude_quaternion,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: tm.local_position,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: tm.global_position,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: tm.home_position,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: tm.extended_sys_state,
            mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: tm.gps_raw,
            mavlink.MAVLINK_MSG_ID_ALTITUDE: tm.altitude,
            mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: tm.battery_status,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: tm.autopilot_version,
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
        }
        self._handlers = {
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_ATTITUDE_TARGET": self._on_attitude_target,
            "PARAM_REQUEST_LIST": self._on_param_list,
            "PARAM_REQUEST_READ": self._on_param_read,
            "PARAM_SET": self._on_param_set,
            "PING": self._on_ping,
            "TIMESYNC": self._on_timesync,
        }

    # --- public ----------------------------------------------------------------------------------
    def fileno(self) -> int:
        return self._sock.fileno()

    def poll(self) -> int:
        """Handle every pending datagram without blocking; returns how many messages were handled."""
        handled = 0
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as e:
                self._warn("recv", f"mavlink: receive failed: {e}")
                break
            calls = self._receive(data, addr)
            if self.link_faults is None:
                handled += self._run(calls, addr)
            else:
                t, drop, delay = self.link_faults("up")
                for d in self._up.send(t, (calls, addr), drop, delay):
                    handled += self._run(*d)
        if self.link_faults is not None:
            for d in self._up.due(self.link_faults("up")[0]):
                handled += self._run(*d)
        try:
            self._announce_changes()
        except Exception as e:
            self._warn("internal", f"mavlink: error sending heartbeat: {type(e).__name__}: {e}")
        return handled

    def last_setpoint(self) -> tuple[float, float, float, float] | None:
        """(vx, vy, vz, yaw_rate) of the newest setpoint come in and checked (``setpoint_body``), in a mission with
        link faults before the fault dropped or held it: a lockstep frame waits for its setpoint to be here, so
        the fault takes it at the frame's sim time, not at whichever tick the datagram happened to be read (the
        flight would then depend on the machine's timing)."""
        return self._heard

    def _receive(self, data: bytes, addr) -> list[Callable[[], None]]:
        try:
            return self._datagram(data)
        except Exception as e:      # a bug on one message must not take the vehicle down
            self._internal_error(addr, e)
            return []

    def _run(self, calls: list[Callable[[], None]], addr) -> int:
        try:
            for call in calls:
                call()
        except Exception as e:
            self._internal_error(addr, e)
        return len(calls)

    def _internal_error(self, addr, e: Exception) -> None:
        self._warn("internal", f"mavlink: error handling datagram from {addr[0]}:{addr[1]}: {type(e).__name__}: {e}")

    def _sendto(self, buf: bytes) -> None:
        try:
            self._sock.sendto(buf, self.target)
        except OSError as e:        # nobody listening, buffer full: telemetry is best effort
            self._warn("send", f"mavlink: send to {self.target[0]}:{self.target[1]} failed: {e}")

    def update(self, wall_time_s: float) -> None:
        """Send what is due. Called every physics tick, so the nothing-due path is a few comparisons."""
        ap = self.autopilot
        if self.link_faults is not None:
            for b in self._down.due(self.link_faults("down")[0]):
                self._sendto(b)
        if wall_time_s >= self._next_heartbeat:
            nxt = self._next_heartbeat + HEARTBEAT_PERIOD_S
            self._next_heartbeat = nxt if wall_time_s < nxt else wall_time_s + HEARTBEAT_PERIOD_S
            self._send_heartbeat()
        else:
            self._announce_changes()
        events = getattr(ap, "events", None)
        if events is not None and len(events) != self._events_sent:
            self._forward_events(events)
        # Streams run on sim time; while the sim stands still (lockstep waiting for the companion) they run on
        # wall time instead, so MAVSDK keeps its health and position while the clock waits for it.
        sim_t = ap.vehicle.time_s                   # cheap; the full state only when something is due
        if sim_t == self._last_raw_sim_t:
            self._paused_s += min(max(wall_time_s - self._last_wall, 0.0), 1.0)
        self._last_raw_sim_t, self._last_wall = sim_t, wall_time_s
        t = sim_t + self._paused_s + GRID_SLACK_S
        if t < self._last_sim_t:                    # the sim was reset: restart every schedule
            for mid, due in self._next_due.items():
                if due != math.inf:
                    self._next_due[mid] = t
            self._earliest_due = t
        self._last_sim_t = t
        if t < self._earliest_due:
            return
        state = ap.state()
        self._writer.hold()
        try:
            for mid, due in self._next_due.items():
                if t >= due:
                    interval = self._intervals[mid]
                    self._next_due[mid] = (math.floor(t / interval) + 1) * interval
                    self._mav.send(self._producers[mid](state))
        finally:
            self._writer.flush()
        self._earliest_due = min(self._next_due.values())

    def streams_due(self) -> bool:
        """A stream falls due now, or a link fault may hold datagrams for now: what must go out at this physics
        tick. Heartbeats, mode changes and events keep to wall time and can wait for the next update."""
        return self.link_faults is not None or self._sim_time() + GRID_SLACK_S >= self._earliest_due

    def close(self) -> None:
        self._sock.close()

    # --- helpers ---------------------------------------------------------------------------------
    def _new_parser(self) -> mavlink.MAVLink:
        p = mavlink.MAVLink(None)
        p.robust_parsing = True
        return p

    def _warn(self, kind: str, text: str) -> None:
        """One log line per kind of problem per LOG_EVERY_S, with a count of what was held back."""
        now = time.monotonic()
        last = self._last_log.get(kind)
        if last is not None and now - last < LOG_EVERY_S:
            self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
            return
        self._last_log[kind] = now
        n = self._suppressed.pop(kind, 0)
        self.log(text + (f" (and {n} more like it)" if n else ""))

    def _sim_time(self) -> float:
        return self.autopilot.vehicle.time_s + self._paused_s

    def _announce_changes(self) -> None:
        ap = self.autopilot
        key = (int(ap.mode), bool(ap.armed), self._system_status())
        if key != self._announced:
            self._send_heartbeat()

    def _system_status(self) -> int:
        ap = self.autopilot
        if ap.crashed:
            return mavlink.MAV_STATE_CRITICAL
        return mavlink.MAV_STATE_ACTIVE if ap.armed else mavlink.MAV_STATE_STANDBY

    def _send_heartbeat(self) -> None:
        self._mav.send(self._heartbeat(None))

    def _forward_events(self, events: list) -> None:
        start = self._events_sent if self._events_sent <= len(events) else 0
        for _, text in events[start:]:
            self._statustext(mavlink.MAV_SEVERITY_INFO, str(text))
        self._events_sent = len(events)

    def _statustext(self, severity: int, text: str) -> None:
        """MAVLink 2 STATUSTEXT; longer texts go in 50-byte chunks sharing an id (a short chunk ends them)."""
        data = text.encode("ascii", "replace")[:50 * 20]
        if len(data) <= 50:
            self._mav.send(self._mav.statustext_encode(severity, data))
            return
        self._text_id = self._text_id % 65535 + 1
        chunks = [data[i:i + 50] for i in range(0, len(data), 50)]
        if len(chunks[-1]) == 50:
            chunks.append(b"")
        for seq, chunk in enumerate(chunks):
            self._mav.send(self._mav.statustext_encode(severity, chunk, self._text_id, seq))

    # --- messages out ----------------------------------------------------------------------------
    def _heartbeat(self, _state) -> mavlink.MAVLink_message:
        ap = self.autopilot
        mode, armed, status = int(ap.mode), bool(ap.armed), self._system_status()
        self._announced = (mode, armed, status)
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        return self._mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, mode,
                                          status, 3)

    def _param_value(self, index: int) -> mavlink.MAVLink_message:
        params = self.autopilot.params
        name = self._param_names[index]
        value = params.get(name)
        if params.spec(name).is_int:
            encoded, ptype = int_to_param_float(int(round(value))), PARAM_TYPE_INT32
        else:
            encoded, ptype = float(value), PARAM_TYPE_REAL32
        return self._mav.param_value_encode(name.encode("ascii"), encoded, ptype, len(self._param_names), index)

    # --- messages in -----------------------------------------------------------------------------
    def _datagram(self, data: bytes) -> list[Callable[[], None]]:
        """The handler calls of a datagram's messages, to make now or (a link fault) when the fault lets them."""
        setpoint = one_setpoint(data)
        msgs = [setpoint] if setpoint is not None else self._parse(data)
        calls = []
        for msg in msgs:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                self._warn("bad_data", f"mavlink: dropped bad data: {msg.reason}")
                continue
            if kind.startswith("UNKNOWN"):
                msg_id = kind.removeprefix("UNKNOWN_")
                self._warn(kind, f"mavlink: ignored message with unknown id {msg_id}")
                continue
            src = (msg.get_srcSystem(), msg.get_srcComponent())
            if src == (self.sysid, self.compid):
                continue                         # our own message looped back
            if src not in self._peers:           # at its first message: MAVSDK's commands come before its heartbeat
                self._peers.add(src)
                self.log(f"mavlink: peer system {src[0]} component {src[1]} connected (first message {kind})")
            if kind == "SET_POSITION_TARGET_LOCAL_NED":
                checked = self._checked_setpoint(msg, src)
                if checked is not None:
                    self._heard = setpoint_body(checked)
                    self.setpoints_heard += 1
                    calls.append(partial(self._accept_setpoint, checked))
                continue
            handler = self._handlers.get(kind)
            if handler is not None:
                calls.append(partial(handler, msg, src))
        return calls

    def _parse(self, data: bytes) -> list:
        msgs = self._parser.parse_buffer(data) or []
        if self._parser.buf_len() > 0:          # a packet cut short: drop its remains with the datagram
            self._warn("truncated", f"mavlink: dropped a truncated packet ({self._parser.buf_len()} bytes)")
            self._parser = self._new_parser()
        return msgs

    def _for_us(self, msg, kind: str) -> bool:
        ts, tc = msg.target_system, msg.target_component
        if ts not in (0, self.sysid) or tc not in (0, self.compid):
            self._warn(f"other_{kind}", f"mavlink: ignored {kind} for system {ts} component {tc}")
            return False
        return True

    def _on_ping(self, msg, src) -> None:
        if msg.target_system == 0 and msg.target_component == 0:
            self._mav.send(self._mav.ping_encode(msg.time_usec, msg.seq, src[0], src[1]))

    def _on_timesync(self, msg, src) -> None:
        if msg.tc1 == 0:
            now_ns = int(self._sim_time() * 1e9)
            self._mav.send(self._mav.timesync_encode(now_ns, msg.ts1))

    # commands
    def _on_command_long(self, msg, src) -> None:
        if not self._for_us(msg, "COMMAND_LONG"):
            return
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        self._command(msg.command, p, None, src)

    def _on_command_int(self, msg, src) -> None:
        if not self._for_us(msg, "COMMAND_INT"):
            return
        p = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
        self._command(msg.command, p, msg.frame, src)

    def _command(self, command: int, p: list[float], frame: int | None, src: tuple[int, int]) -> None:
        handler = self._commands.get(command)
        self._after_ack = []
        if handler is None:
            result, reason = mavlink.MAV_RESULT_UNSUPPORTED, "not supported"
        else:
            result, reason = handler(p, frame)
            if isinstance(result, bool):        # the autopilot's (ok, reason)
                result = mavlink.MAV_RESULT_ACCEPTED if result else mavlink.MAV_RESULT_DENIED
        self._mav.send(self._mav.command_ack_encode(command, result, 0, 0, src[0], src[1]))
        if result == mavlink.MAV_RESULT_ACCEPTED:
            for producer in self._after_ack:    # requested messages follow their ACK, as in PX4
                self._mav.send(producer(self.autopilot.state()))
        else:
            cmds = mavlink.enums["MAV_CMD"]
            name = cmds[command].name if command in cmds else f"command {command}"
            verdict = mavlink.enums["MAV_RESULT"][result].name
            self._warn(f"cmd_{command}_{result}", f"mavlink: {name} from {src[0]}/{src[1]}: {verdict}: {reason}")
            if result == mavlink.MAV_RESULT_DENIED:
                self._statustext(mavlink.MAV_SEVERITY_WARNING, f"{name.removeprefix('MAV_CMD_')}: {reason}")
        self._after_ack = []
        self._announce_changes()

    def _cmd_arm(self, p, _frame):
        force = p[1] == FORCE_MAGIC
        if p[0] == 1.0:
            return self.autopilot.arm(force=True) if force else self.autopilot.arm()
        if p[0] == 0.0:
            return self.autopilot.disarm(force=force)
        return mavlink.MAV_RESULT_DENIED, f"param1 must be 1 (arm) or 0 (disarm), got {p[0]}"

    def _cmd_takeoff(self, p, frame):
        """PX4: param7 is the altitude AMSL (relative for COMMAND_INT in a relative-altitude frame); NaN means
        MIS_TAKEOFF_ALT above home."""
        alt = p[6]
        if math.isnan(alt):
            return self.autopilot.takeoff(None)
        if not math.isfinite(alt):
            return mavlink.MAV_RESULT_DENIED, f"takeoff altitude (param7) must be finite or NaN, got {alt}"
        if frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            return self.autopilot.takeoff(float(alt))
        home_alt = float(self._telemetry.home_geo()[2])
        if alt <= home_alt:
            return (mavlink.MAV_RESULT_DENIED,
                    f"takeoff altitude {alt:.1f} m AMSL (param7) is not above home at {home_alt:.1f} m AMSL")
        return self.autopilot.takeoff(float(alt) - home_alt)

    def _cmd_set_mode(self, p, _frame):
        base, main, sub = p[0], p[1], p[2] if math.isfinite(p[2]) else 0.0
        if not _finite(base, main) or not int(base) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return (mavlink.MAV_RESULT_DENIED,
                    f"param1 must have MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and param2 a main mode, got {p[0]}, {p[1]}")
        if not (0 <= main <= 255 and 0 <= sub <= 255):
            return mavlink.MAV_RESULT_DENIED, f"main mode {main} / sub mode {sub} out of range"
        return self.autopilot.set_mode((int(main) << 16) | (int(sub) << 24))

    def _cmd_message_interval(self, p, _frame):
        msg_id, interval_us = p[0], p[1]
        if not _finite(msg_id, interval_us) or int(msg_id) not in self._intervals:
            return mavlink.MAV_RESULT_DENIED, f"message id {msg_id} is not a stream we send"
        mid = int(msg_id)
        if interval_us == 0:
            self._intervals[mid] = DEFAULT_INTERVALS[mid]
        elif interval_us < 0:
            self._intervals[mid] = None
        else:
            self._intervals[mid] = max(interval_us * 1e-6, MIN_INTERVAL_S)
        self._next_due[mid] = self._sim_time() if self._intervals[mid] is not None else math.inf
        self._earliest_due = min(self._next_due.values())
        return True, "ok"

    def _cmd_request_message(self, p, _frame):
        mid = int(p[0]) if math.isfinite(p[0]) else -1
        producer = self._producers.get(mid)
        if producer is None:
            return mavlink.MAV_RESULT_UNSUPPORTED, f"message id {p[0]} is not available"
        return self._send_after_ack(producer)

    def _send_after_ack(self, producer: Callable) -> tuple[bool, str]:
        self._after_ack.append(producer)
        return True, "ok"

    # offboard
    def _checked_setpoint(self, msg, src) -> OffboardSetpoint | None:
        """SET_POSITION_TARGET_LOCAL_NED for us, finite where used, in a frame and mask we fly; None (said why)."""
        if not self._for_us(msg, "SET_POSITION_TARGET_LOCAL_NED"):
            return None
        mask = msg.type_mask
        for name, bit in _TYPE_MASK_FIELDS:
            if not mask & bit and not math.isfinite(getattr(msg, name)):
                self._warn(f"setpoint_nonfinite_{name}", f"mavlink: dropped SET_POSITION_TARGET_LOCAL_NED from "
                                                         f"{src[0]}/{src[1]}: {name} is {getattr(msg, name)}")
                return None
        setpoint, reason = setpoint_from_mavlink(msg)
        if setpoint is None:
            self._warn("setpoint_refused", f"mavlink: setpoint refused: {reason}")
        return setpoint

    def _accept_setpoint(self, setpoint: OffboardSetpoint) -> None:
        ok, reason = self.autopilot.set_offboard_setpoint(setpoint)
        if ok:
            self.setpoints_received += 1
        else:
            self._warn("setpoint_refused", f"mavlink: setpoint refused: {reason}")

    def _on_attitude_target(self, msg, src) -> None:
        self._warn("attitude_target", f"mavlink: SET_ATTITUDE_TARGET from {src[0]}/{src[1]} ignored: "
                                      "only SET_POSITION_TARGET_LOCAL_NED is supported")

    # parameters
    def _on_param_list(self, msg, src) -> None:
        if not self._for_us(msg, "PARAM_REQUEST_LIST"):
            return
        for i in range(len(self._param_names)):
            self._mav.send(self._param_value(i))

    def _on_param_read(self, msg, src) -> None:
        if not self._for_us(msg, "PARAM_REQUEST_READ"):
            return
        if msg.param_index >= 0:
            if msg.param_index >= len(self._param_names):
                self._warn("param_read", f"mavlink: PARAM_REQUEST_READ index {msg.param_index} out of range "
                                         f"(have {len(self._param_names)})")
                return
            self._mav.send(self._param_value(msg.param_index))
            return
        index = self._param_index.get(msg.param_id)
        if index is None:
            self._warn("param_read", f"mavlink: PARAM_REQUEST_READ of unknown parameter {msg.param_id!r}")
            return
        self._mav.send(self._param_value(index))

    def _on_param_set(self, msg, src) -> None:
        if not self._for_us(msg, "PARAM_SET"):
            return
        name = msg.param_id
        index = self._param_index.get(name)
        if index is None:
            self._warn("param_set", f"mavlink: PARAM_SET of unknown parameter {name!r} ignored")
            return
        params = self.autopilot.params
        try:
            if msg.param_type in _INT_FORMATS:
                value = float(param_float_to_int(msg.param_value, msg.param_type))
            elif msg.param_type == PARAM_TYPE_REAL32:
                value = float(msg.param_value)
            else:
                raise ValueError(f"param_type {msg.param_type} is not supported")
            params.set(name, value)
        except (ValueError, KeyError) as e:
            self._warn(f"param_set_{name}", f"mavlink: PARAM_SET {name} refused, keeping {params.get(name):g}: {e}")
        self._mav.send(self._param_value(index))       # the echo carries the value now in force
