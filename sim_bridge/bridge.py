"""The bridge loop: one vehicle, its autopilot, the MAVLink endpoint, camera, referee and the clock.

Real time: sim time follows wall time; a slow subscriber never stalls the loop (Zenoh drops, we do not wait).
Lockstep: after publishing frame k the loop waits for the companion's ack of frame k and, when the ack names a
setpoint, for that setpoint to have arrived over MAVLink (or a timeout, logged and counted), then steps at once:
it sleeps in one select() on the MAVLink socket and the acks' wake-up pipe, so neither arrival waits for a poll
interval. MAVLink is served while waiting (heartbeats and commands stay on wall time) and, with a companion
acking, only then: a command lands at a frame boundary, not at whichever physics tick it happened to reach.
A lockstep companion holds a Zenoh liveliness token (``wire.lockstep_token_key``); when a MAVLink client arms
the vehicle while none is present (a plain MAVSDK script, a ground station), the clock leaves lockstep for real
time and says so, since nobody would ever ack a frame.
The mission's [faults] windows (sim_bridge/faults.py) change the frames published, by sim time from arming;
each start and end is a "fault" event on the referee topic (so in the companion's .rrd too).
Zenoh carries the camera, the pose, the referee's events and the bridge's status: "ready" once the links are
open, then the autopilot's events ("armed", "mode OFFBOARD", ...), which the console shows too.
"""
from __future__ import annotations

import collections
import json
import os
import select
import threading
import time
from typing import Callable

from companion import wire
from sim_bridge.autopilot import Autopilot
from sim_bridge.camera import Renderer
from sim_bridge.faults import ImageFault, ImageFaults
from sim_bridge.mavlink_endpoint import MavlinkEndpoint
from sim_bridge.mission import BridgeMission
from sim_bridge.params import Params
from sim_bridge.referee import Referee, RefereeEvent
from sim_bridge.vehicle import F450
from sim_bridge.world import GATE_INNER_M, GATE_OUTER_M

Log = Callable[[str], None]
SETPOINT_MATCH_TOL = 1e-4   # m/s and rad/s: far below any command change that matters, above float32 round trips
WAIT_SLICE_S = 0.005        # longest sleep while waiting: stop requests, MAVLink streams on wall time, timeouts


class AckInbox:
    """Lockstep acks as Zenoh's thread delivers them, for the loop to decode, with a wake-up byte on a pipe so
    that the loop can sleep in select() beside the MAVLink socket. Bounded: in a flood the oldest are dropped."""

    CAPACITY = 1024

    def __init__(self):
        self._queue: collections.deque[bytes] = collections.deque(maxlen=self.CAPACITY)
        self._lock = threading.Lock()
        self._r, self._w = os.pipe()
        for fd in (self._r, self._w):
            os.set_blocking(fd, False)
        self.dropped = 0

    def on_sample(self, sample) -> None:
        """Zenoh's callback: never raises."""
        try:
            self.put(sample.payload.to_bytes())
        except Exception:          # noqa: BLE001 - a payload that cannot be read is a lost ack, not a crash
            pass

    def put(self, payload: bytes) -> None:
        with self._lock:
            self.dropped += len(self._queue) == self.CAPACITY
            self._queue.append(payload)
        try:
            os.write(self._w, b"\0")
        except OSError:                # pipe full: a wake-up is pending anyway
            pass

    def take(self) -> bytes | None:
        with self._lock:
            return self._queue.popleft() if self._queue else None

    def fileno(self) -> int:
        return self._r

    def clear_wakeups(self) -> None:
        """Before draining: a put after this leaves a byte, so the next select() returns at once."""
        try:
            while os.read(self._r, 4096):
                pass
        except OSError:
            pass

    def close(self) -> None:
        for fd in (self._r, self._w):
            os.close(fd)


