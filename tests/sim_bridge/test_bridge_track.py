"""The bridge publishes its track on sim/<vehicle>/track at start and again for late subscribers."""
from __future__ import annotations

import time

import numpy as np
import zenoh

from companion import wire
from sim_bridge.mission import load_bridge_mission
from sim_bridge.world import GATE_INNER_M, GATE_OUTER_M


def test_a_late_subscriber_gets_the_track(start_bridge):
    bridge = start_bridge({"camera": {"width": 64, "height": 48, "hfov_deg": 80.0}})
    time.sleep(0.5)                                   # after the first put: only the re-publish can reach us
    track = load_bridge_mission(bridge.mission_path).track
    with wire.open_session([bridge.zenoh_endpoint]) as session:
        sub = session.declare_subscriber(wire.track_key("f450"), zenoh.handlers.FifoChannel(8))
        deadline, got = time.monotonic() + 3 * wire.TRACK_REPUBLISH_S + 2, None
        while got is None and time.monotonic() < deadline:
            s = sub.try_recv()
            got = None if s is None else wire.decode_track(s.payload.to_bytes())
            time.sleep(0.02)
    assert got is not None, bridge.output()[-2000:]
    assert np.allclose(got.centers_ned, [g.center_ned for g in track.gates])
    assert np.allclose(got.yaws_rad, [g.yaw_rad for g in track.gates])
    assert np.allclose(got.inner_m, GATE_INNER_M) and np.allclose(got.outer_m, GATE_OUTER_M)
    assert got.camera_hfov_deg == 80.0 and got.camera_size == (64, 48) and got.name == track.name
    assert bridge.stop() == 0
