"""The companion daemon: camera frames in, gated body-velocity setpoints out, one Rerun log per flight.

One loop, driven by camera frames: every frame goes through the model and the uncertainty gate; the setpoint
is sent over MAVSDK and, in lockstep, the frame is acknowledged with it so that the bridge's clock waits for
us. Phases are decided by frame stamps (sim time), never by wall time, so two lockstep runs of one mission
switch to offboard, gate and end at the same frames.

Start-up: connect, wait for health, then arm and take off BEFORE the first ack (the lockstep bridge keeps sim
time at 0 until then and serves commands while it waits). A daemon restarted while the vehicle is flying
neither arms nor takes off: it goes straight to offboard. SIGTERM / SIGINT: offboard stop (Hold), log
flushed, exit 0.
"""
from __future__ import annotations

import logging
import math
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np

from companion import notify, wire
from companion.config import CompanionConfig
from companion.gating import HOVER, Decision, gate_prediction

log = logging.getLogger(__name__)

OFFBOARD_AFTER_S = 6.0        # sim time from the take-off command to the offboard switch (as models were trained)
ALTITUDE_TOLERANCE_M = 0.3    # take-off is done within this of the take-off altitude
TAKEOFF_TIMEOUT_S = 20.0      # sim time to reach the take-off altitude
LANDING_TIMEOUT_S = 20.0      # sim time to wait for "landed" at the end (frames keep being acked)
NO_FRAME_WALL_S = 30.0        # wall time without any frame at the end before giving up waiting
POLICY_FILE = {"M0": "ensemble", "M1": "ensemble", "M2": "ensemble", "M3": "deterministic", "M4": "probabilistic"}

Out = Callable[[str], None]


class DaemonError(RuntimeError):
    """The flight cannot start or go on (no vehicle, no model, take-off failed); exit 1 with this message."""


class _Stopped(Exception):
    """SIGTERM / SIGINT before the vehicle was commanded: nothing to undo."""


def missing_weights(name: str, weights_dir: str | Path) -> list[Path]:
    """The weights files model `name` needs that `weights_dir` lacks (empty: it can be loaded)."""
    if name not in POLICY_FILE:
        raise ValueError(f"unknown model {name!r}; known: {', '.join(POLICY_FILE)}")
    d = Path(weights_dir)
    need = [d / f"{k}.{ext}" for k in ("cmvae", POLICY_FILE[name]) for ext in ("pt", "json")]
    return [p for p in need if not p.is_file()]


def with_model(config: CompanionConfig, name: str | None) -> CompanionConfig:
    """The config with `--model` applied (None: unchanged)."""
    if name is None:
        return config
    if name not in POLICY_FILE:
        raise ValueError(f"--model must be one of {', '.join(POLICY_FILE)}, got {name!r}")
    return replace(config, model=replace(config.model, name=name))


def load_navigation_model(config: CompanionConfig):
    """models.navigation.load_model for the configured model; DaemonError naming what is missing."""
    from models.navigation import load_model

    missing = missing_weights(config.model.name, config.model.weights)
    if missing:
        raise DaemonError(f"model {config.model.name}: no weights in {config.model.weights} "
                          f"(missing {', '.join(p.name for p in missing)}); train them or set [model] weights")
    try:
        return load_model(config.model.name, config.model.weights, seed=config.model.seed)
    except ValueError as e:
        raise DaemonError(f"model {config.model.name}: {e}") from None


def quantise(setpoint) -> list[float]:
    """Four finite float32-exact values: what MAVLink carries, so the bridge's arrival check matches exactly."""
    with np.errstate(over="ignore", invalid="ignore"):
        sp = np.asarray(setpoint, dtype=np.float64).reshape(-1).astype(np.float32)
    if sp.shape != (4,) or not np.all(np.isfinite(sp)):          # after the cast: 1e39 is inf in float32
        sp = np.asarray(HOVER, dtype=np.float32)
    return [float(x) for x in sp]


