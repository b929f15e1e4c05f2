"""CameraFeed over two real Zenoh sessions on a loopback TCP port."""
import time

import numpy as np
import pytest

from companion import wire
from companion.camera_feed import CameraFeed
from experiments.processes import free_port

KEY = wire.camera_key("testcopter")


@pytest.fixture(scope="module")
def sessions():
    port = free_port()
    pub = wire.open_session(listen=[f"tcp/127.0.0.1:{port}"])
    sub = wire.open_session(connect=[f"tcp/127.0.0.1:{port}"])
    yield pub, sub
    sub.close()
    pub.close()


@pytest.fixture
def feed(sessions):
    pub, sub = sessions
    f = CameraFeed(sub, KEY, expect_size=(8, 6))
    publisher = pub.declare_publisher(KEY)
    # wait until the subscription has reached the publisher's side
    deadline = time.monotonic() + 5
    seq = 0
    while f.latest(0.05) is None and time.monotonic() < deadline:
        send(publisher, seq, image(seq))
        seq += 1
    assert f.frames_received > 0, "subscriber never saw a frame"
    f.reset()
    f.frames_received = f.frames_dropped = f.frames_skipped = 0
    f.rejects.clear()
    yield f, publisher
    publisher.undeclare()
    f.close()


def image(seed: int, w: int = 8, h: int = 6) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def send(publisher, seq: int, img: np.ndarray, stamp_ns: int | None = None) -> None:
    payload, att = wire.encode_frame(seq, seq * 50_000_000 if stamp_ns is None else stamp_ns, img)
    publisher.put(payload, attachment=att)


def wait_for(cond, timeout=3.0):
    deadline = time.monotonic() + timeout
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.01)
    return cond()


def test_frame_arrives_intact(feed):
    f, pub = feed
    img = image(7)
    send(pub, 1000, img)
    got = f.latest(3.0)
    assert got is not None
    header, out = got
    assert header.seq == 1000 and header.stamp_ns == 1000 * 50_000_000
    assert (header.width, header.height) == (8, 6)
    np.testing.assert_array_equal(out, img)
    assert f.latest(0.05) is None, "a frame is handed out once"


def test_a_frame_larger_than_a_zenoh_batch_arrives_intact(sessions):
    """A 640x480 frame (900 kB: Zenoh fragments it, its batches are 64 kB) comes through whole."""
    pub, sub = sessions
    key = wire.camera_key("bigcopter")
    f = CameraFeed(sub, key, expect_size=(640, 480))
    publisher = pub.declare_publisher(key)
    try:
        img = image(3, 640, 480)
        deadline, seq, got = time.monotonic() + 5, 0, None
        while got is None and time.monotonic() < deadline:      # until the subscription has reached the publisher
            send(publisher, seq, img)
            seq += 1
            got = f.latest(0.2)
        assert got is not None, f"no 640x480 frame arrived; rejects {dict(f.rejects)}"
        np.testing.assert_array_equal(got[1], img)
    finally:
        publisher.undeclare()
        f.close()


def test_only_latest_kept_and_gaps_counted(feed):
    f, pub = feed
    for seq in (2000, 2001, 2002, 2005):           # 2003, 2004 never sent: a gap of 2
        send(pub, seq, image(seq))
    assert wait_for(lambda: f.frames_received == 4)
    header, out = f.latest(1.0)
    assert header.seq == 2005
    np.testing.assert_array_equal(out, image(2005))
    assert f.frames_dropped == 2
    assert f.frames_skipped == 3
    assert f.latest(0.05) is None


