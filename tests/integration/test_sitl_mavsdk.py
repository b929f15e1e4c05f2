"""The real MAVSDK 4.x flying the real bridge process over UDP, in real time: one flight for the whole module.

Order matters and is the order of a flight: connect, take off, offboard velocity, yaw rate, Hold, the offboard
loss failsafe (Hold, then Land), land and auto-disarm. Every test first brings the vehicle to the state it
needs, so a failure earlier shows as its own failure rather than as a cascade.
"""
from __future__ import annotations

import math
import re
import socket
import threading
import time

import pytest
from conftest import start_bridge_process
from mavsdk import ComponentType, Configuration, ConnectionResult, Mavsdk
from mavsdk.plugins.action import Action
from mavsdk.plugins.offboard import Offboard, OffboardError, OffboardResult, VelocityBodyYawspeed
from mavsdk.plugins.param import Param
from mavsdk.plugins.telemetry import FlightMode, LandedState, Telemetry
from pymavlink.dialects.v20 import common as mavlink

TAKEOFF_ALT = 2.5
COM_OF_LOSS_T = 1.0
BODY_VEL_MASK = 1479


def wait_for(cond, timeout: float, period: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(period)
    return cond()


class Drone:
    """MAVSDK plugins on the bridge's autopilot, plus a record of flight-mode changes with their arrival time."""

    def __init__(self, bridge, system):
        self.bridge, self.system = bridge, system
        self.action, self.offboard = Action(system), Offboard(system)
        self.telemetry, self.param = Telemetry(system), Param(system)
        self.modes: list[tuple[float, FlightMode]] = []
        self.telemetry.subscribe_flight_mode(lambda mode, _ud: self.modes.append((time.monotonic(), mode)))
        m = re.search(r"MAVLink udp (\d+)", bridge.output())
        assert m, bridge.output()
        self.bridge_port = int(m.group(1))

    def mode(self) -> FlightMode:
        return self.telemetry.flight_mode()

    def altitude(self) -> float:
        return self.telemetry.position().relative_altitude_m

    def position(self) -> tuple[float, float, float]:
        p = self.telemetry.position_velocity_ned().position
        return p.north_m, p.east_m, p.down_m

    def body_velocity(self) -> tuple[float, float]:
        """(forward, right) from NED velocity and heading, as a user would compute it."""
        v = self.telemetry.velocity_ned()
        h = math.radians(self.telemetry.heading().heading_deg)
        return (v.north_m_s * math.cos(h) + v.east_m_s * math.sin(h),
                -v.north_m_s * math.sin(h) + v.east_m_s * math.cos(h))

    def ensure_hovering(self, allow_offboard: bool = False) -> None:
        """Armed and in the air in Hold (or still in OFFBOARD if allowed), whatever the previous test left."""
        if self.telemetry.armed() and self.telemetry.in_air():
            mode = self.mode()
            if mode == FlightMode.OFFBOARD and not allow_offboard:
                self.offboard.stop()
            elif mode not in (FlightMode.HOLD, FlightMode.OFFBOARD):
                self.action.hold()
            return
        assert wait_for(lambda: self.telemetry.landed_state() == LandedState.ON_GROUND, 15.0)
        self.action.arm()
        self.action.takeoff()
        assert wait_for(lambda: self.mode() == FlightMode.HOLD and abs(self.altitude() - TAKEOFF_ALT) < 0.2, 10.0), \
            f"takeoff did not reach {TAKEOFF_ALT} m: {self.altitude():.2f} m, mode {self.mode().name}"

    def start_offboard(self, setpoint: VelocityBodyYawspeed) -> None:
        """Set a setpoint, then start; set it again and retry on NO_SETPOINT_SET (a known MAVSDK race)."""
        for attempt in range(5):
            self.offboard.set_velocity_body(setpoint)
            time.sleep(0.15)            # a few setpoints in flight, so the stream is alive when OFFBOARD is asked
            try:
                self.offboard.start()
                break
            except OffboardError as e:
                if e.result != OffboardResult.NO_SETPOINT_SET or attempt == 4:
                    raise
        assert wait_for(lambda: self.mode() == FlightMode.OFFBOARD, 1.0)


@pytest.fixture(scope="module")
def drone(tmp_path_factory):
    bridge = start_bridge_process(tmp_path_factory.mktemp("sitl"), {"zenoh": {"enabled": False}})
    try:
        with Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)) as m:
            t0 = time.monotonic()
            result = m.add_any_connection(bridge.mavsdk_url)
            assert result == ConnectionResult.SUCCESS, f"add_any_connection: {result!r}"
            system = m.first_autopilot(5.0)
            assert system is not None, f"no autopilot found:\n{bridge.output()}"
            d = Drone(bridge, system)
            d.connected_after_s = time.monotonic() - t0
            yield d
    finally:
        code = bridge.stop()
        assert code == 0, f"sim-bridge exited with {code}:\n{bridge.output()[-3000:]}"


