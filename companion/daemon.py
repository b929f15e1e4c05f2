"""The companion daemon: camera frames in, gated body-velocity setpoints out, one Rerun log per flight.

One loop, driven by camera frames: each frame goes to the mission pilot (companion/pilot.py: the model, the
uncertainty gate and the mission's phases, no I/O); what it decides is sent over MAVSDK first and, in lockstep,
the frame is then acknowledged with it so that the bridge's clock waits for us; the model's noise for the
next frame is drawn and the frame logged after that. A frame is handled on Zenoh's thread as it arrives (one
thread wake-up less per frame on the critical path), the loop's turns and these serialised by one lock; in real
time only while turns are quick (``_fly``). The pilot decides by frame stamps (sim time), so two
lockstep runs of one mission switch to offboard, gate and end at the same frames. Phase changes and the
mission's end are published on the companion's status topic.

Start-up: connect, wait for health, then arm and take off BEFORE the first ack (the lockstep bridge keeps sim
time at 0 until then and serves commands while it waits). A daemon restarted while the vehicle is flying
neither arms nor takes off: it goes straight to offboard, unless the vehicle is landing or returning (LAND, RTL:
a failsafe or a mission end in progress), when it acks frames until the vehicle has landed and exits 0. SIGTERM / SIGINT: offboard stop (Hold), log
flushed, exit 0.
"""
from __future__ import annotations

import logging
import math
import signal
import threading
import time
import traceback
from dataclasses import dataclass
from typing import Callable

import numpy as np

from companion import notify, wire
from companion.config import CompanionConfig
from companion.deadline import PipelineDeadline
from companion.dependability import DependabilityError
from companion.missionfile import MissionError
from companion.pilot import LANDING_MODES, Command, End, MissionPilot, Phase, PilotError, Step, model_decider
from models.catalog import missing_weights

log = logging.getLogger(__name__)

LANDING_TIMEOUT_S = 20.0      # sim time to wait for "landed" at the end (frames keep being acked)
NO_FRAME_WALL_S = 30.0        # wall time without any frame at the end before giving up waiting

Out = Callable[[str], None]
MODE_WAIT_S = 3.0          # a restarted daemon waits this long for the flight mode of a vehicle in the air


class DaemonError(RuntimeError):
    """The flight cannot start or go on (no vehicle, no model, take-off failed); exit 1 with this message."""


class _Stopped(Exception):
    """SIGTERM / SIGINT before the vehicle was commanded: nothing to undo."""


def load_navigation_model(config: CompanionConfig):
    """models.navigation.load_model for the configured model; DaemonError naming what is missing."""
    from models.navigation import load_model, set_threads

    set_threads(config.model.threads)
    missing = missing_weights(config.model.name, config.model.weights)
    if missing:
        raise DaemonError(f"model {config.model.name}: no weights in {config.model.weights} "
                          f"(missing {', '.join(p.name for p in missing)}); train them or set [model] weights "
                          "(`companion demo` flies a scripted square without them, as sim-bridge fly does then)")
    try:
        return load_model(config.model.name, config.model.weights, seed=config.model.seed)
    except ValueError as e:
        raise DaemonError(f"model {config.model.name}: {e}") from None


def preflight(config: CompanionConfig):
    """What run loads before it touches the vehicle (the model's weights against their cards, the dependability
    framework's fitted files), for the checks: the model, or MissionError naming the table at fault."""
    try:
        model = load_navigation_model(config)
    except DaemonError as e:
        raise MissionError(config.path, "model.weights", str(e)) from None
    try:
        config.framework()
    except DependabilityError as e:
        raise MissionError(config.path, "dependability", str(e).removeprefix("dependability: ")) from None
    return model


@dataclass
class FrameStats:
    processed: int = 0
    first_seq: int | None = None
    last_seq: int | None = None
    earlier: int = 0                    # frames in the ranges of earlier streams (a bridge restarted from 0)

    def seen(self, seq: int) -> None:
        self.processed += 1
        if self.last_seq is not None and seq < self.last_seq:     # a new stream: its range counts on its own
            self.earlier += self.last_seq - self.first_seq + 1
            self.first_seq = None
        self.first_seq = seq if self.first_seq is None else self.first_seq
        self.last_seq = seq

    @property
    def dropped(self) -> int:
        """Frames in the seen ranges that were never processed (overwritten or lost on the way)."""
        if self.first_seq is None:
            return 0
        return self.earlier + self.last_seq - self.first_seq + 1 - self.processed


