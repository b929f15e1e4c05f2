"""The expert pilot flown by a first-order kinematic vehicle and scored by the real referee."""
import math

import numpy as np
import pytest

from sim_bridge.expert import LABEL_HIGH, LABEL_LOW, ExpertPilot
from sim_bridge.referee import Referee
from sim_bridge.vehicle import VehicleState
from sim_bridge.world import make_track

DT = 0.02
TAU = 0.3      # velocity time constant of the stand-in vehicle, s


def state(t, p, v, yaw):
    q = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    return VehicleState(time_s=t, pos_ned=p.copy(), vel_ned=v.copy(), quat_wxyz=q,
                        euler_rpy=np.array([0.0, 0.0, yaw]), rates_frd=np.zeros(3), lat_deg=0.0, lon_deg=0.0,
                        alt_msl_m=0.0, on_ground=False)


def fly(track, expert, referee, p, yaw, t_max=60.0, push=None):
    """Body-frame commands as BODY_NED: rotated by yaw only; velocity follows them with lag TAU."""
    p, v, t = np.asarray(p, float), np.zeros(3), 0.0
    labels, events = [], []
    while t < t_max and not referee.done:
        cmd = expert.command(state(t, p, v, yaw))
        labels.append(cmd)
        c, s = math.cos(yaw), math.sin(yaw)
        v_ned = np.array([c * cmd[0] - s * cmd[1], s * cmd[0] + c * cmd[1], cmd[2]])
        v += (v_ned - v) * DT / TAU
        p = p + v * DT
        yaw += cmd[3] * DT
        t += DT
        if push is not None and referee.gates_passed == push[0] and push[1] is not None:
            p = p + np.asarray(push[1])                 # knocked off track once, between two gates
            push = (push[0], None)
        events += referee.update(t, p)
    return np.array(labels), events


def hover_start(track):
    return np.array(track.start_ned) + np.array([0.0, 0.0, -2.0])


@pytest.mark.parametrize("preset, seed", [("circle", 0), ("level2", 0), ("level2", 1), ("level2", 2),
                                          ("level1", 0)])
def test_expert_passes_eight_gates_with_labels_in_range(preset, seed):
    track = make_track(preset, seed)
    ref = Referee(track, max_gates=8)
    labels, events = fly(track, ExpertPilot(track), ref, hover_start(track), track.start_yaw_rad)
    assert ref.end_reason == "max_gates", [e.to_dict() for e in events if e.kind != "gate_passed"]
    assert [e.gate for e in events] == list(range(8))
    offsets = [math.hypot(*e.data["offset_m"]) for e in events]
    assert max(offsets) < 0.4
    assert np.all(labels >= LABEL_LOW) and np.all(labels <= LABEL_HIGH)
    assert LABEL_LOW[0] == -1 and LABEL_HIGH[0] == 7 and np.all(LABEL_HIGH[1:3] == 3) and LABEL_HIGH[3] == 1
    assert labels[:, 0].mean() > 2.0                    # flies forward, mostly at cruise speed


def test_expert_takes_off_from_the_ground_start():
    track = make_track("circle")
    ref = Referee(track, max_gates=8)
    fly(track, ExpertPilot(track), ref, track.start_ned, track.start_yaw_rad)
    assert ref.end_reason == "max_gates"


@pytest.mark.parametrize("offset, yaw_off", [((0.0, 3.0, 0.0), 0.0), ((2.0, -1.0, -1.5), 1.5), ((-1.5, 0.0, 1.0), -2.0),
                                             ((0.0, 0.0, 0.0), math.pi)])
def test_expert_recovers_from_an_off_track_start(offset, yaw_off):
    track = make_track("level2", 3)
    ref = Referee(track, max_gates=8)
    fly(track, ExpertPilot(track), ref, hover_start(track) + np.array(offset), track.start_yaw_rad + yaw_off)
    assert ref.end_reason == "max_gates"


def test_expert_gets_back_on_track_after_a_push():
    track = make_track("circle")
    ref = Referee(track, max_gates=8)
    fly(track, ExpertPilot(track), ref, hover_start(track), track.start_yaw_rad, push=(3, (1.5, -1.5, 1.0)))
    assert ref.end_reason == "max_gates"


@pytest.mark.parametrize("right, up", [(0.0, 0.0), (0.5, 0.3), (3.0, 0.0)])
def test_expert_pushed_past_a_gate_comes_back_through_it(right, up):
    track = make_track("circle")
    g = track.gates[2]
    start = np.asarray(g.center_ned) + 1.5 * g.normal + right * g.right + np.array([0.0, 0.0, -up])
    expert = ExpertPilot(track)
    expert.reset(next_gate=2)
    ref = Referee(track, max_gates=3, miss_distance_m=12.0, approach_m=0.1)   # lenient: only order counts
    ref.next_gate, ref.gates_passed = 2, 2
    _, events = fly(track, expert, ref, start, g.yaw_rad)
    assert [(e.kind, e.gate) for e in events] == [("gate_passed", 2)]
    assert expert.next_gate == 3


def test_bad_state_is_rejected():
    track = make_track("circle")
    with pytest.raises(ValueError, match="pos_ned"):
        ExpertPilot(track).command(state(0.0, np.array([0.0, np.nan, -2.0]), np.zeros(3), 0.0))
    with pytest.raises(ValueError, match="cruise_speed_mps"):
        ExpertPilot(track, cruise_speed_mps=0.0)
