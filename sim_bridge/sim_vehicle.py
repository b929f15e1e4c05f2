"""One vehicle of the bridge's world: its airframe, autopilot, MAVLink endpoint, camera, referee, faults and
Zenoh topics (``sim/<name>/...``; its companion's ack and lockstep token ``companion/<name>/...``).

The bridge (sim_bridge/bridge.py) owns the clock and steps every vehicle on it; what belongs to one vehicle
lives here. A vehicle flies the mission's track from its ``first_gate`` (``Track.starting_at``), so its
referee, the track it publishes and the gate numbers in its events count from there.
"""
from __future__ import annotations

import collections
import os
import threading
import time
from typing import Callable

import numpy as np

from companion import wire
from companion.missionfile import VehicleEntry
from sim_bridge.autopilot import Autopilot
from sim_bridge.camera import Renderer
from sim_bridge.faults import FlightFaults
from sim_bridge.mavlink_endpoint import MavlinkEndpoint
from sim_bridge.mission import BridgeMission
from sim_bridge.params import Params
from sim_bridge.referee import Referee, RefereeEvent
from sim_bridge.vehicle import F450
from sim_bridge.vehicle_status import Mode
from sim_bridge.world import GATE_INNER_M, GATE_OUTER_M

Log = Callable[[str], None]
SETPOINT_MATCH_TOL = 1e-4   # m/s and rad/s: far below any command change that matters, above float32 round trips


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


def _same_setpoint(a, b) -> bool:
    # MAVLink carries float32, and MAVSDK takes yaw rate in deg/s and converts it back: compare loosely (an
    # unused yaw rate is NaN on both).
    return all(abs(x - y) <= SETPOINT_MATCH_TOL or (x != x and y != y) for x, y in zip(a, b))


def renderer_seed(mission_seed: int, index: int) -> int:
    """Vehicle 0 draws from the mission seed itself (one-vehicle flights as before); others from their own."""
    return mission_seed if index == 0 else int(np.random.SeedSequence([mission_seed, index]).generate_state(1)[0])


