"""The pipeline deadline on its own thread, with real time: hover after hover_after_s, Hold after hold_after_s,
once each per stall, nothing while disarmed, and the frame loop told what fired at its next beat."""
from __future__ import annotations

import time

import pytest

from companion.deadline import PipelineDeadline


def watch(hover_s=0.1, hold_s=0.3):
    fired: list[tuple[str, float, float]] = []
    t0 = time.monotonic()
    d = PipelineDeadline(hover_s, hold_s, lambda late: fired.append(("hover", late, time.monotonic() - t0)),
                         lambda late: fired.append(("hold", late, time.monotonic() - t0)))
    return d.start(), fired, t0


def test_a_stall_hovers_then_holds_once_each_and_the_next_beat_says_so():
    d, fired, _ = watch()
    try:
        d.arm()
        time.sleep(0.6)
        assert [f[0] for f in fired] == ["hover", "hold"], fired
        hover, hold = fired
        assert 0.1 <= hover[1] < 0.1 + 0.15 and 0.3 <= hold[1] < 0.3 + 0.15, fired   # polled every 20 ms
        assert d.beat() == "hold" and d.beat() == ""
        time.sleep(0.4)
        assert len(fired) == 2, "after the Hold nothing is due until offboard is armed again"
    finally:
        d.close()


def test_beats_keep_it_quiet_and_a_short_stall_only_hovers():
    d, fired, _ = watch(hover_s=0.2, hold_s=1.0)
    try:
        d.arm()
        for _ in range(20):
            time.sleep(0.02)
            assert d.beat() == ""
        time.sleep(0.5)
        assert d.beat() == "hover" and [f[0] for f in fired] == ["hover"]
        assert d.beat() == ""
    finally:
        d.close()


def test_disarmed_nothing_fires():
    d, fired, _ = watch()
    try:
        time.sleep(0.4)
        d.arm()
        d.disarm()
        time.sleep(0.4)
        assert fired == []
    finally:
        d.close()


def test_a_failing_command_is_reported_and_the_watcher_goes_on():
    def hover(late):
        raise RuntimeError("link gone")
    holds = []
    d = PipelineDeadline(0.05, 0.2, hover, holds.append).start()
    try:
        d.arm()
        until = time.monotonic() + 5.0             # the Hold is due after 0.2 s; a loaded machine may take longer
        while not holds and time.monotonic() < until:
            time.sleep(0.02)
        assert d.errors() == ["pipeline deadline: hover failed: RuntimeError: link gone"]
        assert len(holds) == 1, "the Hold still came after the hover failed"
    finally:
        d.close()


def test_thresholds_must_be_ordered():
    with pytest.raises(ValueError, match="hover_after_s"):
        PipelineDeadline(0.5, 0.3, print, print)
