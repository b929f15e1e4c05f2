"""The link to the autopilot through MAVSDK 4.x (native binding, synchronous plugins).

One job: turn "arm, take off, fly these body velocities, stop, land" into MAVSDK calls that survive the
known pitfalls of MAVSDK 4 with PX4: discovery keeps retrying, offboard start is retried with the setpoint
set again on NO_SETPOINT_SET, and a restarted daemon can ask whether the vehicle is already flying before
it arms or takes off. Telemetry arrives by subscription into one snapshot, so reading it never blocks.
"""
from __future__ import annotations

import atexit
import errno
import logging
import math
import os
import socket
import threading
import time
import weakref
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from mavsdk import ComponentType, Configuration, ConnectionResult, Mavsdk
from mavsdk.logging import LogLevel, log_subscribe, log_unsubscribe
from mavsdk.plugins.action import Action, ActionError
from mavsdk.plugins.offboard import Offboard, OffboardError, OffboardResult, VelocityBodyYawspeed
from mavsdk.plugins.telemetry import Telemetry, TelemetryError

_EVENT_LEVELS = {"INFO": logging.INFO, "WARN": logging.WARNING, "ERROR": logging.ERROR}
log = logging.getLogger(__name__)
NAN3 = (math.nan, math.nan, math.nan)
_live_links: "weakref.WeakSet[VehicleLink]" = weakref.WeakSet()


_LOG_LEVELS = {LogLevel.INFO: logging.INFO, LogLevel.WARN: logging.WARNING, LogLevel.ERROR: logging.ERROR}


REPEAT_S = 60.0                       # a MAVSDK line said again within this long is counted, not printed
_said: dict[str, tuple[float, int]] = {}  # line -> (when printed, times repeated since)


def _mavsdk_log(level: LogLevel, message: str, file: str | None, line: int) -> bool:
    """MAVSDK's log lines through ours: its debug lines (among them the autopilot's status texts, which the
    daemon reports itself) dropped, the rest as this module's log records, shown at the process's logging level
    (the daemon's: warnings and errors): no colour codes, and whole lines (its own writes interleaved with ours
    mid-line on a shared console). A line repeated (MAVSDK says "Sending message failed" at every resend while the
    autopilot is gone) is printed once per REPEAT_S with how often it came."""
    if level not in _LOG_LEVELS:
        return True                   # handled: MAVSDK prints nothing itself
    now = time.monotonic()
    printed, repeats = _said.get(message, (-math.inf, 0))
    if now - printed < REPEAT_S:
        _said[message] = (printed, repeats + 1)
        return True
    if len(_said) > 256:              # lines with changing numbers in them: a bound, not a history
        _said.clear()
    _said[message] = (now, 0)
    again = f" (and {repeats} times more since it was last printed)" if repeats else ""
    log.log(_LOG_LEVELS[level], "MAVSDK: %s%s", message, again)
    return True


_log_routed = False


def _route_mavsdk_log() -> None:
    """Once a process: subscribing again frees the callback another thread of MAVSDK may be running."""
    global _log_routed
    if not _log_routed:
        log_subscribe(_mavsdk_log)
        _log_routed = True


@atexit.register                      # registered after mavsdk's own, so it runs before it
def _close_live_links() -> None:
    try:
        for link in list(_live_links):
            link.close()
    finally:
        if _log_routed:
            log_unsubscribe()         # no call into Python while the interpreter finalises


# MAVSDK posts every message to its I/O thread, which the kernel wakes on this CPU: yielding it once lets that
# thread put the setpoint on the wire now rather than after our ack and logging (about 2 ms of work). Measured
# in bench_companion.py, four alternations: MAVLink to the bridge p99 2.30-2.94 -> 1.70-2.43 ms.
_yield_cpu = getattr(os, "sched_yield", lambda: None)


class LinkError(RuntimeError):
    """The vehicle could not be reached or refused a step; the message says which step and why."""


