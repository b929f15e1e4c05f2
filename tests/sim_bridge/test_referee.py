"""The referee on synthetic trajectories: passes, misses, crashes, timeouts, the end of a trial."""
import math

import numpy as np
import pytest

from sim_bridge.referee import Referee, RefereeEvent
from sim_bridge.world import make_track

TRACK = make_track("circle")
DT = 0.004   # 250 Hz physics


def gate_point(i, along=0.0, right=0.0, up=0.0):
    """A point in gate i's frame: metres along its normal, to its right, up."""
    g = TRACK.gates[i]
    return np.asarray(g.center_ned) + along * g.normal + right * g.right + np.array([0.0, 0.0, -up])


def fly(ref, waypoints, speed=3.0, t0=0.0):
    """Fly straight segments between waypoints at constant speed, one update per tick; all events."""
    events, t = [], t0
    events += ref.update(t, waypoints[0])
    for a, b in zip(waypoints[:-1], waypoints[1:]):
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / speed / DT)))
        for k in range(1, n + 1):
            t += DT
            events += ref.update(t, a + (b - a) * k / n)
            if ref.done:
                return events
    return events


def kinds(events):
    return [(e.kind, e.gate) for e in events]


def test_pass_through_the_centre_then_next_gate():
    ref = Referee(TRACK)
    ev = fly(ref, [gate_point(0, -2), gate_point(0, 1)])
    assert kinds(ev) == [("gate_passed", 0)]
    assert ev[0].lap == 1 and ev[0].to_dict()["offset_m"] == pytest.approx([0.0, 0.0], abs=1e-9)
    assert ref.next_gate == 1 and ref.gates_passed == 1 and not ref.done


def test_pass_off_centre_inside_the_opening():
    ref = Referee(TRACK)
    ev = fly(ref, [gate_point(0, -2, 0.4, -0.3), gate_point(0, 1, 0.4, -0.3)])
    assert kinds(ev) == [("gate_passed", 0)]
    assert ev[0].data["offset_m"] == pytest.approx([0.4, -0.3], abs=1e-6)


def test_miss_beside_the_gate():
    ref = Referee(TRACK)
    ev = fly(ref, [gate_point(0, -2, 2.0), gate_point(0, 1, 2.0)])
    assert kinds(ev) == [("miss", 0)] and "beside" in ev[0].detail
    assert ref.done and ref.end_reason == "miss"
    assert ref.update(99.0, gate_point(1)) == []


@pytest.mark.parametrize("right, up", [(0.85, 0.0), (0.0, -0.9), (0.6, 0.0), (1.05, 0.0), (0.9, 0.9)])
def test_crash_on_the_frame_or_within_the_vehicle_radius_of_it(right, up):
    ref = Referee(TRACK)
    ev = fly(ref, [gate_point(0, -2, right, up), gate_point(0, 1, right, up)])
    assert kinds(ev) == [("crash", 0)] and "frame of gate 0" in ev[0].detail
    assert ref.end_reason == "crash"


def test_clearance_just_inside_the_vehicle_radius_passes():
    ref = Referee(TRACK)            # opening half 0.75 m, vehicle radius 0.25 m: 0.45 m off centre is clear
    assert kinds(fly(ref, [gate_point(0, -2, 0.45), gate_point(0, 1, 0.45)])) == [("gate_passed", 0)]


def test_crash_on_another_gates_frame_even_backwards():
    ref = Referee(TRACK)
    ev = fly(ref, [gate_point(3, 1, 0.85), gate_point(3, -1, 0.85)])
    assert kinds(ev) == [("crash", 3)]


def test_wrong_order_is_a_miss():
    ref = Referee(TRACK)
    ev = fly(ref, [gate_point(1, -2), gate_point(1, 1)])
    assert kinds(ev) == [("miss", 0)] and "wrong order" in ev[0].detail and "gate 1" in ev[0].detail


def test_backwards_through_an_opening_is_not_scored():
    ref = Referee(TRACK)
    assert fly(ref, [gate_point(0, 1), gate_point(0, -1)]) == []
    assert ref.next_gate == 0 and not ref.done


