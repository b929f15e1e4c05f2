"""`sim-bridge check`: a mission file as `sim-bridge fly` reads it, both processes' tables, before anything runs."""
from __future__ import annotations

import json

import pytest

from experiments import cli
from experiments.processes import ROOT


def test_check_reads_the_bridge_and_every_companion(tmp_path, capsys):
    p = tmp_path / "two.toml"
    p.write_text("[[vehicles]]\nname = 'a'\n[[vehicles]]\nname = 'b'\nfirst_gate = 4\n[model]\nname = 'M4'\n"
                 "[link]\nurl = 'udpin://127.0.0.1:14540'\n[logging]\nrrd = 'runs/{vehicle}.rrd'\n")
    assert cli.main(["check", "--mission", str(p)]) == 0
    out = capsys.readouterr().out
    assert "2 vehicle(s)" in out and "# a: companion flies M4" in out and "# b: companion flies M4" in out, out
    assert "udpin://127.0.0.1:14541" in out                  # b's own port: as its companion would read it
    p.write_text(p.read_text().replace("udpin://127.0.0.1:14540", "udpin://127.0.0.1"))    # no port: each its own
    assert cli.main(["check", "--mission", str(p)]) == 0
    assert "udpin://127.0.0.1:14541" in capsys.readouterr().out      # was 'udpin:14541' (the port cut 'udpin:')
    p.write_text(p.read_text().replace("udpin://127.0.0.1", "udp://127.0.0.1:14540"))
    assert cli.main(["check", "--mission", str(p)]) == 2
    assert "got 'udp://127.0.0.1:14540'" in capsys.readouterr().err, "the URL as written, not with a's port"


def test_check_refuses_a_bridge_table_companion_check_passes(tmp_path, capsys):
    """A fault kind misspelt: `companion check` cannot see it (the bridge's tables are not the companion's to
    read); the bridge refused it only when it started."""
    from companion import cli as companion_cli

    p = tmp_path / "m.toml"
    p.write_text("[[faults.camera]]\nkind = 'blurr'\nstart_s = 1.0\nduration_s = 1.0\n")
    assert cli.main(["check", "--mission", str(p)]) == 2
    assert "[faults.camera[0].kind]" in capsys.readouterr().err
    assert companion_cli.main(["check", "--mission", str(p)]) == 0
    assert "sim-bridge check" in capsys.readouterr().out


def test_check_warns_of_a_companion_on_other_keys_than_the_bridge(tmp_path, capsys):
    p = tmp_path / "m.toml"
    p.write_text("[camera_feed]\nkey = 'sim/other/camera/front'\n[lockstep]\nenabled = true\nack_key = 'x/ack'\n")
    assert cli.main(["check", "--mission", str(p)]) == 0
    err = capsys.readouterr().err
    assert "[camera_feed.key] is 'sim/other/camera/front', the bridge uses 'sim/f450/camera/front'" in err, err
    assert "[lockstep.ack_key] is 'x/ack'" in err


def test_check_says_what_fly_would_do_otherwise_than_the_file_seems_to_say(tmp_path, capsys):
    """No weights: fly flies the demo square; a lockstep companion on a real-time bridge flies without its
    pipeline deadline; no sensor noise: frames the policies never saw. No Zenoh: fly refuses it, and so does
    check (exit 1)."""
    p = tmp_path / "m.toml"
    p.write_text(f"[clock]\nmode = 'realtime'\n[lockstep]\nenabled = true\n[model]\nweights = {str(tmp_path)!r}\n")
    assert cli.main(["check", "--mission", str(p)]) == 0
    err = capsys.readouterr().err
    for said in ("scripted demo square", "without the pipeline deadline", "noise-free frames"):
        assert said in err, err
    p.write_text("[zenoh]\nenabled = false\n")
    assert cli.main(["check", "--mission", str(p)]) == 1
    assert "error: [zenoh] enabled = false" in capsys.readouterr().err


def test_check_reads_a_campaign_file_as_the_campaign_does(tmp_path, capsys):
    """A campaign file was refused as a mission ("[campaign] unknown table"): nothing checked it short of flying."""
    from experiments.campaign.config import DEFAULT_CONFIG

    assert cli.main(["check", "--mission", str(DEFAULT_CONFIG)]) == 0
    assert "180 trials" in capsys.readouterr().out
    p = tmp_path / "c.toml"
    p.write_text("[campaign]\nmodels = ['M9']\n")
    assert cli.main(["check", "--mission", str(p)]) == 2
    assert "[campaign.models]" in capsys.readouterr().err