def test_bad_frames_rejected_by_reason(feed):
    f, pub = feed
    send(pub, 3000, image(1))
    assert f.latest(3.0)[0].seq == 3000
    send(pub, 3000, image(2))                                    # duplicate sequence
    send(pub, 2999, image(3))                                    # old sequence
    send(pub, 3001, image(4), stamp_ns=1)                        # sim time went backwards
    send(pub, 3002, image(5, w=16, h=16))                        # wrong size for this feed
    pub.put(b"\x00" * 10, attachment=wire.FrameHeader(3003, 3003 * 50_000_000, 8, 6).to_json())   # short payload
    pub.put(b"\x00" * 144)                                       # no header at all
    bad = wire.FrameHeader(3004, 3004 * 50_000_000, 8, 6, encoding="bgr8")
    pub.put(image(6).tobytes(), attachment=bad.to_json())        # unsupported encoding
    assert wait_for(lambda: sum(f.rejects.values()) == 7)
    assert f.rejects == {"seq": 2, "stamp": 1, "size": 1, "wire": 3}
    assert f.latest(0.1) is None, "no rejected frame is handed out"
    send(pub, 3010, image(9))                                    # the stream goes on afterwards
    assert f.latest(3.0)[0].seq == 3010


def test_latest_times_out_without_frames(feed):
    f, _ = feed
    t0 = time.monotonic()
    assert f.latest(0.2) is None
    assert 0.15 <= time.monotonic() - t0 < 2.0
    assert f.seconds_since_frame() == float("inf")


def test_open_session_needs_an_endpoint():
    with pytest.raises(ValueError, match="endpoint"):
        wire.open_session()
    with pytest.raises(ValueError, match="bad Zenoh endpoint"):
        wire.open_session(connect=["127.0.0.1:7447"])


def test_a_restarted_bridge_is_followed(feed):
    """A bridge started again counts from seq 0 with sim time from 0: the feed takes it up, not rejects it."""
    f, pub = feed
    send(pub, 4000, image(1))
    assert f.latest(3.0)[0].seq == 4000
    send(pub, 0, image(2), stamp_ns=0)
    send(pub, 1, image(3), stamp_ns=66_000_000)
    assert wait_for(lambda: f.frames_received == 3)
    assert f.latest(1.0)[0].seq == 1 and not f.rejects


def test_one_stray_message_does_not_lock_the_camera_out(sessions, monkeypatch):
    """A frame with a huge seq or stamp is refused, and the stream goes on (it was taken, and every real frame
    after it refused, its stamp expiring the pilot's timers). A first frame of another size, or a stream that
    starts far ahead, would have every real frame after it refused for the rest of the flight; once nothing was
    accepted for RESTART_AFTER_S, the frames are a new stream."""
    monkeypatch.setattr(CameraFeed, "RESTART_AFTER_S", 0.3)
    pub, sub = sessions
    f = CameraFeed(sub, KEY, lock_size=True)
    publisher = pub.declare_publisher(KEY)
    try:
        seq = 1
        while f.latest(0.05) is None:                       # the subscription reached the publisher
            send(publisher, seq, image(seq))
            seq += 1
        for far in ("seq", "stamp"):                # the newest seq there can be, a stamp 3 years ahead
            send(publisher, 2**63 - 1 if far == "seq" else seq, image(0),
                 stamp_ns=10**17 if far == "stamp" else seq * 50_000_000)
            send(publisher, seq, image(seq))
            header = f.latest(2.0)[0]
            assert (header.seq, header.stamp_ns) == (seq, seq * 50_000_000), far
            seq += 1
        assert f.rejects["jump"] == 2
        seq += 10**6                                # frames lost for 14 h: seq and sim time still go together
        send(publisher, seq, image(seq))
        assert f.latest(2.0)[0].seq == seq
        seq += 1000                                 # a delayed-frames fault begins: seq runs ahead of sim time
        send(publisher, seq, image(seq), stamp_ns=(seq - 999) * 50_000_000)
        assert f.latest(2.0)[0].seq == seq and f.rejects["jump"] == 2
        t0 = time.monotonic()
        while f.latest(0.0) is None and time.monotonic() - t0 < 3.0:
            seq += 1
            send(publisher, seq, image(seq), stamp_ns=10**18 + seq * 50_000_000)
            time.sleep(0.05)
        assert f.rejects["jump"] >= 2 + 3 and 0.3 <= time.monotonic() - t0 < 1.5   # refused, then taken up
        f.reset()
        send(publisher, seq + 1, image(1, w=2, h=2), stamp_ns=10**17)   # stray first frame of another size
        assert f.latest(2.0)[0].width == 2
        t0 = time.monotonic()
        while f.latest(0.0) is None and time.monotonic() - t0 < 3.0:
            seq += 2
            send(publisher, seq, image(seq), stamp_ns=10**18 + seq * 50_000_000)
            time.sleep(0.05)
        assert f.rejects["size"] >= 3 and f.expect_size == (8, 6)
    finally:
        publisher.undeclare()
        f.close()