def test_timeout_without_reaching_the_gate():
    ref = Referee(TRACK, gate_timeout_s=5.0)
    ref.start(0.0)
    hover = gate_point(0, -3.0)
    ev = []
    t = 0.0
    while not ref.done and t < 10:
        t += 0.05
        ev += ref.update(t, hover)
    assert kinds(ev) == [("miss", 0)] and "timeout" in ev[0].detail
    assert ev[0].stamp_s == pytest.approx(5.0, abs=0.06)


def test_clock_waits_for_lift_off():
    ref = Referee(TRACK, gate_timeout_s=5.0)
    ground = np.array(TRACK.start_ned)
    for k in range(400):                          # 20 s on the ground
        assert ref.update(k * 0.05, ground) == []
    ev = fly(ref, [ground, gate_point(0, -2), gate_point(0, 1)], t0=20.0)
    assert kinds(ev) == [("gate_passed", 0)]


def test_flying_away_after_approaching_is_a_miss():
    ref = Referee(TRACK, miss_distance_m=4.0, approach_m=2.0)
    ev = fly(ref, [gate_point(0, -3), gate_point(0, -1.5), gate_point(0, -1.5, -5.0)])
    assert kinds(ev) == [("miss", 0)] and "flew away" in ev[0].detail


def loop_waypoints(laps):
    pts = [np.array(TRACK.start_ned) + np.array([0.0, 0.0, -2.0])]
    for _ in range(laps):
        for i in range(len(TRACK.gates)):
            pts += [gate_point(i, -1.0), gate_point(i, 1.0)]
    return pts


def test_max_gates_ends_the_trial_with_a_summary():
    ref = Referee(TRACK, max_gates=12)
    ev = fly(ref, loop_waypoints(3))
    assert [e.gate for e in ev] == list(range(8)) + [0, 1, 2, 3]
    assert all(e.kind == "gate_passed" for e in ev)
    assert [e.lap for e in ev] == [1] * 8 + [2] * 4
    assert ref.done and ref.end_reason == "max_gates"
    s = ref.summary(1000.0)
    assert isinstance(s, RefereeEvent) and s.kind == "summary"
    d = s.to_dict()
    assert d["gates_passed"] == 12 and d["laps"] == 1 and d["reason"] == "max_gates"
    assert d["time_s"] == pytest.approx(ev[-1].stamp_s - ref._t_start)
    assert d["mean_speed_mps"] == pytest.approx(3.0, rel=0.02)
    assert d["stamp_ns"] == int(round(ev[-1].stamp_s * 1e9))      # stamped at the end, not at the call
    assert {"stamp_s", "kind", "gate", "lap", "detail"} <= set(d)


def test_reported_crash_ends_the_trial():
    ref = Referee(TRACK)
    fly(ref, [gate_point(0, -2), gate_point(0, 1), gate_point(1, -3)])
    ev = ref.report_crash(7.0, "ground impact at 4.1 m/s")
    assert kinds(ev) == [("crash", 1)] and ev[0].detail == "ground impact at 4.1 m/s"
    assert ref.report_crash(8.0, "again") == []
    d = ref.summary(9.0).to_dict()
    assert (d["gates_passed"], d["reason"]) == (1, "crash") and "ground impact" in d["detail"]


def test_summary_while_running_and_finish():
    ref = Referee(TRACK)
    fly(ref, [gate_point(0, -2), gate_point(0, 1)])
    assert ref.summary(3.0).to_dict()["reason"] == "running"
    ref.finish(3.0, "time_limit")
    assert ref.done and ref.summary(4.0).to_dict()["reason"] == "time_limit"


def test_bad_input_is_rejected():
    ref = Referee(TRACK)
    with pytest.raises(ValueError, match="pos_ned"):
        ref.update(0.0, (1.0, float("nan"), 0.0))
    with pytest.raises(ValueError, match="t must be"):
        ref.update(float("inf"), (0, 0, 0))
    ref.update(1.0, (0, 0, 0))
    with pytest.raises(ValueError, match="backwards"):
        ref.update(0.5, (0, 0, 0))
    with pytest.raises(ValueError, match="max_gates"):
        Referee(TRACK, max_gates=0)
    with pytest.raises(ValueError, match="approach_m"):
        Referee(TRACK, miss_distance_m=1.0, approach_m=2.0)
