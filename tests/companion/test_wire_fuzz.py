"""Property-based fuzzing of every wire decoder and of the callbacks that use them.

The contract: a decoder returns a value that satisfies its documented bounds, or raises WireError; nothing
else (no OverflowError, RecursionError, MemoryError, TypeError, KeyError). A callback never raises.
"""
from __future__ import annotations

import json
import math
import time
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion import wire
from companion.camera_feed import CameraFeed
from sim_bridge.bridge import Bridge
from sim_bridge.sim_vehicle import AckInbox, SimVehicle

FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
INT_LO, INT_HI = wire.INT_RANGE

# -- strategies ------------------------------------------------------------------------------------------------
huge_ints = st.one_of(st.integers(), st.integers(min_value=2**62, max_value=2**70),
                      st.integers(min_value=-2**70, max_value=-1), st.just(2**63), st.just(2**63 - 1))
numbers = st.one_of(huge_ints, st.floats(allow_nan=True, allow_infinity=True), st.just(1e308), st.just(-0.0))
scalars = st.one_of(st.none(), st.booleans(), numbers, st.text(max_size=20))
jsonish = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=5),
                                                        st.dictionaries(st.text(max_size=10), inner, max_size=5)),
                       max_leaves=8)
FIELDS = ["seq", "stamp_ns", "setpoint", "width", "height", "encoding", "kind", "text", "detail", "pos_ned",
          "quat_wxyz", "vel_ned", "gates", "camera", "name", "center_ned", "yaw_rad", "inner_m", "outer_m",
          "hfov_deg"]
# Objects that have the right keys but any values, so that decoders get past the "missing field" checks.
keyed = st.dictionaries(st.sampled_from(FIELDS), st.one_of(scalars, st.lists(numbers, min_size=3, max_size=4),
                                                          st.lists(st.dictionaries(st.sampled_from(FIELDS), scalars,
                                                                                   max_size=6), max_size=2)),
                        max_size=8)
# Text that is JSON-like but hostile: huge literals, non-finite constants, deep nesting, junk.
hostile_text = st.one_of(
    st.sampled_from(['{"seq": 1e999, "stamp_ns": 0}', '{"seq": -1e999}', '{"seq": NaN}', '{"seq": Infinity}',
                     '{"seq": 1' + "0" * 5000 + ', "stamp_ns": 0}', '{"seq": 9223372036854775808, "stamp_ns": 0}',
                     '{"seq": 3, "stamp_ns": 1, "setpoint": [1e999, 0, 0, 0]}', '{"seq": true, "stamp_ns": 0}',
                     '{"seq": 3, "stamp_ns": 1, "setpoint": "abcd"}', '{"seq": 3.5, "stamp_ns": 1}',
                     '{"gates": [{"center_ned": [1e308, 1e308, 1e308], "yaw_rad": 1e999}]}', "\ud800", "{}{}"]),
    st.integers(min_value=1, max_value=300_000).map(lambda n: "[" * n),
    st.integers(min_value=1, max_value=5000).map(lambda n: '{"a":' * n + "1" + "}" * n),
    st.integers(min_value=1, max_value=3000).map(lambda n: '{"seq": ' + "[" * n + "]" * n + ', "stamp_ns": 0}'),
)


def dumps(obj) -> bytes:
    return json.dumps(obj).encode()       # writes NaN / Infinity for non-finite floats, as a hostile peer may


payloads = st.one_of(st.binary(max_size=300), jsonish.map(dumps), keyed.map(dumps),
                     hostile_text.map(lambda t: t.encode("utf-8", "surrogatepass")))


# -- contracts -------------------------------------------------------------------------------------------------
def in_range(v) -> bool:
    return type(v) is int and INT_LO <= v < INT_HI


def finite_list(v, n: int) -> bool:
    return isinstance(v, list) and len(v) == n and all(type(x) is float and math.isfinite(x) for x in v)