def test_check_refuses_what_the_command_would_refuse(tmp_path, capsys):
    """--model without its fitted dependability files (a traceback before); a campaign whose weights are missing,
    or given --model (a campaign names its pilots)."""
    p = tmp_path / "m.toml"
    p.write_text("[dependability]\nenabled = true\n")
    assert cli.main(["check", "--mission", str(p), "--model", "M1"]) == 2
    assert "[dependability] enabled, and --model M1 has no fitted monitors_M1.json" in capsys.readouterr().err
    c = tmp_path / "c.toml"
    c.write_text(f"[campaign]\nmodels = ['M4']\nweights = {str(tmp_path)!r}\n")
    assert cli.main(["check", "--mission", str(c), "--model", "M4"]) == 1
    err = capsys.readouterr().err
    assert "error: --model: a campaign file names its pilots" in err and "cmvae.pt: weights file missing" in err, err


def test_check_loads_the_weights_and_fitted_files_as_the_companion_does(tmp_path, capsys):
    """A truncated weights file and a garbage fitted monitor file passed sim-bridge check (and the monitors
    companion check): fly then stopped on the ground."""
    import shutil

    from companion import cli as companion_cli
    from companion.config import DEFAULT_WEIGHTS

    w = tmp_path / "w"
    shutil.copytree(DEFAULT_WEIGHTS, w)
    p = tmp_path / "m.toml"
    p.write_text(f"[model]\nweights = {str(w)!r}\n[dependability]\nenabled = true\nparams_dir = {str(w / 'dependability')!r}\n")
    assert cli.main(["check", "--mission", str(p)]) == 0
    capsys.readouterr()
    (w / "dependability" / "monitors_M0.json").write_text("{not json")
    for main in (cli.main, companion_cli.main):
        assert main(["check", "--mission", str(p)]) == 2
        err = capsys.readouterr().err
        assert "[dependability]" in err and "monitors_M0.json" in err, err
    (w / "ensemble.pt").write_bytes((w / "ensemble.pt").read_bytes()[:1000])
    assert cli.main(["check", "--mission", str(p)]) == 2
    err = capsys.readouterr().err
    assert "[model.weights]" in err and "ensemble.pt" in err and "sha256" in err, err


