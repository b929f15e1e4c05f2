"""The mission pilot's phases, frame by frame, with a scripted decider (no model, no I/O)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from companion.gating import HOVER, Decision
from companion.pilot import (
    ALTITUDE_TOLERANCE_M,
    OFFBOARD_AFTER_S,
    TAKEOFF_TIMEOUT_S,
    Command,
    MissionPilot,
    Phase,
    PilotError,
    PilotRules,
    quantise,
)

IMAGE = np.zeros((64, 64, 3), np.uint8)
FORWARD = Decision(np.array([1.5, 0.0, 0.0, 0.1]), "pass")
HOLD = Decision(HOVER.copy(), "hold", ("vx std 2 > 1",))


class Script:
    """A decider that returns the next scripted decision and records what it was asked."""

    def __init__(self, decision: Decision = FORWARD):
        self.decision = decision
        self.calls: list[float | None] = []

    def __call__(self, image, altitude_m):
        self.calls.append(altitude_m)
        return self.decision, "prediction"


def airborne(pilot: MissionPilot, t0: float = 0.0) -> float:
    """Frames through the take-off until the offboard switch; returns the switch time."""
    t = t0
    while pilot.phase is Phase.TAKEOFF:
        pilot.frame(IMAGE, t, 2.5)
        t += 1 / 15
    return t - 1 / 15


def test_takeoff_waits_for_time_and_altitude_then_starts_offboard():
    script = Script()
    p = MissionPilot(PilotRules(takeoff_altitude_m=2.5), script)
    first = p.frame(IMAGE, 0.004, 0.0)
    assert first.phase is Phase.TAKEOFF and first.command is Command.NONE and first.setpoint is None
    assert first.decision.verdict == "hold" and first.prediction == "prediction"   # decided, not sent
    # at the switch time but below the altitude band: still waiting
    low = p.frame(IMAGE, 0.004 + OFFBOARD_AFTER_S, 2.5 - ALTITUDE_TOLERANCE_M - 0.01)
    assert low.command is Command.NONE
    go = p.frame(IMAGE, 0.004 + OFFBOARD_AFTER_S + 0.07, 2.4)
    assert go.command is Command.START_OFFBOARD and go.phase is Phase.OFFBOARD
    assert go.setpoint == quantise(FORWARD.setpoint) and ("take-off done: offboard", "INFO") in go.events
    nxt = p.frame(IMAGE, 6.2, 2.5)
    assert nxt.command is Command.SETPOINT and nxt.setpoint == go.setpoint
    assert len(script.calls) == 4 and p.verdicts["pass"] == 2     # every frame decided, flown ones counted


def test_takeoff_that_never_climbs_fails_with_the_altitude():
    p = MissionPilot(PilotRules(takeoff_altitude_m=2.5), Script())
    p.frame(IMAGE, 0.0, 0.0)
    with pytest.raises(PilotError, match=r"did not reach 2.5 m .*at 0.30 m"):
        p.frame(IMAGE, TAKEOFF_TIMEOUT_S, 0.3)


def test_a_stream_that_restarts_at_time_zero_keeps_every_timer_running():
    """A restarted bridge stamps its frames from 0 again: the pilot's clock goes on, so an uncertain pilot still
    ends the mission after uncertain_for_s and max_duration_s still counts (negative elapsed times kept both off)."""
    script = Script()
    p = MissionPilot(PilotRules(uncertain_action="land", uncertain_for_s=0.95), script)
    t = airborne(p)
    script.decision = HOLD
    assert p.frame(IMAGE, t + 0.5, 2.5).end is None                       # uncertain from here
    ends = [p.frame(IMAGE, k / 10, 2.5).end for k in range(15)]           # the stream restarted
    first = next(i for i, e in enumerate(ends) if e is not None)
    assert first == 10 and ends[first].reason == "uncertain"
    long = MissionPilot(PilotRules(max_duration_s=20.0), Script())
    t = airborne(long)
    ends = [long.frame(IMAGE, k / 10, 2.5).end for k in range(0, 250)]
    assert next(i for i, e in enumerate(ends) if e is not None) == pytest.approx(10 * (20.0 - t), abs=1)


def test_uncertain_for_long_enough_ends_the_mission_with_its_action():
    script = Script()
    p = MissionPilot(PilotRules(uncertain_action="land", uncertain_for_s=1.0), script)
    t = airborne(p)
    script.decision = HOLD
    s = p.frame(IMAGE, t + 0.1, 2.5)
    assert s.phase is Phase.UNCERTAIN and s.command is Command.SETPOINT and s.setpoint == [0.0] * 4
    assert p.frame(IMAGE, t + 1.0, 2.5).end is None
    end = p.frame(IMAGE, t + 1.1, 2.5)
    assert end.end is not None and end.end.reason == "uncertain" and end.end.action == "land"
    assert end.phase is Phase.ENDED and end.events[-1][1] == "ERROR"
    # a pass in between restarts the timer
    p3 = MissionPilot(PilotRules(uncertain_action="land", uncertain_for_s=1.0), script)
    script.decision = FORWARD
    t = airborne(p3)
    script.decision = HOLD
    assert all(p3.frame(IMAGE, t + k / 10, 2.5).end is None for k in range(1, 10))
    script.decision = FORWARD
    assert p3.frame(IMAGE, t + 1.0, 2.5).phase is Phase.OFFBOARD
    script.decision = HOLD
    assert p3.frame(IMAGE, t + 1.2, 2.5).end is None and p3.frame(IMAGE, t + 2.1, 2.5).end is None
    assert p3.frame(IMAGE, t + 2.3, 2.5).end.reason == "uncertain"
    # "hold" as the action never ends the mission
    p2 = MissionPilot(PilotRules(uncertain_action="hold", uncertain_for_s=0.1), script)
    t = airborne(p2)
    assert all(p2.frame(IMAGE, t + k, 2.5).end is None for k in range(1, 10))


def test_camera_stale_hovers_once_then_lost_holds_and_the_next_frame_resumes():
    p = MissionPilot(PilotRules(camera_stale_s=0.5, camera_lost_s=2.0, camera_lost_action="hold"), Script())
    assert p.no_frame(10.0) is None                                   # not offboard yet: nothing to do
    t = airborne(p)
    assert p.no_frame(0.2) is None
    stale = p.no_frame(0.6)
    assert stale.command is Command.SETPOINT and stale.setpoint == [0.0] * 4 and stale.events[0][1] == "WARN"
    assert p.no_frame(0.7) is None                                    # one hover per stale spell
    lost = p.no_frame(2.1)
    assert lost.command is Command.STOP_OFFBOARD and lost.phase is Phase.HELD and lost.end is None
    assert p.no_frame(5.0) is None
    back = p.frame(IMAGE, t + 3.0, 2.5, armed=True)
    assert back.command is Command.START_OFFBOARD and back.events[0][0] == "camera back: offboard"
    # with "land" as the camera-lost failsafe the mission ends instead
    p = MissionPilot(PilotRules(camera_lost_action="land"), Script())
    airborne(p)
    lost = p.no_frame(2.5)
    assert lost.end.reason == "camera_lost" and lost.end.action == "land" and p.phase is Phase.ENDED


def test_limits_referee_and_link_loss():
    p = MissionPilot(PilotRules(max_duration_s=10.0, max_gates=2), Script())
    t = airborne(p)
    assert p.referee_event("gate_passed") is None
    p.referee_event("gate_passed")
    end = p.frame(IMAGE, t + 0.1, 2.5)
    assert end.end.reason == "max_gates" and end.end.text == "max_gates 2 reached"
    p = MissionPilot(PilotRules(max_duration_s=10.0), Script())
    t = airborne(p)
    assert p.frame(IMAGE, 9.9, 2.5).end is None and p.frame(IMAGE, 10.0, 2.5).end.reason == "max_duration"
    p = MissionPilot(PilotRules(mission_end_action="return"), Script())
    airborne(p)
    assert p.referee_event("summary").action == "return" and p.referee_event("summary") is None
    # the link drops and comes back with the vehicle in its failsafe mode: offboard restarts at once
    p = MissionPilot(PilotRules(), Script())
    t = airborne(p)
    p.frame(IMAGE, t + 0.1, 2.5, connected=False)
    back = p.frame(IMAGE, t + 0.2, 2.5, connected=True, flight_mode="HOLD", armed=True)
    assert back.command is Command.START_OFFBOARD and back.events[0][1] == "WARN"


def test_resumed_in_the_air_goes_straight_to_offboard_and_setpoints_are_finite_float32():
    p = MissionPilot(PilotRules(), Script(Decision(np.array([1e39, 0.1, math.nan, 0.0]), "pass")), resumed=True)
    s = p.frame(IMAGE, 50.0, math.nan, armed=True)
    assert s.command is Command.START_OFFBOARD and s.events[0][0] == "resumed in the air: offboard"
    assert s.setpoint == [0.0] * 4                                   # never a non-finite number to the vehicle
    assert quantise([0.1, 0.2, 0.3, 0.4]) == [float(np.float32(x)) for x in (0.1, 0.2, 0.3, 0.4)]


def test_rules_are_validated():
    with pytest.raises(ValueError, match="uncertain_action"):
        PilotRules(uncertain_action="rtl")
    with pytest.raises(ValueError, match="max_duration_s"):
        PilotRules(max_duration_s=math.inf)


def test_a_vehicle_leaving_offboard_by_itself_ends_the_mission_without_commanding_it():
    """A PX4 failsafe or an operator switching mode while the link is up: the vehicle is not ours to take
    back. Telemetry that has not shown OFFBOARD yet after our switch (it lags) does not count; a link loss is
    the link rule's (restart once it is back), not this one's."""
    p = MissionPilot(PilotRules(takeoff_altitude_m=2.5), Script())
    t = airborne(p)
    lagging = p.frame(IMAGE, t + 0.07, 2.5, True, "HOLD")           # still the take-off's mode in telemetry
    assert lagging.end is None and lagging.command is Command.SETPOINT
    p.frame(IMAGE, t + 0.13, 2.5, True, "OFFBOARD")
    gone = p.frame(IMAGE, t + 0.2, 2.5, True, "HOLD")
    assert gone.end is not None and gone.end.reason == "left_offboard" and gone.end.action == "none"
    assert gone.command is Command.NONE and gone.phase is Phase.ENDED
    assert any(level == "ERROR" and "left offboard" in text for text, level in gone.events)

    q = MissionPilot(PilotRules(takeoff_altitude_m=2.5), Script())
    t = airborne(q)
    q.frame(IMAGE, t + 0.07, 2.5, True, "OFFBOARD")
    assert q.frame(IMAGE, t + 0.13, 2.5, False, "HOLD").end is None      # link down: nothing to conclude
    back = q.frame(IMAGE, t + 0.2, 2.5, True, "HOLD", True)
    assert back.end is None and back.command is Command.START_OFFBOARD   # link back: offboard again


def test_a_held_vehicle_landing_or_returning_is_not_taken_back():
    """PX4's failsafe (or an operator) landed or returned it while it was held, after a link or a camera loss: as
    a restarted daemon, leave it be."""
    for mode in ("LAND", "RETURN_TO_LAUNCH"):
        p = MissionPilot(PilotRules(takeoff_altitude_m=2.5), Script())
        t = airborne(p)
        p.frame(IMAGE, t + 0.07, 2.5, True, "OFFBOARD", True)
        p.frame(IMAGE, t + 0.13, 2.5, False, "OFFBOARD", True)
        back = p.frame(IMAGE, t + 0.2, 2.0, True, mode, True)
        assert back.command is Command.NONE and back.phase is Phase.ENDED, mode
        assert back.end.reason == "left_offboard" and back.end.action == "none" and mode in back.end.text
        held = MissionPilot(PilotRules(camera_lost_action="hold"), Script())    # held after a camera loss
        t = airborne(held)
        held.no_frame(2.5)
        assert held.frame(IMAGE, t + 3.0, 2.0, True, mode, True).end.reason == "left_offboard", mode


def test_offboard_is_never_restarted_on_a_disarmed_vehicle():
    """The autopilot restarted while the link was down (a bridge killed and started again): its vehicle is on the
    ground, disarmed, and took OFFBOARD (PX4 allows the switch disarmed); the companion started offboard and ran
    the model on it. Now the mission ends, leaving the vehicle be."""
    for lose in ("link", "camera"):
        p = MissionPilot(PilotRules(takeoff_altitude_m=2.5, camera_lost_action="hold"), Script())
        t = airborne(p)
        p.frame(IMAGE, t + 0.07, 2.5, True, "OFFBOARD", True)
        if lose == "link":
            p.frame(IMAGE, t + 0.13, 2.5, False, "OFFBOARD", True)
        else:
            assert p.no_frame(2.5).phase is Phase.HELD
        back = p.frame(IMAGE, t + 3.0, 0.0, True, "HOLD", False)
        assert back.command is Command.NONE and back.phase is Phase.ENDED, lose
        assert back.end.reason == "disarmed" and back.end.action == "none"
        assert any(level == "ERROR" and "disarmed" in text for text, level in back.events)
    p = MissionPilot(PilotRules(camera_lost_action="hold"), Script())
    t = airborne(p)
    p.no_frame(2.5)
    assert p.frame(IMAGE, t + 3.0, 2.5, True, "HOLD", True).command is Command.START_OFFBOARD, "armed: resumes"
    # not known (a restarted daemon before the autopilot said, a link just back) or the link down: held, nothing sent
    resumed = MissionPilot(PilotRules(), Script(), resumed=True)
    waiting = resumed.frame(IMAGE, 0.0, 2.5, True, "HOLD", None)
    assert waiting.command is Command.NONE and waiting.phase is Phase.HELD and waiting.end is None
    assert resumed.frame(IMAGE, 0.1, 2.5, False, "HOLD", True).command is Command.NONE, "link down: stale telemetry"
    assert resumed.frame(IMAGE, 0.2, 2.5, True, "HOLD", True).command is Command.START_OFFBOARD
