"""The bridge process over real Zenoh sessions: camera frames, referee events, lockstep determinism."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest
import zenoh
from conftest import lockstep_timed_out
from pymavlink import mavutil

from companion import wire
from sim_bridge.world import make_track

mav = mavutil.mavlink


def test_frames_arrive_in_order_with_headers(start_bridge):
    bridge = start_bridge({"camera": {"width": 64, "height": 48, "rate_hz": 15.0}})
    with wire.open_session([bridge.zenoh_endpoint]) as session:
        sub = session.declare_subscriber(wire.camera_key("f450"), zenoh.handlers.FifoChannel(256))
        frames = []
        deadline = time.monotonic() + 10
        while len(frames) < 20 and time.monotonic() < deadline:
            s = sub.try_recv()
            if s is None:
                time.sleep(0.005)
                continue
            frames.append(wire.decode_frame(s.payload.to_bytes(), s.attachment.to_bytes()))
    assert len(frames) == 20, bridge.output()
    seqs = [h.seq for h, _ in frames]
    assert seqs == list(range(seqs[0], seqs[0] + 20))
    stamps = np.diff([h.stamp_ns for h, _ in frames]) / 1e9
    assert np.allclose(stamps, 1 / 15, atol=0.005)
    for h, img in frames:
        assert (h.width, h.height, h.encoding) == (64, 48, "rgb8")
        assert img.shape == (48, 64, 3)
    assert bridge.stop() == 0


def _command(m, cmd: int, *params: float) -> int:
    p = list(params) + [math.nan] * (7 - len(params))
    m.mav.command_long_send(1, 1, cmd, 0, *p)
    ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
    assert ack is not None and ack.command == cmd
    return ack.result


def lockstep_links(session):
    """A scripted lockstep companion's Zenoh side: the camera (a FIFO), the ack publisher and the token held (the
    bridge waits for our acks), once the bridge has seen them; subscriptions declared before are seen too."""
    frames = session.declare_subscriber(wire.camera_key("f450"), zenoh.handlers.FifoChannel(64))
    acks = session.declare_publisher(wire.ack_key("f450"))
    token = session.liveliness().declare_token(wire.lockstep_token_key("f450"))   # "I ack: wait for me"
    time.sleep(0.3)  # let the subscriptions reach the bridge before the first ack
    return frames, acks, token


def fly_through_gate_0(bridge, speed: float = 2.0, until_s: float = 20.0, mode: str = "peer") -> list[dict]:
    """A scripted lockstep companion: arm, take off, then fly straight at gate 0; returns the referee events.
    ``mode`` "client": its Zenoh session goes through a router at ``bridge.zenoh_endpoint``."""
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{bridge.mavlink_port}", source_system=245,
                                   source_component=190)
    try:
        assert m.wait_heartbeat(timeout=10) is not None
        with wire.open_session([bridge.zenoh_endpoint], mode=mode) as session:
            referee = session.declare_subscriber(wire.referee_key("f450"), zenoh.handlers.FifoChannel(256))
            frames, acks, token = lockstep_links(session)
            assert _command(m, 400, 1) == mav.MAV_RESULT_ACCEPTED
            assert _command(m, 22) == mav.MAV_RESULT_ACCEPTED    # to MIS_TAKEOFF_ALT, the gate's height
            events, offboard = [], False
            last_seq = None
            while True:
                s = frames.recv()
                header, _ = wire.decode_frame(s.payload.to_bytes(), s.attachment.to_bytes())
                if header.seq == last_seq:
                    continue  # the bridge re-sends the frame it waits on until the first ack
                assert last_seq is None or header.seq == last_seq + 1
                last_seq = header.seq
                t = header.stamp_ns / 1e9
                while m.recv_msg() is not None:  # keep reading telemetry, as a companion does
                    pass
                setpoint = None
                if t >= 7.0:
                    setpoint = [speed, 0.0, 0.0, 0.0]
                    m.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_BODY_NED, 1479,
                                                             0, 0, 0, *setpoint[:3], 0, 0, 0, 0, 0)
                if t >= 7.5 and not offboard:
                    assert _command(m, 176, 1 | 128, 6, 0) == mav.MAV_RESULT_ACCEPTED
                    offboard = True
                acks.put(wire.encode_ack(header.seq, header.stamp_ns, setpoint))
                while (r := referee.try_recv()) is not None:
                    events.append(wire.decode_json(r.payload.to_bytes()))
                if t > until_s or any(e["kind"] == "gate_passed" for e in events):
                    token.undeclare()
                    return events
    finally:
        m.close()


@pytest.mark.timeout(120)
def test_lockstep_flight_through_gate_0_is_deterministic(start_bridge):
    runs = []
    for _ in range(2):
        gate_alt = -make_track("circle").gates[0].center_ned[2]
        bridge = start_bridge({"clock": {"mode": "lockstep", "lockstep_timeout_s": 2.0},
                               "params": {"MIS_TAKEOFF_ALT": gate_alt}})
        runs.append(fly_through_gate_0(bridge))
        assert bridge.stop() == 0
        assert not lockstep_timed_out(bridge.output()), bridge.output()[-3000:]
    assert any(e["kind"] == "gate_passed" and e["gate"] == 0 for e in runs[0]), runs[0]
    assert runs[0] == runs[1]


def test_lockstep_waiting_for_companion_keeps_telemetry_flowing(start_bridge):
    """Before the companion's first ack the sim stands still, yet MAVSDK needs position and health to connect."""
    bridge = start_bridge({"clock": {"mode": "lockstep"}})
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{bridge.mavlink_port}", source_system=245,
                                   source_component=190)
    try:
        assert m.wait_heartbeat(timeout=10) is not None
        t0, n = time.monotonic(), 0
        while time.monotonic() - t0 < 1.0:
            if m.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=0.2) is not None:
                n += 1
        assert n >= 30, f"{n} GLOBAL_POSITION_INT in 1 s of waiting"
    finally:
        m.close()
    assert "stopped at sim time 0.00 s" in (bridge.stop(), bridge.output())[1]


