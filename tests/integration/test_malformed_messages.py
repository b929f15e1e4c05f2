"""A flood of malformed messages on every key the processes subscribe to: nothing dies, everything still serves.

A lockstep `sim-bridge run` (subscribes to the ack), the companion's Bus (camera, referee, pose, track) and a
FlightRecorder (bridge and companion status, referee, pose, ack) get 10^4 malformed messages per key from a
separate Zenoh session. Afterwards the bridge answers MAVLink and steps on a valid ack, the feed accepts the
next frame, and the rejects were counted by reason (the bridge logs its counts on exit).
"""
from __future__ import annotations

import ast
import re
import socket
import time

import numpy as np
import zenoh
from pymavlink import mavutil

from companion import wire
from companion.config import load_config
from companion.daemon import Bus
from companion.missionfile import write_toml
from experiments.processes import free_port
from experiments.recorder import FlightRecorder

N = 10_000
V = "f450"

# JSON payloads that each decoder must reject: non-finite / huge numbers, deep nesting, junk, wrong types.
BAD_JSON = [b'{"seq": 1e999, "stamp_ns": 0, "setpoint": null}', b"[" * 200, b'{"a":' * 50 + b"1" + b"}" * 50,
            b"\xff\xfe\x00", b"null", b"{}", b'{"seq": -1, "stamp_ns": 0}', b'{"seq": 1' + b"0" * 5000 + b"}",
            b'{"stamp_ns": 9223372036854775808, "kind": "x"}', b'{"stamp_ns": 0, "kind": ["x"]}',
            b'{"stamp_ns": NaN, "pos_ned": [0, 0, 0]}', b'{"gates": "no", "stamp_ns": 0}']
HUGE = [b"[" * 200_000, b"[" * 60_000]          # over the size bound; under it but far too deep


