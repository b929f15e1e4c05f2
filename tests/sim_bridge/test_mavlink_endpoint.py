"""The MAVLink endpoint against a pymavlink peer over real UDP: telemetry, parameters, commands, bad input.

The vehicle (real JSBSim F450 + Autopilot) and the endpoint run in a thread at real time, as in the bridge;
the peer is a plain UDP socket with pymavlink's MAVLink 2 encoder and a receiver thread.
"""
from __future__ import annotations

import math
import random
import select
import socket
import struct
import threading
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.autopilot import Autopilot, Mode
from sim_bridge.mavlink_endpoint import (MavlinkEndpoint, int_to_param_float, one_setpoint, param_float_to_int,
                                        setpoint_from_mavlink)
from sim_bridge.params import Params
from sim_bridge.setpoints import Frame, PositionNed, TrajectorySetpoint, VelocityBody, VelocityNed
from sim_bridge.vehicle import F450, Home

NAN = math.nan
HOME = Home(47.397742, 8.545594, 488.0)
PEER_SYS, PEER_COMP = 255, 190
BODY_VEL_MASK = 1479           # MAVSDK set_velocity_body: velocity + yaw rate used


class Peer:
    """A ground station / companion: sends MAVLink 2 to the endpoint and records everything it receives."""

    def __init__(self, sysid: int = PEER_SYS, compid: int = PEER_COMP):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.addr = self.sock.getsockname()
        self.mav = mavlink.MAVLink(None, sysid, compid)
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self.dest: tuple[str, int] | None = None
        self.received: list[tuple[float, object]] = []
        self.datagrams = 0
        self._lock = threading.Lock()
        self._stop = False
        self._thread = threading.Thread(target=self._recv_loop, daemon=True)
        self._thread.start()

    def _recv_loop(self) -> None:
        while not self._stop:
            try:
                data = self.sock.recv(65535)
            except socket.timeout:
                continue
            except OSError:
                return
            now = time.monotonic()
            self.datagrams += 1
            for m in self._parser.parse_buffer(data) or []:
                with self._lock:
                    self.received.append((now, m))

    def send(self, msg) -> None:
        self.send_raw(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.dest)

    def command(self, command: int, *params: float, target: tuple[int, int] = (1, 1)) -> None:
        p = list(params) + [NAN] * (7 - len(params))
        self.send(self.mav.command_long_encode(target[0], target[1], command, 0, *p))

    def messages(self, kind: str, since: float = 0.0, until: float = math.inf) -> list:
        with self._lock:
            return [m for t, m in self.received if since <= t < until and m.get_type() == kind]

    def times(self, kind: str, since: float = 0.0, until: float = math.inf) -> list[float]:
        with self._lock:
            return [t for t, m in self.received if since <= t < until and m.get_type() == kind]

    def arrival(self, msg) -> float:
        with self._lock:
            return next(t for t, m in self.received if m is msg)

    def wait(self, kind: str, cond=lambda m: True, timeout: float = 2.0, since: float | None = None):
        """The first message of this kind (after `since`) that meets cond, or None after timeout."""
        since = time.monotonic() if since is None else since
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for m in self.messages(kind, since):
                if cond(m):
                    return m
            time.sleep(0.01)
        return None

    def ack(self, command: int, since: float, timeout: float = 1.0):
        return self.wait("COMMAND_ACK", lambda m: m.command == command, timeout, since)

    def close(self) -> None:
        self._stop = True
        self._thread.join(1.0)
        self.sock.close()