def test_re_sent_frames_and_a_fixed_size_never_start_a_new_stream(feed, monkeypatch):
    """A lockstep bridge re-sends its first frame until it is acked: however long, it is the same frame, never
    taken again, and no reject (every lockstep flight warned of one). Frames of another size than a fixed
    expect_size stay refused and leave the staleness clock as is."""
    monkeypatch.setattr(CameraFeed, "RESTART_AFTER_S", 0.2)
    f, pub = feed
    send(pub, 5, image(5))
    assert f.latest(2.0)[0].seq == 5
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.6:
        send(pub, 5, image(5))
        time.sleep(0.05)
    assert wait_for(lambda: f.frames_resent >= 8) and f.frames_received == 1 and f.latest(0.1) is None
    assert not f.rejects
    for k in range(12):
        send(pub, 6 + k, image(k, w=4, h=4))
        time.sleep(0.05)
    assert wait_for(lambda: f.rejects["size"] >= 12) and f.frames_received == 1
    assert f.seconds_since_frame() >= 1.0                  # counted from seq 5, not restarted


def test_on_frame_runs_on_delivery_and_a_frame_it_leaves_wakes_the_waiter(feed):
    """The lockstep daemon handles a frame on Zenoh's thread as it arrives; one it leaves (the loop was busy)
    must still reach whoever waits in latest(), and rejected frames never call it."""
    import threading

    f, pub = feed
    taken, threads = [], []

    def take():
        threads.append(threading.current_thread())
        if len(threads) == 1:
            taken.append(f.latest())         # the first frame: handled on the spot

    f.on_frame = take
    try:
        send(pub, 2000, image(1))
        assert wait_for(lambda: len(threads) == 1)
        assert taken[0] is not None and taken[0][0].seq == 2000
        assert threads[0] is not threading.main_thread()
        assert not f.wait(0.05), "a frame taken by on_frame is handed out once"
        send(pub, 1999, image(2))            # old seq: rejected, no call
        send(pub, 2001, image(3))            # left by on_frame: the waiter gets it
        got = f.latest(3.0)
        assert got is not None and got[0].seq == 2001
        assert len(threads) == 2 and f.rejects["seq"] == 1
    finally:
        f.on_frame = None


def test_a_frame_further_ahead_than_the_slowest_camera_takes_is_a_jump(feed):
    """The bound: MAX_LEAD_S past what a 0.1 Hz camera takes for the frames between (40 s for the next frame)."""
    f, pub = feed
    slowest = 1 / wire.CAMERA_RATE_RANGE_HZ[0]
    send(pub, 100, image(1), stamp_ns=10**12)
    assert f.latest(2.0)[0].seq == 100
    send(pub, 101, image(2), stamp_ns=10**12 + int((slowest + CameraFeed.MAX_LEAD_S + 1) * 1e9))
    send(pub, 102, image(3), stamp_ns=10**12 + int((2 * slowest + CameraFeed.MAX_LEAD_S - 1) * 1e9))
    assert f.latest(2.0)[0].seq == 102 and f.rejects == {"jump": 1}
