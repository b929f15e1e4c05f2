"""`companion demo`: a scripted MAVSDK flight for when no model weights exist yet.

Take off, fly an offboard square in body velocities (forward for side_s, then a 90 degree yaw, `sides` times),
land. The script runs on camera-frame stamps (sim time) and acks every frame in lockstep, like the daemon, so
a lockstep bridge steps with it; without frames in real time it falls back to wall time. Its flight log (the
mission's [logging] rrd, opened once the vehicle is healthy, as the daemon's) has the camera, the setpoints,
the telemetry, the track, the referee's events and what the console said, on the frames' time.
"""
from __future__ import annotations

import math
import sys
import threading
import time
from typing import Callable

import numpy as np

from companion import notify
from companion.config import CompanionConfig
from companion.flight_view import SCRIPTED
from companion.gating import HOVER, Decision
from companion.missionfile import finite_number
from companion.pilot import OFFBOARD_AFTER_S as SETTLE_S
from companion.pilot import Phase, quantise

TURN_RATE = math.radians(45.0)        # rad/s: a 90 degree turn takes 2 s
LAND_TIMEOUT_S = 30.0


class FrameClock:
    """Sim time from camera frames, acking each with the setpoint of that frame; wall time without frames.
    ``on_frame(header, image, setpoint)``, when set, is called after each ack (the flight log)."""

    def __init__(self, bus, lockstep: bool):
        self.bus, self.lockstep = bus, lockstep
        self.on_frame: Callable | None = None
        self.t: float | None = None
        self._wall0 = time.monotonic()
        self._last_frame = time.monotonic()
        self.link = None                # the VehicleLink, for _no_frame
        if lockstep:
            bus.on_no_frame = self._no_frame

    def _no_frame(self, seq: int, stamp_ns: int) -> None:
        """Zenoh's thread, lockstep: a frame slot without a frame (a dropped-frames fault). The setpoint in force
        goes out again, as MAVSDK's stream sends it in that slot of real time (sim time runs faster here: without
        it the autopilot's offboard-loss failsafe saw a gap), then the slot is acked with it."""
        sp = None if self.link is None else self.link.setpoint_in_force
        sent = None
        if sp is not None:
            try:
                self.link.send_setpoint(sp)
                sent = sp
            except Exception:           # noqa: BLE001 - not sent; the frame loop meets a dead link itself
                pass
        self.bus.ack_slot(seq, stamp_ns, sent)

    def step(self, decide: Callable[[float], list[float] | None] = lambda t: None) -> float:
        """Wait for the next frame (up to 0.1 s), let decide(t) send this frame's setpoint, then ack the frame
        with it (the lockstep bridge steps only once that setpoint has arrived); returns the time in s."""
        frame = self.bus.feed.latest(0.1)
        if frame is not None:
            header, image = frame
            self.t = header.stamp_ns / 1e9
            self._last_frame = time.monotonic()
            setpoint = decide(self.t)
            self.bus.ack(header, setpoint)
            if self.on_frame is not None:
                self.on_frame(header, image, setpoint)
            return self.t
        if not self.lockstep and time.monotonic() - self._last_frame > 1.0:
            self.t = (self.t or 0.0) + 0.1                  # no camera: wall time
            decide(self.t)
        if self.lockstep and time.monotonic() - self._last_frame > 30.0:
            raise RuntimeError("no camera frame for 30 s in lockstep: is the bridge running?")
        return self.t if self.t is not None else 0.0


def square_setpoint(t: float, speed: float, side_s: float, sides: int) -> list[float] | None:
    """The square's body-velocity setpoint at time t from the offboard switch; None when it is done."""
    turn_s = (math.pi / 2) / TURN_RATE
    leg = side_s + turn_s
    if t >= sides * leg:
        return None
    within = t % leg
    return [speed, 0.0, 0.0, 0.0] if within < side_s else [0.0, 0.0, 0.0, TURN_RATE]


class DemoLog:
    """The square's flight log. Console lines come from any thread (MAVSDK's events): they are kept and logged on
    the next frame's time, from the frame loop's thread (Rerun's frame time is per thread)."""

    def __init__(self, config: CompanionConfig, link, bus, say: Callable[[str], None]):
        from companion.flight_log import FlightLog

        self.link, self.bus = link, bus
        self.flog = FlightLog(config.rrd_path(), config.logging.app_id, config.logging.live_url or None,
                              config.logging.jpeg_quality, on_error=say, dependability=False, model=False)
        self._lock = threading.Lock()
        self._texts: list[tuple[str, str]] = []
        self._time = (0, 0.0)
        self.phase = Phase.TAKEOFF      # the phase lane: take-off, offboard, ended (the landing)

    def text(self, line: str, level: str = "INFO") -> None:
        with self._lock:
            self._texts.append((line, level))

    def _set_time(self, seq: int, t: float) -> None:
        self._time = (seq, t)
        self.flog.set_time(seq, t)
        with self._lock:
            texts, self._texts = self._texts, []
        self.flog.log_news(self.bus.track, texts, self.bus.events(), self.bus.pose)

    def frame(self, header, image: np.ndarray, setpoint: list[float] | None) -> None:
        self._set_time(header.seq, header.stamp_ns / 1e9)
        fl, tel = self.flog, self.link.telemetry()
        fl.log_image(image)
        sent = np.asarray(HOVER if setpoint is None else setpoint, dtype=float)
        fl.log_decision(Decision(sent, SCRIPTED, ("the demo's square: no model, no gating",)), self.phase.value)
        fl.log_link_telemetry(tel)

    def close(self) -> str:
        """Finish the file and say where it is on the status topic, as the daemon does (fly prints it at the end);
        the console line that names it ('' without a file)."""
        self._set_time(*self._time)             # what came after the last frame, on its time
        self.flog.close()
        self.bus.report_flight_log(int(self._time[1] * 1e9), self.flog)
        return self.flog.report()