class Sim:
    """Real F450 + Autopilot + endpoint stepped at real time in a thread, like the bridge's real-time loop."""

    def __init__(self, peer: Peer, params: dict | None = None):
        self.vehicle = F450(HOME)
        self.ap = Autopilot(self.vehicle, Params(params))
        self.logs: list[str] = []
        self.ep = MavlinkEndpoint(self.ap, target=peer.addr, log=self.logs.append)
        peer.dest = ("127.0.0.1", self.ep.local_port)
        self.error: BaseException | None = None
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            v, ap, ep = self.vehicle, self.ap, self.ep
            dt = v.dt
            t0 = time.monotonic()
            while not self._stop:
                now = time.monotonic() - t0
                while v.time_s + dt <= now:
                    ap.step()
                    ep.poll()
                    ep.update(time.monotonic())
                ep.poll()
                ep.update(time.monotonic())
                select.select([ep.fileno()], [], [], max(0.0, t0 + v.time_s + dt - time.monotonic()))
        except BaseException as e:         # surfaced by the test at teardown
            self.error = e

    def alive(self) -> bool:
        return self._thread.is_alive() and self.error is None

    def close(self) -> None:
        self._stop = True
        self._thread.join(2.0)
        self.ep.close()
        if self.error is not None:
            raise self.error


@pytest.fixture
def link():
    peer = Peer()
    sim = Sim(peer)
    yield sim, peer
    peer.close()
    sim.close()


def wait_armable(peer: Peer, timeout: float = 3.0) -> None:
    m = peer.wait("SYS_STATUS", lambda m: m.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK,
                  timeout)
    assert m is not None, "PREARM_CHECK never became healthy"


def rate(peer: Peer, kind: str, t0: float, t1: float) -> float:
    return len(peer.times(kind, t0, t1)) / (t1 - t0)


def test_heartbeat_and_streams_content_and_rate(link):
    sim, peer = link
    t0 = time.monotonic() + 0.3
    time.sleep(2.6)
    t1 = time.monotonic()

    hb = peer.messages("HEARTBEAT", t0, t1)
    hb_t = peer.times("HEARTBEAT", t0, t1)
    assert 2 <= len(hb) <= 3
    assert all(abs((b - a) - 1.0) < 0.15 for a, b in zip(hb_t, hb_t[1:])), hb_t
    h = hb[-1]
    assert (h.type, h.autopilot) == (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4)
    assert h.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not h.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert h.custom_mode == int(sim.ap.mode) == int(Mode.AUTO_LOITER)
    assert h.system_status == mavlink.MAV_STATE_STANDBY
    assert h.get_srcSystem() == 1 and h.get_srcComponent() == 1

    for kind in ("ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
        assert 35.0 <= rate(peer, kind, t0, t1) <= 65.0, kind
    for kind in ("SYS_STATUS", "EXTENDED_SYS_STATE", "GPS_RAW_INT"):
        assert 3.5 <= rate(peer, kind, t0, t1) <= 6.5, kind
    assert 7.0 <= rate(peer, "ALTITUDE", t0, t1) <= 13.0
    assert 2 <= len(peer.messages("HOME_POSITION", t0, t1)) <= 3

    sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
               | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
               | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_PREARM_CHECK)
    s = peer.messages("SYS_STATUS", t0, t1)[-1]
    assert sim.ap.prearm_failures == []
    for field in ("onboard_control_sensors_present", "onboard_control_sensors_enabled",
                  "onboard_control_sensors_health"):
        assert getattr(s, field) & sensors == sensors, field

    g = peer.messages("GLOBAL_POSITION_INT", t0, t1)[-1]
    assert abs(g.lat - HOME.lat_deg * 1e7) < 20 and abs(g.lon - HOME.lon_deg * 1e7) < 20
    assert abs(g.relative_alt) < 100 and abs(g.alt - HOME.alt_m * 1000) < 100
    assert 0 <= g.hdg < 36000
    hp = peer.messages("HOME_POSITION", t0, t1)[-1]
    assert (hp.latitude, hp.longitude, hp.altitude) == (round(HOME.lat_deg * 1e7), round(HOME.lon_deg * 1e7),
                                                        round(HOME.alt_m * 1000))
    assert peer.messages("EXTENDED_SYS_STATE", t0, t1)[-1].landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
    assert peer.messages("GPS_RAW_INT", t0, t1)[-1].fix_type == mavlink.GPS_FIX_TYPE_3D_FIX
    q = peer.messages("ATTITUDE_QUATERNION", t0, t1)[-1]
    assert abs(q.q1 ** 2 + q.q2 ** 2 + q.q3 ** 2 + q.q4 ** 2 - 1.0) < 1e-4
    lp = peer.messages("LOCAL_POSITION_NED", t0, t1)[-1]
    assert math.hypot(lp.x, lp.y) < 0.05 and abs(lp.z) < 0.05