@pytest.mark.timeout(60)
def test_lockstep_streams_carry_every_due_tick_between_frames(start_bridge):
    """Between two frames the physics runs 16-17 ticks at once; each stream still goes out at the ticks it falls
    due, with that tick's sim time, so a MAVSDK client sees its rate per simulated second (50 Hz: 20 ms apart),
    not a burst at each frame."""
    bridge = start_bridge({"clock": {"mode": "lockstep", "lockstep_timeout_s": 2.0}})
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{bridge.mavlink_port}", source_system=245,
                                   source_component=190)
    stamps: list[int] = []
    try:
        assert m.wait_heartbeat(timeout=10) is not None
        with wire.open_session([bridge.zenoh_endpoint]) as session:
            frames, acks, token = lockstep_links(session)
            last_seq, t = None, 0.0
            while t < 3.0:
                s = frames.recv()
                header, _ = wire.decode_frame(s.payload.to_bytes(), s.attachment.to_bytes())
                if header.seq != last_seq:
                    last_seq, t = header.seq, header.stamp_ns / 1e9
                    acks.put(wire.encode_ack(header.seq, header.stamp_ns, None))
                while (msg := m.recv_msg()) is not None:
                    if msg.get_type() == "ATTITUDE":
                        stamps.append(msg.time_boot_ms)
            token.undeclare()
    finally:
        m.close()
    assert bridge.stop() == 0
    flown = [ms for ms in stamps if 500 <= ms <= 2500]       # sim time running, clear of the start and the end
    assert len(flown) >= 95, f"{len(flown)} ATTITUDE stamps between 0.5 and 2.5 s of sim time"
    # 20 ms apart, or less where the clock stood waiting for an ack (then streams run on wall time), never more
    gaps = np.diff(flown)
    assert gaps.min() >= 0 and gaps.max() <= 20 and np.median(gaps) == 20, sorted(set(gaps.tolist()))