def check_ack(out) -> None:
    seq, sp = out
    assert in_range(seq) and (sp is None or finite_list(sp, 4))


def check_ack_message(a) -> None:
    assert in_range(a.seq) and in_range(a.stamp_ns) and (a.setpoint is None or finite_list(a.setpoint, 4))


def check_status(d) -> None:
    assert isinstance(d, dict) and in_range(d["stamp_ns"]) and isinstance(d["kind"], str)
    assert isinstance(d["text"], str) and len(d["text"]) <= wire.MAX_STRING


def check_referee(d) -> None:
    assert isinstance(d, dict) and in_range(d["stamp_ns"]) and isinstance(d["kind"], str)
    assert isinstance(d.get("detail", ""), str)


def check_pose(d) -> None:
    assert in_range(d["stamp_ns"]) and finite_list(d["pos_ned"], 3) and finite_list(d["vel_ned"], 3)
    assert finite_list(d["quat_wxyz"], 4) and (d["seq"] is None or in_range(d["seq"]))


def check_track(t) -> None:
    assert isinstance(t, wire.TrackInfo) and isinstance(t.name, str)
    g = len(t.yaws_rad)
    assert t.centers_ned.shape == (g, 3) and t.inner_m.shape == t.outer_m.shape == (g,)
    for a in (t.centers_ned, t.yaws_rad, t.inner_m, t.outer_m):
        assert np.all(np.isfinite(a))
    assert np.all(t.inner_m > 0) and np.all(t.outer_m > t.inner_m)
    if t.camera_size is not None:
        assert all(in_range(x) and 1 <= x <= wire.MAX_FRAME_SIDE for x in t.camera_size)
        assert 0 < t.camera_hfov_deg < 180


def check_json(d) -> None:
    assert isinstance(d, dict)


def check_no_frame(out) -> None:
    assert all(in_range(v) for v in out) and len(out) == 2


DECODERS = [(wire.decode_json, check_json), (wire.decode_ack, check_ack),
            (wire.decode_ack_message, check_ack_message), (wire.decode_status, check_status),
            (wire.decode_referee, check_referee), (wire.decode_pose, check_pose), (wire.decode_track, check_track),
            (wire.decode_no_frame, check_no_frame)]


def total(decode, check, payload) -> None:
    try:
        out = decode(payload)
    except wire.WireError as e:
        assert isinstance(e.reason, str) and e.reason
        return
    check(out)


@pytest.mark.parametrize("decode,check", DECODERS, ids=[d.__name__ for d, _ in DECODERS])
@FUZZ
@given(payload=payloads)
def test_json_decoders_are_total(decode, check, payload):
    total(decode, check, payload)


@FUZZ
@given(attachment=st.one_of(st.none(), payloads,
                            st.fixed_dictionaries({"seq": huge_ints, "stamp_ns": huge_ints,
                                                   "width": st.one_of(huge_ints, jsonish),
                                                   "height": st.one_of(st.integers(-2, 5000), jsonish),
                                                   "encoding": st.one_of(st.just("rgb8"), jsonish)}).map(dumps)),
       payload=st.one_of(st.binary(max_size=64), st.integers(0, 200).map(lambda n: bytes(n * 3))))
def test_decode_frame_is_total(attachment, payload):
    try:
        header, image = wire.decode_frame(payload, attachment)
    except wire.WireError:
        return
    assert in_range(header.seq) and in_range(header.stamp_ns) and header.encoding == wire.ENCODING_RGB8
    assert 1 <= header.width <= wire.MAX_FRAME_SIDE and 1 <= header.height <= wire.MAX_FRAME_SIDE
    assert image.shape == (header.height, header.width, 3) and image.dtype == np.uint8


def _outcome(decode, *args):
    try:
        return decode(*args)
    except wire.WireError as e:
        return e.reason