def test_battery_in_sys_status_and_battery_status_drains_while_armed():
    peer = Peer()
    sim = Sim(peer, {"SIM_BAT_DRAIN": 4.0, "SIM_BAT_MIN_PCT": 50.0})
    try:
        t0 = time.monotonic() + 0.2
        time.sleep(2.3)
        t1 = time.monotonic()
        assert 1 <= len(peer.messages("BATTERY_STATUS", t0, t1)) <= 3, "BATTERY_STATUS at 1 Hz"
        full_v = 4 * 4.05
        s = peer.messages("SYS_STATUS", t0, t1)[-1]
        assert s.onboard_control_sensors_present & mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
        assert (s.voltage_battery, s.current_battery, s.battery_remaining) == (round(full_v * 1000), -1, 100)
        b = peer.messages("BATTERY_STATUS", t0, t1)[-1]
        assert b.id == 0 and b.voltages[0] == round(full_v * 1000) and set(b.voltages[1:]) == {65535}
        assert b.battery_remaining == 100 and b.current_battery == -1

        wait_armable(peer)
        t = time.monotonic()
        peer.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert peer.ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, t).result == mavlink.MAV_RESULT_ACCEPTED
        low = peer.wait("SYS_STATUS", lambda m: m.battery_remaining <= 75, timeout=3.0, since=t)
        assert low is not None, "no drain while armed"
        assert low.voltage_battery < round(full_v * 1000)
        b = peer.wait("BATTERY_STATUS", lambda m: m.battery_remaining <= 75, timeout=2.0, since=t)
        assert b is not None and b.voltages[0] < round(full_v * 1000)
    finally:
        peer.close()
        sim.close()


def test_streams_due_at_one_tick_share_a_datagram_and_all_arrive(link):
    _, peer = link
    time.sleep(1.0)
    with peer._lock:
        seqs = [m.get_seq() for _, m in peer.received]
        datagrams = peer.datagrams
    assert len(seqs) >= 200                                     # four streams at 50 Hz and the slow ones
    assert datagrams <= len(seqs) / 2
    assert all((b - a) % 256 == 1 for a, b in zip(seqs, seqs[1:]))    # every message of a datagram parsed


def test_set_message_interval_changes_a_rate(link):
    sim, peer = link
    att = mavlink.MAVLINK_MSG_ID_ATTITUDE
    t = time.monotonic()
    peer.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, att, 100_000)
    assert peer.ack(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, t).result == mavlink.MAV_RESULT_ACCEPTED
    time.sleep(1.1)
    assert 8 <= len(peer.times("ATTITUDE", t + 0.1, t + 1.1)) <= 12
    assert rate(peer, "ATTITUDE_QUATERNION", t + 0.1, t + 1.1) >= 40.0     # the others keep theirs

    t = time.monotonic()
    peer.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, att, -1)
    assert peer.ack(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, t).result == mavlink.MAV_RESULT_ACCEPTED
    time.sleep(0.6)
    assert peer.times("ATTITUDE", t + 0.1, t + 0.6) == []

    t = time.monotonic()
    peer.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, att, 0)                 # back to the default
    assert peer.ack(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, t).result == mavlink.MAV_RESULT_ACCEPTED
    time.sleep(0.6)
    assert 20 <= len(peer.times("ATTITUDE", t + 0.1, t + 0.6)) <= 30

    t = time.monotonic()
    peer.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 100_000)          # not a stream of ours
    assert peer.ack(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, t).result == mavlink.MAV_RESULT_DENIED