@pytest.mark.timeout(60)
def test_mission_faults_change_frames_wind_and_track_in_their_windows_and_are_reported(start_bridge):
    """[faults]: from arming + start_s for duration_s the published frames are the camera fault's (here black,
    where the sky and ground are not); a gust and a moved gate (re-published on the track topic) too; the
    referee topic says when each started and ended."""
    bridge = start_bridge({"faults": {"camera": [{"kind": "blackout", "start_s": 0.5, "duration_s": 0.6}],
                                      "wind": [{"start_s": 0.2, "duration_s": 0.4, "north_mps": 5.0}],
                                      "gate": [{"gate": 2, "start_s": 0.3, "east_m": 1.0}]}})
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{bridge.mavlink_port}", source_system=245,
                                   source_component=190)
    try:
        assert m.wait_heartbeat(timeout=10) is not None
        with wire.open_session([bridge.zenoh_endpoint]) as session:
            frames = session.declare_subscriber(wire.camera_key("f450"), zenoh.handlers.FifoChannel(256))
            referee = session.declare_subscriber(wire.referee_key("f450"), zenoh.handlers.FifoChannel(256))
            status = session.declare_subscriber(wire.bridge_status_key("f450"), zenoh.handlers.FifoChannel(256))
            tracks = session.declare_subscriber(wire.track_key("f450"), zenoh.handlers.FifoChannel(256))
            time.sleep(0.3)
            for _ in range(3):                  # arm (the fault clock starts); resent as MAVSDK would if unanswered
                m.mav.command_long_send(1, 1, 400, 0, 1, *[math.nan] * 6)
                ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
                if ack is not None:
                    break
            assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED, (ack, bridge.output()[-3000:])
            seen, events, t_arm = [], [], None
            deadline = time.monotonic() + 15
            while time.monotonic() < deadline and len([e for e in events if e["kind"] == "fault"]) < 5:
                while (s := status.try_recv()) is not None:
                    d = wire.decode_status(s.payload.to_bytes())
                    if d.get("text") == "armed" and t_arm is None:
                        t_arm = d["stamp_ns"] / 1e9
                while (s := frames.try_recv()) is not None:
                    h, img = wire.decode_frame(s.payload.to_bytes(), s.attachment.to_bytes())
                    seen.append((h.stamp_ns / 1e9, int(img.max())))
                while (r := referee.try_recv()) is not None:
                    events.append(wire.decode_referee(r.payload.to_bytes()))
                time.sleep(0.01)
            for _ in range(30):                                              # frames after the window
                if (s := frames.recv()) is not None:
                    h, img = wire.decode_frame(s.payload.to_bytes(), s.attachment.to_bytes())
                    seen.append((h.stamp_ns / 1e9, int(img.max())))
            published = [wire.decode_track(s.payload.to_bytes()) for s in iter(tracks.try_recv, None)]
    finally:
        m.close()
    assert bridge.stop() == 0
    assert t_arm is not None, bridge.output()
    faults = [(e["fault"], e["state"], round(e["stamp_ns"] / 1e9 - t_arm, 1)) for e in events if e["kind"] == "fault"]
    assert faults == [("wind_gust", "start", 0.2), ("gate_moved", "start", 0.3), ("blackout", "start", 0.5),
                      ("wind_gust", "end", 0.6), ("blackout", "end", 1.1)], events
    before, after = make_track("circle").gates[2].center_ned, published[-1].centers_ned[2]
    assert np.allclose(np.subtract(after, before), [0.0, 1.0, 0.0], atol=1e-9), published[-1]
    window = [mx for t, mx in seen if t_arm + 0.55 < t < t_arm + 1.05]
    outside = [mx for t, mx in seen if t > t_arm + 1.2 or t < t_arm]
    assert window and all(mx == 0 for mx in window)
    assert outside and all(mx > 0 for mx in outside)