def square_problem(config: CompanionConfig, speed: float = 2.0) -> str:
    """'' when the square keeps the mission's [limits] (as the pilot's setpoints do), else why not."""
    high = config.limits.command.high
    if speed > high[0] or TURN_RATE > high[3]:
        return (f"the square flies {speed:g} m/s and turns {TURN_RATE:.3f} rad/s: the mission's [limits] allow vx "
                f"up to {high[0]:g} and yaw_rate up to {high[3]:g}")
    return ""


def run(config: CompanionConfig, speed: float = 2.0, side_s: float = 3.0, sides: int = 4, out=None) -> int:
    """Fly the square; 0 when it landed, 1 when the vehicle could not be flown."""
    from companion.daemon import Bus
    from companion.vehicle_link import LinkError, VehicleLink

    for name, v, lo, hi in (("--speed", speed, 0.0, 10.0), ("--side-s", side_s, 0.1, 60.0), ("--sides", sides, 1, 16)):
        if not (finite_number(v) and lo <= v <= hi):
            raise ValueError(f"{name} must be in [{lo}, {hi}], got {v!r}")
    if problem := square_problem(config, speed):
        raise ValueError(problem)
    console = notify.passenger(out or notify.console("companion demo"))
    flight_log: DemoLog | None = None

    def say(line: str, level: str = "INFO") -> None:
        console(notify.leveled(line, level))
        if flight_log is not None:
            flight_log.text(line, level)

    bus = Bus(config)
    clock = FrameClock(bus, config.lockstep.enabled)
    try:
        with VehicleLink(config.link.url, on_event=say, telemetry_hz=config.link.telemetry_hz) as link:
            clock.link = link
            link.connect(config.link.connect_timeout_s)
            link.wait_healthy(config.link.health_timeout_s)
            flight_log = DemoLog(config, link, bus, console)
            clock.on_frame = flight_log.frame
            if link.vehicle_in_air():
                say("vehicle already in the air: not arming, not taking off")
            else:
                link.arm()
                link.takeoff(config.link.takeoff_altitude_m)
                say(f"taking off to {config.link.takeoff_altitude_m:.1f} m")
            t0 = clock.step()
            while clock.step() < t0 + SETTLE_S:
                pass
            sp = quantise(square_setpoint(0.0, speed, side_s, sides))
            link.start_offboard(sp)
            flight_log.phase = Phase.OFFBOARD
            t_start = clock.t or 0.0
            say(f"offboard square: {sides} x ({speed:g} m/s for {side_s:g} s, then yaw 90 deg)")
            state = {"last": None, "done": False}

            def fly_square(t: float) -> list[float] | None:
                nxt = square_setpoint(t - t_start, speed, side_s, sides)
                if nxt is None:               # the square is flown: this frame's decision is a hover
                    state["done"] = True
                    nxt = [0.0, 0.0, 0.0, 0.0]
                sp = quantise(nxt)
                if sp != state["last"]:
                    what = "forward" if sp[0] else "turn" if sp[3] else "hover"
                    say(f"t={t - t_start:5.2f} s: {what} [{', '.join(f'{x:.3g}' for x in sp)}]")
                    state["last"] = sp
                link.send_setpoint(sp)
                return sp

            while not state["done"]:
                clock.step(fly_square)
            link.stop_offboard()
            flight_log.phase = Phase.ENDED
            link.land()
            say("landing")
            t_land = clock.step()
            while link.telemetry().in_air and clock.step() < t_land + LAND_TIMEOUT_S:
                pass
            say("landed" if not link.telemetry().in_air else "still in the air after the landing timeout")
            return 0
    except (LinkError, RuntimeError) as e:
        say(f"error: {e}")
        return 1
    finally:
        if flight_log is not None:
            line = flight_log.close()
            if line:
                console(line)
        bus.close()


if __name__ == "__main__":
    from companion.cli import main

    sys.exit(main(["demo", *sys.argv[1:]]))
