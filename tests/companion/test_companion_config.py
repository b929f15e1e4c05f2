"""The companion's mission tables: defaults, the shipped example, and errors that name file and field."""
import dataclasses
from pathlib import Path

import pytest

from companion import wire
from companion.config import DEFAULT_WEIGHTS, load_config
from companion.gating import ACTIONS, SOURCES
from companion.missionfile import COMPANION_TABLES
from companion.missionfile import MissionError

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "missions" / "companion_example.toml"


def mission(tmp_path, text: str, name: str = "m.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_empty_file_gives_documented_defaults(tmp_path):
    c = load_config(mission(tmp_path, ""))
    assert c.vehicle == "f450" and c.mission == "m"
    assert c.link.url == "udpin://127.0.0.1:14540"
    assert c.camera_feed.key == wire.camera_key("f450") and c.camera_feed.connect == ("tcp/127.0.0.1:7447",)
    assert c.model.name == "M0" and c.model.setpoint == "mean" and c.model.weights == DEFAULT_WEIGHTS
    assert c.gating.action == "slow" and not c.lockstep.enabled
    assert c.logging.rrd == "runs/{mission}-{time}.rrd"


def test_example_file_matches_the_defaults(tmp_path):
    """The commented example documents every field with its default value."""
    ex = load_config(EXAMPLE)
    empty = load_config(mission(tmp_path, 'name = "companion_example"\n'))
    for f in dataclasses.fields(ex):
        if f.name != "path":
            assert getattr(ex, f.name) == getattr(empty, f.name), f.name
    assert set(COMPANION_TABLES) <= set(__import__("tomllib").loads(EXAMPLE.read_text()))


def test_shared_fields_and_bridge_tables(tmp_path):
    p = mission(tmp_path, '''
name = "night-run"
vehicle = "quad7"
seed = 11
[clock]
mode = "lockstep"
[camera]
width = 64
height = 64
[zenoh]
listen = ["tcp/127.0.0.1:7447"]
[track]
preset = "level2"
[[track.gates]]
x = 1
''')
    c = load_config(p)
    assert c.mission == "night-run" and c.vehicle == "quad7" and c.model.seed == 11
    assert c.camera_feed.key == "sim/quad7/camera/front" and c.lockstep.ack_key == "companion/quad7/ack"
    assert c.lockstep.enabled, "follows the bridge's clock mode unless set"
    assert c.rrd_path(0).name.startswith("night-run-")


def test_default_and_example_missions_are_accepted_by_the_bridge_too():
    bridge = pytest.importorskip("sim_bridge.mission")
    for p in (ROOT / "missions" / "default.toml", EXAMPLE):
        load_config(p)
        bridge.load_bridge_mission(p)


def test_overrides(tmp_path):
    weights = tmp_path / "w"
    weights.mkdir()
    c = load_config(mission(tmp_path, '''
[link]
url = "udpin://127.0.0.1:15000"
[camera_feed]
connect = []
listen = ["tcp/127.0.0.1:7500"]
[model]
name = "M3"
weights = "w"
setpoint = "mode"
[gating]
std = [0.5, 0.5, 0.5, 0.2]
action = "hold"
[limits]
vx = [0.0, 3.0]
altitude_m = [1.0, 4.0]
[logging]
rrd = ""
[lockstep]
enabled = true
'''))
    assert c.link.url == "udpin://127.0.0.1:15000"
    assert c.camera_feed.connect == () and c.camera_feed.listen == ("tcp/127.0.0.1:7500",)
    assert c.model.name == "M3" and c.model.weights == weights and c.model.setpoint == "mode"
    assert c.gating.std == (0.5, 0.5, 0.5, 0.2) and c.gating.action == "hold"
    assert c.limits.command.low[0] == 0.0 and c.limits.command.high[0] == 3.0
    assert c.limits.command.altitude == (1.0, 4.0)
    assert c.rrd_path() is None and c.lockstep.enabled


@pytest.mark.parametrize("text, field, allowed", [
    ("[model]\nname = 'M9'", "model.name", "M0, M1, M2, M3, M4"),
    ("[model]\nsetpoint = 'median'", "model.setpoint", "mean, mode"),
    ("[model]\nweights = 'nowhere'", "model.weights", "does not exist"),
    ("[model]\nnmae = 'M1'", "model.nmae", "allowed: name, seed, setpoint, threads, weights"),
    ("[gating]\naction = 'panic'", "gating.action", ", ".join(ACTIONS)),
    ("[gating]\nstd = [1, 1, 1]", "gating.std", "4 finite numbers"),
    ("[gating]\nstd = [1, 1, 0, 1]", "gating.std", "> 0"),
    ("[gating]\nslow_factor = 0", "gating.slow_factor", "[0.01, 1]"),
    ("[gating]\nhold_factor = 0.5", "gating.hold_factor", "[1, 100]"),
    ("[gating]\nsource = 'aleatoric'", "gating.source", ", ".join(SOURCES)),
    ("[gating]\nlatent_dispersion = nan", "gating.latent_dispersion", "finite"),
    ("[limits]\nvx = [1.0, 7.0]", "limits.vx", "contain 0"),
    ("[limits]\nvy = [3.0, -3.0]", "limits.vy", "low < high"),
    ("[limits]\nmax_gates = 0", "limits.max_gates", "integer in [1, 10000]"),
    ("[failsafe]\ncamera_lost = 'pray'", "failsafe.camera_lost", "hold, land, return"),
    # MAVSDK refused these only once the daemon ran (CONNECTION_URL_INVALID, exit 1); check passed them
    ("[link]\nurl = 'udpin://127.0.0.1:99999'", "link.url", "port in [1, 65535]"),
    ("[link]\nurl = 'udpin://127.0.0.1'", "link.url", "port in [1, 65535]"),
    ("[link]\nurl = 'udpin://127.0.0.1:\u00b2'", "link.url", "port in [1, 65535]"),      # isdigit, not int
    ("[link]\nurl = 'serial:///dev/serial/by-path/pci-0:00:14.0:57600'", "link.url", "without ':'"),
    ("[link]\nurl = 'udpin://localhost:14540'", "link.url", "local IPv4 address"),
    ("[link]\nurl = 'udpin://:14540'", "link.url", "needs a host"),
    ("[link]\nurl = 'serial:///dev/ttyACM0'", "link.url", "baud rate"),
    ("[link]\nurl = 'udp://127.0.0.1:14540'", "link.url", "MAVSDK connection URL"),
    ("[camera_feed]\nconnect = ['127.0.0.1:7447']", "camera_feed.connect", "tcp/127.0.0.1:7447"),
    ("[camera_feed]\nconnect = []", "camera_feed.connect", "at least one endpoint"),
    ("[camera_feed]\nkey = 'sim/**'", "camera_feed.key", "without wildcards"),
    ("[camera_feed]\nkey = 'sim//camera'", "camera_feed.key", "no leading, trailing or double '/'"),
    ("[camera_feed]\nconnect = ['tcp/127.0.0.1:99999']", "camera_feed.connect", "port in [0, 65535]"),
    ("[camera_feed]\nconnect = ['tcp/127.0.0.1:\u00b2']", "camera_feed.connect", "port in [0, 65535]"),
    ("[lockstep]\nack_key = 'companion/f450/ack/'", "lockstep.ack_key", "no leading, trailing or double '/'"),
    ("[failsafe]\nuncertain_for_s = 0", "failsafe.uncertain_for_s", "[0.01, 600.0]"),
    ("[link]\ntakeoff_altitude_m = 20\n[limits]\naltitude_m = [0.5, 10.0]", "link.takeoff_altitude_m",
     "[limits] altitude_m [0.5, 10.0]"),
    ("[camera_feed]\nmode = 'client'\nlisten = ['tcp/127.0.0.1:7000']", "camera_feed.mode", "listen = []"),
    ("[camera_feed]\nmode = 'router'", "camera_feed.mode", "peer, client"),
    ("[camera_feed]\nstale_after_s = 1.0\nhold_after_s = 0.5", "camera_feed.hold_after_s", ">= stale_after_s"),
    ("[link]\nurl = 'localhost:14540'", "link.url", "udpin://127.0.0.1:14540"),
    ("[link]\nconnect_timeout_s = true", "link.connect_timeout_s", "finite number"),
    ("[logging]\nrrd = 'runs/{date}.rrd'", "logging.rrd", "{mission}, {time}, {vehicle}, {model}"),
    ("[logging]\nrrd = 'runs/flight.txt'", "logging.rrd", ".rrd"),
    ("[logging]\nlive_url = 'localhost'", "logging.live_url", "rerun+http://"),
    ("[lockstep]\nenabled = 'yes'", "lockstep.enabled", "true or false"),
    ("vehicle = 'my quad'", "vehicle", "letters, digits"),
    ("link = 3", "link", "must be a table"),
])
def test_bad_values_name_file_field_and_allowed(tmp_path, text, field, allowed):
    p = mission(tmp_path, text + "\n")
    with pytest.raises(MissionError) as e:
        load_config(p)
    assert e.value.field == field
    assert str(p) in str(e.value) and allowed in str(e.value)


def test_missing_and_broken_files(tmp_path):
    with pytest.raises(MissionError, match="file not found"):
        load_config(tmp_path / "absent.toml")
    with pytest.raises(MissionError, match="not valid TOML"):
        load_config(mission(tmp_path, "[model\n"))


def test_describe_lists_every_resolved_field():
    text = load_config(EXAMPLE).describe()
    for line in ("vehicle = 'f450'", "model.name = 'M0'", "gating.std = [1.0, 1.0, 1.0, 0.5]",
                 "limits.vx = [-1.0, 7.0]", "lockstep.enabled = false", "camera_feed.key = 'sim/f450/camera/front'"):
        assert line in text.splitlines()


def test_a_table_neither_side_reads_is_refused(tmp_path):
    p = tmp_path / "typo.toml"
    p.write_text("[failsafes]\ncamera_lost = 'land'\n")
    with pytest.raises(MissionError, match=r"\[failsafes\] unknown table"):
        load_config(p)


def test_non_loopback_listen_addresses_are_warned_about_not_refused(tmp_path, capsys):
    from companion import cli

    assert load_config(ROOT / "missions" / "default.toml").exposure_warnings() == []
    assert load_config(EXAMPLE).exposure_warnings() == []
    p = mission(tmp_path, "[link]\nurl = 'udpin://0.0.0.0:14540'\n[camera_feed]\n"
                          "listen = ['tcp/192.168.1.5:7447', 'tcp/127.0.0.1:7448']\n")
    c = load_config(p)
    assert [w.split("]")[0].split("[")[1] for w in c.exposure_warnings()] == ["link.url", "camera_feed.listen"]
    assert load_config(mission(tmp_path, "[link]\nurl = 'udpout://192.168.1.9:14540'\n", "o.toml")
                       ).exposure_warnings() == [], "udpout names the peer, it binds nothing"
    assert cli.main(["check", "--mission", str(p)]) == 0
    err = capsys.readouterr().err
    assert "companion: warning:" in err and "udpin://0.0.0.0:14540" in err and "tcp/192.168.1.5:7447" in err, err
    assert "7448" not in err


def test_a_directory_or_non_utf8_mission_is_a_clear_error(tmp_path):
    from companion.missionfile import load_toml

    with pytest.raises(MissionError, match="is a directory") as e:
        load_toml(tmp_path)
    assert str(tmp_path) in str(e.value)
    p = tmp_path / "latin1.toml"
    p.write_bytes('name = "café"\n'.encode("latin-1"))
    with pytest.raises(MissionError, match="not UTF-8") as e:
        load_config(p)
    assert str(p) in str(e.value)


@pytest.mark.parametrize("rrd, placeholder", [("{time:x}.rrd", "{time:x}"), ("runs/{mission!z}.rrd", "{mission!z}"),
                                              ("runs/{model:%Y}.rrd", "{model:%Y}")])
def test_a_log_pattern_that_run_cannot_format_fails_at_load(tmp_path, rrd, placeholder):
    p = mission(tmp_path, f"[logging]\nrrd = {rrd!r}\n")
    with pytest.raises(MissionError) as e:
        load_config(p)
    assert e.value.field == "logging.rrd" and placeholder in str(e.value) and str(p) in str(e.value)


def test_check_refuses_what_run_would_refuse(tmp_path, capsys):
    """check loads the weights and their cards as run does; endpoints follow wire.endpoint_problem."""
    import json
    import shutil

    from companion import cli

    p = mission(tmp_path, "[camera_feed]\nconnect = ['tcp/127.0.0.1:7447\"']\n")
    assert cli.main(["check", "--mission", str(p)]) == 2
    assert "[camera_feed.connect]" in capsys.readouterr().err
    w = tmp_path / "w"
    shutil.copytree(DEFAULT_WEIGHTS, w)
    p = mission(tmp_path, f"[model]\nname = 'M3'\nweights = {str(w)!r}\n", "w.toml")
    assert cli.main(["check", "--mission", str(p)]) == 0, capsys.readouterr().err
    assert "verified" in capsys.readouterr().out
    card = json.loads((w / "deterministic.json").read_text())
    for bad, words in (({**card, "sha256": 5}, "'sha256' must be a string"), ({**card, "sha256": "0" * 64}, "sha256"),
                       ({k: v for k, v in card.items() if k != "tensors"}, "lacks 'tensors'"),
                       ([1, 2], "JSON object")):
        (w / "deterministic.json").write_text(json.dumps(bad))
        assert cli.main(["check", "--mission", str(p)]) == 2
        err = capsys.readouterr().err
        assert "[model.weights]" in err and str(w / "deterministic") in err and words in err, err
        assert "Traceback" not in err
    (w / "deterministic.json").write_bytes(b"\xff\xfe{}")
    assert cli.main(["check", "--mission", str(p)]) == 2
    err = capsys.readouterr().err
    assert "deterministic.json" in err and "not UTF-8" in err, err


def test_a_flight_log_path_that_cannot_be_written_is_named_before_the_flight(tmp_path):
    """run flies on without its log (a passenger); check says so first, naming the path and why."""
    (tmp_path / "file").write_text("")
    (tmp_path / "folder.rrd").mkdir()
    assert load_config(mission(tmp_path, f"[logging]\nrrd = '{tmp_path}/new/a.rrd'\n")).log_problem() == ""
    assert load_config(mission(tmp_path, "[logging]\nrrd = ''\n")).log_problem() == ""
    assert "is a directory" in load_config(mission(tmp_path, f"[logging]\nrrd = '{tmp_path}/folder.rrd'\n")).log_problem()
    under_a_file = load_config(mission(tmp_path, f"[logging]\nrrd = '{tmp_path}/file/x/a.rrd'\n")).log_problem()
    assert f"{tmp_path}/file is not a writable folder" in under_a_file
    too_long = load_config(mission(tmp_path, f"[logging]\nrrd = '{tmp_path}/{'x' * 300}.rrd'\n")).log_problem()
    assert "File name too long" in too_long and len(too_long) < 300, "an OSError from is_dir was a traceback"


def test_a_mission_saved_with_a_byte_order_mark_reads_as_without(tmp_path):
    p = tmp_path / "bom.toml"
    p.write_bytes(b"\xef\xbb\xbfname = 'bom'\n[model]\nname = 'M4'\n")
    c = load_config(p)
    assert c.mission == "bom" and c.model.name == "M4"


def test_demo_options_out_of_range_are_named_as_typed(capsys):
    from companion.cli import main

    assert main(["demo", "--speed", "-1"]) == 2
    assert "companion demo: --speed must be in [0.0, 10.0], got -1.0" in capsys.readouterr().err
    assert main(["demo", "--speed", "9"]) == 2          # the mission's [limits] vx: up to 7 (it flew 9)
    assert "the mission's [limits] allow vx up to 7" in capsys.readouterr().err


def test_an_empty_mission_path_is_an_error_not_the_default_mission(capsys):
    """`--mission "$UNSET"` flew missions/default.toml; every reader now says no file was named."""
    from companion.cli import main as companion
    from experiments.campaign.config import load_campaign
    from sim_bridge.mission import load_bridge_mission

    assert companion(["check", "--mission", ""]) == 2
    assert "an empty path names no mission file" in capsys.readouterr().err
    for load in (load_bridge_mission, load_campaign, load_config):
        with pytest.raises(MissionError, match="an empty path names no mission file"):
            load("")