def bad_json(i: int) -> bytes:
    return HUGE[(i // 500) % 2] if i % 500 == 0 else BAD_JSON[i % len(BAD_JSON)]


def bad_frame(i: int) -> tuple[bytes, bytes | None]:
    hdr = [b'{"seq": 1e999, "stamp_ns": 0, "width": 2, "height": 2, "encoding": "rgb8"}',
           b'{"seq": 1, "stamp_ns": 0, "width": 100000, "height": 2, "encoding": "rgb8"}',
           b'{"seq": 1, "stamp_ns": 0, "width": 2, "height": 2, "encoding": "bgr8"}', None]
    k = i % (len(hdr) + 1)
    return (bytes(12), bad_json(i)) if k == len(hdr) else (bytes(12), hdr[k])


def _counts(output: str) -> dict:
    m = re.search(r"lockstep: rejected acks by reason: (\{.*\})", output)
    return ast.literal_eval(m.group(1)) if m else {}


def test_a_flood_of_malformed_messages_kills_nothing(tmp_path, start_bridge):
    t_start = time.monotonic()
    bridge = start_bridge({"clock": {"mode": "lockstep", "lockstep_timeout_s": 2.0},
                           "camera": {"width": 64, "height": 48, "rate_hz": 15.0}})
    mav = mavutil.mavlink_connection(f"udpin:127.0.0.1:{bridge.mavlink_port}")
    bus_ep, rec_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    cfg = load_config(write_toml(tmp_path / "companion.toml", {
        "vehicle": V, "camera_feed": {"connect": [bridge.zenoh_endpoint], "listen": [bus_ep]},
        "lockstep": {"enabled": True}}))
    bus = Bus(cfg)
    recorder = FlightRecorder(V, rec_ep, trajectory=True)
    attacker = wire.open_session([bridge.zenoh_endpoint, bus_ep, rec_ep])
    try:
        # the first frame: the feed locks on its size, and the links are up
        deadline = time.monotonic() + 15
        while bus.feed.frames_received == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        first = bus.feed.latest(0.0)
        assert first is not None and (first[0].width, first[0].height) == (64, 48), bridge.output()
        assert first[0].seq == 0

        block = zenoh.CongestionControl.BLOCK
        keys = [wire.ack_key(V), wire.referee_key(V), wire.pose_key(V), wire.track_key(V),
                wire.bridge_status_key(V), wire.companion_status_key(V)]
        pubs = {k: attacker.declare_publisher(k, congestion_control=block) for k in keys}
        cam = attacker.declare_publisher(wire.camera_key(V), congestion_control=block)
        time.sleep(0.5)          # the declarations reach every peer
        feed_rejects_before = sum(bus.feed.rejects.values())
        for i in range(N):
            for pub in pubs.values():
                pub.put(bad_json(i))
            payload, att = bad_frame(i)
            cam.put(payload) if att is None else cam.put(payload, attachment=att)
        small = wire.encode_frame(10**6, 10**15, np.zeros((16, 32, 3), np.uint8))
        cam.put(small[0], attachment=small[1])           # a well-formed 32x16 frame: the wrong size

        # everything counted (callbacks run in order on Zenoh's threads; BLOCK drops nothing)
        def counted() -> bool:
            return (sum(bus.feed.rejects.values()) - feed_rejects_before >= N + 1
                    and bus.rejects["referee"].total >= N and bus.rejects["pose"].total >= N
                    and bus.rejects["track"].total >= N and recorder.rejects.total >= 5 * N)
        deadline = time.monotonic() + 90       # 7 x 10^4 callbacks: a loaded machine needs more than 20 s
        while not counted() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert bus.feed.rejects["size"] >= 1, bus.feed.rejects
        assert bus.feed.rejects["wire"] >= N, (bus.feed.rejects, bus.feed.wire_rejects.counts)
        assert {"range", "depth", "json", "encoding", "field"} <= set(bus.feed.wire_rejects.counts)
        assert bus.rejects["referee"].total >= N and bus.rejects["pose"].total >= N, \
            {k: r.counts for k, r in bus.rejects.items()}
        # the bridge re-sends its track only while stepping, so none came before the flood: every flood payload
        # went through the track decoder, and none was taken for the track
        assert bus.track is None and bus.rejects["track"].total >= N, bus.rejects["track"].counts
        assert recorder.rejects.total >= 5 * N, recorder.rejects.counts
        assert bus.feed.expect_size == (64, 48) and bus.feed.frames_received == 1

        # MAVLink too: junk, truncated and corrupted v1 / v2 frames at the bridge's UDP port
        port = int(re.search(r"MAVLink udp (\d+) ->", bridge.output()).group(1))
        rng = np.random.default_rng(0)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp:
            for i in range(N):
                junk = rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
                udp.sendto((b"\xfd", b"\xfe", b"")[i % 3] + junk, ("127.0.0.1", port))
                if i % 200 == 0:
                    time.sleep(0.002)            # the bridge's socket buffer, not the point of the test

        # both still serve: MAVLink heartbeat, then a valid ack steps the bridge to frame 1, which the feed takes
        assert bridge.running(), bridge.output()
        hb = mav.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
        assert hb is not None, "the bridge stopped answering MAVLink"
        bus.ack(first[0], None)
        nxt = bus.feed.latest(10.0)
        assert nxt is not None and nxt[0].seq == 1, (bus.feed.rejects, bridge.output()[-2000:])
    finally:
        attacker.close()
        recorder.close()
        bus.close()
        mav.close()
    assert bridge.stop() == 0
    out = bridge.output()
    assert not any(w in out for w in ("Traceback", "OverflowError", "RecursionError", "MemoryError")), out[-3000:]
    acks = _counts(out)
    assert sum(acks.values()) == N, (acks, out[-2000:])
    assert sum(1 for line in out.splitlines() if "lockstep: ack rejected" in line) <= 4 * len(acks), \
        "the ack rejects are rate-limited"
    assert time.monotonic() - t_start < 90
