"""Faults as both loops run them: what each camera fault does to a frame, the gust's profile, a moved gate, the
events in time order, and the [faults] table read back."""
from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bridge.faults import IMAGE_FAULTS, FaultPlan, FlightFaults, GateMove, ImageFault, ImageFaults, WindGust
from sim_bridge.world import make_track


def _textured(k: int) -> np.ndarray:
    return np.random.default_rng(k).integers(20, 236, (64, 64, 3), dtype=np.uint8)


def _occluded(out: np.ndarray, image: np.ndarray) -> bool:
    """A grey block over 40 % of the frame, the rest kept."""
    grey = np.all(out == 110, axis=2) & np.any(image != 110, axis=2)
    return abs(grey.mean() - 0.40) < 0.01 and np.array_equal(out[~grey], image[~grey])


# What each image fault makes of a frame (the table of sim_bridge/faults.py); frames (faulty, clean, first faulty
# clean one) of the window. A new kind needs its line here.
FAULTY = {
    "blackout": lambda out, image, first: np.all(out == 0),
    "noise_burst": lambda out, image, first: 30 < np.std(out.astype(float) - image) < 45,
    "brightness": lambda out, image, first: np.array_equal(out, np.clip(image * 1.8, 0, 255).astype(np.uint8)),
    "contrast": lambda out, image, first: np.abs(out.astype(float) - 128 - (image - 128.0) * 0.3).max() <= 1,
    "occlusion": lambda out, image, first: _occluded(out, image),
    "freeze": lambda out, image, first: np.array_equal(out, first),
}


@pytest.mark.parametrize("kind", IMAGE_FAULTS)
def test_each_image_fault_changes_the_frames_of_its_window_only_and_the_same_on_every_run(kind):
    assert set(FAULTY) == set(IMAGE_FAULTS), "a camera fault kind without its test line"
    faults = (ImageFault(kind, 1.0, 0.5, seed=3),)
    runs = []
    for _ in range(2):
        f, outs = ImageFaults(faults), []
        for k in range(40):
            image, t = _textured(k), k / 15
            out = f(image, t)
            outs.append(out)
            assert out.dtype == np.uint8 and out.shape == image.shape
            if not faults[0].active(t):
                assert np.array_equal(out, image), t
            else:
                assert FAULTY[kind](out, image, _textured(15)), (kind, t)
        runs.append(outs)
    assert all(np.array_equal(a, b) for a, b in zip(*runs)), "seeded: the same faulty frames on every run"
    if kind == "occlusion":         # one block for the whole fault, not one per frame
        blocks = {np.all(o == 110, axis=2).tobytes() for o, k in zip(runs[0], range(40)) if faults[0].active(k / 15)}
        assert len(blocks) == 1


def test_a_gust_rises_to_its_peak_and_back():
    g = WindGust(1.0, 2.0, (4.0, -2.0, 0.0))
    assert np.allclose(g.wind_ned(0.99), 0.0) and np.allclose(g.wind_ned(1.0), 0.0)
    assert np.allclose(g.wind_ned(2.0), [4.0, -2.0, 0.0])
    assert np.allclose(g.wind_ned(1.5), [2.0, -1.0, 0.0]) and np.allclose(g.wind_ned(3.0), 0.0)
    with pytest.raises(ValueError, match="peak_ned"):
        WindGust(0.0, 1.0, (1.0, math.nan, 0.0))


def test_a_moved_gate_changes_that_gate_only_and_must_stay_a_valid_track():
    t = make_track("circle")
    m = GateMove(3, 0.0, (0.5, -1.0, 0.0), 10.0).moved(t)
    assert m.gates[:3] == t.gates[:3] and m.gates[4:] == t.gates[4:] and m.start_ned == t.start_ned
    assert np.allclose(np.subtract(m.gates[3].center_ned, t.gates[3].center_ned), [0.5, -1.0, 0.0])
    assert math.isclose(m.gates[3].yaw_rad - t.gates[3].yaw_rad, math.radians(10.0))
    with pytest.raises(ValueError, match="gate 9 is not a gate"):
        FlightFaults(FaultPlan(gates=(GateMove(9, 1.0),)), t)


