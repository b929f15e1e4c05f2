"""One frame through the daemon: the setpoint goes out before anything else is done with the frame."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from companion import daemon, wire
from companion.config import CompanionConfig, LockstepConfig
from companion.gating import Decision
from companion.pilot import Command, Phase, Step
from companion.vehicle_link import TelemetrySnapshot


class Recorder:
    """Stands in for the link, the bus, the flight log, the pilot and the model: each call is recorded."""

    def __init__(self, calls: list[str], name: str, **returns):
        self.calls, self.name, self.returns = calls, name, returns

    def __getattr__(self, attr):
        if attr.startswith("_"):
            raise AttributeError(attr)

        def call(*a, **k):
            self.calls.append(f"{self.name}.{attr}")
            return self.returns.get(attr)
        return call


def test_setpoint_first_then_ack_then_the_next_noise_then_the_log():
    calls: list[str] = []
    step = Step(Phase.OFFBOARD, Decision(np.zeros(4), "pass"), Command.SETPOINT, [1.0, 0.0, 0.0, 0.0])
    d = daemon.Daemon(CompanionConfig(Path("m.toml")), model=Recorder(calls, "model"), out=calls.append)
    d.link = Recorder(calls, "link", telemetry=TelemetrySnapshot(connected=True))
    d.pilot = Recorder(calls, "pilot", frame=step)
    d.bus = Recorder(calls, "bus")
    d.bus.pose = None
    d.flog = Recorder(calls, "log")
    d.offboard, d._phase = True, Phase.OFFBOARD
    header = wire.FrameHeader(seq=7, stamp_ns=10**9, width=64, height=64)
    d._frame(header, np.zeros((64, 64, 3), np.uint8), 1.0)
    frame_calls = [c for c in calls if c != "link.telemetry"]
    assert frame_calls[:4] == ["pilot.frame", "link.send_setpoint", "bus.ack", "model.draw_ahead"], calls
    assert frame_calls[4:] and all(c.startswith("log.") for c in frame_calls[4:]), calls


def test_a_setpoint_that_did_not_go_out_is_not_named_in_the_ack():
    """MAVSDK refused the setpoint: the ack names none, so a lockstep bridge does not wait for one that will never
    come (its timeout, frame after frame)."""
    from companion.vehicle_link import LinkError

    calls: list[str] = []
    acks = []

    class Link(Recorder):
        def send_setpoint(self, setpoint):
            raise LinkError("setpoint refused: CONNECTION_ERROR")

    step = Step(Phase.OFFBOARD, Decision(np.zeros(4), "pass"), Command.SETPOINT, [1.0, 0.0, 0.0, 0.0])
    d = daemon.Daemon(CompanionConfig(Path("m.toml")), model=Recorder(calls, "model"), out=calls.append)
    d.link = Link(calls, "link", telemetry=TelemetrySnapshot(connected=True))
    d.pilot = Recorder(calls, "pilot", frame=step)
    d.bus = Recorder(calls, "bus")
    d.bus.pose, d.bus.ack = None, lambda header, setpoint: acks.append((header.seq, setpoint))
    d.flog = Recorder(calls, "log")
    d.offboard, d._phase = True, Phase.OFFBOARD
    header = wire.FrameHeader(seq=7, stamp_ns=10**9, width=64, height=64)
    d._frame(header, np.zeros((64, 64, 3), np.uint8), 1.0)
    assert acks == [(7, None)] and any("setpoint not sent" in str(c) for c in calls), (acks, calls)


def test_a_lockstep_slot_without_a_frame_counts_on_sim_time_and_is_acked_with_what_went_out():
    """A dropped-frames fault in lockstep: the camera timers see the gap in sim time from the last frame (on wall
    time the hover fell on one slot or the next by the machine's timing), and the slot's ack names the hover, or
    the setpoint in force sent again (MAVSDK's stream: in lockstep its wall-time resends may miss the slot)."""
    calls: list[str] = []
    ages, acks = [], []

    class Pilot:
        def no_frame(self, age_s):
            ages.append(age_s)
            return Step(Phase.OFFBOARD, Decision(np.zeros(4), "hold"), Command.SETPOINT, [0.0, 0.0, 0.0, 0.0])

    class Link(Recorder):                  # keeps what is in force, as VehicleLink does
        setpoint_in_force = [1.0, 0.0, 0.0, 0.0]

        def send_setpoint(self, setpoint):
            calls.append("link.send_setpoint")
            self.setpoint_in_force = setpoint

    d = daemon.Daemon(CompanionConfig(Path("m.toml")), model=Recorder(calls, "model"), out=calls.append)
    d.link, d.pilot, d.bus = Link(calls, "link"), Pilot(), Recorder(calls, "bus")
    d.bus.ack_slot = lambda seq, stamp_ns, setpoint: acks.append((seq, stamp_ns, setpoint))
    d.offboard, d._phase, d._frame_ns, d._flying = True, Phase.OFFBOARD, 10**9, True
    d._on_no_frame(12, 10**9 + 600_000_000)
    assert ages == [pytest.approx(0.6)] and acks == [(12, 1_600_000_000, [0.0, 0.0, 0.0, 0.0])], (ages, acks)
    assert calls.count("link.send_setpoint") == 1 and d._failed is None
    Pilot.no_frame = lambda self, age_s: ages.append(age_s)            # before the hover: nothing decided
    d._on_no_frame(13, 10**9 + 666_000_000)
    assert acks[-1] == (13, 1_666_000_000, [0.0, 0.0, 0.0, 0.0]) and calls.count("link.send_setpoint") == 2, \
        "the setpoint in force again, as MAVSDK's stream resends it"


def test_in_lockstep_the_camera_rules_run_on_slots_only_never_on_the_wall_clock():
    """A slow bridge (a loaded machine, another vehicle's companion) leaves wall seconds between frames: a hover on
    wall time fell outside any slot, by the machine's timing."""
    calls: list[str] = []
    cfg = CompanionConfig(Path("m.toml"), lockstep=LockstepConfig(enabled=True))
    d = daemon.Daemon(cfg, model=Recorder(calls, "model"), out=calls.append)
    d.link, d.pilot = Recorder(calls, "link"), Recorder(calls, "pilot")
    d.bus = Recorder(calls, "bus", events=[])
    d.bus.feed = Recorder(calls, "feed", seconds_since_frame=0.6)       # no frame waiting, 0.6 s of wall time
    d.offboard, d._phase = True, Phase.OFFBOARD
    assert d._next_turn(from_loop=True)
    assert "pilot.no_frame" not in calls and "link.send_setpoint" not in calls, calls


def test_the_demo_sends_its_setpoint_again_in_a_slot_without_a_frame():
    """companion demo (lockstep): the square's setpoint goes out again in each slot of a gap, as MAVSDK's stream
    does in real time, and the ack names it (acked bare, the gap ran past the autopilot's offboard-loss failsafe)."""
    from companion.demo import FrameClock

    acks, sent = [], []
    bus = Recorder([], "bus")
    bus.ack_slot = lambda seq, stamp_ns, setpoint: acks.append((seq, setpoint))
    from types import SimpleNamespace

    clock = FrameClock(bus, lockstep=True)
    clock.link = SimpleNamespace(setpoint_in_force=None, send_setpoint=sent.append)
    bus.on_no_frame(3, 10**9)                                  # before offboard: nothing in force
    clock.link.setpoint_in_force = [1.0, 0.0, 0.0, 0.0]
    bus.on_no_frame(4, 10**9 + 66_666_667)
    assert acks == [(3, None), (4, [1.0, 0.0, 0.0, 0.0])] and sent == [[1.0, 0.0, 0.0, 0.0]], (acks, sent)


@pytest.mark.parametrize("lockstep", [False, True])
def test_after_a_slow_turn_real_time_frames_wait_for_the_loop(lockstep):
    """Zenoh queues the frames that come while its thread is busy: in real time, after a turn longer than half a
    frame period, a frame is left to the loop (which takes only the newest) until a turn is quick again. In
    lockstep nothing can queue (the bridge waits for each ack): frames are always handled as they arrive."""
    calls: list[str] = []
    step = Step(Phase.OFFBOARD, Decision(np.zeros(4), "pass"), Command.SETPOINT, [1.0, 0.0, 0.0, 0.0])
    d = daemon.Daemon(CompanionConfig(Path("m.toml"), lockstep=LockstepConfig(enabled=lockstep), frame_period_s=0.04),
                      model=Recorder(calls, "model"), out=calls.append)
    d.link = Recorder(calls, "link", telemetry=TelemetrySnapshot(connected=True))
    d.bus, d.flog = Recorder(calls, "bus"), Recorder(calls, "log")
    d.bus.pose = None
    d.offboard, d._phase, d._flying = True, Phase.OFFBOARD, True
    turns: list[bool] = []
    d._next_turn = lambda from_loop: turns.append(from_loop)
    header = wire.FrameHeader(seq=7, stamp_ns=10**9, width=64, height=64)

    class Pilot:
        delay_s = 0.0

        def frame(self, *a):
            time.sleep(self.delay_s)
            return step

    d.pilot = Pilot()
    for delay_s, handled_now in ((0.0, True), (0.03, lockstep), (0.0, True)):
        d.pilot.delay_s = delay_s
        d._frame(header, np.zeros((64, 64, 3), np.uint8), 1.0)
        turns.clear()
        d._on_frame()                      # the next frame arrives on Zenoh's thread
        assert turns == ([False] if handled_now else []), (delay_s, lockstep)
        assert not d._turn.locked()


def test_the_true_pose_is_logged_on_the_frame_it_was_taken_at():
    """The bridge publishes the pose after the frame: handled on Zenoh's thread (lockstep) the frame comes first,
    so its pose is logged with the next frame, on this frame's time; a pose that is already in, at once."""
    logged = []

    class Log:
        def log_truth(self, pos, at=None):
            logged.append((pos, at))

    d = daemon.Daemon(CompanionConfig(Path("m.toml")), model=None, out=lambda s: None)
    d.flog, d.bus = Log(), Recorder([], "bus")
    d.bus.pose = {"stamp_ns": 0, "pos_ned": [0.0, 0.0, 0.0]}
    d._log_truth(1, 0.1, 100)              # frame 1's pose not in yet: nothing
    assert logged == []
    d.bus.pose = {"stamp_ns": 100, "pos_ned": [1.0, 0.0, 0.0]}
    d._log_truth(2, 0.2, 200)              # frame 1's pose now: on frame 1
    assert logged == [([1.0, 0.0, 0.0], (1, 0.1))]
    d.bus.pose = {"stamp_ns": 300, "pos_ned": [3.0, 0.0, 0.0]}
    d._log_truth(3, 0.3, 300)              # real time: the pose came before the frame was logged
    assert logged[-1] == ([3.0, 0.0, 0.0], (3, 0.3))
    d._log_truth(4, 0.4, 400)              # the same pose again: not logged twice
    assert len(logged) == 2


def test_dropped_frames_count_each_stream_of_a_restarted_bridge_on_its_own():
    """A bridge restarted mid-flight counts its frames from 0 again: 'dropped -357' was printed."""
    stats = daemon.FrameStats()
    for seq in (0, 1, 3, 4, 600, 601):                    # the first bridge: 596 frames never seen
        stats.seen(seq)
    for seq in (0, 1, 2, 5):                              # the restarted one: 2
        stats.seen(seq)
    assert stats.dropped == 596 + 2
    assert daemon.FrameStats().dropped == 0