@FUZZ
@given(seq=huge_ints, stamp_ns=huge_ints, width=st.integers(-2, 5000), height=st.integers(-2, 5000),
       spelling=st.sampled_from(["bridge", "compact", "reordered"]))
def test_decode_frame_reads_the_bridges_header_as_the_json_parser_does(seq, stamp_ns, width, height, spelling):
    """The bridge's own spelling of a header is read without the JSON parser: the same header, or the same
    reject, as the parser gives (any other spelling goes through the parser)."""
    d = {"seq": seq, "stamp_ns": stamp_ns, "width": width, "height": height, "encoding": "rgb8"}
    if spelling == "reordered":
        d = dict(reversed(d.items()))
    attachment = json.dumps(d, separators=(",", ":") if spelling == "compact" else None).encode()
    exact = 0 < width * height <= 10**6
    payload = bytes(width * height * 3 if exact else 3)
    want = _outcome(wire.decode_frame_header, attachment)
    got = _outcome(wire.decode_frame, payload, attachment)
    if isinstance(want, wire.FrameHeader) and exact:
        assert isinstance(got, tuple) and got[0] == want and got[1].shape == (height, width, 3)
    else:
        assert got == (want if not isinstance(want, wire.FrameHeader) else "size")
    if spelling == "bridge" and isinstance(want, wire.FrameHeader):
        assert attachment == want.to_json()


def test_known_holes_are_wire_errors():
    """The payloads found from outside: each is a WireError with a reason, never a crash."""
    for payload, reason in [(b'{"seq": 1e999, "stamp_ns": 0, "setpoint": null}', "range"),
                            (b"[" * 200_000, "size"), (b"[" * 60_000, "depth"),
                            (b'{"seq": 9223372036854775808, "stamp_ns": 0}', "range"),
                            (b'{"seq": -1, "stamp_ns": 0}', "range"), (b'{"seq": "1", "stamp_ns": 0}', "type")]:
        with pytest.raises(wire.WireError) as e:
            wire.decode_ack(payload)
        assert e.value.reason == reason, payload[:40]
    att = b'{"seq": 1e999, "stamp_ns": 0, "width": 2, "height": 2, "encoding": "rgb8"}'
    with pytest.raises(wire.WireError):
        wire.decode_frame(bytes(12), att)
    with pytest.raises(wire.WireError, match="depth|nested"):
        wire.decode_frame(bytes(12), b"[" * 4000)


def test_valid_messages_still_decode():
    assert wire.decode_ack(wire.encode_ack(7, 9, [1, 2, 3, 4])) == (7, [1.0, 2.0, 3.0, 4.0])
    assert wire.decode_ack(wire.encode_ack(2**63 - 1, 0)) == (2**63 - 1, None)
    assert wire.decode_no_frame(wire.encode_no_frame(31, 2_068_000_000)) == (31, 2_068_000_000)
    assert wire.decode_status(wire.encode_status(5, "ready"))["kind"] == "ready"
    pose = {"stamp_ns": 1, "pos_ned": [0, 1, 2], "quat_wxyz": [1, 0, 0, 0], "vel_ned": [0.0, 0.0, 0.5]}
    assert wire.decode_pose(wire.encode_json(pose))["pos_ned"] == [0.0, 1.0, 2.0]
    ev = {"stamp_s": 1.0, "stamp_ns": 10**9, "kind": "pass", "gate": 0, "lap": 0, "detail": ""}
    assert wire.decode_referee(wire.encode_json(ev))["kind"] == "pass"
    header, image = wire.decode_frame(*wire.encode_frame(3, 4, np.zeros((6, 8, 3), np.uint8)))
    assert (header.seq, header.width, header.height) == (3, 8, 6)


def test_rejects_are_counted_and_rate_limited():
    lines = []
    r = wire.Rejects("thing", lines.append, period_s=60.0)
    for _ in range(1000):
        r("range", "seq out of range")
        r("json", "not json")
    assert r.counts == {"range": 1000, "json": 1000} and r.total == 2000 and len(lines) == 2


