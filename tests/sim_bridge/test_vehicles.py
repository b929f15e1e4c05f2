"""Several vehicles in one world: the [[vehicles]] list both processes read, each vehicle's start and ports, and
vehicle-vehicle collisions scored as crashes of both (a real bridge, JSBSim and referees, Zenoh off)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import write_mission

from companion.config import load_config
from companion.missionfile import MissionError
from sim_bridge.bridge import Bridge
from sim_bridge.mission import load_bridge_mission
from sim_bridge.world import circular_track

TWO = {"name": "two", "vehicles": [{"name": "a"}, {"name": "b", "first_gate": 4}],
       "logging": {"rrd": "runs/{vehicle}.rrd"}}


def test_starting_at_flies_the_same_gates_from_another_one():
    t = circular_track()
    s = t.starting_at(3)
    assert s.gates == t.gates[3:] + t.gates[:3] and t.starting_at(0) is t
    g = np.asarray(t.gates[3].center_ned)
    assert math.isclose(math.dist(s.start_ned[:2], g[:2]), math.dist(t.start_ned[:2], np.asarray(t.gates[0].center_ned)[:2]))
    assert s.start_ned[2] == 0.0 and s.start_yaw_rad == t.gates[3].yaw_rad
    with pytest.raises(ValueError, match="first gate 8"):
        t.starting_at(8)


def test_both_sides_read_the_same_names_and_ports(tmp_path):
    path = write_mission(tmp_path / "two.toml", TWO)
    m = load_bridge_mission(path)
    assert [(v.name, v.first_gate, v.mavlink_port) for v in m.vehicles] == [("a", 0, 14540), ("b", 4, 14541)]
    assert [m.vehicle_target(v) for v in m.vehicles] == [("127.0.0.1", 14540), ("127.0.0.1", 14541)]
    b = load_config(path, vehicle="b")
    assert b.vehicle == "b" and b.link.url == "udpin://127.0.0.1:14541"
    assert b.camera_feed.key == "sim/b/camera/front" and b.lockstep.ack_key == "companion/b/ack"
    with pytest.raises(MissionError, match=r"lists 2 vehicles \(a, b\): choose one with --vehicle"):
        load_config(path)
    with pytest.raises(MissionError, match="no vehicle 'c'"):
        load_config(path, vehicle="c")
    one = load_bridge_mission(write_mission(tmp_path / "one.toml", {"vehicle": "solo"}))
    assert [(v.name, v.mavlink_port) for v in one.vehicles] == [("solo", 14540)]


@pytest.mark.parametrize("vehicles, field, words", [
    ([{"name": "a"}, {"name": "a", "first_gate": 1}], "vehicles[1].name", "already vehicles[0]'s name"),
    ([{"name": "a", "mavlink_port": 14600}, {"name": "b", "first_gate": 1, "mavlink_port": 14600}],
     "vehicles[1].mavlink_port", "already a's port"),
    ([{"name": "a"}, {"name": "b"}], "vehicles[1].first_gate", "the same place"),
    ([{"name": "a"}, {"name": "b", "first_gate": 8}], "vehicles[1].first_gate", "gate of the track (0-7)"),
    ([{"first_gate": 1}], "vehicles[0].name", "required"),
    ([{"name": "a b"}], "vehicles[0].name", "letters, digits"),
    ([{"name": "a", "speed": 3}], "vehicles[0].speed", "unknown field"),
])
def test_bad_vehicle_lists_name_their_field(tmp_path, vehicles, field, words):
    path = write_mission(tmp_path / "bad.toml", {"vehicles": vehicles})
    with pytest.raises(MissionError) as e:
        load_bridge_mission(path)
    assert e.value.field == field and words in e.value.problem, str(e.value)


def test_vehicle_and_vehicles_together_and_a_shared_log_name_are_refused(tmp_path):
    both = write_mission(tmp_path / "both.toml", {"vehicle": "x", "vehicles": [{"name": "a"}]})
    with pytest.raises(MissionError, match="not both"):
        load_bridge_mission(both)
    shared = write_mission(tmp_path / "shared.toml", {**TWO, "logging": {"rrd": "runs/{time}.rrd"}})
    with pytest.raises(MissionError, match=r"\[logging.rrd\] must contain \{vehicle\}"):
        load_config(shared, vehicle="a")


def _bridge(tmp_path, vehicles=({"name": "a"}, {"name": "b", "first_gate": 4})) -> Bridge:
    vehicles = [{**v, "mavlink_port": 24540 + i} for i, v in enumerate(vehicles)]
    doc = {**TWO, "vehicles": vehicles, "zenoh": {"enabled": False}}
    return Bridge(load_bridge_mission(write_mission(tmp_path / "w.toml", doc)), log=lambda s: None)


def test_vehicles_start_apart_with_their_own_ids_and_referees(tmp_path):
    bridge = _bridge(tmp_path)
    try:
        a, b = bridge.vehicles
        assert (a.endpoint.sysid, b.endpoint.sysid) == (1, 2)
        assert a.endpoint.target == ("127.0.0.1", 24540) and b.endpoint.target == ("127.0.0.1", 24541)
        pa, pb = a.vehicle.state().pos_ned, b.vehicle.state().pos_ned
        assert math.dist(pa, pb) > 10.0          # across the 8 m circle
        assert b.referee.track.gates[0] == a.referee.track.gates[4]
        for _ in range(50):
            bridge.tick()
        assert not a.referee.done and not b.referee.done
    finally:
        bridge.close()


def test_vehicles_that_touch_both_crash_naming_each_other(tmp_path):
    bridge = _bridge(tmp_path, [{"name": "a"}, {"name": "b", "first_gate": 4}, {"name": "c", "first_gate": 2}])
    try:
        a, b, c = bridge.vehicles
        p = np.asarray(a.vehicle.state().pos_ned) * [1.0, 1.0, 0.0]     # on the ground
        b.vehicle.reset(tuple(p + [0.3, 0.0, 0.0]), 0.0)             # centres 0.3 m apart: the airframes touch
        c.vehicle.reset(tuple(p + [0.0, 0.8, 0.0]), 0.0)             # 0.8 m: clear of both
        bridge.tick()
        sa, sb = a.referee.summary(0.0).to_dict(), b.referee.summary(0.0).to_dict()
        assert sa["reason"] == "crash" and sa["reason_detail"] == "collision with b"
        assert sb["reason"] == "crash" and sb["reason_detail"] == "collision with a"
        assert not c.referee.done
    finally:
        bridge.close()


def test_a_vehicle_may_start_where_its_table_says(tmp_path):
    bridge = _bridge(tmp_path, [{"name": "a"}, {"name": "b", "first_gate": 2,
                                                "start": {"north": 1.0, "east": -2.0, "yaw_deg": 90.0}}])
    try:
        b = bridge.vehicles[1]
        assert np.allclose(b.vehicle.state().pos_ned[:2], [1.0, -2.0], atol=1e-6)
        assert math.isclose(b.vehicle.state().euler_rpy[2], math.pi / 2, abs_tol=1e-6)
        assert b.referee.track.gates[0] == bridge.vehicles[0].referee.track.gates[2]
    finally:
        bridge.close()
    with pytest.raises(MissionError, match=r"vehicles\[1\].start.north.*needs north and east"):
        load_bridge_mission(write_mission(tmp_path / "bad.toml", {"vehicles": [
            {"name": "a"}, {"name": "b", "first_gate": 1, "start": {"east": 1.0}}]}))


def test_two_vehicles_starting_on_one_spot_are_refused(tmp_path):
    """Different first gates or starts a few cm apart passed the duplicate check and put two vehicles inside
    each other; the bridge computes every start and wants them MIN_START_GAP_M apart."""
    from sim_bridge.mission import MIN_START_GAP_M

    track = load_bridge_mission(write_mission(tmp_path / "one.toml", {"vehicles": [{"name": "a"}]})).track
    n, e, _ = track.start_ned
    for second in ({"name": "b", "first_gate": 3, "start": {"north": n, "east": e}},
                   {"name": "b", "start": {"north": n + 0.1, "east": e}}):
        with pytest.raises(MissionError, match=rf"\[vehicles\[1\]\] starts 0\.\d+ m from a \(at least "
                                               rf"{MIN_START_GAP_M:g} m apart"):
            load_bridge_mission(write_mission(tmp_path / "bad.toml", {"vehicles": [{"name": "a"}, second]}))