def test_ticks_report_starts_and_ends_in_order_with_the_wind_and_the_new_track():
    t = make_track("circle")
    ff = FlightFaults(FaultPlan(camera=(ImageFault("freeze", 0.5, 0.5),), wind=(WindGust(0.2, 0.6, (3, 0, 0)),),
                                gates=(GateMove(1, 0.4, (0, 1, 0)),)), t)
    seen = []
    for k in range(300):
        ch = ff.tick(k * 0.004)
        assert ch.wind_ned is not None
        seen += [(round(k * 0.004, 3), d["fault"], d["state"], ch.track is not None) for _, d in ch.events]
    assert seen == [(0.2, "wind_gust", "start", False), (0.4, "gate_moved", "start", True),
                    (0.5, "freeze", "start", False), (0.8, "wind_gust", "end", False), (1.0, "freeze", "end", False)]
    assert ff.track.gates[1].center_ned != t.gates[1].center_ned
    assert FlightFaults(FaultPlan(), t).tick(1.0).wind_ned is None and not FaultPlan()


def test_camera_frames_dropped_or_delayed_never_go_back_in_time():
    ff = FlightFaults(FaultPlan(camera=(ImageFault("dropped", 1.0, 0.5), ImageFault("delayed", 2.0, 1.0, delay_s=0.3))),
                      make_track("circle"))
    image = np.zeros((4, 4, 3), np.uint8)
    out = {}
    for k in range(60):
        t = k / 15
        got = ff.camera_frame(t, t, image)
        out[round(t, 3)] = None if got is None else round(got[0], 3)
    delivered = [v for v in out.values() if v is not None]
    assert delivered == sorted(set(delivered))
    assert all(out[t] is None for t in out if 1.0 <= t < 1.5)
    assert all(out[t] == t for t in out if t < 1.0 or 1.5 <= t < 2.0 or t >= 3.0)
    assert all(out[t] is None for t in out if 2.0 <= t < 2.3)        # nothing newer than 1.933 s yet
    assert all(math.isclose(out[t], t - 0.3, abs_tol=0.07) for t in out if 2.3 <= t < 3.0)


def test_the_faults_table_reads_back_as_the_plan(tmp_path):
    from companion.missionfile import Section
    from sim_bridge.faults import LinkFault, faults_from_mission, faults_table

    plan = FaultPlan(camera=(ImageFault("occlusion", 3.0, 1.0, seed=7000), ImageFault("delayed", 5.0, 2.0, 7001, 0.25)),
                     wind=(WindGust(4.0, 2.0, (1.0, -2.0, 0.5)),), gates=(GateMove(2, 6.0, (0.0, 1.0, 0.0), 5.0),),
                     link=(LinkFault("latency", "up", 1.0, 2.0, 0.2), LinkFault("loss", "both", 9.0, 0.5)))
    assert faults_from_mission(Section(tmp_path / "m.toml", "faults", faults_table(plan)), seed=7) == plan
    assert faults_table(FaultPlan()) == {}


def test_overlapping_camera_faults_and_a_zero_latency_are_refused_by_name(tmp_path):
    """Only the first of two overlapping camera faults would show; a latency fault of 0 s would do nothing."""
    from companion.missionfile import MissionError, Section
    from sim_bridge.faults import faults_from_mission

    def read(table):
        return faults_from_mission(Section(tmp_path / "m.toml", "faults", table), seed=0)

    back_to_back = {"camera": [{"kind": "blackout", "start_s": 10.0, "duration_s": 2.0},
                               {"kind": "freeze", "start_s": 12.0, "duration_s": 1.0}]}
    assert len(read(back_to_back).camera) == 2
    overlap = {"camera": [back_to_back["camera"][0], {"kind": "freeze", "start_s": 11.0, "duration_s": 1.0}]}
    with pytest.raises(MissionError, match=r"\[faults.camera\[1\].start_s\] overlaps camera\[0\] \(blackout, 10-12 s\)"):
        read(overlap)
    with pytest.raises(MissionError, match=r"\[faults.link\[0\].latency_s\] must be in \[0.001, 10.0\]"):
        read({"link": [{"kind": "latency", "start_s": 1.0, "latency_s": 0.0}]})