# -- the callbacks, with fake samples --------------------------------------------------------------------------
class FakeBytes:
    def __init__(self, b: bytes):
        self._b = b

    def to_bytes(self) -> bytes:
        return self._b


def sample(payload: bytes, attachment: bytes | None = None):
    return SimpleNamespace(payload=FakeBytes(payload), attachment=None if attachment is None else FakeBytes(attachment))


class FakeSession:
    def declare_subscriber(self, key, callback):
        return SimpleNamespace(undeclare=lambda: None, callback=callback)


@FUZZ
@given(payload=st.one_of(st.binary(max_size=64), st.integers(0, 40).map(lambda n: bytes(n * 3))),
       attachment=st.one_of(st.none(), payloads))
def test_camera_feed_callback_never_raises(payload, attachment):
    feed = CameraFeed(FakeSession(), "k", lock_size=True)
    feed._on_sample(sample(payload, attachment))
    accepted = feed.frames_received
    assert accepted + sum(feed.rejects.values()) == 1
    # a valid frame is still accepted afterwards (a fresh sequence when the fuzz frame was accepted)
    feed.reset()
    feed._on_sample(sample(*wire.encode_frame(1, 1, np.zeros((2, 2, 3), np.uint8))))
    assert feed.frames_received == accepted + 1 or feed.rejects["size"] == 1


def test_camera_feed_locks_on_the_first_size_and_counts_holes():
    feed = CameraFeed(FakeSession(), "k", lock_size=True)
    feed._on_sample(sample(*wire.encode_frame(1, 1, np.zeros((6, 8, 3), np.uint8))))
    feed._on_sample(sample(*wire.encode_frame(2, 2, np.zeros((16, 32, 3), np.uint8))))
    feed._on_sample(sample(bytes(12), b'{"seq": 1e999, "stamp_ns": 0, "width": 2, "height": 2, "encoding": "rgb8"}'))
    feed._on_sample(sample(bytes(12), b"[" * 200_000))
    feed._on_sample(sample(bytes(12), b"[" * 3000))
    assert feed.frames_received == 1 and feed.expect_size == (8, 6)
    assert feed.rejects == {"size": 1, "wire": 3}
    assert feed.wire_rejects.counts == {"range": 1, "size": 1, "depth": 1}


def fake_bridge(samples) -> Bridge:
    """Just what Bridge._wait_for_acks reads of one vehicle: no physics, no sockets."""
    b = Bridge.__new__(Bridge)
    lines: list[str] = []
    b.log = lines.append
    b.lines = lines
    b.mission = SimpleNamespace(clock=SimpleNamespace(lockstep_timeout_s=5.0))
    v = SimVehicle.__new__(SimVehicle)
    v.name, v.tag, v.log = "f450", "", b.log
    v.acks = AckInbox()
    for s in samples:
        v.acks.on_sample(s)
    v._unscored = []
    v.companions, v.companion_seen = 1, True
    v.ack_rejects = wire.Rejects("lockstep: ack", b.log)
    v.autopilot = SimpleNamespace(last_setpoint_body=lambda: [0.0, 0.0, 0.0, 0.0], mode=None, landed=True)
    v.endpoint = SimpleNamespace(setpoints_heard=0, link_faults=None)
    v._done, v._early_step, v._early_trusted, v._slot_without_frame = False, None, True, False
    b.vehicles, b.ack_rejects, b._acks = [v], v.ack_rejects, v.acks
    b._acked_once, b._left = True, set()
    b.lockstep_timeouts = 0
    b._serve_mavlink = lambda timeout_s, *fds: None
    return b