class Bus:
    """The Zenoh side: latest camera frame, referee events, ground-truth pose and track, lockstep acks.

    Ground truth (pose, track) is for the flight log only: nothing that flies reads it."""

    def __init__(self, config: CompanionConfig):
        from companion.camera_feed import CameraFeed

        c = config.camera_feed
        self.session = wire.open_session(c.connect, c.listen, c.mode)
        self._lock = threading.Lock()
        self._events: list[dict] = []
        self.pose: dict | None = None
        self.track: wire.TrackInfo | None = None
        self.rejects = {k: wire.Rejects(f"{k} message", log.warning)
                        for k in ("referee", "pose", "track", "no_frame")}
        # lockstep: called on Zenoh's thread with (seq, stamp_ns) of a frame slot with no frame; None: acked as is
        self.on_no_frame: Callable[[int, int], None] | None = None
        try:        # a session left open keeps the process from exiting: closed if any declaration fails
            # The companion's config has no camera size: the first frame's size is the flight's, a change a reject.
            self.feed = CameraFeed(self.session, c.key, lock_size=True)
            self._subs = [self.session.declare_subscriber(wire.referee_key(config.vehicle), self._on_referee),
                          self.session.declare_subscriber(wire.pose_key(config.vehicle), self._on_pose),
                          self.session.declare_subscriber(wire.track_key(config.vehicle), self._on_track)]
            self._acks = (self.session.declare_publisher(config.lockstep.ack_key) if config.lockstep.enabled
                          else None)
            if config.lockstep.enabled:
                self._subs.append(self.session.declare_subscriber(wire.no_frame_key(config.vehicle),
                                                                  self._on_no_frame))
            # held from before arming: a lockstep bridge then keeps its clock waiting for our acks
            self._token = (self.session.liveliness().declare_token(wire.lockstep_token_key(config.vehicle))
                           if config.lockstep.enabled else None)
            self._status = self.session.declare_publisher(wire.companion_status_key(config.vehicle))
        except BaseException:
            self.session.close()
            raise

    # Zenoh's threads call these: each decodes with a total decoder, counts a reject, and never raises.
    def _on_referee(self, sample) -> None:
        try:
            ev = wire.decode_referee(sample.payload.to_bytes())
        except wire.WireError as e:
            self.rejects["referee"].error(e)
            return
        with self._lock:
            if len(self._events) < 10000:          # bounded between two frames, whatever a peer sends
                self._events.append(ev)

    def _on_pose(self, sample) -> None:
        try:
            self.pose = wire.decode_pose(sample.payload.to_bytes())
        except wire.WireError as e:
            self.rejects["pose"].error(e)

    def _on_track(self, sample) -> None:
        if self.track is None:
            try:
                self.track = wire.decode_track(sample.payload.to_bytes())
            except wire.WireError as e:
                self.rejects["track"].error(e)

    def _on_no_frame(self, sample) -> None:
        try:
            seq, stamp_ns = wire.decode_no_frame(sample.payload.to_bytes())
        except wire.WireError as e:
            self.rejects["no_frame"].error(e)
            return
        handler = self.on_no_frame
        if handler is not None:
            handler(seq, stamp_ns)
        else:
            self.ack_slot(seq, stamp_ns, None)

    def events(self) -> list[dict]:
        with self._lock:
            out, self._events = self._events, []
        return out

    def ack(self, header: wire.FrameHeader, setpoint: list[float] | None) -> None:
        self.ack_slot(header.seq, header.stamp_ns, setpoint)

    def ack_slot(self, seq: int, stamp_ns: int, setpoint: list[float] | None) -> None:
        if self._acks is not None:
            self._acks.put(wire.encode_ack(seq, stamp_ns, setpoint))

    def status(self, stamp_ns: int, kind: str, text: str = "", **fields) -> None:
        self._status.put(wire.encode_status(stamp_ns, kind, text, **fields))

    def report_flight_log(self, stamp_ns: int, flog) -> None:
        """Where a finished flight log is and whether it is whole, on the status topic (fly prints it at the end)."""
        if flog.path is not None:
            self.status(stamp_ns, "flight_log", flog.report(), path=str(flog.path), complete=not flog.failed)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        if self._token is not None:
            self._token.undeclare()
        self.feed.close()
        self.session.close()