def test_check_refuses_a_campaigns_ece_file_and_results_folder_as_the_campaign_does(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    for table, problem in ((f"ece = {str(tmp_path / 'none.csv')!r}", "none.csv' not found"),
                           (f"ece = {str(tmp_path / 'file')!r}", "has no validation rows"),
                           (f"out = {str(tmp_path / 'file' / 'results')!r}", "is not a writable folder")):
        c = tmp_path / "c.toml"
        c.write_text(f"[campaign]\nmodels = ['expert']\n{table}\n")
        assert cli.main(["check", "--mission", str(c)]) == 1
        assert problem in capsys.readouterr().err


HUGE = "1" + "0" * 400              # a TOML integer no float holds


@pytest.mark.parametrize("text, field", [
    (f"[params]\nCOM_OF_LOSS_T = {HUGE}\n", "[params"),
    (f"[clock]\nphysics_hz = {HUGE}\n", "[clock.physics_hz]"),
    (f"[gating]\nstd = [1, 1, {HUGE}, 1]\n", "[gating.std]"),
    (f"[gating]\nslow_factor = {HUGE}\n", "[gating.slow_factor]"),
    (f"[limits]\nvx = [-1, {HUGE}]\n", "[limits.vx]"),
    (f"[camera]\nnoise_std = {HUGE}\n", "[camera.noise_std]"),
    (f"[[faults.camera]]\nkind = 'blackout'\nstart_s = {HUGE}\nduration_s = 1\n", "[faults.camera[0].start_s]"),
    (f"[track]\ngates = [{{ north = {HUGE}, east = 0.0, height = 2.0, yaw_deg = 0.0 }}, "
     "{ north = 10.0, east = 0.0, height = 2.0, yaw_deg = 0.0 }]\n", "[track.gates[0]"),
])
def test_a_number_no_float_holds_is_refused_by_name(tmp_path, capsys, text, field):
    """TOML integers have no bound: 1e400 written out crashed every reader (OverflowError) instead of naming
    the field."""
    p = tmp_path / "m.toml"
    p.write_text(text)
    assert cli.main(["check", "--mission", str(p)]) == 2
    assert field in capsys.readouterr().err


@pytest.mark.parametrize("name", ["../../elsewhere", "", "x" * 101, "a\x00b", "."])
def test_a_mission_name_that_is_no_file_name_is_refused_by_both_readers(tmp_path, capsys, name):
    """The name is the flight log's {mission}: '../../x' put it outside the log folder, 5000 characters made
    companion check crash on a file name too long."""
    from companion import cli as companion_cli

    p = tmp_path / "m.toml"
    p.write_text(f"name = {json.dumps(name)}\n")
    for main in (cli.main, companion_cli.main):
        assert main(["check", "--mission", str(p)]) == 2
        assert "[name] must be 1 to 100 printable characters" in capsys.readouterr().err


@pytest.mark.parametrize("text, message", [
    ("[[home]]\nlat_deg = 1.0\n", "[home] is one table: write [home], not [[home]]"),
    ("[[gating]]\naction = 'hold'\n", "[gating] is one table: write [gating], not [[gating]]"),
    ("[campaign]\nmodels = ['M0']\n", "[campaign] is a campaign file's table: run it with `sim-bridge campaign"),
])
def test_a_file_of_the_wrong_shape_or_kind_says_what_was_meant(tmp_path, capsys, text, message):
    """These said 'unknown top-level field' / 'unknown table' before."""
    from companion import cli as companion_cli

    p = tmp_path / "m.toml"
    p.write_text(text)
    if "home" not in text:                            # a bridge table: not the companion's to read
        assert companion_cli.main(["check", "--mission", str(p)]) == 2
        assert message in capsys.readouterr().err
    assert cli.main(["fly", "--mission", str(p)]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("name", ["default.toml", "multi.toml", "companion_example.toml"])
def test_a_mission_file_given_to_the_campaign_says_how_to_fly_it(capsys, name):
    from experiments.campaign import cli as campaign_cli

    assert campaign_cli.main(["--config", str(ROOT / "missions" / name)]) == 2
    assert "this one has no [campaign] table: a mission file? fly it with `sim-bridge fly" in capsys.readouterr().err


def test_check_refuses_a_demo_square_beyond_the_missions_limits_as_the_demo_does(tmp_path, capsys):
    """Without weights fly flies the demo square, which refuses limits it would break; check passed it."""
    (tmp_path / "none").mkdir()
    p = tmp_path / "m.toml"
    p.write_text(f"[model]\nweights = {str(tmp_path / 'none')!r}\n[limits]\nvx = [-1.0, 1.5]\n")
    assert cli.main(["check", "--mission", str(p)]) == 1
    err = capsys.readouterr().err
    assert "error: f450: fly would fly the demo square, which refuses it: the square flies 2 m/s" in err, err


def test_fly_realtime_flies_the_companion_in_real_time_too(capsys):
    """fly --realtime made only the bridge real time: the companion stayed in lockstep (default.toml's clock),
    its acks ignored and without the pipeline deadline (hover, then Hold, on a hung pipeline)."""
    from companion import cli as companion_cli
    from companion.config import load_config
    from experiments.fly import companion_command

    default = ROOT / "missions" / "default.toml"
    args, _ = companion_command(load_config(default), realtime=True)
    assert args[:2] == ["companion", "run"] and "--realtime" in args
    assert "--realtime" not in companion_command(load_config(default))[0]
    assert companion_cli.main(["check", "--mission", str(default), *args[args.index("--realtime"):]]) == 0
    out = capsys.readouterr()
    assert "lockstep.enabled = false" in out.out and "the pipeline deadline" not in out.err
    assert companion_cli.main(["check", "--mission", str(default)]) == 0     # a deployment copying default.toml
    assert "the pipeline deadline (a hover, then Hold, when the pipeline hangs) is off" in capsys.readouterr().err


def test_python_dash_m_experiments_is_sim_bridge():
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "experiments", "check", "--help"], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.startswith("usage: sim-bridge check"), r.stdout + r.stderr


def test_fly_says_what_a_flight_the_referee_did_not_end_did():
    """A companion ending its mission first (max_duration_s) left fly saying only 'none (no trial ended)'."""
    import socket

    from experiments.fly import _no_summary
    from experiments.processes import free_port
    from experiments.recorder import FlightRecorder

    r = FlightRecorder("f450", f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}")
    try:
        for gate in range(3):
            r._on_referee({"kind": "gate_passed", "gate": gate, "stamp_ns": gate})
        assert _no_summary(r) == "none for f450 (the referee did not end its trial): 3 gates passed"
        r._on_companion({"kind": "mission_end", "text": "mission end (max_duration_s 20 reached): land"})
        assert _no_summary(r).endswith("3 gates passed; the companion ended the mission: mission end "
                                       "(max_duration_s 20 reached): land")
    finally:
        r.close()


def test_fly_prints_the_summary_on_the_referee_s_clock_without_float_artefacts():
    """The referee's clock is a sum of physics steps: fly printed 'stamp_s': 53.800000000000004."""
    import json

    from experiments.fly import _summary_json

    line = _summary_json("f450", {"stamp_s": 0.004 * 13450, "stamp_ns": 53800000000, "kind": "summary",
                                  "time_s": 8.248000000000001, "mean_speed_mps": 0.6373652227383074})
    assert json.loads(line) == {"vehicle": "f450", "stamp_s": 53.8, "stamp_ns": 53800000000, "kind": "summary",
                                "time_s": 8.248, "mean_speed_mps": 0.6373652227383074}, line
    assert '"stamp_s": 53.8,' in line and '"time_s": 8.248,' in line, line