def test_streams_of_one_rate_share_datagrams_whenever_their_rates_were_set(link):
    _, peer = link
    att, quat = mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
    t = time.monotonic()
    peer.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, att, 100_000)
    assert peer.ack(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, t).result == mavlink.MAV_RESULT_ACCEPTED
    time.sleep(0.35)                                     # half an interval off the first stream's phase
    t = time.monotonic()
    peer.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, quat, 100_000)
    assert peer.ack(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, t).result == mavlink.MAV_RESULT_ACCEPTED
    time.sleep(1.2)
    window = (t + 0.15, t + 1.15)
    att_t, quat_t = peer.times("ATTITUDE", *window), peer.times("ATTITUDE_QUATERNION", *window)
    assert 8 <= len(att_t) <= 12 and 8 <= len(quat_t) <= 12
    assert att_t == quat_t                               # the messages of one datagram share their arrival time
    local_t = set(peer.times("LOCAL_POSITION_NED", *window))                # 50 Hz: a fifth of its ticks
    assert set(att_t) <= local_t


def test_requested_messages_ping_and_timesync(link):
    sim, peer = link
    t = time.monotonic()
    peer.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    ack = peer.ack(mavlink.MAV_CMD_REQUEST_MESSAGE, t)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert (ack.target_system, ack.target_component) == (PEER_SYS, PEER_COMP)
    v = peer.wait("AUTOPILOT_VERSION", since=t)
    assert v is not None
    assert v.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert v.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE

    t = time.monotonic()
    peer.command(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
    assert peer.ack(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, t).result == mavlink.MAV_RESULT_ACCEPTED
    assert peer.wait("AUTOPILOT_VERSION", since=t) is not None

    peer.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_HOME_POSITION, -1)
    time.sleep(0.1)
    t = time.monotonic()
    peer.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
    assert peer.ack(mavlink.MAV_CMD_REQUEST_MESSAGE, t).result == mavlink.MAV_RESULT_ACCEPTED
    assert peer.wait("HOME_POSITION", since=t, timeout=0.3) is not None

    t = time.monotonic()
    peer.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 12345)
    assert peer.ack(mavlink.MAV_CMD_REQUEST_MESSAGE, t).result == mavlink.MAV_RESULT_UNSUPPORTED

    t = time.monotonic()
    peer.send(peer.mav.ping_encode(123456, 7, 0, 0))
    p = peer.wait("PING", lambda m: m.seq == 7, since=t)
    assert p is not None and p.time_usec == 123456 and (p.target_system, p.target_component) == (PEER_SYS, PEER_COMP)
    peer.send(peer.mav.timesync_encode(0, 987654321))
    ts = peer.wait("TIMESYNC", lambda m: m.ts1 == 987654321, since=t)
    assert ts is not None and ts.tc1 > 0