def test_a_bad_fault_table_is_refused_with_its_field(tmp_path):
    from companion.missionfile import MissionError
    from sim_bridge.mission import parse_bridge_mission

    with pytest.raises(MissionError, match=r"faults.camera\[0\].kind.*blackout"):
        parse_bridge_mission(tmp_path / "m.toml", {"faults": {"camera": [{"kind": "smoke", "start_s": 1.0}]}})
    with pytest.raises(MissionError, match=r"faults.camera\[0\].duration_s"):
        parse_bridge_mission(tmp_path / "m.toml", {"faults": {"camera": [{"kind": "freeze", "duration_s": -1}]}})
    with pytest.raises(MissionError, match=r"faults.smoke"):
        parse_bridge_mission(tmp_path / "m.toml", {"faults": {"smoke": []}})
    with pytest.raises(MissionError, match=r"faults.wind\[0\].north_mps.*-30.0, 30.0"):
        parse_bridge_mission(tmp_path / "m.toml", {"faults": {"wind": [{"north_mps": 99}]}})
    with pytest.raises(MissionError, match=r"faults.gate\[0\].gate.*required"):
        parse_bridge_mission(tmp_path / "m.toml", {"faults": {"gate": [{"start_s": 3.0}]}})
    with pytest.raises(MissionError, match=r"faults.gate\[1\]\] gate move: gate 8 is not a gate of this 8-gate"):
        parse_bridge_mission(tmp_path / "m.toml", {"faults": {"gate": [{"gate": 1, "start_s": 5.0},   # the second
                                                                      {"gate": 8, "start_s": 3.0}]}})  # moved first


@pytest.mark.timeout(60)
def test_a_mission_link_loss_silences_the_link_both_ways_in_its_window(start_bridge):
    """[[faults.link]] loss, both directions, 1.0-2.5 s after arming (real time): no heartbeat reaches the client
    and a command sent then is never answered; before and after, both flow."""
    bridge = start_bridge({"faults": {"link": [{"kind": "loss", "direction": "both", "start_s": 1.0,
                                                "duration_s": 1.5}]}})
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{bridge.mavlink_port}", source_system=245,
                                   source_component=190)
    try:
        assert m.wait_heartbeat(timeout=10) is not None
        for _ in range(3):                      # arm: the fault clock starts
            m.mav.command_long_send(1, 1, 400, 0, 1, *[math.nan] * 6)
            ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
            if ack is not None:
                break
        assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED, bridge.output()[-3000:]
        t_arm = time.monotonic()
        beats = []
        answered_in_window = None
        while time.monotonic() < t_arm + 4.0:
            now = time.monotonic() - t_arm
            if answered_in_window is None and 1.4 < now:
                m.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)     # sent inside the window
                answered_in_window = False
            msg = m.recv_match(blocking=True, timeout=0.05)
            if msg is None:
                continue
            if msg.get_type() == "HEARTBEAT":
                beats.append(time.monotonic() - t_arm)
            elif msg.get_type() == "PARAM_VALUE":
                answered_in_window = True
        m.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
        after = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=3)
    finally:
        m.close()
    assert bridge.stop() == 0
    gaps = np.diff(beats)
    assert gaps.max() > 1.2 and all(b < 1.25 or b > 2.25 for b in beats), beats
    assert answered_in_window is False and after is not None and after.param_id == "COM_OF_LOSS_T"
    assert "MAVLink loss (both) starts" in bridge.output() and "MAVLink loss (both) ends" in bridge.output()