class SimVehicle:
    def __init__(self, mission: BridgeMission, entry: VehicleEntry, index: int, zenoh, log: Log, tag: str = ""):
        self.name, self.log, self.tag = entry.name, log, tag
        self.zenoh = None                   # before the autopilot, whose events vehicle_event reports
        self.track = track = mission.track.starting_at(entry.first_gate, entry.start)
        self.vehicle = F450(mission.home, mission.clock.physics_hz, track.start_ned, track.start_yaw_rad)
        self.autopilot = Autopilot(self.vehicle, Params(mission.params), on_event=self.vehicle_event)
        # PX4 SITL instance i: MAVLink system id 1 + i on port 14540 + i
        self.endpoint = MavlinkEndpoint(self.autopilot, mission.vehicle_target(entry), mission.mavlink.bind,
                                        sysid=1 + index, log=log,
                                        avoid_ports=[v.mavlink_port for v in mission.vehicles])
        self.renderer = Renderer(track, mission.camera, seed=renderer_seed(mission.seed, index))
        self.referee = Referee(track, max_gates=mission.referee.max_gates,
                               gate_timeout_s=mission.referee.gate_timeout_s)
        self._entry = entry
        self.faults = FlightFaults(mission.faults, mission.track)      # gate moves: the mission track's numbers
        self._faulty = bool(mission.faults)
        if mission.faults.link:
            self.endpoint.link_faults = self._link_now
        self._t_arm: float | None = None    # sim time of arming: fault windows count from it
        self._unscored: list[tuple[float, object, str | None]] = []     # (sim s, pos_ned, crash reason) per tick
        self._crash_reported = False
        self._summary_sent = False
        self.acks: AckInbox | None = None
        self.ack_rejects = wire.Rejects(f"{tag}lockstep: ack", log)
        self.companions = 0                 # lockstep companions present (their liveliness tokens)
        self.companion_seen = False         # one has been present
        self._acked = False
        self._want_setpoint: list | None = None
        self._heard_before = 0
        # Stepping on the setpoint alone (see ack_done): allowed for this frame; the setpoint in force when it
        # was published; the frame before was done in time; the last frame stepped so, and on what.
        self._seq = -1
        self._early = False
        self._in_force: tuple | None = None
        self._done = False
        self._early_step: tuple[int, tuple] | None = None
        self._early_trusted = True
        self.last_frame: tuple | None = None
        self._slot_without_frame = False
        self.zenoh = zenoh
        if zenoh is None:
            return
        v = self.name
        self._pub_camera = zenoh.declare_publisher(wire.camera_key(v))
        self._pub_no_frame = zenoh.declare_publisher(wire.no_frame_key(v))
        self._pub_pose = zenoh.declare_publisher(wire.pose_key(v))
        self._pub_referee = zenoh.declare_publisher(wire.referee_key(v))
        self._pub_status = zenoh.declare_publisher(wire.bridge_status_key(v))
        self._pub_track = zenoh.declare_publisher(wire.track_key(v))
        self._camera = mission.camera
        self._track_msg = self._track_message(track)
        self._track_due = 0.0

    def _track_message(self, track) -> bytes:
        cam = self._camera
        return wire.encode_track(
            track.name, [(g.center_ned, g.yaw_rad) for g in track.gates], GATE_INNER_M, GATE_OUTER_M,
            {"width": cam.width, "height": cam.height, "hfov_deg": cam.hfov_deg})

    def listen_for_lockstep(self) -> None:
        """Subscribe to the companion's acks and its lockstep token."""
        self.acks = AckInbox()
        self._ack_sub = self.zenoh.declare_subscriber(wire.ack_key(self.name), self.acks.on_sample)
        self._presence = self.zenoh.liveliness().declare_subscriber(
            wire.lockstep_token_key(self.name), self._on_presence, history=True)

    def stop_lockstep(self) -> None:
        self._ack_sub.undeclare()
        self._presence.undeclare()
        self.acks.close()
        self.acks = None

    def announce(self) -> None:
        """'ready' on the status topic (the links are open), then the track for the companion's log."""
        self._pub_status.put(wire.encode_status(0, "ready"))
        self.publish_track()

    def _on_presence(self, sample) -> None:
        """Zenoh's thread: a lockstep companion's token appeared (PUT) or went (DELETE)."""
        import zenoh

        put = sample.kind == zenoh.SampleKind.PUT
        self.companions = max(0, self.companions + (1 if put else -1))
        self.companion_seen |= put

    @property
    def companion_left(self) -> bool:
        """Its lockstep companion was here and has gone (ended or killed): nobody will ack its frames."""
        return self.companion_seen and self.companions == 0

    # --- one physics tick ----------------------------------------------------------------------
    def step(self) -> tuple[float, tuple[float, float, float]]:
        """Advance the physics one tick; (sim s, position NED) after it. The full state (five arrays) is built
        only for a frame (publish_frame): 17 ticks a frame, each on the lockstep handshake's serial path."""
        ap, vehicle = self.autopilot, self.vehicle
        ap.step()
        t = vehicle.time_s
        if self._t_arm is None and ap.armed:
            self._t_arm = t - vehicle.dt     # the command landed before this step, at its start
        if self._faulty and self._t_arm is not None:
            self._apply_faults(t)
        return t, vehicle.position_ned()

    def _link_now(self, direction: str) -> tuple[float, bool, float]:
        """(sim s, drop, delay_s) for a MAVLink datagram going ``direction`` now: the endpoint's link faults."""
        t = self.vehicle.time_s
        if self._t_arm is None:
            return t, False, 0.0
        return (t, *self.faults.plan.link_now(t - self._t_arm, direction))

    def _apply_faults(self, t: float) -> None:
        """This tick's world faults: the wind set for the next step, a moved gate drawn, scored and published,
        each start and end a "fault" event after the referee's events before it."""
        changes = self.faults.tick(t - self._t_arm)
        if changes.wind_ned is not None:
            self.vehicle.set_wind_ned(changes.wind_ned)
        if changes.events or changes.track is not None:
            self.score()
        if changes.track is not None:
            self.track = changes.track.starting_at(self._entry.first_gate, self._entry.start)
            self.renderer.set_track(self.track)
            self.referee.set_track(self.track)
            if self.zenoh is not None:
                self._track_msg = self._track_message(self.track)
                self.publish_track()
        for detail, data in changes.events:
            self.referee_event(self.referee.note(t, "fault", detail, data))

    def record(self, t: float, pos_ned, collision: str | None) -> None:
        """This tick for the referee (scored by ``score``), with a crash when the autopilot or the world saw one."""
        ap = self.autopilot
        crash = ap.crash_reason if ap.crashed else collision
        self._unscored.append((t, pos_ned, crash))

    def serve(self, now: float, poll: bool) -> None:
        """MAVLink: read what came in and send what is due (``poll``), or, in lockstep between frames, only the
        streams due at this tick (the rest, on wall time, is served while the bridge waits for the ack: this runs
        on every physics tick between the setpoint's arrival and the next frame); the track re-sent on wall time."""
        if poll:
            self.endpoint.poll()
        if poll or self.endpoint.streams_due():
            self.endpoint.update(now)
        if self.zenoh is not None and now >= self._track_due:
            self.publish_track()

    def score(self) -> None:
        """The referee over the ticks not scored yet, in order. In lockstep this runs while the companion works
        on the frame just published (the ticks and their order are the same, so are the events and their
        stamps; the companion handles them after that frame, as it would have anyway)."""
        for t, pos_ned, crash in self._unscored:
            for ev in self.referee.update(t, pos_ned):
                self.referee_event(ev)
            if crash is not None and not self._crash_reported:
                self._crash_reported = True
                for ev in self.referee.report_crash(t, crash):
                    self.referee_event(ev)
            if self.referee.done and not self._summary_sent:
                self._summary_sent = True
                self.referee_event(self.referee.summary(t))
        self._unscored.clear()

    def publish_frame(self, seq: int) -> None:
        """The camera frame at this tick (as the mission's camera faults deliver it), then the true pose. In
        lockstep a frame the faults drop is a no_frame message: the companion counts the gap on sim time and acks
        it, so its camera timers do not depend on this machine's timing."""
        if self.zenoh is None:
            return
        state = self.autopilot.state()
        stamp, image = state.time_s, self.renderer.render(state.pos_ned, state.quat_wxyz)
        got = (stamp, image)
        if self._faulty and self._t_arm is not None:
            got = self.faults.camera_frame(state.time_s - self._t_arm, stamp, image)
        if got is not None:
            payload, attachment = wire.encode_frame(seq, int(round(got[0] * 1e9)), got[1])
            self._pub_camera.put(payload, attachment=attachment)
            self.last_frame = (payload, attachment)
        elif self.acks is not None:
            self._pub_no_frame.put(wire.encode_no_frame(seq, int(round(stamp * 1e9))))
        self._slot_without_frame = got is None
        self._pub_pose.put(wire.encode_json({
            "stamp_ns": int(round(stamp * 1e9)), "seq": seq, "pos_ned": [float(x) for x in state.pos_ned],
            "quat_wxyz": [float(x) for x in state.quat_wxyz], "vel_ned": [float(x) for x in state.vel_ned]}))

    def republish_frame(self) -> None:
        """The waiting frame again, for a companion that subscribed late (same seq: a duplicate to skip)."""
        if self.last_frame is not None:
            self._pub_camera.put(self.last_frame[0], attachment=self.last_frame[1])

    def publish_track(self) -> None:
        self._pub_track.put(self._track_msg)
        self._track_due = time.monotonic() + wire.TRACK_REPUBLISH_S

    def referee_event(self, ev: RefereeEvent) -> None:
        d = ev.to_dict()
        self.log(f"{self.tag}[{ev.stamp_s:8.3f}] referee: {wire.referee_text(d)}")   # programs read the topic
        if self.zenoh is not None:
            self._pub_referee.put(wire.encode_json(d))

    def vehicle_event(self, t: float, text: str) -> None:
        self.log(f"{self.tag}[{t:8.3f}] {text}")           # for people; programs read the status topic
        if self.zenoh is not None:
            self._pub_status.put(wire.encode_status(int(round(t * 1e9)), "vehicle", text))

    # --- lockstep: this vehicle's ack of the frame just published -----------------------------------
    def expect_ack(self, seq: int) -> None:
        self._acked, self._want_setpoint = False, None
        self._heard_before = self.endpoint.setpoints_heard
        self._seq, self._in_force = seq, self.autopilot.last_setpoint_body()
        self._early = self._done and self.endpoint.link_faults is None and self.autopilot.mode is Mode.OFFBOARD
        self._done = False

    def take_acks(self, seq: int) -> None:
        """Decode the acks that came in; one of frame ``seq`` (with the setpoint it names) counts, and one of a
        frame stepped on its setpoint alone must name that setpoint."""
        self.acks.clear_wakeups()
        while (payload := self.acks.take()) is not None:
            try:
                ack_seq, setpoint = wire.decode_ack(payload)
            except wire.WireError as e:
                self.ack_rejects.error(e)          # counted; one line per reason per few seconds
                continue
            if ack_seq == seq:
                self._acked, self._want_setpoint = True, setpoint
            if self._early_step is not None and ack_seq == self._early_step[0]:
                if setpoint is None or not _same_setpoint(setpoint, self._early_step[1]):
                    self._early_trusted = False
                    self.log(f"{self.tag}lockstep: frame {ack_seq} stepped on a setpoint its ack does not name "
                             f"({setpoint}); each frame waits for its ack from now on")
                self._early_step = None

    def ack_done(self) -> bool:
        """Frame acked, and the setpoint the ack names has come in over MAVLink (in a mission with link faults,
        before the fault drops or holds it: from this frame's sim time; ``MavlinkEndpoint.last_setpoint``). In
        offboard, a new setpoint over MAVLink (not the one in force at the frame: MAVSDK resends that) is this
        frame's decision and is enough: its ack comes over Zenoh, mostly a little later, and is checked then."""
        if self._acked:
            self._done = self._want_setpoint is None or self._setpoint_arrived(self._want_setpoint)
        elif self._early and self._early_trusted:
            got = self.autopilot.last_setpoint_body()
            self._done = got is not None and (self._in_force is None or not _same_setpoint(got, self._in_force))
            if self._done:
                self._early_step = (self._seq, got)
        return self._done

    def ack_missing(self) -> str:
        """What this vehicle's frame still waits for, for the timeout's log line."""
        if not self._acked:
            if self._slot_without_frame:
                return (f"{self.tag}no ack of a slot without a frame (no_frame: a companion older than this bridge "
                        "acks only frames)")
            return f"{self.tag}no ack"
        return (f"{self.tag}setpoint {self._want_setpoint} not arrived "
                f"(last {self.endpoint.last_setpoint()})")

    def _setpoint_arrived(self, want: list) -> bool:
        """Come in since the frame went out (the same values in force before are not this frame's datagram)."""
        got = self.endpoint.last_setpoint()
        return (self.endpoint.setpoints_heard > self._heard_before and got is not None
                and _same_setpoint(want, got))

    def close(self) -> None:
        if self.ack_rejects.counts:
            self.log(f"{self.tag}lockstep: rejected acks by reason: {dict(sorted(self.ack_rejects.counts.items()))}")
        self.endpoint.close()
        if self.acks is not None:
            if self.acks.dropped:
                self.log(f"{self.tag}lockstep: {self.acks.dropped} acks dropped unread (more than "
                         f"{AckInbox.CAPACITY} waiting at once)")
            self.acks.close()
            self.acks = None