def test_parameter_protocol(link):
    sim, peer = link
    names = sim.ap.params.names()
    t = time.monotonic()
    peer.send(peer.mav.param_request_list_encode(1, 1))
    deadline = time.monotonic() + 2.0
    while len(peer.messages("PARAM_VALUE", t)) < len(names) and time.monotonic() < deadline:
        time.sleep(0.02)
    values = peer.messages("PARAM_VALUE", t)
    assert sorted(m.param_index for m in values) == list(range(len(names)))
    assert all(m.param_count == len(names) for m in values)
    by_name = {m.param_id: m for m in values}
    assert set(by_name) == set(names)
    tko = by_name["MIS_TAKEOFF_ALT"]
    assert tko.param_type == mavlink.MAV_PARAM_TYPE_REAL32 and tko.param_value == pytest.approx(2.5)
    act = by_name["COM_OBL_RC_ACT"]
    assert act.param_type == mavlink.MAV_PARAM_TYPE_INT32
    assert param_float_to_int(act.param_value) == int(sim.ap.params.get("COM_OBL_RC_ACT"))

    # read by name and by index
    t = time.monotonic()
    peer.send(peer.mav.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1))
    m = peer.wait("PARAM_VALUE", lambda m: m.param_id == "COM_OF_LOSS_T", since=t)
    assert m is not None and m.param_value == pytest.approx(1.0) and m.param_index == names.index("COM_OF_LOSS_T")
    peer.send(peer.mav.param_request_read_encode(1, 1, b"", 3))
    m = peer.wait("PARAM_VALUE", lambda m: m.param_index == 3, since=t)
    assert m is not None and m.param_id == names[3]

    # set REAL32: echoed and in force
    t = time.monotonic()
    peer.send(peer.mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 3.0, mavlink.MAV_PARAM_TYPE_REAL32))
    m = peer.wait("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT", since=t)
    assert m is not None and m.param_value == pytest.approx(3.0)
    assert sim.ap.params.get("MIS_TAKEOFF_ALT") == pytest.approx(3.0)

    # out of range and NaN: refused, the old value echoed
    for bad in (1000.0, NAN):
        t = time.monotonic()
        peer.send(peer.mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", bad, mavlink.MAV_PARAM_TYPE_REAL32))
        m = peer.wait("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT", since=t)
        assert m is not None and m.param_value == pytest.approx(3.0)
        assert sim.ap.params.get("MIS_TAKEOFF_ALT") == pytest.approx(3.0)
    assert any("PARAM_SET MIS_TAKEOFF_ALT refused" in line for line in sim.logs)

    # set INT32, PX4's bytewise encoding
    t = time.monotonic()
    peer.send(peer.mav.param_set_encode(1, 1, b"COM_OBL_RC_ACT", int_to_param_float(4), mavlink.MAV_PARAM_TYPE_INT32))
    m = peer.wait("PARAM_VALUE", lambda m: m.param_id == "COM_OBL_RC_ACT", since=t)
    assert m is not None and m.param_type == mavlink.MAV_PARAM_TYPE_INT32 and param_float_to_int(m.param_value) == 4
    assert sim.ap.params.get("COM_OBL_RC_ACT") == 4

    # unknown name: no answer (as PX4), one log line
    t = time.monotonic()
    peer.send(peer.mav.param_request_read_encode(1, 1, b"NO_SUCH_PARAM", -1))
    time.sleep(0.2)
    assert peer.messages("PARAM_VALUE", t) == []
    assert any("NO_SUCH_PARAM" in line for line in sim.logs)


def test_commands_ack_and_modes(link):
    sim, peer = link
    wait_armable(peer)

    t = time.monotonic()
    peer.command(31999, 1, 2, 3)                                  # not a command we know
    ack = peer.ack(31999, t)
    assert ack is not None and ack.result == mavlink.MAV_RESULT_UNSUPPORTED
    assert (ack.target_system, ack.target_component) == (PEER_SYS, PEER_COMP)

    t = time.monotonic()
    peer.command(mavlink.MAV_CMD_DO_SET_MODE, 129, 6, 0)            # OFFBOARD without a setpoint stream
    assert peer.ack(mavlink.MAV_CMD_DO_SET_MODE, t).result == mavlink.MAV_RESULT_DENIED
    # a peer that never sent a heartbeat (MAVSDK's commands come before its first): said once, at its first message
    said = f"mavlink: peer system {PEER_SYS} component {PEER_COMP} connected (first message COMMAND_LONG)"
    assert [line for line in sim.logs if "connected" in line] == [said], sim.logs
    assert sim.ap.mode == Mode.AUTO_LOITER
    time.sleep(0.1)
    text = "".join(m.text for m in peer.messages("STATUSTEXT", t))       # MAVLink 2 chunks, in order
    assert "refused" in text and "stream" in text, text
    t = time.monotonic()
    peer.command(mavlink.MAV_CMD_DO_SET_MODE, 0, 4, 3)              # no CUSTOM_MODE flag
    assert peer.ack(mavlink.MAV_CMD_DO_SET_MODE, t).result == mavlink.MAV_RESULT_DENIED

    t = time.monotonic()
    peer.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=(7, 1))   # another system's: no answer
    time.sleep(0.3)
    assert peer.messages("COMMAND_ACK", t) == [] and not sim.ap.armed

    t = time.monotonic()
    peer.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    ack = peer.ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, t)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and sim.ap.armed
    armed_hb = peer.wait("HEARTBEAT", lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 0.5, t)
    assert armed_hb is not None and armed_hb.system_status == mavlink.MAV_STATE_ACTIVE
    assert peer.arrival(armed_hb) - t < 0.15, "the HEARTBEAT after a change is sent at once, not on the 1 Hz schedule"

    t = time.monotonic()
    peer.command(mavlink.MAV_CMD_NAV_TAKEOFF, NAN, NAN, NAN, NAN, NAN, NAN, 2.5)   # param7 is AMSL in PX4
    assert peer.ack(mavlink.MAV_CMD_NAV_TAKEOFF, t).result == mavlink.MAV_RESULT_DENIED
    assert any("AMSL" in line for line in sim.logs)

    t = time.monotonic()
    peer.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert peer.ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, t).result == mavlink.MAV_RESULT_ACCEPTED
    assert peer.wait("HEARTBEAT", lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 0.3, t)

    # with a setpoint stream (> 2 Hz) OFFBOARD is accepted and announced at once
    for _ in range(6):
        peer.send(peer.mav.set_position_target_local_ned_encode(0, 1, 1, 8, BODY_VEL_MASK, 0, 0, 0,
                                                                0, 0, 0, 0, 0, 0, 0, 0))
        time.sleep(0.05)
    t = time.monotonic()
    peer.command(mavlink.MAV_CMD_DO_SET_MODE, 129, 6, 0)
    assert peer.ack(mavlink.MAV_CMD_DO_SET_MODE, t).result == mavlink.MAV_RESULT_ACCEPTED
    assert peer.wait("HEARTBEAT", lambda m: m.custom_mode == int(Mode.OFFBOARD), 0.15, t) is not None
    assert sim.ep.setpoints_received == 6

    t = time.monotonic()
    peer.command(mavlink.MAV_CMD_DO_SET_MODE, 129, 4, 3)            # Hold, as MAVSDK's offboard stop()
    assert peer.ack(mavlink.MAV_CMD_DO_SET_MODE, t).result == mavlink.MAV_RESULT_ACCEPTED
    assert sim.ap.mode == Mode.AUTO_LOITER