@pytest.mark.timeout(60)
def test_dropped_and_delayed_frames_in_lockstep(start_bridge):
    """[[faults.camera]] dropped (2.0-2.5 s after arming) and delayed by 0.2 s (3.0-3.6 s), lockstep with a
    scripted acker: no frame of the dropped window arrives; each slot without a frame (those, and the delay's
    first 0.2 s) comes as a no_frame message at the slot's sim time, and the clock waits for its ack as for a
    frame (the companion counts the gap on sim time); delayed frames carry stamps 0.2 s behind their sequence's."""
    bridge = start_bridge({"clock": {"mode": "lockstep", "lockstep_timeout_s": 2.0},
                           "faults": {"camera": [{"kind": "dropped", "start_s": 2.0, "duration_s": 0.5},
                                                 {"kind": "delayed", "start_s": 3.0, "duration_s": 0.6,
                                                  "delay_s": 0.2}]}})
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{bridge.mavlink_port}", source_system=245,
                                   source_component=190)
    got, slots = [], []                          # frames (seq, stamp s); no_frame slots (seq, stamp s)
    try:
        assert m.wait_heartbeat(timeout=10) is not None
        with wire.open_session([bridge.zenoh_endpoint]) as session:
            status = session.declare_subscriber(wire.bridge_status_key("f450"), zenoh.handlers.FifoChannel(256))
            gaps = session.declare_subscriber(wire.no_frame_key("f450"), zenoh.handlers.FifoChannel(64))
            frames, acks, token = lockstep_links(session)
            assert _command(m, 400, 1) == mav.MAV_RESULT_ACCEPTED          # faults count from arming
            while not got or got[-1][1] < 5.0:
                s = frames.try_recv()
                if s is not None:
                    header, _ = wire.decode_frame(s.payload.to_bytes(), s.attachment.to_bytes())
                    if got and header.seq == got[-1][0]:
                        continue
                    got.append((header.seq, header.stamp_ns / 1e9))
                    seq, stamp_ns = header.seq, header.stamp_ns
                elif (g := gaps.try_recv()) is not None:
                    seq, stamp_ns = wire.decode_no_frame(g.payload.to_bytes())
                    slots.append((seq, stamp_ns / 1e9))
                else:
                    time.sleep(0.001)
                    continue
                while m.recv_msg() is not None:
                    pass
                acks.put(wire.encode_ack(seq, stamp_ns))
            token.undeclare()
            armed = [d for d in (wire.decode_status(x.payload.to_bytes()) for x in iter(status.try_recv, None))
                     if d.get("text") == "armed"]
    finally:
        m.close()
    assert bridge.stop() == 0
    assert "lockstep: timeout" not in bridge.output(), "each slot was acked as a frame"
    t_arm = armed[0]["stamp_ns"] / 1e9
    seq, stamp = (np.array(c) for c in zip(*got))
    assert np.all(np.diff(stamp) > 0) and np.all(np.diff(seq) > 0)
    nominal = seq / 15.0                         # frame k is published at the first tick at or after k / 15 s
    dropped = (stamp > t_arm + 2.01) & (stamp < t_arm + 2.49)
    assert not dropped.any(), stamp[dropped]
    slot_seq, slot_stamp = (np.array(c) for c in zip(*slots))
    assert sorted([*seq, *slot_seq]) == list(range(int(seq[0]), int(seq[-1]) + 1)), "every slot: a frame or not"
    assert np.allclose(slot_stamp, slot_seq / 15.0, atol=0.005), slots
    in_drop = (slot_stamp > t_arm + 1.99) & (slot_stamp < t_arm + 2.51)
    held = (slot_stamp > t_arm + 2.99) & (slot_stamp < t_arm + 3.21)      # the delay's first 0.2 s: none out yet
    assert in_drop.sum() in (7, 8) and held.sum() in (3, 4) and np.all(in_drop | held), (t_arm, slots)
    late = (nominal > t_arm + 3.25) & (nominal < t_arm + 3.55)
    assert late.any() and np.allclose(nominal[late] - stamp[late], 0.2, atol=0.01), (nominal - stamp)[late]
    after = nominal > t_arm + 3.7
    assert np.allclose(nominal[after] - stamp[after], 0.0, atol=0.005)


