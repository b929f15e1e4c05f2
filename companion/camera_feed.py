"""The camera over Zenoh: only the newest valid frame matters.

A queue behind a slow pipeline would make the vehicle fly on seconds-old images, so the subscriber keeps
one frame and overwrites it. Frames are validated on arrival; rejects are counted by reason so that a
misconfigured bridge shows up in the log instead of as a silent hover.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from typing import Callable

import numpy as np
import zenoh

from companion import wire

log = logging.getLogger(__name__)


class CameraFeed:
    """Latest-frame subscriber. `latest()` hands out each accepted frame once.

    Rejected reasons: "wire" (bad header, size or encoding: ``wire_rejects`` counts them by the WireError's
    reason), "size" (not the expected width x height), "seq" (sequence not going forward: duplicate or old
    frame), "stamp" (sim time not going forward), "jump" (a stray message: seq more than ``MAX_SEQ_GAP`` ahead,
    or sim time ``MAX_LEAD_S`` further ahead than the slowest camera takes for the frames between; its stamp
    would have had the pilot's timers expire at once. Frames dropped or lost, however long, move seq and sim time
    together; a delayed-frames fault moves seq ahead of sim time). Each reason is logged at most once per
    ``log_period_s``.

    ``expect_size`` (width, height) fixes the frame size; with ``lock_size`` and no expect_size the first
    accepted frame's size becomes the expected one (until ``reset()``), so a stream never changes size mid-flight.
    When well-formed frames have been refused, with none accepted, for ``RESTART_AFTER_S``, they are a new stream
    (a restarted bridge, or frames behind one stray message with a huge seq or another size): its size, sequence
    and stamps start over, so one bad message cannot lock the camera out for the rest of a flight, while a lone
    stray frame is still refused (and a lone frame far ahead is refused, not taken first).

    ``on_frame``, when set, is called on Zenoh's thread right after a frame is accepted (it must not raise); a
    frame it does not take with ``latest()`` then wakes whoever waits in ``latest()`` or ``wait()``.
    """

    RESTART_AFTER_S = 1.0       # wall s: under the camera-loss failsafe's default 2 s, over its 0.5 s hover
    MAX_SEQ_GAP = 2 ** 32       # frames: the fastest camera's in 200 days, more than a flight may last
    MAX_LEAD_S = 30.0           # sim s: over a delayed-frames fault's longest delay (10 s), at its end

    def __init__(self, session: zenoh.Session, key: str, expect_size: tuple[int, int] | None = None,
                 lock_size: bool = False, log_period_s: float = 5.0):
        self.key = key
        self.expect_size = expect_size        # (width, height) or None for any
        self.lock_size = lock_size
        self._locked_size = expect_size is None and lock_size
        self.rejects: Counter[str] = Counter()
        self.wire_rejects = wire.Rejects("camera frame", log.warning, log_period_s)
        self._log_period_s = log_period_s
        self._next_log: dict[str, float] = {}
        self.frames_received = 0              # accepted frames
        self.frames_dropped = 0               # sequence gaps: frames the bridge sent that never arrived
        self.frames_skipped = 0               # accepted frames overwritten before latest() took them
        self.frames_resent = 0                # copies of the last accepted frame (seq, stamp, image): not rejects
        self._cond = threading.Condition()
        self._frame: tuple[wire.FrameHeader, np.ndarray] | None = None
        self._last: wire.FrameHeader | None = None
        self._last_image: np.ndarray | None = None
        self._last_arrival = 0.0
        self._refused_since: float | None = None   # the first refusal since the last accepted frame
        self.on_frame: Callable[[], None] | None = None
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _reject(self, reason: str, detail: str) -> None:
        self.rejects[reason] += 1
        now = time.monotonic()
        if now >= self._next_log.get(reason, 0.0):              # at most one line per reason per period
            self._next_log[reason] = now + self._log_period_s
            log.warning("camera frame rejected (%s, %d so far): %s", reason, self.rejects[reason], detail[:300])

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            accepted = self._take(sample)
        except Exception as e:      # noqa: BLE001 - never raise in Zenoh's callback; a reject, not a crash
            self._reject("error", f"{type(e).__name__}: {e}")
            return
        if not accepted:
            return
        on_frame = self.on_frame
        if on_frame is not None:
            on_frame()
        with self._cond:
            if self._frame is not None:        # not taken by on_frame: for whoever waits
                self._cond.notify_all()

    def _take(self, sample) -> bool:
        """Decode and check one sample; True when it is the new latest frame."""
        try:
            att = sample.attachment
            header, image = wire.decode_frame(sample.payload.to_bytes(), None if att is None else att.to_bytes())
        except wire.WireError as e:
            self.rejects["wire"] += 1
            self.wire_rejects.error(e)
            return False
        refused = self._accept(header, image)
        if refused is None:
            return True
        last = self._last
        if (last is not None and (header.seq, header.stamp_ns) == (last.seq, last.stamp_ns)
                and np.array_equal(image, self._last_image)):
            self.frames_resent += 1         # a lockstep bridge re-sends its first frame until it is acked: no fault
            return False
        curable = refused[0] != "size" or self._locked_size        # a size fixed by expect_size stays
        if curable:
            now = time.monotonic()
            self._refused_since = self._refused_since or now
            if now - self._refused_since >= self.RESTART_AFTER_S:
                log.warning("camera: frames refused for %.1f s, none accepted (%s): a new stream",
                            now - self._refused_since, refused[1])
                self.reset()
                refused = self._accept(header, image)
        if refused:
            self._reject(*refused)
            return False
        return True

    def _accept(self, header: wire.FrameHeader, image: np.ndarray) -> tuple[str, str] | None:
        """Make the frame the latest one, or (reason, detail) why not."""
        with self._cond:
            if self.expect_size is None and self._locked_size:
                self.expect_size = (header.width, header.height)
                log.info("camera frames are %dx%d", header.width, header.height)
            if self.expect_size is not None and (header.width, header.height) != tuple(self.expect_size):
                return "size", f"{header.width}x{header.height}, expected {self.expect_size[0]}x{self.expect_size[1]}"
            last = self._last
            if last is not None and header.seq == 0 and last.seq > 0:      # a restarted bridge counts from 0
                log.warning("camera stream restarted (seq 0 after %d)", last.seq)
                last = None
            if last is not None and header.seq <= last.seq:
                return "seq", f"seq {header.seq} after {last.seq}"
            if last is not None and header.stamp_ns <= last.stamp_ns:
                return "stamp", f"stamp_ns {header.stamp_ns} not after {last.stamp_ns}"
            if last is not None:
                frames, gap_s = header.seq - last.seq, (header.stamp_ns - last.stamp_ns) / 1e9
                if frames > self.MAX_SEQ_GAP or gap_s > frames / wire.CAMERA_RATE_RANGE_HZ[0] + self.MAX_LEAD_S:
                    return "jump", f"seq {last.seq} -> {header.seq} in {gap_s:.6g} s of sim time"
                self.frames_dropped += frames - 1
            if self._frame is not None:
                self.frames_skipped += 1
            self._last, self._last_image = header, image
            self._frame = (header, image)
            self._last_arrival = time.monotonic()
            self._refused_since = None
            self.frames_received += 1
        return None

    def latest(self, timeout_s: float = 0.0) -> tuple[wire.FrameHeader, np.ndarray] | None:
        """The newest frame not handed out yet, waiting up to timeout_s for one; None if none came."""
        with self._cond:                  # re-entrant: wait() takes it again
            if not self.wait(timeout_s):
                return None
            frame, self._frame = self._frame, None
            return frame

    def wait(self, timeout_s: float) -> bool:
        """Wait up to timeout_s for a frame not handed out yet, without taking it; True if one is waiting."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._cond:
            while self._frame is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def seconds_since_frame(self) -> float:
        """Wall time since the last accepted frame (inf before the first): the daemon's staleness test."""
        with self._cond:
            return time.monotonic() - self._last_arrival if self._last is not None else float("inf")

    def reset(self) -> None:
        """Forget the sequence history, e.g. after the bridge restarted and counts from 0 again."""
        with self._cond:
            self._last, self._last_image, self._frame, self._refused_since = None, None, None, None
            if self._locked_size:
                self.expect_size = None

    def close(self) -> None:
        self._sub.undeclare()