def _v2_packet(msg_id: int, payload: bytes, seq: int = 0) -> bytes:
    """A MAVLink 2 frame by hand (for ids pymavlink cannot encode); its CRC is arbitrary."""
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq, PEER_SYS, PEER_COMP,
                         msg_id & 0xFFFF, msg_id >> 16)
    return header + payload + b"\x12\x34"


def test_bad_input_is_dropped_and_logged_once_per_kind(link):
    sim, peer = link
    wait_armable(peer)
    rng = random.Random(1234)
    mode = sim.ap.mode
    arm = peer.mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, *[NAN] * 6).pack(peer.mav)
    bad_crc = arm[:-2] + bytes([arm[-2] ^ 0xFF, arm[-1]])
    nan_sp = peer.mav.set_position_target_local_ned_encode(0, 1, 1, 8, BODY_VEL_MASK, 0, 0, 0, NAN, 0, 0,
                                                           0, 0, 0, 0, 0).pack(peer.mav)
    inf_sp = peer.mav.set_position_target_local_ned_encode(0, 1, 1, 8, BODY_VEL_MASK, 0, 0, 0, 1, 0, 0,
                                                           0, 0, 0, 0, math.inf).pack(peer.mav)
    other_sp = peer.mav.set_position_target_local_ned_encode(0, 7, 1, 8, BODY_VEL_MASK, 0, 0, 0, 1, 0, 0,
                                                             0, 0, 0, 0, 0).pack(peer.mav)
    ok_sp = peer.mav.set_position_target_local_ned_encode(0, 1, 1, 8, BODY_VEL_MASK, 0, 0, 0, 1, 0, 0,
                                                          0, 0, 0, 0, 0).pack(peer.mav)
    bad_crc_sp = ok_sp[:-1] + bytes([ok_sp[-1] ^ 0xFF])          # off the setpoint's fast read: the parser's
    att_sp = peer.mav.set_attitude_target_encode(0, 1, 1, 0, [1, 0, 0, 0], 0, 0, 0, 0.5).pack(peer.mav)
    for _ in range(20):
        peer.send_raw(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))))    # garbage
        peer.send_raw(arm[:9])                                                          # truncated
        peer.send_raw(bad_crc)
        peer.send_raw(bad_crc_sp)
        peer.send_raw(_v2_packet(0x9999, bytes(20)))                                    # unknown id
        peer.send_raw(nan_sp)
        peer.send_raw(inf_sp)
        peer.send_raw(other_sp)
        peer.send_raw(att_sp)
        peer.send_raw(b"")
    time.sleep(0.5)
    assert sim.alive(), f"the vehicle loop died: {sim.error!r}"
    assert not sim.ap.armed and sim.ap.mode == mode and sim.ep.setpoints_received == 0
    assert peer.messages("COMMAND_ACK") == []

    for needle in ("bad data", "truncated", "unknown id 39321", "vx is nan", "yaw_rate is inf",
                   "for system 7", "SET_ATTITUDE_TARGET"):
        hits = [line for line in sim.logs if needle in line]
        assert len(hits) == 1, (needle, sim.logs)
    assert len(sim.logs) < 20, sim.logs

    # the link still works, and a truncated packet does not swallow the next datagram
    t = time.monotonic()
    peer.send_raw(arm[:9])
    peer.send(peer.mav.ping_encode(42, 99, 0, 0))
    assert peer.wait("PING", lambda m: m.seq == 99, since=t) is not None
    peer.send(peer.mav.set_position_target_local_ned_encode(0, 1, 1, 8, BODY_VEL_MASK, 0, 0, 0, 1, 0, 0,
                                                            0, 0, 0, 0, 0))
    deadline = time.monotonic() + 1.0
    while sim.ep.setpoints_received == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert sim.ep.setpoints_received == 1