@dataclass
class FrameStats:
    processed: int = 0
    first_seq: int | None = None
    last_seq: int | None = None

    def seen(self, seq: int) -> None:
        self.processed += 1
        self.first_seq = seq if self.first_seq is None else self.first_seq
        self.last_seq = seq

    @property
    def dropped(self) -> int:
        """Frames in the seen range that were never processed (overwritten or lost on the way)."""
        if self.first_seq is None:
            return 0
        return self.last_seq - self.first_seq + 1 - self.processed


class Bus:
    """The Zenoh side: latest camera frame, referee events, ground-truth pose, lockstep acks."""

    def __init__(self, config: CompanionConfig):
        from companion.camera_feed import CameraFeed, open_session

        c = config.camera_feed
        self.session = open_session(c.connect, c.listen)
        self.feed = CameraFeed(self.session, c.key)
        self._lock = threading.Lock()
        self._events: list[dict] = []
        self.pose: dict | None = None
        self._subs = [self.session.declare_subscriber(wire.referee_key(config.vehicle), self._on_referee),
                      self.session.declare_subscriber(wire.pose_key(config.vehicle), self._on_pose)]
        self._acks = (self.session.declare_publisher(config.lockstep.ack_key) if config.lockstep.enabled else None)

    def _on_referee(self, sample) -> None:
        try:
            ev = wire.decode_json(sample.payload.to_bytes())
        except wire.WireError as e:
            log.warning("referee message ignored: %s", e)
            return
        with self._lock:
            self._events.append(ev)

    def _on_pose(self, sample) -> None:
        try:
            self.pose = wire.decode_json(sample.payload.to_bytes())
        except wire.WireError:
            pass

    def events(self) -> list[dict]:
        with self._lock:
            out, self._events = self._events, []
        return out

    def ack(self, header: wire.FrameHeader, setpoint: list[float] | None) -> None:
        if self._acks is not None:
            self._acks.put(wire.encode_ack(header.seq, header.stamp_ns, setpoint))

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.feed.close()
        self.session.close()