class Bridge:
    def __init__(self, mission: BridgeMission, log: Log = print):
        self.mission, self.log = mission, log
        self.zenoh = None                   # before the autopilot, whose events _vehicle_event reports
        track = mission.track
        self.vehicle = F450(mission.home, mission.clock.physics_hz, track.start_ned, track.start_yaw_rad)
        self.autopilot = Autopilot(self.vehicle, Params(mission.params), on_event=self._vehicle_event)
        self.endpoint = MavlinkEndpoint(self.autopilot, mission.mavlink.target, mission.mavlink.bind, log=log)
        self.renderer = Renderer(track, mission.camera, seed=mission.seed)
        self.referee = Referee(track, max_gates=mission.referee.max_gates,
                               gate_timeout_s=mission.referee.gate_timeout_s)
        self.lockstep = mission.clock.mode == "lockstep"
        self.frame_period = 1.0 / mission.camera.rate_hz
        self.next_frame_t = 0.0
        self.seq = 0
        self.lockstep_timeouts = 0
        self.ack_rejects = wire.Rejects("lockstep: ack", lambda line: self.log(line))
        self._acks: AckInbox | None = None
        self._companions = 0                # lockstep companions present (their liveliness tokens)
        self.faults = ImageFaults(mission.faults)
        self._t_arm: float | None = None    # sim time of arming: fault windows count from it
        self._fault: ImageFault | None = None
        self._unscored: list[tuple[float, object, str | None]] = []     # (sim s, pos_ned, crash reason) per tick
        self._acked_once = False
        self._crash_reported = False
        self._summary_sent = False
        if mission.zenoh.enabled:
            v = mission.vehicle
            try:
                self.zenoh = wire.open_session(mission.zenoh.connect, mission.zenoh.listen, mission.zenoh.mode)
            except Exception:
                self.endpoint.close()
                raise
            self._pub_camera = self.zenoh.declare_publisher(wire.camera_key(v))
            self._pub_pose = self.zenoh.declare_publisher(wire.pose_key(v))
            self._pub_referee = self.zenoh.declare_publisher(wire.referee_key(v))
            self._pub_status = self.zenoh.declare_publisher(wire.bridge_status_key(v))
            if self.lockstep:
                self._acks = AckInbox()
                self._ack_sub = self.zenoh.declare_subscriber(wire.ack_key(v), self._acks.on_sample)
                self._presence = self.zenoh.liveliness().declare_subscriber(
                    wire.lockstep_token_key(v), self._on_presence, history=True)
            # Peers we connect to are known once the session is open, so they hear this (a recorder waits for it).
            self._pub_status.put(wire.encode_status(0, "ready"))
            # The track as rendered, for the companion's log only; re-sent on wall time for a late subscriber.
            self._pub_track = self.zenoh.declare_publisher(wire.track_key(v))
            cam = mission.camera
            self._track_msg = wire.encode_track(
                track.name, [(g.center_ned, g.yaw_rad) for g in track.gates], GATE_INNER_M, GATE_OUTER_M,
                {"width": cam.width, "height": cam.height, "hfov_deg": cam.hfov_deg})
            self._publish_track()

    # --- one physics tick ----------------------------------------------------------------------
    def tick(self) -> int | None:
        """Advance one physics step; returns the frame seq if a camera frame was published."""
        ap = self.autopilot
        ap.step()
        state = ap.state()
        if self._t_arm is None and ap.armed:
            self._t_arm = state.time_s
        self._unscored.append((state.time_s, state.pos_ned, ap.crash_reason if ap.crashed else None))
        if self._acks is None:             # with a companion acking, both happen while waiting for it
            self._score()
            self.endpoint.poll()
        self.endpoint.update(time.monotonic())
        if self.zenoh is not None and time.monotonic() >= self._track_due:
            self._publish_track()
        if state.time_s + 1e-9 >= self.next_frame_t:
            self.next_frame_t += self.frame_period
            return self._publish_frame(state)
        return None

    def _on_presence(self, sample) -> None:
        """Zenoh's thread: a lockstep companion's token appeared (PUT) or went (DELETE)."""
        import zenoh

        self._companions = max(0, self._companions + (1 if sample.kind == zenoh.SampleKind.PUT else -1))

    def clock_line(self) -> str:
        """Which clock the loop runs on, and why (printed at start)."""
        if not self.lockstep:
            return "clock: real time ([clock] mode or --realtime)"
        if self._acks is None:
            return "clock: lockstep without Zenoh: physics runs as fast as it can, nothing to wait for"
        return (f"clock: lockstep: after each frame sim time waits for a lockstep companion's ack (it holds "
                f"{wire.lockstep_token_key(self.mission.vehicle)}); until one acks, the vehicle waits at t = 0; a "
                "MAVLink client that arms with no lockstep companion present switches the clock to real time")

    def _leave_lockstep(self, why: str) -> None:
        self.log(f"clock: lockstep -> real time: {why}")
        self._vehicle_event(self.vehicle.state().time_s, f"clock: real time ({why})")
        self._ack_sub.undeclare()
        self._presence.undeclare()
        self._acks.close()
        self._acks, self.lockstep = None, False
        self._score()

    def _score(self) -> None:
        """The referee over the ticks not scored yet, in order. In lockstep this runs while the companion works
        on the frame just published (the ticks and their order are the same, so are the events and their
        stamps; the companion handles them after that frame, as it would have anyway)."""
        for t, pos_ned, crash in self._unscored:
            for ev in self.referee.update(t, pos_ned):
                self._referee_event(ev)
            if crash is not None and not self._crash_reported:
                self._crash_reported = True
                for ev in self.referee.report_crash(t, crash):
                    self._referee_event(ev)
            if self.referee.done and not self._summary_sent:
                self._summary_sent = True
                self._referee_event(self.referee.summary(t))
        self._unscored.clear()

    def _publish_frame(self, state) -> int:
        seq = self.seq
        self.seq += 1
        if self.zenoh is None:
            return seq
        stamp_ns = int(round(state.time_s * 1e9))
        image = self.renderer.render(state.pos_ned, state.quat_wxyz)
        if self.faults.faults and self._t_arm is not None:
            image = self._inject(image, state.time_s)
        payload, attachment = wire.encode_frame(seq, stamp_ns, image)
        self._pub_camera.put(payload, attachment=attachment)
        self._last_frame = (payload, attachment)
        self._pub_pose.put(wire.encode_json({
            "stamp_ns": stamp_ns, "pos_ned": [float(x) for x in state.pos_ned],
            "quat_wxyz": [float(x) for x in state.quat_wxyz], "vel_ned": [float(x) for x in state.vel_ned]}))
        return seq

    def _inject(self, image, t: float):
        """The frame as the mission's faults make it at sim time t; a "fault" event when one starts or ends."""
        active = self.faults.active(t - self._t_arm)
        if active is not self._fault:
            self._score()                   # the referee's events before it, in order
            for f, what in ((self._fault, "end"), (active, "start")):
                if f is not None:
                    self._referee_event(self.referee.note(
                        t, "fault", f"camera {f.kind} {what}s ({f.duration_s:g} s from {f.start_s:g} s after arming)",
                        {"fault": f.kind, "state": what}))
            self._fault = active
        return self.faults(image, t - self._t_arm)

    def _publish_track(self) -> None:
        self._pub_track.put(self._track_msg)
        self._track_due = time.monotonic() + wire.TRACK_REPUBLISH_S

    def _referee_event(self, ev: RefereeEvent) -> None:
        d = ev.to_dict()
        self.log(f"referee: {json.dumps(d)}")
        if self.zenoh is not None:
            d["stamp_ns"] = int(round(ev.stamp_s * 1e9))
            self._pub_referee.put(wire.encode_json(d))

    def _vehicle_event(self, t: float, text: str) -> None:
        self.log(f"[{t:8.3f}] {text}")                     # for people; programs read the status topic
        if self.zenoh is not None:
            self._pub_status.put(wire.encode_status(int(round(t * 1e9)), "vehicle", text))

    # --- clocks ----------------------------------------------------------------------------------
    def _serve_mavlink(self, timeout_s: float, *wake_fds: int) -> None:
        select.select([self.endpoint.fileno(), *wake_fds], [], [], max(0.0, timeout_s))
        self.endpoint.poll()
        self.endpoint.update(time.monotonic())

    def _wait_for_ack(self, seq: int, should_stop: Callable[[], bool]) -> None:
        timeout = self.mission.clock.lockstep_timeout_s
        deadline = time.monotonic() + timeout
        want_setpoint = None
        acked = False
        republish_at = time.monotonic() + 0.5
        self._score()
        while not should_stop():
            self._acks.clear_wakeups()
            while (payload := self._acks.take()) is not None:
                try:
                    ack_seq, setpoint = wire.decode_ack(payload)
                except wire.WireError as e:
                    self.ack_rejects.error(e)      # counted; one line per reason per few seconds
                    continue
                if ack_seq == seq:
                    acked, want_setpoint = True, setpoint
            if acked and (want_setpoint is None or self._setpoint_arrived(want_setpoint)):
                self._acked_once = True
                return
            now = time.monotonic()
            if not self._acked_once and self._companions == 0 and self.autopilot.armed:
                self._leave_lockstep("a MAVLink client armed the vehicle and no lockstep companion is present")
                return
            # Until the companion's first ack the vehicle waits on the ground, so the flight starts at sim time 0;
            # the waiting frame is re-sent for a companion that subscribes late (same seq: a duplicate to skip).
            if not self._acked_once and now > republish_at:
                republish_at += 0.5
                self._pub_camera.put(self._last_frame[0], attachment=self._last_frame[1])
            if self._acked_once and now > deadline:
                self.lockstep_timeouts += 1
                what = ("no ack" if not acked else
                        f"setpoint {want_setpoint} not arrived (last {self.autopilot.last_setpoint_body()})")
                self.log(f"lockstep: timeout on frame {seq} after {timeout:.2f} s: {what} "
                         f"({self.lockstep_timeouts} timeouts)")
                return
            left = deadline - now if self._acked_once else WAIT_SLICE_S
            self._serve_mavlink(min(WAIT_SLICE_S, left), self._acks.fileno())

    def _setpoint_arrived(self, want: list) -> bool:
        got = self.autopilot.last_setpoint_body()
        if got is None:
            return False
        # MAVLink carries float32, and MAVSDK takes yaw rate in deg/s and converts it back: compare loosely.
        return all(abs(w - g) <= SETPOINT_MATCH_TOL for w, g in zip(want, got))

    def run(self, should_stop: Callable[[], bool]) -> None:
        if self.lockstep:
            self._run_lockstep(should_stop)
        if not self.lockstep:               # from the start, or after leaving lockstep
            self._run_realtime(should_stop)

    def _run_realtime(self, should_stop: Callable[[], bool]) -> None:
        dt = self.vehicle.dt
        t0 = time.monotonic() - self.vehicle.state().time_s
        behind_logged = False
        while not should_stop():
            now = time.monotonic() - t0
            steps = 0
            while self.vehicle.state().time_s + dt <= now and steps < 50:
                self.tick()
                steps += 1
            if steps == 50 and not behind_logged:
                behind_logged = True
                self.log("realtime: physics falls behind wall time")
            self._serve_mavlink(t0 + self.vehicle.state().time_s + dt - time.monotonic())

    def _run_lockstep(self, should_stop: Callable[[], bool]) -> None:
        try:
            while self.lockstep and not should_stop():
                seq = self.tick()
                if seq is not None and self._acks is not None:
                    self._wait_for_ack(seq, should_stop)
        finally:
            self._score()

    def close(self) -> None:
        if self.ack_rejects.counts:
            self.log(f"lockstep: rejected acks by reason: {dict(sorted(self.ack_rejects.counts.items()))}")
        self.endpoint.close()
        if self.zenoh is not None:
            self.zenoh.close()
            self.zenoh = None
        if self._acks is not None:
            if self._acks.dropped:
                self.log(f"lockstep: {self._acks.dropped} acks dropped unread (more than "
                         f"{AckInbox.CAPACITY} waiting at once)")
            self._acks.close()
            self._acks = None