def test_one_setpoint_reads_the_offboard_stream_as_the_parser_does():
    """MAVSDK's datagram of one SET_POSITION_TARGET_LOCAL_NED, read without the parser: the parser's message field
    for field (trailing zero bytes trimmed by MAVLink 2 included); anything else is left to the parser."""
    rng = random.Random(7)
    mav = mavlink.MAVLink(None, srcSystem=PEER_SYS, srcComponent=PEER_COMP)
    for i in range(400):
        floats = [rng.choice([0.0, rng.uniform(-50, 50), rng.choice([NAN, math.inf])]) for _ in range(11)]
        data = mav.set_position_target_local_ned_encode(
            rng.getrandbits(32), rng.choice([0, 1, 7]), rng.choice([0, 1]), rng.choice([0, 1, 8]),
            rng.choice([0, BODY_VEL_MASK, 2552, rng.getrandbits(16)]), *floats).pack(mav)
        fast, (parsed,) = one_setpoint(data), mavlink.MAVLink(None).parse_buffer(data)
        assert fast is not None, data.hex()
        assert repr(fast.to_dict()) == repr(parsed.to_dict())          # repr: NaN == NaN
        mav.seq = i % 256
        assert (fast.get_srcSystem(), fast.get_srcComponent(), fast.get_seq()) == \
            (PEER_SYS, PEER_COMP, parsed.get_seq())
        assert fast.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert len(mav.set_position_target_local_ned_encode(0, 0, 0, 0, 0, *[0.0] * 11).pack(mav)) < 65     # trimmed
    ping = mav.ping_encode(1, 2, 0, 0).pack(mav)
    signed = data[:2] + bytes([mavlink.MAVLINK_IFLAG_SIGNED]) + data[3:]
    for other in (data[:-1], data[:-1] + bytes([data[-1] ^ 1]), data + data, ping, signed, b"\xfe" + data[1:], b""):
        assert one_setpoint(other) is None


def test_endpoint_rejects_bad_ids():
    ap = Autopilot(F450(HOME))
    with pytest.raises(ValueError, match="sysid"):
        MavlinkEndpoint(ap, sysid=0)