class Daemon:
    """One flight of one mission. `model` may be given (tests); otherwise it is loaded from the config."""

    def __init__(self, config: CompanionConfig, model=None, out: Out | None = None, link_factory=None):
        self.config = config
        self.model = model
        self.out = notify.passenger(out or notify.console("companion"))
        self._link_factory = link_factory
        self.stop_requested = False
        self._commanded = False             # once the vehicle got a command, a signal must not abort mid-way
        self._pending: list[tuple[str, str]] = []   # (text, level) from other threads, logged by the loop
        self._plock = threading.Lock()
        self.stats = FrameStats()
        self.summary: dict | None = None
        self.pilot: MissionPilot | None = None
        self.flog = None
        self.link = None
        self.deadline: PipelineDeadline | None = None   # real time only
        self._deadline_held = False         # the deadline's thread stopped offboard
        self.bus: Bus | None = None
        self.offboard = False               # what the vehicle was told (the pilot says what it should be)
        self._phase: Phase | None = None    # the last phase published
        self.end_reason = ""                # why the mission ends: a pilot End's reason, or "signal"
        self._end_by: End | None = None
        self._stamp_ns = 0                  # sim time of what the companion reports now
        self._frame_ns = 0                  # the last frame's stamp
        self._next_watchdog = 0.0
        self._watchdog_s = notify.watchdog_interval_s()
        self._referee_pending: list[dict] = []
        self._time: tuple[int, float] = (0, 0.0)     # the frame (seq, sim s) the log's entries go on now
        self._turn = threading.Lock()       # one frame-loop turn at a time: the loop's, or Zenoh's thread's
        self._flying = False                # the frame loop runs (Zenoh's thread takes turns only then)
        self._failed: Exception | None = None   # raised on Zenoh's thread, re-raised by the loop
        self._slow_turns = False            # the last frame's turn took longer than _quick_turn_s
        self._quick_turn_s = math.inf if config.lockstep.enabled else config.frame_period_s / 2
        self._truth_due: dict[int, tuple[int, float]] = {}   # frame stamp_ns -> (seq, t): true pose not logged

    @property
    def gates_passed(self) -> int:
        return self.pilot.gates_passed if self.pilot is not None else 0

    # -- reporting ---------------------------------------------------------------------------------------
    def event(self, text: str, level: str = "INFO", kind: str = "event") -> None:
        """Print now; into the flight log from the loop's thread (Rerun's frame time is per thread); a WARN or
        ERROR also on the status topic (as `kind`), where a campaign sees what noticed a fault; an ERROR also as the
        service's status (`systemctl status` shows the last one)."""
        self.out(notify.leveled(text, level))
        if level == "ERROR":
            notify.status(text)
        with self._plock:
            self._pending.append((text, level))
        if level in ("WARN", "ERROR") and self.bus is not None:
            self.bus.status(self._stamp_ns, kind, text, level=level)

    def _flush_events(self) -> None:
        """Log what happened since the last frame, on that frame's time (call after set_time)."""
        with self._plock:
            pending, self._pending = self._pending, []
        referee, self._referee_pending = self._referee_pending, []
        if self.flog is not None:
            bus = self.bus
            self.flog.log_news(bus.track if bus else None, pending, referee, bus.pose if bus else None)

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
            self._error(f"error: {e}")
            self._safe_end("land")
            return 1
        except Exception as e:                      # a bug must not leave the vehicle in offboard: hold, report
            self._error(f"error: unexpected {type(e).__name__}: {e}")
            self.out(traceback.format_exc())
            self._safe_end("hold")
            return 1
        finally:
            self._close()
            for s, h in old.items():
                signal.signal(s, h)

    def _error(self, text: str) -> None:
        """Why the flight stops: on the console, in the flight log (when there is one) and on the status topic
        (kind "error"); never raises, so that the safe end follows."""
        try:
            self.event(text, "ERROR", kind="error")
        except Exception:                            # noqa: BLE001 - printed first; the topic is best effort
            pass

    def _log_failed(self, text: str) -> None:
        """The flight log gave up (a sink failed, its disk is filling): said at once, to the console and systemd."""
        self.out(text)
        notify.status(text)

    def _run(self) -> int:
        from companion.flight_log import FlightLog
        from companion.vehicle_link import LinkError, VehicleLink

        cfg = self.config
        if self.model is None:
            self.model = load_navigation_model(cfg)
        self.out(f"model {self.model.describe()}")
        try:
            framework = cfg.framework()         # before arming: a missing fitted file stops us on the ground
        except DependabilityError as e:
            raise DaemonError(str(e)) from None
        self.out(f"mission {cfg.mission}: model {cfg.model.name} ({cfg.model.setpoint} setpoint), "
                 f"{'lockstep' if cfg.lockstep.enabled else 'real time'}")
        self.bus = Bus(cfg)
        rules = cfg.pilot_rules()               # before the vehicle is touched: a bad rule must not wait until airborne
        factory = self._link_factory or VehicleLink
        self.link = factory(cfg.link.url, on_event=self.event, telemetry_hz=cfg.link.telemetry_hz)
        try:
            self.link.connect(cfg.link.connect_timeout_s)
            self.link.wait_healthy(cfg.link.health_timeout_s)
            notify.ready(f"connected to {cfg.link.url}, healthy")
            self.out("vehicle healthy")
            # the flight log from here on, as PX4's logger starts at arming: a daemon that systemd restarts while
            # the vehicle is not up leaves no log per attempt (what came before is in it, from the pending events)
            self.flog = FlightLog(cfg.rrd_path(), cfg.logging.app_id, cfg.logging.live_url or None,
                                  cfg.logging.jpeg_quality, on_error=self._log_failed,
                                  dependability=cfg.dependability.enabled)
            in_air = self.link.vehicle_in_air()
            if not in_air:
                self._wait_for_camera(cfg.link.health_timeout_s)
            self._pet_watchdog()
            self._commanded = True
            if in_air:
                mode = self._landing_mode()
                if mode is None:                  # it may be landing or returning: not ours to take over
                    self.event(f"vehicle in the air, its flight mode unknown (none named within {MODE_WAIT_S:g} "
                               "s): not taking it over", "ERROR")
                    return 1
                if mode:
                    return self._resume_landing(mode)
                self.event("vehicle already in the air: not arming, not taking off")
            else:
                if not self.link.telemetry().armed:
                    self.link.arm()
                self._pet_watchdog()
                self.link.takeoff(cfg.link.takeoff_altitude_m)
        except LinkError as e:
            raise DaemonError(str(e)) from None
        f = cfg.failsafe
        if not cfg.lockstep.enabled:           # in lockstep the bridge's clock waits for each decision
            self.deadline = PipelineDeadline(f.pipeline_hover_s, f.pipeline_hold_s, self._deadline_hover,
                                             self._deadline_hold).start()
        self.pilot = MissionPilot(rules, model_decider(self.model, rules), resumed=in_air, dependability=framework)
        self._fly()
        self._end()
        return 0

    def _wait_for_camera(self, timeout_s: float) -> None:
        """Before arming: a camera frame, without taking it (the pilot's first); DaemonError when none comes, so the
        vehicle never takes off on a feed that is not there (it armed, climbed and hovered, silent)."""
        deadline = time.monotonic() + timeout_s
        while not self.bus.feed.wait(min(1.0, deadline - time.monotonic())):     # in slices: systemd's watchdog
            self._pet_watchdog()
            if time.monotonic() >= deadline:
                c = self.config.camera_feed
                where = ", ".join(c.connect or c.listen) or "Zenoh's scouting"
                raise DaemonError(f"no camera frame on {c.key} (via {where}) within {timeout_s:g} s ([link] "
                                  "health_timeout_s): not arming; is the bridge publishing there ([zenoh] listen, "
                                  "[camera_feed] connect)?")

    def _landing_mode(self) -> str | None:
        """The vehicle's flight mode when it is landing or returning (a failsafe or a mission end), None when it
        is not known (none arrived, or MAVSDK cannot name it), else ''."""
        wait_for = getattr(self.link, "wait_for", None)
        if wait_for is not None and not wait_for("flight_mode", MODE_WAIT_S):
            return None
        mode = self.link.telemetry().flight_mode
        return None if mode == "UNKNOWN" else mode if mode in LANDING_MODES else ""

    def _resume_landing(self, mode: str) -> int:
        """Restarted while the vehicle lands or returns: never take it back into offboard; ack frames until landed."""
        text = (f"vehicle already in the air in {mode} (a failsafe or a mission end in progress): "
                "not resuming offboard, waiting until it has landed")
        self.end_reason = "resumed_landing"
        notify.status(text)
        self.event(text, "WARN")
        self.bus.status(self._stamp_ns, "mission_end", text, reason=self.end_reason, action="none")
        self._wait_landed()
        return 0

    def _fly(self) -> None:
        """The frame loop until the mission ends, a failsafe ends it or a signal comes. Each frame is handled on
        Zenoh's thread the moment it arrives (``_on_frame``: no hand-off to this thread on the critical path);
        this loop handles the rest: the absence of frames, and a frame that came while it was busy. Zenoh queues
        the frames that come while its thread is busy, so in real time, after a turn longer than half a frame
        period, frames are left to this loop (which takes only the newest) until a turn is quick again; in
        lockstep none can queue, since the bridge's clock waits for each ack."""
        feed = self.bus.feed
        feed.on_frame, self.bus.on_no_frame = self._on_frame, self._on_no_frame
        self._flying = True
        try:
            while True:
                feed.wait(0.05)
                with self._turn:
                    if not self._next_turn(from_loop=True):
                        break
        finally:
            feed.on_frame = self.bus.on_no_frame = None
            with self._turn:               # a frame on Zenoh's thread finishes first, and none starts after
                self._flying = False
        if self.stop_requested:
            self.event("signal: stopping offboard (Hold)")
            self.end_reason = "signal"

    def _on_frame(self) -> None:
        """Zenoh's thread, a frame just accepted: handle it now, unless the loop is busy or turns are slow (the
        loop takes it next)."""
        if self._slow_turns or not self._turn.acquire(blocking=False):
            return
        try:
            if self._flying and self._failed is None:
                self._next_turn(from_loop=False)
        except Exception as e:             # noqa: BLE001 - the loop raises it
            self._failed = e
        finally:
            self._turn.release()

    def _on_no_frame(self, seq: int, stamp_ns: int) -> None:
        """Zenoh's thread, lockstep: frame slot ``seq`` had no frame (a dropped-frames fault). The camera timers
        count the gap on sim time, as the in-process loop does (on wall time the hover fell on one frame or the
        next by this machine's timing), and the slot is acked with the setpoint that went out, if one did: the
        pilot's hover, or else the setpoint in force again, as MAVSDK's stream resends it (at 20 Hz of wall time,
        which in lockstep may not fall in the slot: the autopilot's offboard-loss failsafe would see a gap)."""
        with self._turn:
            sent = None
            try:
                if self._flying and self._failed is None and not (self.stop_requested or self.end_reason):
                    step = self.pilot.no_frame((stamp_ns - self._frame_ns) / 1e9)
                    if step is not None:
                        self._stamp_ns = stamp_ns
                        sent = self._apply(step)
                    elif self.offboard and (sp := self.link.setpoint_in_force) is not None and self._send(sp):
                        sent = sp                       # MAVSDK resends it at 20 Hz of wall time: here once a slot
            except Exception as e:             # noqa: BLE001 - the loop raises it
                self._failed = e
            self.bus.ack_slot(seq, stamp_ns, sent)

    def _next_turn(self, from_loop: bool) -> bool:
        """One turn of the frame loop (the caller holds ``_turn``): the waiting frame, or from the loop its
        absence; False once the flight is over (a waiting frame is left for the landing to ack)."""
        if self._failed is not None:
            failed, self._failed = self._failed, None
            raise failed
        if self.stop_requested or self.end_reason:
            return False
        self._pet_watchdog()
        self._referee()
        if self.end_reason:
            return False
        frame = self.bus.feed.latest()
        if frame is None and not from_loop:
            return True                     # the loop took the frame first
        if frame is not None:
            header, image = frame
            self._frame(header, image, header.stamp_ns / 1e9)
        elif not self.config.lockstep.enabled:    # in lockstep a gap comes as slots on sim time: _on_no_frame
            age = self.bus.feed.seconds_since_frame()
            step = self.pilot.no_frame(age)
            if step is not None:
                # stamped when it happens: the last frame's sim time plus the gap (wall s)
                self._stamp_ns = self._frame_ns + int(age * 1e9)
                self._apply(step)
        self._beat()
        return True

    def _frame(self, header: wire.FrameHeader, image: np.ndarray, t: float) -> None:
        start = time.monotonic()
        tel = self.link.telemetry()
        self.stats.seen(header.seq)
        self._stamp_ns = self._frame_ns = header.stamp_ns
        try:
            step = self.pilot.frame(image, t, tel.altitude_m, tel.connected, tel.flight_mode, tel.armed)
        except PilotError as e:
            raise DaemonError(str(e)) from None
        self.bus.ack(header, self._apply(step))     # what went out: a lockstep bridge waits for it to come in
        self._draw_ahead()
        self._log_frame(header, image, t, step, tel)
        self._slow_turns = time.monotonic() - start > self._quick_turn_s

    def _draw_ahead(self) -> None:
        """The model's noise for the next frame, drawn now that the setpoint is out (models.navigation)."""
        draw = getattr(self.model, "draw_ahead", None)       # test stand-ins may have none
        if draw is not None:
            draw()

    def _apply(self, step: Step) -> list[float] | None:
        """Tell the vehicle what the pilot decided, then report it (the phase on the status topic when it changes);
        the setpoint that went out, if one did."""
        sent = None
        if step.command is Command.START_OFFBOARD:
            self._start_offboard(step.setpoint)
            sent = step.setpoint
        elif step.command is Command.SETPOINT and self.offboard and self._send(step.setpoint):
            sent = step.setpoint
        elif step.command is Command.STOP_OFFBOARD:
            self._stop_offboard()
        for text, level in step.events:
            self.event(text, level)
        if step.end is not None:
            self._ending(step.end)
        if step.phase is not self._phase:
            self._phase = step.phase
            self.bus.status(self._stamp_ns, "phase", step.phase.value, phase=step.phase.value)
            notify.status(f"phase {step.phase.value}")           # after an error's status: what it is now
        return sent

    def _start_offboard(self, setpoint: list[float]) -> None:
        from companion.vehicle_link import LinkError

        try:
            self.link.start_offboard(setpoint)
        except LinkError as e:
            raise DaemonError(str(e)) from None
        self.offboard = True
        if self.deadline is not None:
            self.deadline.arm()

    def _send(self, setpoint: list[float]) -> bool:
        from companion.vehicle_link import LinkError

        try:
            self.link.send_setpoint(setpoint)
        except LinkError as e:
            self.event(f"setpoint not sent: {e}", "WARN")
            return False
        return True

    def _referee(self) -> None:
        for ev in self.bus.events():
            self._referee_pending.append(ev)
            kind = ev.get("kind")
            if kind == "summary":
                self.summary = ev
                self.out(f"referee {wire.referee_text(ev)}")
            elif kind in ("miss", "crash", "fault"):
                self.event(f"referee: {wire.referee_text(ev)}", "WARN")
            end = self.pilot.referee_event(kind) if self._commanded and self.pilot is not None else None
            if end is not None:
                self._ending(end)

    def _ending(self, end: End) -> None:
        if not self.end_reason:
            self.end_reason, self._end_by = end.reason, end

    def _log_frame(self, header, image, t, step: Step, tel) -> None:
        fl = self.flog
        self._set_time(header.seq, t)
        fl.log_image(image)
        if step.prediction is not None:
            fl.log_prediction(step.prediction)
        fl.log_decision(step.decision, step.phase.value)
        if step.dependability is not None:
            fl.log_dependability(step.dependability)
        fl.log_link_telemetry(tel)
        self._log_truth(header.seq, t, header.stamp_ns)

    def _log_truth(self, seq: int, t: float, stamp_ns: int) -> None:
        """The bridge's true pose on the time of the frame it was taken at: it follows the frame on the wire, so
        it is this frame's or (lockstep, the frame handled before Zenoh delivers what follows it) the last one's."""
        due = self._truth_due
        due[stamp_ns] = (seq, t)
        pose = self.bus.pose
        at = due.pop(pose.get("stamp_ns"), None) if isinstance(pose, dict) and "pos_ned" in pose else None
        if at is not None:
            self.flog.log_truth(pose["pos_ned"], at=at)
        while len(due) > 2:                 # a pose that never came is not waited for
            del due[next(iter(due))]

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
        end = self._end_by or End(reason, "hold", reason)          # no End: a signal, offboard stop (Hold) only
        text = f"mission end ({end.text}): {end.action}"
        notify.stopping(text)
        self.bus.status(self._stamp_ns, "mission_end", text, reason=reason, action=end.action)
        if reason == "signal":
            self._stop_offboard()
            return
        self.event(text)
        self._safe_end(end.action)

    def _safe_end(self, action: str) -> None:
        """Leave offboard and hold / land / return; never raises (the vehicle's own failsafe is the backstop)."""
        from companion.vehicle_link import LinkError

        if self.link is None or not self._commanded:
            return
        if action == "none":                  # PX4 (a failsafe) or an operator has the vehicle: leave it be
            if self.deadline is not None:
                self.deadline.disarm()
            self.offboard = False
            tel = self.link.telemetry()
            if tel.in_air and tel.flight_mode in LANDING_MODES:     # as a restarted daemon: ack frames (the
                self._wait_landed()                                  # lockstep clock) and log until landed
            return
        try:
            if self.offboard:
                self._stop_offboard()
            if action == "hold":
                return
            (self.link.land if action == "land" else self.link.return_to_launch)()
        except LinkError as e:
            self.event(str(e), "ERROR")           # names the step
            return
        self._wait_landed()

    def _stop_offboard(self) -> None:
        from companion.vehicle_link import LinkError

        if self.deadline is not None:
            self.deadline.disarm()
        if not self.offboard:
            return
        try:
            self.link.stop_offboard()
            self.event("offboard stopped (Hold)")
        except LinkError as e:
            self.event(str(e), "ERROR")        # names the step
        self.offboard = False

    def _beat(self) -> None:
        """The loop is alive (a frame decided, or its absence handled); after the deadline's Hold, restart."""
        if self.deadline is None:
            return
        if self.deadline.beat() == "hold" and self._deadline_held:
            self._deadline_held, self.offboard = False, False
            self.pilot.pipeline_stalled()
            self.event("pipeline back after the deadline's Hold: restarting offboard at the next frame", "WARN")
        for text in self.deadline.errors():
            self.event(text, "ERROR")

    def _deadline_hover(self, late_s: float) -> None:
        """The deadline's thread: replace the setpoint MAVSDK keeps resending by a hover."""
        self.event(f"pipeline deadline: no decision for {late_s:.2f} s -> hover", "ERROR")
        self._send([0.0, 0.0, 0.0, 0.0])

    def _deadline_hold(self, late_s: float) -> None:
        """The deadline's thread: stop offboard (Hold) before the autopilot's offboard-loss failsafe would;
        never when the vehicle already lands or returns (its own failsafe or the mission's end)."""
        from companion.vehicle_link import LinkError

        mode = self.link.telemetry().flight_mode
        if mode in LANDING_MODES:
            self.event(f"pipeline deadline: no decision for {late_s:.2f} s; the vehicle is in {mode}: left as is",
                       "ERROR")
            return
        self.event(f"pipeline deadline: no decision for {late_s:.2f} s -> Hold", "ERROR")
        try:
            self.link.stop_offboard()
            self._deadline_held = True
        except LinkError as e:
            self.event(str(e), "ERROR")        # names the step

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
            self.bus.ack(header, None)
            self._set_time(header.seq, t)
            self.flog.log_image(image)
            self.flog.log_link_telemetry(tel)
            if t >= t_end:
                self.event(f"not landed after {LANDING_TIMEOUT_S:.0f} s of sim time: leaving it to the autopilot",
                           "WARN")
                return

    def _set_time(self, seq: int, t: float) -> None:
        self.flog.set_time(seq, t)
        self._time = (seq, t)
        self._flush_events()

    def _close(self) -> None:
        if self.deadline is not None:
            self.deadline.close()
        if self.flog is not None:
            # every entry on the frame timeline, even without a frame; on this thread's too (Rerun's frame time
            # is per thread, and in lockstep the frames were logged on Zenoh's)
            self.flog.set_time(*self._time)
            self._flush_events()
            self.flog.close()
        log_line = self.flog.report() if self.flog is not None else ""
        if self.bus is not None:
            if self.flog is not None:
                self.bus.report_flight_log(self._stamp_ns, self.flog)
            feed = self.bus.feed
            self.out(f"frames: processed {self.stats.processed}, dropped {self.stats.dropped}, "
                     f"skipped {feed.frames_skipped}, lost on the wire {feed.frames_dropped}, "
                     f"re-sent {feed.frames_resent}, rejected {dict(feed.rejects)}")
            self.bus.close()
        if self.link is not None:
            self.link.close()
        if log_line:
            self.out(log_line)
        notify.stopping()


def run(config: CompanionConfig, model=None) -> int:
    """`companion run`: fly the mission; the exit code."""
    return Daemon(config, model=model).run()
