"""The campaign: config, parallel trials, resume, results folder, and the SITL mission of a trial."""
from __future__ import annotations

import csv
import math
import os

import cv2
import numpy as np
import pytest

from companion.missionfile import MissionError
from sim_bridge import campaign as cp
from sim_bridge.inprocess import perturbation, start_pose
from tests.conftest import write_mission


def tiny(tmp_path, **campaign) -> str:
    doc = {"name": "tiny",
           "campaign": {"models": ["expert", "M4"], "levels": [1], "seeds": [0], "trials": 1,
                        "weights": "untrained", "out": str(tmp_path / "out"), **campaign},
           "limits": {"max_gates": 3, "max_duration_s": 30.0},
           "failsafe": {"uncertain": "land", "uncertain_for_s": 2.0}}
    return str(write_mission(tmp_path / "tiny.toml", doc))


def rows_of(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_default_config_is_the_papers_protocol():
    cfg = cp.load_campaign()
    assert cfg.models == ("M0", "M1", "M2", "M3", "M4") and cfg.levels == (1, 2)
    assert cfg.seeds == (0, 1, 2, 3, 4, 5) and cfg.trials == 3 and cfg.flight.max_gates == 32
    assert len(cp.trial_keys(cfg)) == 5 * 2 * 6 * 3
    assert cfg.mode == "inprocess" and cfg.flight.physics_hz == 250.0 and cfg.flight.camera.rate_hz == 15.0


def test_tiny_campaign_writes_all_files_then_resumes(tmp_path, capsys):
    cfg_path = tiny(tmp_path)
    out = tmp_path / "out"
    assert cp.main(["--config", cfg_path, "--workers", "2", "--no-progress"]) == 0
    rows = rows_of(out / "trials.csv")
    assert sorted(r["model"] for r in rows) == ["M4", "expert"]
    expert = next(r for r in rows if r["model"] == "expert")
    assert int(expert["gates_passed"]) == 3 and expert["reason"] == "max_gates"
    assert float(expert["mean_speed_mps"]) > 1.0
    md = (out / "results.md").read_text()
    assert "| model | ECE | gates L1 |" in md and "| expert | - | 3.00 ± 0.00 (1) |" in md
    img = cv2.imread(str(out / "gates.png"))
    assert img is not None and img.shape[2] == 3 and img.std() > 5
    assert (out / "campaign.json").is_file()

    # an interrupted write leaves a cut-off row: it is dropped, done trials are skipped, new ones flown
    with open(out / "trials.csv", "a") as f:
        f.write("M4,1,0,1,0,0,1.0")
    capsys.readouterr()
    assert cp.main(["--config", cfg_path, "--trials", "2", "--models", "expert", "--workers", "1",
                    "--no-progress"]) == 0
    assert "1 trials flown, 1 already done" in capsys.readouterr().out
    rows = rows_of(out / "trials.csv")
    keys = sorted((r["model"], r["trial"]) for r in rows)
    assert keys == [("M4", "0"), ("expert", "0"), ("expert", "1")]
    assert "(2) |" in (out / "results.md").read_text()

    # resuming with settings that change results is refused before flying
    other = tiny(tmp_path)
    text = open(other).read().replace("[limits]", "[perturbation]\nimage_noise_std = 9.0\n[limits]")
    open(other, "w").write(text)
    assert cp.main(["--config", other, "--no-progress"]) == 2
    assert "other settings (perturbation)" in capsys.readouterr().err


def test_a_folder_is_not_resumed_with_other_weights(tmp_path, capsys):
    import json
    import shutil

    from models.weights import DEFAULT_DIR
    weights = tmp_path / "weights"
    shutil.copytree(DEFAULT_DIR, weights)
    cfg_path = tiny(tmp_path, models=["expert"], weights=str(weights))
    assert cp.main(["--config", cfg_path, "--no-progress"]) == 0
    card = json.loads((weights / "ensemble.json").read_text())      # retrained weights: another sha256
    (weights / "ensemble.json").write_text(json.dumps({**card, "sha256": "0" * 64}))
    capsys.readouterr()
    assert cp.main(["--config", cfg_path, "--trials", "2", "--no-progress"]) == 2
    assert "other settings (weights_sha256)" in capsys.readouterr().err


def test_results_table_statistics_and_ece(tmp_path):
    def row(model, level, gates, speed, lap=""):
        return {"model": model, "level": str(level), "seed": "0", "trial": "0", "gates_passed": str(gates),
                "laps": str(gates // 8), "time_s": "10.0", "mean_speed_mps": str(speed), "lap_time_s": lap,
                "reason": "miss", "detail": "", "sim_time_s": "16", "frames": "1", "holds": "", "slows": "",
                "wall_s": "1", "mode": "inprocess", "weights": "x"}

    rows = [row("M1", 1, 4, 2.0), row("M1", 1, 10, 3.0, "20.0"), row("M0", 2, 8, 1.0, "30.0")]
    ece = tmp_path / "ece.csv"
    ece.write_text("model,set,ece\nM0,val,0.00700\nM0,one,0.5\nM1,val,0.00129\n")
    cfg = cp.load_campaign()
    md = cp.results_markdown(rows, cp.find_ece(cfg, str(ece)), cfg)
    assert "| M0 | 0.00700 | - | 8.00 ± 0.00 (1) | 1.00 | 30.0 (1) | 1 |" in md
    assert "| M1 | 0.00129 | 7.00 ± 3.00 (2) | - | 2.50 | 20.0 (1) | 2 |" in md
    assert md.index("| M0 |") < md.index("| M1 |")
    with pytest.raises(ValueError, match="not found"):
        cp.find_ece(cfg, str(tmp_path / "missing.csv"))


def test_config_errors_name_the_field(tmp_path):
    def bad(doc):
        return write_mission(tmp_path / "bad.toml", doc)

    with pytest.raises(MissionError, match=r"\[campaign.models\].*M9"):
        cp.load_campaign(bad({"campaign": {"models": ["M0", "M9"]}}))
    with pytest.raises(MissionError, match=r"\[campaign.levels\]"):
        cp.load_campaign(bad({"campaign": {"levels": [3]}}))
    with pytest.raises(MissionError, match=r"\[campaign.trails\]"):
        cp.load_campaign(bad({"campaign": {"trails": 3}}))
    with pytest.raises(MissionError, match=r"\[campain\] unknown table"):
        cp.load_campaign(bad({"campain": {"trials": 3}}))
    with pytest.raises(MissionError, match=r"\[campaign.weights\].*does not exist"):
        cp.load_campaign(bad({"campaign": {"weights": "nowhere"}}))
    with pytest.raises(MissionError, match=r"\[gating.action\]"):
        cp.load_campaign(bad({"gating": {"action": "panic"}}))
    with pytest.raises(MissionError, match="file not found"):
        cp.load_campaign(tmp_path / "none.toml")
    parser = cp.argparse.ArgumentParser()
    cp.add_arguments(parser)
    with pytest.raises(ValueError, match="--models: unknown pilot 'M7'"):
        cp.config_from_args(parser.parse_args(["--models", "M7"]))
    with pytest.raises(ValueError, match="--levels"):
        cp.config_from_args(parser.parse_args(["--levels", "1", "1"]))


def test_missing_weights_fail_before_flying(tmp_path, capsys):
    empty = tmp_path / "weights"
    empty.mkdir()
    cfg = tiny(tmp_path, models=["M0"], weights=str(empty))
    assert cp.main(["--config", cfg, "--no-progress"]) == 2
    assert "weights file missing" in capsys.readouterr().err
    assert not (tmp_path / "out" / "trials.csv").read_text().strip().count("\n")   # header only


def test_sitl_mode_is_refused_and_its_trial_mission_matches_inprocess(tmp_path, capsys):
    from companion.config import load_config
    from sim_bridge.mission import parse_bridge_mission

    cfg_path = tiny(tmp_path, mode="sitl")
    assert cp.main(["--config", cfg_path, "--no-progress"]) == 2
    assert "companion daemon" in capsys.readouterr().err

    cfg = cp.load_campaign(cfg_path)
    doc = cp.trial_mission(cfg, "M4", 1, 0, 2)
    mission = parse_bridge_mission(tmp_path / "trial.toml", doc)
    track = cp.trial_track(1, 0)
    pert = perturbation(0, 1, 2, cfg.start_position_m, cfg.start_yaw_deg, cfg.image_noise_std)
    (n, e, d), yaw = start_pose(track, pert)
    assert mission.track.gates == track.gates
    assert np.allclose(mission.track.start_ned, (n, e, d)) and math.isclose(mission.track.start_yaw_rad, yaw)
    assert mission.seed == pert.seed and mission.camera.randomization.noise_std == cfg.image_noise_std
    assert mission.clock.mode == "lockstep" and mission.referee.max_gates == 3
    comp = load_config(write_mission(tmp_path / "trial.toml", doc))
    assert comp.model.name == "M4" and comp.lockstep.enabled and comp.gating == cfg.thresholds
    assert comp.limits.command == cfg.limits and comp.link.takeoff_altitude_m == track.gates[0].height_m


def test_one_campaign_per_folder(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / ".lock").write_text(str(os.getpid()))           # a live owner
    assert cp.main(["--config", tiny(tmp_path), "--no-progress"]) == 2
    assert "another campaign" in capsys.readouterr().err
    (out / ".lock").write_text("999999999")                              # a dead owner: taken over
    with cp._FolderLock(out):
        assert (out / ".lock").read_text() == str(os.getpid())
    assert not (out / ".lock").exists()