@pytest.mark.timeout(120)
def test_lockstep_steps_on_a_new_offboard_setpoint_before_its_ack(start_bridge):
    """In offboard a new setpoint over MAVLink is the frame's decision: the clock steps on without waiting for the
    ack (it comes over Zenoh, mostly later). The setpoint in force again (what MAVSDK resends) is no decision:
    that frame waits for its ack. An ack that names another setpoint than the one stepped on (another client's)
    ends stepping early: from then on each frame waits for its ack."""
    gate_alt = -make_track("circle").gates[0].center_ned[2]
    bridge = start_bridge({"clock": {"mode": "lockstep", "lockstep_timeout_s": 2.0},
                           "params": {"MIS_TAKEOFF_ALT": gate_alt}})
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{bridge.mavlink_port}", source_system=245,
                                   source_component=190)

    def send(sp):
        m.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_BODY_NED, 1479, 0, 0, 0, *sp[:3],
                                                 0, 0, 0, 0, 0)

    try:
        assert m.wait_heartbeat(timeout=10) is not None
        with wire.open_session([bridge.zenoh_endpoint]) as session:
            frames, acks, token = lockstep_links(session)
            last = [-1]

            def next_frame(timeout_s: float):
                """The next new frame's header, or None if none came within timeout_s of wall time."""
                deadline = time.monotonic() + timeout_s
                while time.monotonic() < deadline:
                    while m.recv_msg() is not None:       # keep reading telemetry, as a companion does
                        pass
                    s = frames.try_recv()
                    if s is None:
                        time.sleep(0.002)
                        continue
                    header, _ = wire.decode_frame(s.payload.to_bytes(), s.attachment.to_bytes())
                    if header.seq != last[0]:         # the frame waited on is re-sent until the first ack
                        last[0] = header.seq
                        return header
                return None

            def ack(h, sp):
                acks.put(wire.encode_ack(h.seq, h.stamp_ns, sp))

            assert _command(m, 400, 1) == mav.MAV_RESULT_ACCEPTED
            assert _command(m, 22) == mav.MAV_RESULT_ACCEPTED
            hover = [0.0, 0.0, 0.0, 0.0]
            while True:                                   # take off, then into offboard on a hover stream
                h = next_frame(30)
                t = h.stamp_ns / 1e9
                sp = hover if t >= 7.0 else None
                if sp is not None:
                    send(sp)
                if t >= 7.5:
                    assert _command(m, 176, 1 | 128, 6, 0) == mav.MAV_RESULT_ACCEPTED
                    ack(h, sp)
                    break
                ack(h, sp)
            h = next_frame(30)                            # the first frame published in offboard
            send([1.0, 0.0, 0.0, 0.0])                    # a new setpoint, no ack: stepped on at once
            h2 = next_frame(0.5)
            assert h2 is not None and h2.seq == h.seq + 1, "the clock waited for the ack of a new setpoint"
            ack(h, [1.0, 0.0, 0.0, 0.0])                  # late, and names what was stepped on
            send([1.0, 0.0, 0.0, 0.0])                    # the setpoint in force again: wait for the ack
            assert next_frame(0.5) is None, "a repeated setpoint was taken for the frame's decision"
            ack(h2, [1.0, 0.0, 0.0, 0.0])
            h3 = next_frame(2.0)
            assert h3 is not None and h3.seq == h2.seq + 1
            send([1.5, 0.0, 0.0, 0.0])                    # stepped on, but its ack names another setpoint
            h4 = next_frame(0.5)
            assert h4 is not None and h4.seq == h3.seq + 1
            ack(h3, [9.0, 0.0, 0.0, 0.0])
            time.sleep(0.3)                               # the bridge reads it while waiting on h4
            send([2.0, 0.0, 0.0, 0.0])                    # new, but stepping early has ended
            assert next_frame(0.5) is None, "stepped early after an ack named another setpoint"
            ack(h4, [2.0, 0.0, 0.0, 0.0])
            assert next_frame(2.0) is not None
            token.undeclare()
    finally:
        m.close()
    assert bridge.stop() == 0
    out = bridge.output()
    assert f"frame {h3.seq} stepped on a setpoint its ack does not name" in out, out[-3000:]
    assert not lockstep_timed_out(out), out[-3000:]