def test_connects_and_reports_healthy_within_5_s(drone):
    t0 = time.monotonic()
    assert wait_for(drone.telemetry.health_all_ok, 5.0 - drone.connected_after_s), vars(drone.telemetry.health())
    assert drone.connected_after_s + (time.monotonic() - t0) < 5.0
    assert drone.telemetry.health().is_armable
    assert drone.system.has_autopilot()
    home = drone.telemetry.home()
    assert home.latitude_deg == pytest.approx(47.397742, abs=1e-6)
    assert drone.telemetry.landed_state() == LandedState.ON_GROUND
    # parameters through MAVSDK: REAL32 and INT32 (PX4 bytewise) both round-trip
    drone.action.set_takeoff_altitude(TAKEOFF_ALT)
    assert drone.action.get_takeoff_altitude() == pytest.approx(TAKEOFF_ALT)
    drone.param.set_param_int("COM_OBL_RC_ACT", 5)
    assert drone.param.get_param_int("COM_OBL_RC_ACT") == 5
    assert drone.param.get_param_float("COM_OF_LOSS_T") == pytest.approx(COM_OF_LOSS_T)


def test_arm_and_take_off_to_the_takeoff_altitude(drone):
    assert not drone.telemetry.armed()
    drone.action.arm()
    assert wait_for(drone.telemetry.armed, 1.0)
    t0 = time.monotonic()
    drone.action.takeoff()
    assert wait_for(lambda: abs(drone.altitude() - TAKEOFF_ALT) < 0.2 and drone.mode() == FlightMode.HOLD, 10.0), \
        f"altitude {drone.altitude():.2f} m, mode {drone.mode().name} after {time.monotonic() - t0:.1f} s"
    assert drone.telemetry.in_air()


def test_offboard_forward_velocity_is_tracked(drone):
    drone.ensure_hovering()
    drone.start_offboard(VelocityBodyYawspeed(1.5, 0.0, 0.0, 0.0))
    time.sleep(3.0)
    samples = []
    for _ in range(5):
        samples.append(drone.body_velocity())
        time.sleep(0.1)
    forward = sum(s[0] for s in samples) / len(samples)
    assert forward == pytest.approx(1.5, rel=0.10), samples
    assert max(abs(s[1]) for s in samples) < 0.3, samples
    assert abs(drone.altitude() - TAKEOFF_ALT) < 0.3


def test_offboard_yaw_rate_is_tracked(drone):
    drone.ensure_hovering(allow_offboard=True)
    if drone.mode() != FlightMode.OFFBOARD:
        drone.start_offboard(VelocityBodyYawspeed(0.0, 0.0, 0.0, 30.0))
    drone.offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 30.0))
    time.sleep(1.5)                    # brake from the forward flight and spin up
    t, unwrapped, last = [], [], None
    for _ in range(16):
        h = drone.telemetry.heading().heading_deg
        if last is None:
            unwrapped.append(h)
        else:
            unwrapped.append(unwrapped[-1] + (h - last + 180.0) % 360.0 - 180.0)
        last = h
        t.append(time.monotonic())
        time.sleep(0.1)
    rate = (unwrapped[-1] - unwrapped[0]) / (t[-1] - t[0])
    assert rate == pytest.approx(30.0, rel=0.15)


def test_offboard_stop_holds_position(drone):
    drone.ensure_hovering(allow_offboard=True)
    if drone.mode() == FlightMode.OFFBOARD:
        drone.offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
        time.sleep(1.0)
        drone.offboard.stop()
    assert wait_for(lambda: drone.mode() == FlightMode.HOLD, 1.0)
    p0 = drone.position()
    drift = 0.0
    t_end = time.monotonic() + 5.0
    while time.monotonic() < t_end:
        drift = max(drift, math.dist(p0, drone.position()))
        time.sleep(0.1)
    assert drift < 0.5


