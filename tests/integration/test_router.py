"""A Zenoh router between the bridge and a companion (the multi-host layout, here on one host): the bridge and the
companion's session only connect to `sim-bridge router`, which routes frames, referee events and lockstep acks."""
from __future__ import annotations

import socket
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
from conftest import lockstep_timed_out, start_bridge_process

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "sim_bridge"))
from test_bridge_zenoh import fly_through_gate_0  # noqa: E402

from experiments.processes import Process, free_port  # noqa: E402
from sim_bridge.world import make_track  # noqa: E402


@pytest.mark.timeout(120)
def test_a_lockstep_flight_through_a_router(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    router = Process(["sim_bridge", "router", "--listen", endpoint], tmp_path / "router.log")
    try:
        deadline = time.monotonic() + 20.0
        while "sim-bridge router: listening" not in router.output():
            assert router.running() and time.monotonic() < deadline, router.output()
            time.sleep(0.05)
        gate_alt = -make_track("circle").gates[0].center_ned[2]
        bridge = start_bridge_process(tmp_path, {"clock": {"mode": "lockstep", "lockstep_timeout_s": 2.0},
                                                 "params": {"MIS_TAKEOFF_ALT": gate_alt},
                                                 "zenoh": {"mode": "client", "listen": [], "connect": [endpoint]}})
        try:
            events = fly_through_gate_0(SimpleNamespace(mavlink_port=bridge.mavlink_port, zenoh_endpoint=endpoint),
                                        mode="client")
        finally:
            assert bridge.stop() == 0, bridge.output()[-3000:]
        assert any(e["kind"] == "gate_passed" and e["gate"] == 0 for e in events), events
        assert not lockstep_timed_out(bridge.output()), bridge.output()[-3000:]
    finally:
        assert router.stop() == 0, router.output()


def test_a_router_needs_an_endpoint_it_can_use(capsys):
    from sim_bridge.cli import main

    assert main(["router", "--listen", "bogus"]) == 2
    assert "bad Zenoh endpoint 'bogus'" in capsys.readouterr().err


def test_client_mode_is_checked_where_it_is_written(tmp_path):
    from companion.missionfile import MissionError
    from sim_bridge.mission import parse_bridge_mission

    with pytest.raises(MissionError, match=r"zenoh.mode.*listen = \[\]"):
        parse_bridge_mission(tmp_path / "m.toml", {"zenoh": {"mode": "client", "connect": ["tcp/127.0.0.1:7447"]}})
    with pytest.raises(MissionError, match=r"zenoh.mode.*peer, client"):
        parse_bridge_mission(tmp_path / "m.toml", {"zenoh": {"mode": "router"}})