def test_the_ephemeral_port_is_never_one_a_companion_will_listen_on(monkeypatch):
    """The kernel may hand out a port a launcher just probed free for a companion (it was, in a two-vehicle
    flight: the companion could not bind it and the bridge waited for its first ack for ever). Which port the
    kernel picks cannot be forced here, so a socket class reports the companion's port for its first bind."""
    import sim_bridge.mavlink_endpoint as me

    companion_port, made = 14541, []

    class FirstBindGetsTheCompanionsPort(socket.socket):
        def __init__(self, *a):
            super().__init__(*a)
            made.append(self)

        def getsockname(self):
            host, port = super().getsockname()
            return (host, companion_port) if self is made[0] else (host, port)

    monkeypatch.setattr(me.socket, "socket", FirstBindGetsTheCompanionsPort)
    ep = MavlinkEndpoint(Autopilot(F450(HOME)), target=("127.0.0.1", 14540), avoid_ports=[14540, companion_port])
    try:
        assert len(made) == 2 and made[0].fileno() == -1           # the rejected socket was let go
        assert ep.local_port not in (14540, companion_port) and ep.local_port == made[1].getsockname()[1]
    finally:
        ep.close()
    monkeypatch.undo()
    # a port set in the mission is the user's: bound as given
    with me.bind_udp(("127.0.0.1", 0), ()) as probe:
        port = probe.getsockname()[1]
    with me.bind_udp(("127.0.0.1", port), [port]) as s:
        assert s.getsockname()[1] == port and not s.getblocking()


def _target(frame: int, mask: int, *values: float):
    """A SET_POSITION_TARGET_LOCAL_NED as pymavlink decodes it: x y z vx vy vz afx afy afz yaw yaw_rate."""
    v = list(values) + [0.0] * (11 - len(values))
    return mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, *v)


def test_setpoint_targets_map_to_named_setpoints():
    body, local = mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_LOCAL_NED
    # MAVSDK's masks; the ignored fields carry NaN, as MAVSDK sends them
    assert setpoint_from_mavlink(_target(body, BODY_VEL_MASK, NAN, NAN, NAN, 1.5, -0.5, 0.25, NAN, NAN, NAN, NAN,
                                         0.3)) == (VelocityBody(1.5, -0.5, 0.25, 0.3), "ok")
    assert setpoint_from_mavlink(_target(local, BODY_VEL_MASK, 0, 0, 0, 1.0, 2.0, 0.0, 0, 0, 0, 0, -0.1)) == \
        (VelocityNed(1.0, 2.0, 0.0, -0.1), "ok")
    assert setpoint_from_mavlink(_target(local, 0b1001_1111_1000, 2.0, 1.0, -3.0, NAN, NAN, NAN, NAN, NAN, NAN,
                                         0.5, NAN)) == (PositionNed(2.0, 1.0, -3.0, 0.5), "ok")
    # any other mix: the general form; an ignored component of a used vector reads 0
    sp, _ = setpoint_from_mavlink(_target(body, 0b1101_1100_0001, NAN, 1.0, -2.0, 0.5, 0.0, 0.0))
    assert sp == TrajectorySetpoint(position=(0.0, 1.0, -2.0), velocity=(0.5, 0.0, 0.0), frame=Frame.BODY)
    # refused here, with the reasons the autopilot used to give
    assert setpoint_from_mavlink(_target(9, BODY_VEL_MASK)) == \
        (None, "setpoint refused: frame 9 not supported (1 LOCAL_NED, 8 BODY_NED)")
    assert setpoint_from_mavlink(_target(local, 0xFFF)) == \
        (None, "setpoint refused: type_mask must use position, velocity or acceleration")
    # and the autopilot refuses what it cannot fly
    ap = Autopilot(F450(HOME))
    sp, _ = setpoint_from_mavlink(_target(local, 0b1001_1111_1000, 0.0, 0.0, 50.0))
    ok, why = ap.set_offboard_setpoint(sp)
    assert not ok and "below ground" in why