class Streamer:
    """A companion that really goes silent: pymavlink setpoints at 20 Hz from its own socket, then nothing."""

    def __init__(self, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.dest = ("127.0.0.1", port)
        self.mav = mavlink.MAVLink(None, 1, 196)
        self.last_sent = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.dest)
        self.mav.seq = (self.mav.seq + 1) % 256

    def _run(self) -> None:
        while not self._stop.is_set():
            self._send(self.mav.set_position_target_local_ned_encode(0, 1, 1, 8, BODY_VEL_MASK, 0, 0, 0,
                                                                     0, 0, 0, 0, 0, 0, 0, 0))
            self.last_sent = time.monotonic()
            self._stop.wait(0.05)

    def start(self) -> None:
        self._thread.start()
        time.sleep(0.3)
        nan = math.nan
        self._send(self.mav.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 129, 6, 0,
                                                nan, nan, nan, nan))

    def go_silent(self) -> float:
        self._stop.set()
        self._thread.join()
        self.sock.close()
        return self.last_sent


def _loss_failsafe(drone, action: int, expected: FlightMode) -> float:
    drone.param.set_param_int("COM_OBL_RC_ACT", action)
    assert drone.param.get_param_int("COM_OBL_RC_ACT") == action
    streamer = Streamer(drone.bridge_port)
    streamer.start()
    assert wait_for(lambda: drone.mode() == FlightMode.OFFBOARD, 2.0), "the streamer could not select OFFBOARD"
    time.sleep(0.5)
    silent_since = streamer.go_silent()

    def switch() -> float | None:
        # the recorded mode changes, not drone.mode(): MAVSDK's cached mode can change before the subscription's
        # callback has appended it (on a loaded machine the last change recorded was then the one into OFFBOARD)
        return next((t for t, m in drone.modes if t >= silent_since and m != FlightMode.OFFBOARD), None)

    assert wait_for(lambda: switch() is not None, COM_OF_LOSS_T + 1.0)
    assert wait_for(lambda: drone.mode() == expected, 1.0), drone.mode()
    return switch() - silent_since


def test_silent_companion_triggers_the_loss_failsafe_in_time(drone):
    drone.ensure_hovering()
    delay = _loss_failsafe(drone, 5, FlightMode.HOLD)
    assert COM_OF_LOSS_T - 0.05 <= delay <= COM_OF_LOSS_T + 0.2, delay


def test_loss_failsafe_lands_when_com_obl_rc_act_is_4(drone):
    drone.ensure_hovering()
    delay = _loss_failsafe(drone, 4, FlightMode.LAND)
    assert COM_OF_LOSS_T - 0.05 <= delay <= COM_OF_LOSS_T + 0.2, delay
    assert wait_for(lambda: drone.telemetry.landed_state() == LandedState.ON_GROUND, 8.0)
    assert wait_for(lambda: not drone.telemetry.armed(), 4.0), "no auto-disarm after the failsafe landing"


def test_land_and_auto_disarm(drone):
    drone.ensure_hovering()
    drone.action.land()
    assert wait_for(lambda: drone.mode() == FlightMode.LAND, 1.0)
    assert wait_for(lambda: drone.telemetry.landed_state() == LandedState.ON_GROUND, 8.0), drone.altitude()
    assert abs(drone.altitude()) < 0.2
    assert wait_for(lambda: not drone.telemetry.armed(), 4.0), "no auto-disarm after landing"


@pytest.mark.timeout(120)
def test_a_plain_mavsdk_client_flies_a_lockstep_bridge(tmp_path):
    """The default mission is lockstep, yet a MAVSDK script with no companion flies it: when the client arms and
    no lockstep companion holds its token, the bridge leaves lockstep for real time and says so."""
    bridge = start_bridge_process(tmp_path, {"clock": {"mode": "lockstep"}})
    try:
        assert "clock: lockstep: after each frame sim time waits" in bridge.output()
        with Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)) as m:
            assert m.add_any_connection(bridge.mavsdk_url) == ConnectionResult.SUCCESS
            system = m.first_autopilot(5.0)
            assert system is not None, bridge.output()
            d = Drone(bridge, system)
            assert wait_for(d.telemetry.health_all_ok, 10.0), vars(d.telemetry.health())
            d.action.set_takeoff_altitude(TAKEOFF_ALT)
            d.ensure_hovering()
            d.start_offboard(VelocityBodyYawspeed(1.5, 0.0, 0.0, 0.0))
            assert wait_for(lambda: d.body_velocity()[0] > 1.0, 5.0), d.body_velocity()
            d.offboard.stop()
        assert "clock: lockstep -> real time: a MAVLink client armed the vehicle" in bridge.output()
    finally:
        assert bridge.stop() == 0, bridge.output()[-3000:]
