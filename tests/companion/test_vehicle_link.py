"""VehicleLink (MAVSDK 4.x) against the real sim-bridge process over UDP on loopback."""
import math
import socket
import time

import numpy as np
import pytest

from companion import vehicle_link
from companion.vehicle_link import LinkError, VehicleLink
from experiments.processes import free_port


def wait_until(cond, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.05)
    return cond()


@pytest.fixture
def bridge(start_bridge):
    return start_bridge({"clock": {"mode": "realtime"}, "zenoh": {"enabled": False}})


def test_flight_restart_and_link_loss(bridge):
    events = []
    link = VehicleLink(bridge.mavsdk_url, on_event=lambda text, level: events.append((text, level)))
    link.connect(timeout_s=20)
    link.wait_healthy(timeout_s=20)
    assert link.vehicle_in_air() is False
    t = link.telemetry()
    assert t.connected and not t.armed and np.all(np.isfinite(t.position_ned))

    link.arm()
    link.takeoff(altitude_m=2.0)
    link.wait_altitude(2.0, timeout_s=20)
    link.start_offboard()
    assert wait_until(lambda: link.telemetry().flight_mode == "OFFBOARD", 5)
    yaw = math.radians(link.telemetry().attitude_deg[2])
    for _ in range(30):                                   # 1.5 s forward at 1 m/s, body frame
        link.send_setpoint([1.0, 0.0, 0.0, 0.0])
        time.sleep(0.05)
    assert link.setpoint_in_force == [1.0, 0.0, 0.0, 0.0], "what MAVSDK's stream resends"
    t = link.telemetry()
    forward = t.velocity_ned[0] * math.cos(yaw) + t.velocity_ned[1] * math.sin(yaw)
    assert forward > 0.5, f"body-forward speed {forward:.2f} m/s, telemetry {t}"
    assert t.armed and t.in_air and link.vehicle_in_air()

    # The daemon dies mid-flight; a restarted one must see a flying vehicle (and so not arm or take off).
    link.close()
    again = VehicleLink(bridge.mavsdk_url, on_event=lambda text, level: events.append((text, level)))
    again.connect(timeout_s=20)
    assert again.vehicle_in_air() is True
    assert again.wait_for("armed", 3) and again.telemetry().armed
    again.start_offboard()                                # resume from the air, no take-off
    assert wait_until(lambda: again.telemetry().flight_mode == "OFFBOARD", 5)
    again.stop_offboard()
    assert again.setpoint_in_force is None
    assert wait_until(lambda: again.telemetry().flight_mode == "HOLD", 5)
    again.land()
    assert wait_until(lambda: again.telemetry().flight_mode == "LAND", 5)

    assert bridge.stop() == 0                             # the autopilot goes away
    assert wait_until(lambda: not again.telemetry().connected, 8), "link loss not noticed"
    assert again.link_losses == 1 and ("link lost: no heartbeat from the autopilot", "WARN") in events
    again.close()


def test_a_setpoint_yields_the_cpu_to_mavsdks_sender(monkeypatch):
    """MAVSDK sends from its I/O thread, woken on our CPU: the link yields once right after the call, so the
    setpoint goes out before the daemon's ack and logging (the gain is measured by bench/bench_companion.py)."""
    calls = []

    class Offboard:                        # stands in for MAVSDK's plugin (no autopilot needed for the order)
        def set_velocity_body(self, msg):
            calls.append(("set_velocity_body", msg.forward_m_s, msg.yawspeed_deg_s))

    link = VehicleLink("udpin://127.0.0.1:14540")          # never connected
    link._system, link.offboard = object(), Offboard()
    monkeypatch.setattr(vehicle_link, "_yield_cpu", lambda: calls.append("yield"))
    link.send_setpoint([1.0, 0.0, 0.0, math.pi])
    assert calls == [("set_velocity_body", 1.0, pytest.approx(180.0)), "yield"]
    with pytest.raises(ValueError, match="4 finite numbers"):
        link.send_setpoint([1.0, 0.0, 0.0])
    assert len(calls) == 2