@dataclass(frozen=True)
class TelemetrySnapshot:
    position_ned: np.ndarray = field(default_factory=lambda: np.array(NAN3))   # m, from home
    velocity_ned: np.ndarray = field(default_factory=lambda: np.array(NAN3))   # m/s
    attitude_deg: np.ndarray = field(default_factory=lambda: np.array(NAN3))   # roll, pitch, yaw
    flight_mode: str = "UNKNOWN"
    armed: bool | None = None       # None until the autopilot has said (a default False read as disarmed)
    in_air: bool = False
    connected: bool = False
    battery_v: float = math.nan     # V, the whole pack (of the battery MAVSDK reported last, with several)
    battery_remaining_pct: float = math.nan   # 0-100
    updated_s: float = 0.0          # time.monotonic() of the latest update

    @property
    def altitude_m(self) -> float:
        return -float(self.position_ned[2])


class VehicleLink:
    """Call connect() first; every other call needs the autopilot found. telemetry_hz: the position and attitude
    rate asked of the autopilot on connecting (0: its own rates)."""

    def __init__(self, url: str, on_event: Callable[[str, str], None] | None = None,
                 telemetry_hz: float = 0.0):
        self.url = url
        self.telemetry_hz = telemetry_hz
        # (text, level): "INFO", or "WARN" for what an operator must see (the link lost, a rate refused)
        self._on_event = on_event or (lambda text, level: log.log(_EVENT_LEVELS[level], "%s", text))
        self._lock = threading.Lock()
        self._snap = TelemetrySnapshot()
        self._seen: set[str] = set()
        self._mavsdk: Mavsdk | None = None
        self._config: Configuration | None = None
        self._system = None
        self.action: Action | None = None
        self.offboard: Offboard | None = None
        self.telemetry_plugin: Telemetry | None = None
        self.link_losses = 0
        self.setpoint_in_force: list[float] | None = None     # what MAVSDK's offboard stream resends until stopped

    # -- connection -------------------------------------------------------------------------------------
    def connect(self, timeout_s: float = 30.0) -> None:
        """Listen on the URL and wait for an autopilot, retrying until timeout_s; LinkError after that."""
        if self._system is not None:
            return
        if taken := _port_taken(self.url):
            raise LinkError(taken)
        _route_mavsdk_log()
        self._config = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        self._mavsdk = Mavsdk(self._config)
        _live_links.add(self)
        result = self._mavsdk.add_any_connection(self.url)
        if result != ConnectionResult.SUCCESS:
            self.close()
            raise LinkError(f"cannot open MAVLink connection {self.url!r}: {result.name}")
        deadline = time.monotonic() + timeout_s
        tries = 0
        while True:
            left = deadline - time.monotonic()
            system = self._mavsdk.first_autopilot(max(0.0, min(1.0, left)))
            if system is not None:
                break
            tries += 1
            if left <= 1.0:
                self.close()
                raise LinkError(f"no autopilot on {self.url} after {timeout_s:.1f} s "
                                "(is the bridge running and sending to this port?)")
            if tries % 5 == 1:
                self._on_event(f"waiting for an autopilot on {self.url}", "INFO")
        self._system = system
        self.action = Action(system)
        self.offboard = Offboard(system)
        self.telemetry_plugin = Telemetry(system)
        self._subscribe()
        self._set_rates()
        with self._lock:
            self._snap = _replace(self._snap, connected=True)
        self._on_event(f"autopilot found on {self.url} (system {system.get_system_id()})", "INFO")

    def _subscribe(self) -> None:
        t = self.telemetry_plugin
        self._system.subscribe_is_connected(lambda ok, _ud: self._on_connected(ok))
        t.subscribe_position_velocity_ned(lambda pv, _ud: self._update(
            "position", position_ned=np.array([pv.position.north_m, pv.position.east_m, pv.position.down_m]),
            velocity_ned=np.array([pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s])))
        t.subscribe_attitude_euler(lambda e, _ud: self._update(
            "attitude", attitude_deg=np.array([e.roll_deg, e.pitch_deg, e.yaw_deg])))
        t.subscribe_flight_mode(lambda m, _ud: self._update("flight_mode", flight_mode=m.name))
        t.subscribe_armed(lambda a, _ud: self._update("armed", armed=bool(a)))
        t.subscribe_in_air(lambda a, _ud: self._update("in_air", in_air=bool(a)))
        t.subscribe_battery(lambda b, _ud: self._update(
            "battery", battery_v=float(b.voltage_v), battery_remaining_pct=float(b.remaining_percent)))

    def _set_rates(self) -> None:
        """Ask the autopilot for the position and attitude streams at telemetry_hz (MAV_CMD_SET_MESSAGE_INTERVAL;
        PX4 sends them at 50 Hz, each a Python callback here, which in lockstep SITL, sim time running several
        times faster than wall time, took a fifth of the companion's CPU). Refused: the autopilot's rates stay."""
        if not self.telemetry_hz:
            return
        for name in ("position_velocity_ned", "attitude_euler", "attitude_quaternion", "position"):
            try:
                getattr(self.telemetry_plugin, f"set_rate_{name}")(self.telemetry_hz)
            except TelemetryError as e:
                self._on_event(f"telemetry: {name} at {self.telemetry_hz:g} Hz refused ({e}); "
                               "keeping the autopilot's rate", "WARN")

    def _update(self, what: str, **values) -> None:
        with self._lock:
            old = self._snap
            self._snap = _replace(old, updated_s=time.monotonic(), **values)
            self._seen.add(what)
        if what == "flight_mode" and values["flight_mode"] != old.flight_mode:
            self._on_event(f"flight mode {values['flight_mode']}", "INFO")

    def _on_connected(self, ok: bool) -> None:
        with self._lock:
            was = self._snap.connected
            armed = self._snap.armed if ok else None      # not known while the link is down, nor once back until said
            self._snap = _replace(self._snap, connected=bool(ok), armed=armed)
        if was and not ok:
            self.link_losses += 1
            self._on_event("link lost: no heartbeat from the autopilot", "WARN")
        elif ok and not was:
            self._on_event("link back", "INFO")

    def close(self) -> None:
        """Release MAVSDK. The autopilot's own offboard-loss failsafe takes over if it was flying.

        Plugins and the system go before the Mavsdk instance: MAVSDK aborts the process otherwise.
        """
        _live_links.discard(self)
        parts = [self.telemetry_plugin, self.offboard, self.action, self._system]
        self._system = self.action = self.offboard = self.telemetry_plugin = None
        for part in parts:
            if part is not None:
                part.destroy()
        mav, self._mavsdk = self._mavsdk, None
        if mav is not None:
            mav.destroy()
        if self._config is not None:
            self._config.destroy()
            self._config = None

    def __enter__(self) -> "VehicleLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- state ------------------------------------------------------------------------------------------
    def telemetry(self) -> TelemetrySnapshot:
        with self._lock:
            return self._snap

    def wait_for(self, what: str, timeout_s: float) -> bool:
        """Wait until a telemetry field (position, attitude, flight_mode, armed, in_air, battery) has been received."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if what in self._seen:
                    return True
            time.sleep(0.02)
        return False

    def wait_healthy(self, timeout_s: float = 30.0) -> None:
        """Wait for health_all_ok (sensors, GPS, home, armable); LinkError naming what is missing."""
        t = self._need().telemetry_plugin
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if t.health_all_ok():
                return
            time.sleep(0.1)
        h = t.health()
        missing = [k for k, v in vars(h).items() if k.startswith("is_") and not v]
        raise LinkError(f"vehicle not healthy after {timeout_s:.1f} s: not ok: {', '.join(missing) or 'unknown'}")

    def vehicle_in_air(self, timeout_s: float = 3.0) -> bool:
        """Whether the vehicle is already flying: a restarted daemon must then neither arm nor take off."""
        self._need()
        if not self.wait_for("in_air", timeout_s):
            raise LinkError(f"no landed state from the autopilot within {timeout_s:.1f} s")
        return self.telemetry().in_air

    def wait_altitude(self, altitude_m: float, timeout_s: float = 20.0, tolerance_m: float = 0.3) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.telemetry().altitude_m >= altitude_m - tolerance_m:
                return
            time.sleep(0.05)
        raise LinkError(f"did not reach {altitude_m:.1f} m within {timeout_s:.1f} s "
                        f"(at {self.telemetry().altitude_m:.2f} m)")

    # -- commands ---------------------------------------------------------------------------------------
    def arm(self) -> None:
        self._action("arm", lambda a: a.arm())

    def takeoff(self, altitude_m: float | None = None) -> None:
        if altitude_m is not None:
            self._action("set takeoff altitude", lambda a: a.set_takeoff_altitude(float(altitude_m)))
        self._action("takeoff", lambda a: a.takeoff())

    def hold(self) -> None:
        self._action("hold", lambda a: a.hold())

    def land(self) -> None:
        self._action("land", lambda a: a.land())

    def return_to_launch(self) -> None:
        self._action("return to launch", lambda a: a.return_to_launch())

    def send_setpoint(self, setpoint) -> None:
        """Body velocity [vx fwd, vy right, vz down (m/s), yaw_rate (rad/s)]; MAVSDK resends it until stop."""
        sp = np.asarray(setpoint, dtype=float).reshape(-1).tolist()      # floats: no numpy call per check
        if len(sp) != 4 or not all(map(math.isfinite, sp)):
            raise ValueError(f"setpoint must be 4 finite numbers [vx, vy, vz, yaw_rate], got {setpoint!r}")
        msg = VelocityBodyYawspeed(sp[0], sp[1], sp[2], math.degrees(sp[3]))
        try:
            self._need().offboard.set_velocity_body(msg)
        except OffboardError as e:
            raise LinkError(f"setpoint refused: {e.result.name}") from None
        self.setpoint_in_force = sp
        _yield_cpu()

    def start_offboard(self, setpoint=(0.0, 0.0, 0.0, 0.0), attempts: int = 5) -> None:
        """Set a setpoint, then start; on NO_SETPOINT_SET set it again and retry (a heartbeat can reset it)."""
        last = None
        for i in range(attempts):
            self.send_setpoint(setpoint)
            try:
                self._need().offboard.start()
                self._on_event("offboard started" + (f" after {i + 1} attempts" if i else ""), "INFO")
                return
            except OffboardError as e:
                last = e.result
                if e.result not in (OffboardResult.NO_SETPOINT_SET, OffboardResult.TIMEOUT, OffboardResult.BUSY):
                    break
                self._on_event(f"offboard start: {e.result.name}, retrying", "INFO")
                time.sleep(0.1)
        raise LinkError(f"offboard start failed: {last.name if last is not None else 'unknown'}")

    def stop_offboard(self) -> None:
        """Leave offboard into Hold."""
        try:
            self._need().offboard.stop()
        except OffboardError as e:
            raise LinkError(f"offboard stop failed: {e.result.name}") from None
        self.setpoint_in_force = None

    def _action(self, what: str, call) -> None:
        try:
            call(self._need().action)
        except ActionError as e:
            raise LinkError(f"{what} failed: {e.result.name}") from None
        self._on_event(what, "INFO")

    def _need(self) -> "VehicleLink":
        if self._system is None:
            raise LinkError("not connected: call connect() first")
        return self


def _port_taken(url: str) -> str:
    """'' unless ``url`` listens on a UDP port a socket here holds already (MAVSDK binds it shared, so a second
    companion on the port went unnoticed, and the two fought over one vehicle), else why not to connect."""
    from companion.config import mavlink_url_parts

    scheme, host, port = mavlink_url_parts(url)
    if scheme != "udpin" or not port.isdigit():
        return ""
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind((host, int(port)))
    except OSError as e:
        if e.errno == errno.EADDRINUSE:
            return (f"cannot listen on {url}: UDP port {port} is in use here (another companion or MAVSDK program "
                    "on it would take this vehicle's messages: stop it, or give this one another port)")
    return ""


def _replace(s: TelemetrySnapshot, **kw) -> TelemetrySnapshot:
    return TelemetrySnapshot(**{**vars(s), **kw})