@FUZZ
@given(bad=st.lists(payloads, min_size=1, max_size=5))
def test_bridge_ack_handling_never_raises(bad):
    b = fake_bridge([sample(p) for p in bad] + [sample(wire.encode_ack(4, 0))])
    calls = iter(range(10**6))
    t0 = time.monotonic()
    b._wait_for_acks(4, lambda: next(calls) > 3)
    assert b.lockstep_timeouts == 0 and time.monotonic() - t0 < 5.0
    assert b.vehicles[0].ack_done() and next(calls) == 1, "the good ack after the bad ones ended the first wait"
    assert b.ack_rejects.total <= len(bad)


def test_bridge_ack_flood_logs_one_line_per_reason():
    bad = [b'{"seq": 1e999, "stamp_ns": 0}', b"[" * 200_000, b"[" * 3000, b"\xff\xfe"] * 250
    b = fake_bridge([sample(p) for p in bad] + [sample(wire.encode_ack(9, 0))])
    b._wait_for_acks(9, lambda: False)
    assert b.ack_rejects.counts == {"range": 250, "size": 250, "depth": 250, "json": 250}
    assert len(b.lines) == 4


def test_ack_inbox_is_bounded_and_wakes_select():
    import select

    inbox = AckInbox()
    try:
        assert select.select([inbox], [], [], 0)[0] == []
        for i in range(AckInbox.CAPACITY + 10):
            inbox.put(wire.encode_ack(i, 0))
        assert select.select([inbox], [], [], 0)[0] == [inbox]       # a put wakes the loop's select()
        inbox.clear_wakeups()
        assert select.select([inbox], [], [], 0)[0] == []
        assert inbox.dropped == 10                                   # the oldest went
        assert wire.decode_ack(inbox.take())[0] == 10
    finally:
        inbox.close()


def test_with_every_companion_gone_the_bridge_says_so_once_not_a_timeout_a_frame():
    """Once the last companion has left, each frame waits lockstep_timeout_s (PX4's failsafes run on): said once,
    where every normal flight used to end with a 'timeout on frame' line."""
    b = fake_bridge([])
    b.mission.clock.lockstep_timeout_s = 0.02
    b._wait_for_acks(1, lambda: False)                       # the companion is there: its missing ack is news
    v = b.vehicles[0]
    v.companions = 0                                         # its token is gone
    for seq in (2, 3, 4):
        b._wait_for_acks(seq, lambda: False)
    timeouts = [line for line in b.lines if "lockstep: timeout on frame" in line]
    assert len(timeouts) == 1 and "frame 1 " in timeouts[0], b.lines
    assert sum("no companion left" in line for line in b.lines) == 1 and b.lockstep_timeouts == 4, b.lines
    # after a landing: the companion's normal exit, said as such
    assert "lockstep: f450's companion left (its token is gone), the vehicle on the ground" in b.lines, b.lines


def test_a_referee_event_reads_as_people_say_it_on_every_console_and_in_the_flight_log():
    """The flight log's events listed every field ('summary: stamp_s=53.800000000000004, gate=3, ... path_m=130.2...')
    where the bridge's console said the detail: one spelling for both now, and the companion's lines."""
    summary = {"stamp_s": 53.800000000000004, "stamp_ns": 53_800_000_000, "kind": "summary", "gate": 3, "lap": 2,
               "detail": "19 gates, 2 laps, 53.3 s, 2.44 m/s; miss: passed beside gate 3", "path_m": 130.20563643273582}
    assert wire.referee_text(summary) == "summary: 19 gates, 2 laps, 53.3 s, 2.44 m/s; miss: passed beside gate 3"
    passed = {"stamp_ns": 1, "kind": "gate_passed", "gate": 0, "lap": 1, "detail": "gate 0 offset 0.16 m"}
    assert wire.referee_text(passed) == "gate_passed: gate 0 offset 0.16 m (lap 1)"
    assert wire.referee_text({"stamp_ns": 1, "kind": "crash", "gate": 1, "detail": ""}) == "crash: gate=1"
    assert wire.referee_text({"kind": "summary"}) == "summary"