def test_no_autopilot_times_out_with_the_url():
    url = f"udpin://127.0.0.1:{free_port(socket.SOCK_DGRAM)}"
    link = VehicleLink(url)
    t0 = time.monotonic()
    with pytest.raises(LinkError, match="no autopilot on udpin://127.0.0.1"):
        link.connect(timeout_s=1.5)
    assert time.monotonic() - t0 < 5


def test_bad_calls_say_what_is_wrong():
    link = VehicleLink("udpin://127.0.0.1:1")
    with pytest.raises(LinkError, match="not connected"):
        link.arm()
    with pytest.raises(LinkError, match="not connected"):
        link.vehicle_in_air()
    with pytest.raises(ValueError, match="4 finite numbers"):
        link.send_setpoint([1.0, math.nan, 0.0, 0.0])
    with pytest.raises(LinkError, match="cannot open MAVLink connection 'bogus://x'"):
        VehicleLink("bogus://x").connect(timeout_s=1)


class _CountingLink(VehicleLink):
    """Counts the telemetry callbacks MAVSDK makes, per kind."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.updates: dict[str, int] = {}

    def _update(self, what, **values):
        self.updates[what] = self.updates.get(what, 0) + 1
        super()._update(what, **values)


def _updates_per_s(url: str, telemetry_hz: float, window_s: float = 2.0) -> dict[str, float]:
    link = _CountingLink(url, telemetry_hz=telemetry_hz)
    try:
        link.connect(timeout_s=20)
        link.wait_for("position", 10)
        time.sleep(0.5)                                  # the rate requests acked and in effect
        before = dict(link.updates)
        time.sleep(window_s)
        return {k: (link.updates.get(k, 0) - before.get(k, 0)) / window_s for k in ("position", "attitude")}
    finally:
        link.close()


def test_the_link_asks_the_autopilot_for_its_telemetry_rate(bridge):
    """PX4 streams position and attitude at 50 Hz; the companion asks for [link] telemetry_hz, 0 keeps the
    autopilot's rates."""
    default = _updates_per_s(bridge.mavsdk_url, 0.0)      # first: the bridge keeps a rate it was asked for
    slow = _updates_per_s(bridge.mavsdk_url, 5.0)
    assert default["position"] >= 40 and default["attitude"] >= 40, default
    assert 2 <= slow["position"] <= 15 and 2 <= slow["attitude"] <= 15, slow


def test_battery_arrives_through_mavsdk_and_drains_while_armed(start_bridge):
    """The bridge's simulated battery (SYS_STATUS and BATTERY_STATUS, as PX4 SITL) reaches MAVSDK's telemetry
    battery: volts of the whole pack, remaining in percent (0-100, MAVSDK 2 and later), draining while armed."""
    bridge = start_bridge({"clock": {"mode": "realtime"}, "zenoh": {"enabled": False},
                           "params": {"SIM_BAT_DRAIN": 4.0, "SIM_BAT_MIN_PCT": 50.0}})
    with VehicleLink(bridge.mavsdk_url) as link:
        link.connect(timeout_s=20)
        assert link.wait_for("battery", 5), "no battery telemetry from MAVSDK"
        t = link.telemetry()
        assert t.battery_v == pytest.approx(4 * 4.05, abs=0.01) and t.battery_remaining_pct == pytest.approx(100.0)
        link.wait_healthy(timeout_s=20)
        link.arm()
        assert wait_until(lambda: link.telemetry().battery_remaining_pct <= 80.0, 5), link.telemetry()
        assert link.telemetry().battery_v < 4 * 4.05


def test_mavsdk_log_lines_become_our_log_records(caplog):
    """MAVSDK's own printing (colour codes, debug lines, writes that split our lines) is replaced by records."""
    import logging

    from mavsdk.logging import LogLevel

    from companion import vehicle_link

    with caplog.at_level(logging.DEBUG, logger=vehicle_link.__name__):
        for level in (LogLevel.DEBUG, LogLevel.INFO, LogLevel.WARN, LogLevel.ERROR):
            assert vehicle_link._mavsdk_log(level, f"{level.name} text", "x.cpp", 1) is True   # MAVSDK prints nothing
    assert [(r.levelno, r.getMessage()) for r in caplog.records] == [
        (logging.INFO, "MAVSDK: INFO text"), (logging.WARNING, "MAVSDK: WARN text"),
        (logging.ERROR, "MAVSDK: ERROR text")]