SETPOINT = [1.5, -0.25, 0.0, 0.1]          # vx, vy, vz m/s, yaw rate rad/s


class LockstepVehicle:
    """One bridge vehicle (no Zenoh) under 0.2 s of uplink latency from arming, frame 7 out and acked with
    SETPOINT, and a MAVLink peer on real UDP."""

    def __init__(self):
        import socket

        from pymavlink.dialects.v20 import common as mavlink

        from companion import wire
        from sim_bridge.mission import parse_bridge_mission
        from sim_bridge.sim_vehicle import AckInbox, SimVehicle

        mission = parse_bridge_mission("m.toml", {"faults": {"link": [
            {"kind": "latency", "direction": "up", "start_s": 0.0, "duration_s": 10.0, "latency_s": 0.2}]}})
        self.v = v = SimVehicle(mission, mission.vehicles[0], 0, None, lambda s: None)
        self.peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.mav = mavlink.MAVLink(None, 245, 190)
        assert v.autopilot.arm()[0]
        v.step()                                     # armed: the fault's clock runs
        v.acks = AckInbox()
        v.expect_ack(7)
        v.acks.put(wire.encode_ack(7, 0, SETPOINT))
        v.take_acks(7)

    def setpoint(self, target_system: int = 1):
        from pymavlink.dialects.v20 import common as mavlink

        return self.mav.set_position_target_local_ned_encode(0, target_system, 1, mavlink.MAV_FRAME_BODY_NED, 1479,
                                                             0, 0, 0, *SETPOINT[:3], 0, 0, 0, 0, SETPOINT[3])

    def send(self, *msgs) -> None:
        self.peer.sendto(b"".join(m.pack(self.mav) for m in msgs), ("127.0.0.1", self.v.endpoint.local_port))

    def ack_done_within(self, seconds: float) -> bool:
        import time

        deadline = time.monotonic() + seconds
        while not self.v.ack_done() and time.monotonic() < deadline:
            self.v.endpoint.poll()
        return self.v.ack_done()

    def close(self) -> None:
        self.peer.close()
        self.v.close()


@pytest.fixture
def lockstep_vehicle():
    lv = LockstepVehicle()
    yield lv
    lv.close()


def test_under_uplink_latency_a_lockstep_frame_waits_for_its_setpoint_and_holds_it_from_the_frame(
        lockstep_vehicle):
    """The frame's ack alone does not step the bridge on: its setpoint must have come off the socket, so the
    fault holds it from the frame's sim time (a datagram read a few ticks later would land later, and the flight
    would depend on the machine's timing); it lands at the first frame 0.2 s of sim time on, as in process."""
    lv = lockstep_vehicle
    v = lv.v
    assert not v.ack_done(), "the ack alone"
    lv.send(lv.setpoint())
    assert lv.ack_done_within(5.0) and v.autopilot.last_setpoint_body() is None, "come in, and held"
    t_frame = v.vehicle.time_s
    while v.vehicle.time_s < t_frame + 0.2 - 1e-6:
        v.endpoint.poll()
        assert v.autopilot.last_setpoint_body() is None, v.vehicle.time_s - t_frame
        v.step()
    v.endpoint.poll()
    assert v.autopilot.last_setpoint_body() == pytest.approx(SETPOINT)


def test_under_link_faults_a_frame_waits_for_a_setpoint_the_vehicle_takes_however_it_came(lockstep_vehicle):
    """Not only MAVSDK's one message a datagram: a setpoint behind a heartbeat in one datagram (a pymavlink
    client) counts; one for another system, which the vehicle ignores, does not."""
    from pymavlink.dialects.v20 import common as mavlink

    lv = lockstep_vehicle
    lv.send(lv.setpoint(target_system=7))
    assert not lv.ack_done_within(0.3), "not ours"
    lv.send(lv.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0), lv.setpoint())
    assert lv.ack_done_within(5.0)
