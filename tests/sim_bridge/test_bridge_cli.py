"""`sim-bridge run` as a user meets it: clear errors for bad missions, clean exits on signals."""
from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest
import zenoh
from conftest import ROOT, write_mission

from companion import wire


def run_bridge(mission) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sim_bridge", "run", "--mission", str(mission)], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("doc, field, words", [
    ({"track": {"preset": "level9"}}, "track.preset", "circle"),
    ({"track": {"preset": "circle", "radius_m": 0.0}}, "track.radius_m", "[0.5"),
    ({"track": {"gates": [{"north": 5.0, "east": 0.0, "height": 2.0},
                          {"north": 5.2, "east": 0.0, "height": 2.0}]}}, "track", "overlap"),
    ({"camera": {"width": 8, "height": 64}}, "camera.width", "[16"),
    ({"camera": {"width": 64, "height": 5000}}, "camera.height", "got 5000"),
    ({"clock": {"mode": "fast"}}, "clock.mode", "lockstep"),
    ({"params": {"COM_OF_LOSS_T": -1.0}}, "params", "COM_OF_LOSS_T"),
    ({"params": {"NO_SUCH_PARAM": 1.0}}, "params", "'NO_SUCH_PARAM'; sim_bridge/params.py lists them"),
    ({"params": {"COM_OF_LOS_T": 1.0}}, "params", "'COM_OF_LOS_T'; did you mean COM_OF_LOSS_T"),
    ({"params": {"COM_OBL_RC_ACT": 7}}, "params", "must be in [0, 5], got 7"),
    ({"params": {"MIS_TAKEOFF_ALT": 100.0000001}}, "params", "must be in [0.5, 100] m, got 100.0000001"),
    ({"params": {"MPC_THR_MIN": 0.5, "MPC_THR_HOVER": 0.3}}, "params.MPC_THR_HOVER", "MPC_THR_MIN < MPC_THR_HOVER"),
    ({"seed": 2**40}, "seed", "[0, 4294967295]"),
    ({"mavlink": {"target": "localhost"}}, "mavlink.target", "host:port"),
    ({"mavlink": {"target": "127.0.0.1:0"}}, "mavlink.target", "port 1-65535"),
    ({"mavlink": {"target": "no such host!:14540"}}, "mavlink.target", "does not resolve"),
    ({"mavlink": {"bind": "999.1.1.1:0"}}, "mavlink.bind", "does not resolve"),
    ({"home": {"lat_deg": 123.0}}, "home.lat_deg", "[-90"),
    ({"camera": {"widht": 64}}, "camera.widht", "unknown field"),
])
def test_bad_mission_is_refused_naming_file_and_field(tmp_path, doc, field, words):
    mission = write_mission(tmp_path / "bad.toml", doc)
    r = run_bridge(mission)
    assert r.returncode == 2, r.stdout + r.stderr
    assert str(mission) in r.stderr and f"[{field}" in r.stderr and words in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def test_missing_and_malformed_files(tmp_path):
    r = run_bridge(tmp_path / "nope.toml")
    assert r.returncode == 2 and "file not found" in r.stderr
    bad = tmp_path / "broken.toml"
    bad.write_text("[clock\nmode = 1\n")
    r = run_bridge(bad)
    assert r.returncode == 2 and "not valid TOML" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_stops_cleanly(start_bridge, sig):
    bridge = start_bridge()
    time.sleep(0.5)
    assert bridge.stop(sig) == 0
    out = bridge.output()
    assert "Traceback" not in out and "stopped at sim time" in out


def test_lagging_subscriber_does_not_stall_realtime(start_bridge):
    """A camera subscriber that takes 0.3 s per frame: sim time still follows wall time."""
    bridge = start_bridge({"camera": {"width": 640, "height": 480}})
    with wire.open_session([bridge.zenoh_endpoint]) as slow, wire.open_session([bridge.zenoh_endpoint]) as probe:
        slow.declare_subscriber(wire.camera_key("f450"), lambda _sample: time.sleep(0.3))
        poses = probe.declare_subscriber(wire.pose_key("f450"), zenoh.handlers.RingChannel(1))
        time.sleep(1.0)

        def sim_and_wall():
            deadline = time.monotonic() + 2
            while (s := poses.try_recv()) is None and time.monotonic() < deadline:
                time.sleep(0.002)
            assert s is not None
            return wire.decode_json(s.payload.to_bytes())["stamp_ns"] / 1e9, time.monotonic()

        (s0, w0) = sim_and_wall()
        time.sleep(3.0)
        (s1, w1) = sim_and_wall()
    assert (s1 - s0) / (w1 - w0) == pytest.approx(1.0, abs=0.1)
    assert bridge.stop() == 0


def test_unknown_table_and_bad_vehicle_name_are_refused(tmp_path):
    r = run_bridge(write_mission(tmp_path / "typo.toml", {"gatting": {"std": [1.0, 1.0, 1.0, 1.0]}}))
    assert r.returncode == 2 and "[gatting]" in r.stderr and "unknown table" in r.stderr, r.stderr
    r = run_bridge(write_mission(tmp_path / "veh.toml", {"vehicle": "a*b"}))
    assert r.returncode == 2 and "[vehicle]" in r.stderr and "Zenoh keys" in r.stderr, r.stderr


def test_a_zenoh_port_in_use_is_a_clear_error(tmp_path, start_bridge):
    first = start_bridge()
    mission = write_mission(tmp_path / "second.toml", {"zenoh": {"listen": [first.zenoh_endpoint]},
                                                       "mavlink": {"target": "127.0.0.1:9"}})
    r = run_bridge(mission)
    assert r.returncode == 1 and "cannot open the mission's links" in r.stderr, r.stdout + r.stderr
    assert "Traceback" not in r.stderr


def test_defaults_bind_loopback_and_other_binds_are_warned_about(tmp_path, capsys):
    from sim_bridge.mission import MavlinkConfig, ZenohConfig, load_bridge_mission

    assert MavlinkConfig.bind[0] == "127.0.0.1" and MavlinkConfig.target[0] == "127.0.0.1"
    assert all("127.0.0.1" in e for e in ZenohConfig.listen)
    m = load_bridge_mission(ROOT / "missions" / "default.toml")
    assert m.exposure_warnings() == [] and capsys.readouterr().err == ""
    mission = write_mission(tmp_path / "open.toml", {"mavlink": {"bind": "0.0.0.0:0"},
                                                     "zenoh": {"listen": ["tcp/0.0.0.0:7447", "tcp/[::1]:7448",
                                                                          "tcp/localhost:7449"]}})
    m = load_bridge_mission(mission)
    err = capsys.readouterr().err
    assert "sim-bridge: warning:" in err and "[mavlink.bind]" in err and "0.0.0.0:0" in err, err
    assert "[zenoh.listen]" in err and "tcp/0.0.0.0:7447" in err and "7448" not in err and "7449" not in err, err
    assert len(m.exposure_warnings()) == 2