class Daemon:
    """One flight of one mission. `model` may be given (tests); otherwise it is loaded from the config."""

    def __init__(self, config: CompanionConfig, model=None, out: Out | None = None, link_factory=None):
        self.config = config
        self.model = model
        self.out = out or (lambda s: print(f"companion: {s}", flush=True))
        self._link_factory = link_factory
        self.stop_requested = False
        self._commanded = False             # once the vehicle got a command, a signal must not abort mid-way
        self._pending: list[tuple[str, str]] = []   # (text, level) from other threads, logged by the loop
        self._plock = threading.Lock()
        self.stats = FrameStats()
        self.summary: dict | None = None
        self.gates_passed = 0
        self.flog = None
        self.link = None
        self.bus: Bus | None = None
        self.offboard = False
        self.camera_held = False
        self.hover_sent = False
        self.hold_since: float | None = None
        self.t_takeoff: float | None = None
        self.end_reason = ""
        self._next_watchdog = 0.0
        self._watchdog_s = notify.watchdog_interval_s()
        self._link_was_up = True
        self._end_action: str | None = None
        self._referee_pending: list[dict] = []
        self._time_set = False
        self.resumed = False

    # -- reporting ---------------------------------------------------------------------------------------
    def event(self, text: str, level: str = "INFO") -> None:
        """Print now; into the flight log from the loop's thread (Rerun's frame time is per thread)."""
        self.out(text)
        with self._plock:
            self._pending.append((text, level))

    def _flush_events(self) -> None:
        """Log what happened since the last frame, on that frame's time (call after set_time)."""
        with self._plock:
            pending, self._pending = self._pending, []
        referee, self._referee_pending = self._referee_pending, []
        if self.flog is not None:
            for text, level in pending:
                self.flog.log_text(text, level)
            for ev in referee:
                self.flog.log_event(ev)

    def _on_signal(self, signum, _frame) -> None:
        self.stop_requested = True
        if not self._commanded:
            raise _Stopped()

    # -- the flight ----------------------------------------------------------------------------------------
    def run(self) -> int:
        """Fly the mission; 0 on a normal end or a signal, 1 when the flight could not start or go on."""
        old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
        try:
            return self._run()
        except _Stopped:
            self.out("stopped before the flight")
            return 0
        except DaemonError as e:
            self.out(f"error: {e}")
            self._safe_end("land")
            return 1
        except Exception as e:                      # a bug must not leave the vehicle in offboard: hold, report
            self.out(f"error: unexpected {type(e).__name__}: {e}\n{traceback.format_exc()}")
            self._safe_end("hold")
            return 1
        finally:
            self._close()
            for s, h in old.items():
                signal.signal(s, h)

    def _run(self) -> int:
        from companion.flight_log import FlightLog
        from companion.vehicle_link import LinkError, VehicleLink

        cfg = self.config
        if self.model is None:
            self.model = load_navigation_model(cfg)
        self.out(f"mission {cfg.mission}: model {cfg.model.name} ({cfg.model.setpoint} setpoint), "
                 f"{'lockstep' if cfg.lockstep.enabled else 'real time'}")
        path = cfg.rrd_path()
        self.flog = FlightLog(path, cfg.logging.app_id, cfg.logging.live_url or None, cfg.logging.jpeg_quality,
                              on_error=lambda m: self.out(m))
        self.bus = Bus(cfg)
        factory = self._link_factory or VehicleLink
        self.link = factory(cfg.link.url, on_event=self.event)
        try:
            self.link.connect(cfg.link.connect_timeout_s)
            self.link.wait_healthy(cfg.link.health_timeout_s)
            notify.ready(f"connected to {cfg.link.url}, healthy")
            self.out("vehicle healthy")
            in_air = self.link.vehicle_in_air()
            self._pet_watchdog()
            self._commanded = True
            if in_air:
                self.event("vehicle already in the air: not arming, not taking off")
            else:
                if not self.link.telemetry().armed:
                    self.link.arm()
                self._pet_watchdog()
                self.link.takeoff(cfg.link.takeoff_altitude_m)
        except LinkError as e:
            raise DaemonError(str(e)) from None
        self.resumed = in_air
        self._fly()
        self._end()
        return 0

    def _fly(self) -> None:
        """The frame loop until the mission ends, a failsafe ends it or a signal comes."""
        while not self.stop_requested and not self.end_reason:
            self._pet_watchdog()
            self._referee()
            if self.end_reason:
                break
            frame = self.bus.feed.latest(0.05)
            if frame is None:
                self._no_frame()
                continue
            header, image = frame
            t = header.stamp_ns / 1e9
            if self.t_takeoff is None:
                self.t_takeoff = t
            self._frame(header, image, t)
        if self.stop_requested:
            self.event("signal: stopping offboard (Hold)")
            self.end_reason = "signal"

    def _frame(self, header: wire.FrameHeader, image: np.ndarray, t: float) -> None:
        cfg, tel = self.config, self.link.telemetry()
        self.stats.seen(header.seq)
        self._check_link(tel)
        prediction, failure = self._predict(image)
        if failure:
            decision = Decision(HOVER.copy(), "hold", (failure,))
        else:
            decision = gate_prediction(prediction, cfg.gating, cfg.limits.command, cfg.model.setpoint,
                                       tel.altitude_m if math.isfinite(tel.altitude_m) else None)
        sent = None
        if not self.offboard:
            if self._takeoff_done(t, tel):
                sent = quantise(decision.setpoint)
                why = "camera back" if self.camera_held else "resumed in the air" if self.resumed else "take-off done"
                self._start_offboard(sent, why)
            else:
                decision = Decision(HOVER.copy(), "hold", ("take-off phase: no setpoint sent",))
        else:
            sent = quantise(decision.setpoint)
            self._send(sent)
        self.hover_sent = False
        self._uncertain(decision, t)
        self._end_by_limits(t)
        self._log_frame(header, image, t, prediction, decision, tel)
        self.bus.ack(header, sent)

    def _predict(self, image: np.ndarray):
        try:
            return self.model.predict(image), ""
        except (ValueError, FloatingPointError, RuntimeError) as e:
            return None, f"model failed on this frame: {e}"

    def _takeoff_done(self, t: float, tel) -> bool:
        if self.camera_held or self.resumed:
            return True
        if t < self.t_takeoff + OFFBOARD_AFTER_S:
            return False
        alt = tel.altitude_m
        if math.isfinite(alt) and alt >= self.config.link.takeoff_altitude_m - ALTITUDE_TOLERANCE_M:
            return True
        if t >= self.t_takeoff + TAKEOFF_TIMEOUT_S:
            raise DaemonError(f"take-off did not reach {self.config.link.takeoff_altitude_m:.1f} m within "
                              f"{TAKEOFF_TIMEOUT_S:.0f} s of sim time (at {alt:.2f} m)")
        return False

    def _start_offboard(self, setpoint: list[float], why: str) -> None:
        from companion.vehicle_link import LinkError

        try:
            self.link.start_offboard(setpoint)
        except LinkError as e:
            raise DaemonError(str(e)) from None
        self.offboard, self.camera_held = True, False
        self.event(f"{why}: offboard")

    def _send(self, setpoint: list[float]) -> None:
        from companion.vehicle_link import LinkError

        try:
            self.link.send_setpoint(setpoint)
        except LinkError as e:
            self.event(f"setpoint not sent: {e}", "WARN")

    def _check_link(self, tel) -> None:
        """After a link loss the vehicle may have left offboard (its failsafe): take it back once it is back."""
        if not tel.connected:
            self._link_was_up = False
            return
        if not self._link_was_up:
            self._link_was_up = True
            if self.offboard and tel.flight_mode != "OFFBOARD":
                self.event(f"link back with the vehicle in {tel.flight_mode}: restarting offboard", "WARN")
                self.offboard = False
                self.camera_held = True          # resume at the next frame without the take-off wait

    def _no_frame(self) -> None:
        """Stale camera: hover, then the camera-lost failsafe (Hold by default) if it lasts."""
        if not self.offboard:
            return
        age = self.bus.feed.seconds_since_frame()
        c = self.config.camera_feed
        if age >= c.hold_after_s:
            action = self.config.failsafe.camera_lost
            self.event(f"camera lost: no valid frame for {age:.1f} s -> {action}", "ERROR")
            if action == "hold":
                self._stop_offboard()
                self.camera_held = True
            else:
                self.end_reason = "camera_lost"
                self._end_action = action
        elif age >= c.stale_after_s and not self.hover_sent:
            self.hover_sent = True
            self.event(f"camera stale: no valid frame for {age:.2f} s -> hover", "WARN")
            self._send(quantise(HOVER))

    def _uncertain(self, decision: Decision, t: float) -> None:
        if decision.verdict != "hold" or not self.offboard:
            self.hold_since = None
            return
        if self.hold_since is None:
            self.hold_since = t
        if t - self.hold_since >= self.config.failsafe.uncertain_for_s:
            self.event(f"uncertain for {t - self.hold_since:.1f} s ({decision.text}) -> "
                       f"{self.config.failsafe.uncertain}", "ERROR")
            self.end_reason = "uncertain"
            self._end_action = self.config.failsafe.uncertain

    def _end_by_limits(self, t: float) -> None:
        lim = self.config.limits
        if self.end_reason:
            return
        if self.offboard and t - self.t_takeoff >= lim.max_duration_s:
            self.end_reason = f"max_duration_s {lim.max_duration_s:g} reached"
        elif self.gates_passed >= lim.max_gates:
            self.end_reason = f"max_gates {lim.max_gates} reached"

    def _referee(self) -> None:
        for ev in self.bus.events():
            self._referee_pending.append(ev)
            kind = ev.get("kind")
            if kind == "gate_passed":
                self.gates_passed += 1
            if kind == "summary":
                self.summary = ev
                self.out(f"referee summary: {wire.encode_json(ev).decode()}")
                if self._commanded and not self.end_reason:
                    self.end_reason = "referee summary"
            elif kind in ("miss", "crash"):
                self.event(f"referee: {kind}: {ev.get('detail', '')}", "WARN")

    def _log_frame(self, header, image, t, prediction, decision, tel) -> None:
        fl = self.flog
        self._set_time(header.seq, t)
        fl.log_image(image)
        if prediction is not None:
            fl.log_prediction(prediction)
        fl.log_decision(decision)
        fl.log_telemetry(tel.position_ned, tel.attitude_deg, tel.flight_mode, tel.armed)
        pose = self.bus.pose
        if pose is not None and "pos_ned" in pose:
            fl.log_truth(pose["pos_ned"])

    def _pet_watchdog(self) -> None:
        if self._watchdog_s is None:
            return
        now = time.monotonic()
        if now >= self._next_watchdog:
            self._next_watchdog = now + self._watchdog_s
            notify.watchdog()

    # -- the end -------------------------------------------------------------------------------------------
    def _end(self) -> None:
        """Mission end: stop offboard, then the configured action; frames keep being acked while landing."""
        reason = self.end_reason
        notify.stopping(f"mission end: {reason}")
        if reason == "signal":
            self._stop_offboard()
            return
        action = self._end_action or self.config.failsafe.mission_end
        self.event(f"mission end ({reason}): {action}")
        self._safe_end(action)

    def _safe_end(self, action: str) -> None:
        """Leave offboard and hold / land / return; never raises (the vehicle's own failsafe is the backstop)."""
        from companion.vehicle_link import LinkError

        if self.link is None or not self._commanded:
            return
        try:
            if self.offboard:
                self._stop_offboard()
            if action == "hold":
                return
            (self.link.land if action == "land" else self.link.return_to_launch)()
        except LinkError as e:
            self.event(f"{action} failed: {e}", "ERROR")
            return
        self._wait_landed()

    def _stop_offboard(self) -> None:
        from companion.vehicle_link import LinkError

        if not self.offboard:
            return
        try:
            self.link.stop_offboard()
            self.event("offboard stopped (Hold)")
        except LinkError as e:
            self.event(f"offboard stop failed: {e}", "ERROR")
        self.offboard = False

    def _wait_landed(self) -> None:
        """Ack frames (no setpoint) until the vehicle is on the ground, bounded in sim and wall time."""
        t_end, last_frame = None, time.monotonic()
        while not self.stop_requested:
            self._pet_watchdog()
            tel = self.link.telemetry()
            if not tel.in_air:
                self.event("landed")
                return
            self._referee()
            frame = self.bus.feed.latest(0.05)
            if frame is None:
                if time.monotonic() - last_frame > NO_FRAME_WALL_S:
                    self.event("no frames while landing: not waiting any longer", "WARN")
                    return
                continue
            last_frame = time.monotonic()
            header, image = frame
            t = header.stamp_ns / 1e9
            t_end = t + LANDING_TIMEOUT_S if t_end is None else t_end
            self.stats.seen(header.seq)
            self._set_time(header.seq, t)
            self.flog.log_image(image)
            self.flog.log_telemetry(tel.position_ned, tel.attitude_deg, tel.flight_mode, tel.armed)
            self.bus.ack(header, None)
            if t >= t_end:
                self.event(f"not landed after {LANDING_TIMEOUT_S:.0f} s of sim time: leaving it to the autopilot",
                           "WARN")
                return

    def _set_time(self, seq: int, t: float) -> None:
        self.flog.set_time(seq, t)
        self._time_set = True
        self._flush_events()

    def _close(self) -> None:
        if self.flog is not None:
            if not self._time_set:
                self.flog.set_time(0, 0.0)       # every entry on the frame timeline, even without a frame
            self._flush_events()
            self.flog.close()
        if self.bus is not None:
            feed = self.bus.feed
            self.out(f"frames: processed {self.stats.processed}, dropped {self.stats.dropped}, "
                     f"skipped {feed.frames_skipped}, lost on the wire {feed.frames_dropped}, "
                     f"rejected {dict(feed.rejects)}")
            self.bus.close()
        if self.link is not None:
            self.link.close()
        if self.flog is not None and self.flog.path is not None:
            state = f" (incomplete: {self.flog.failed})" if self.flog.failed else ""
            self.out(f"flight log: {self.flog.path}{state}")
        notify.stopping()


def run(config: CompanionConfig, model=None) -> int:
    """`companion run`: fly the mission; the exit code."""
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format="companion: %(name)s: %(message)s")
    return Daemon(config, model=model).run()
