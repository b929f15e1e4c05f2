"""One frame through the daemon: the setpoint goes out before anything else is done with the frame."""
from __future__ import annotations

import numpy as np

from companion import daemon, wire
from companion.gating import Decision
from companion.pilot import Command, Phase, Step
from companion.vehicle_link import TelemetrySnapshot


class Recorder:
    """Stands in for the link, the bus, the flight log, the pilot and the model: each call is recorded."""

    def __init__(self, calls: list[str], name: str, **returns):
        self.calls, self.name, self.returns = calls, name, returns

    def __getattr__(self, attr):
        if attr.startswith("_"):
            raise AttributeError(attr)

        def call(*a, **k):
            self.calls.append(f"{self.name}.{attr}")
            return self.returns.get(attr)
        return call


def test_setpoint_first_then_ack_then_the_next_noise_then_the_log():
    calls: list[str] = []
    step = Step(Phase.OFFBOARD, Decision(np.zeros(4), "pass"), Command.SETPOINT, [1.0, 0.0, 0.0, 0.0])
    d = daemon.Daemon(None, model=Recorder(calls, "model"), out=calls.append)
    d.link = Recorder(calls, "link", telemetry=TelemetrySnapshot(connected=True))
    d.pilot = Recorder(calls, "pilot", frame=step)
    d.bus = Recorder(calls, "bus")
    d.bus.pose = None
    d.flog = Recorder(calls, "log")
    d.offboard, d._phase = True, Phase.OFFBOARD
    header = wire.FrameHeader(seq=7, stamp_ns=10**9, width=64, height=64)
    d._frame(header, np.zeros((64, 64, 3), np.uint8), 1.0)
    frame_calls = [c for c in calls if c != "link.telemetry"]
    assert frame_calls[:4] == ["pilot.frame", "link.send_setpoint", "bus.ack", "model.draw_ahead"], calls
    assert frame_calls[4:] and all(c.startswith("log.") for c in frame_calls[4:]), calls