def test_a_repeated_mavsdk_line_is_printed_once_a_minute_with_its_count(caplog, monkeypatch):
    """With the autopilot gone MAVSDK says "Sending message failed" at every resend, about once a second."""
    import logging

    from mavsdk.logging import LogLevel

    from companion import vehicle_link

    now = [1000.0]
    monkeypatch.setattr(vehicle_link.time, "monotonic", lambda: now[0])
    monkeypatch.setattr(vehicle_link, "_said", {})
    with caplog.at_level(logging.WARNING, logger=vehicle_link.__name__):
        for _ in range(30):
            vehicle_link._mavsdk_log(LogLevel.WARN, "Sending message failed", "x.cpp", 1)
            now[0] += 1.0
        vehicle_link._mavsdk_log(LogLevel.WARN, "another line", "x.cpp", 1)
        now[0] += 31.0
        vehicle_link._mavsdk_log(LogLevel.WARN, "Sending message failed", "x.cpp", 1)
    assert [r.getMessage() for r in caplog.records] == [
        "MAVSDK: Sending message failed", "MAVSDK: another line",
        "MAVSDK: Sending message failed (and 29 times more since it was last printed)"]


def test_console_lines_are_single_writes_and_a_closed_console_is_no_error(monkeypatch):
    import io
    import sys

    from companion import notify

    writes = []

    class Out(io.StringIO):
        def write(self, s):
            writes.append(s)
            return len(s)
    monkeypatch.setattr(sys, "stdout", Out())
    notify.console("companion")("flight mode HOLD")
    assert [w for w in writes if w] == ["companion: flight mode HOLD\n"]   # print()'s newline was a write of its own
    closed = io.StringIO()
    closed.close()
    monkeypatch.setattr(sys, "stdout", closed)
    notify.passenger(notify.console("companion"))("nobody reads this")   # ValueError on a closed file: swallowed


def test_mavsdk_log_is_routed_once_a_process_and_let_go_at_exit_whatever_happens(monkeypatch):
    """Subscribing again freed the callback a MAVSDK thread may be in; a link whose close raises at exit must not
    leave the callback subscribed while the interpreter finalises."""
    from companion import vehicle_link

    calls = []
    monkeypatch.setattr(vehicle_link, "log_subscribe", lambda cb: calls.append("subscribe"))
    monkeypatch.setattr(vehicle_link, "log_unsubscribe", lambda: calls.append("unsubscribe"))
    monkeypatch.setattr(vehicle_link, "_log_routed", False)
    vehicle_link._route_mavsdk_log()
    vehicle_link._route_mavsdk_log()
    assert calls == ["subscribe"]

    class Broken:
        def close(self):
            raise RuntimeError("close failed")
    broken = Broken()
    monkeypatch.setattr(vehicle_link, "_live_links", [broken])
    with pytest.raises(RuntimeError):
        vehicle_link._close_live_links()
    assert calls == ["subscribe", "unsubscribe"]


def test_a_udp_port_another_program_listens_on_is_refused_before_mavsdk_shares_it():
    """MAVSDK binds its UDP port shared: a second companion started on the service's port (by hand, while the
    service runs) took its vehicle's messages and the two fought over the vehicle."""
    import socket

    from experiments.processes import free_port

    port = free_port(socket.SOCK_DGRAM)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as holder:
        holder.bind(("127.0.0.1", port))
        with pytest.raises(vehicle_link.LinkError, match=f"UDP port {port} is in use here"):
            VehicleLink(f"udpin://127.0.0.1:{port}").connect(timeout_s=1.0)
    assert vehicle_link._port_taken(f"udpin://127.0.0.1:{port}") == ""
