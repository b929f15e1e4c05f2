"""The campaign: config, parallel trials, resume, results folder, and the SITL mission of a trial."""
from __future__ import annotations

import argparse
import csv
import math
import os

import cv2
import numpy as np
import pytest
from conftest import write_mission

from companion.missionfile import MissionError
from experiments import campaign as cp
from experiments.inprocess import perturbation, start_pose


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
    assert cfg.threads == 1


def test_tiny_campaign_writes_all_files_then_resumes(tmp_path, capsys):
    cfg_path = tiny(tmp_path)
    out = tmp_path / "out"
    assert cp.main(["--config", cfg_path, "--workers", "2", "--no-progress"]) == 0
    rows = rows_of(out / "trials.csv")
    assert sorted(r["model"] for r in rows) == ["M4", "expert"]
    expert = next(r for r in rows if r["model"] == "expert")
    assert int(expert["gates_passed"]) == 3 and expert["reason"] == "max_gates"
    assert all(r["threads"] == "1" for r in rows), "each trial ran on the configured torch threads"
    assert float(expert["mean_speed_mps"]) > 1.0
    md = (out / "results.md").read_text()
    assert "| model | ECE | gates L1 |" in md and "| expert | - | 3.00 ± 0.00 (1) |" in md
    img = cv2.imread(str(out / "gates.png"))
    assert img is not None and img.shape[2] == 3 and img.std() > 5
    traj = np.load(out / "trajectories" / "M4_L1_s0_t0.npy")              # kept for the top view
    assert traj.ndim == 2 and traj.shape[1] == 9 and (out / "topview_L1.png").stat().st_size > 1000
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
    md = (out / "results.md").read_text()
    assert "(2) |" in md and "All 3 trials of this folder's trials.csv (M4, expert; levels 1; track seeds: 1)" in md

    # resuming with settings that change results is refused before flying
    other = tiny(tmp_path)
    text = open(other).read().replace("[limits]", "[perturbation]\nimage_noise_std = 9.0\n[limits]")
    open(other, "w").write(text)
    assert cp.main(["--config", other, "--no-progress"]) == 2
    assert "other settings (perturbation)" in capsys.readouterr().err
    assert cp.main(["--config", tiny(tmp_path, threads=2), "--no-progress"]) == 2
    assert "other settings (threads)" in capsys.readouterr().err


def test_a_damaged_trials_csv_is_refused_naming_the_line_and_a_cut_off_last_row_dropped(tmp_path):
    from experiments.campaign.runner import read_trials
    from experiments.campaign.trial import CSV_FIELDS

    good = {f: "" for f in CSV_FIELDS}
    good.update(model="M0", level="1", seed="900", trial="0", gates_passed="3", laps="0", time_s="12.5",
                mean_speed_mps="1.6", sim_time_s="13.0", frames="180", wall_s="4.2", threads="1", mode="inprocess",
                reason="miss")
    path = tmp_path / "trials.csv"

    def write(*rows, tail=""):
        lines = [",".join(CSV_FIELDS)] + [",".join({**good, **r}[f] for f in CSV_FIELDS) for r in rows]
        path.write_text("\n".join(lines) + "\n" + tail)
        return path

    assert len(read_trials(write({}, {"trial": "1"}, tail="M0,1,900,2,3,0,1"))) == 2        # cut off: dropped
    with pytest.raises(ValueError, match=r"trials.csv, line 3: time_s 'abc' is not a number"):
        read_trials(write({}, {"trial": "1", "time_s": "abc"}))
    with pytest.raises(ValueError, match=r"lines 2 and 3: trial \('M0', 1, 900, 0\) twice"):
        read_trials(write({}, {}))
    with pytest.raises(ValueError, match=r"line 3: a row cut short before the last one"):
        read_trials(write({}, tail="M0,1,900,2,3\n" + ",".join({**good, "trial": "1"}[f] for f in CSV_FIELDS)))


def test_a_campaign_on_ray_flies_the_pools_rows_and_resumes(tmp_path, monkeypatch, capsys):
    ray = pytest.importorskip("ray")
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    cfg_path = tiny(tmp_path, trials=2)
    local, on_ray = tmp_path / "local", tmp_path / "ray"
    assert cp.main(["--config", cfg_path, "--out", str(local), "--workers", "2", "--no-progress"]) == 0
    want = rows_of(local / "trials.csv")
    on_ray.mkdir()                                  # a campaign cut off after its first row: the rest is flown
    with open(local / "trials.csv") as f:
        (on_ray / "trials.csv").write_text("".join(f.readlines()[:2]))
    capsys.readouterr()
    assert cp.main(["--config", cfg_path, "--out", str(on_ray), "--workers", "2", "--engine", "ray",
                    "--no-progress"]) == 0
    assert "3 trials flown, 1 already done, 2 workers on Ray" in capsys.readouterr().out
    assert not ray.is_initialized(), "the Ray started for the campaign is shut down"
    got = rows_of(on_ray / "trials.csv")

    def same(rows):                                 # all but the wall-clock column, in key order
        return sorted(tuple(v for k, v in r.items() if k != "wall_s") for r in rows)

    assert len(got) == 4 and same(got) == same(want)
    flown = os.listdir(on_ray / "trajectories")                      # written by this process, as the rows
    assert len(flown) == 3 and all(np.array_equal(np.load(local / "trajectories" / name),
                                                  np.load(on_ray / "trajectories" / name), equal_nan=True)
                                   for name in flown)


def test_the_engine_is_a_setting_of_where_trials_run_not_of_their_results(tmp_path):
    parser = argparse.ArgumentParser()
    cp.add_arguments(parser)
    local = cp.load_campaign(tiny(tmp_path))
    ray = cp.load_campaign(tiny(tmp_path, engine="ray", address="head:6379"))
    assert (ray.engine, ray.address) == ("ray", "head:6379") and local.engine == "local"
    assert ray.fingerprint() == local.fingerprint(), "a folder may be resumed on the other engine"
    cfg = cp.config_from_args(parser.parse_args(["--config", tiny(tmp_path, engine="ray", address="head:6379"),
                                                 "--engine", "local"]))
    assert (cfg.engine, cfg.address) == ("local", ""), "the file's address goes with the file's engine"
    cfg = cp.config_from_args(parser.parse_args(["--config", tiny(tmp_path), "--engine", "ray"]))
    assert (cfg.engine, cfg.address) == ("ray", "")
    with pytest.raises(ValueError, match="--address: 'head:6379' is a Ray cluster's address; it needs engine 'ray'"):
        cp.config_from_args(parser.parse_args(["--config", tiny(tmp_path), "--address", "head:6379"]))
    with pytest.raises(MissionError, match=r"\[campaign.engine\] must be one of local, ray; got 'spark'"):
        cp.load_campaign(tiny(tmp_path, engine="spark"))
    with pytest.raises(MissionError, match=r"\[campaign.address\] 'head:6379' is a Ray cluster's address"):
        cp.load_campaign(tiny(tmp_path, address="head:6379"))
    with pytest.raises(MissionError, match=r"\[campaign.address\] 'head' is not HOST:PORT"):
        cp.load_campaign(tiny(tmp_path, engine="ray", address="head"))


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
                "wall_s": "1", "threads": "1", "mode": "inprocess", "weights": "x"}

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
    (tmp_path / "notes.txt").write_text("not a table\n")
    with pytest.raises(ValueError, match="has no validation rows"):       # was an empty ECE column, silently
        cp.find_ece(cfg, str(tmp_path / "notes.txt"))


def test_gates_and_top_view_figures_have_their_axes():
    from matplotlib.collections import PathCollection

    def row(model, level, seed, trial, gates):
        return {"model": model, "level": str(level), "seed": str(seed), "trial": str(trial),
                "gates_passed": str(gates), "time_s": "10", "mean_speed_mps": "2", "lap_time_s": "", "reason": "miss"}

    rows = [row(m, lv, s, t, 3 * s + t + lv) for m in ("M4", "M0") for lv in (1, 2) for s in range(3) for t in range(2)]
    ax, = cp.report.gates_figure(rows, max_gates=32).get_axes()
    bars = [b for c in ax.containers if hasattr(c, "patches") for b in c.patches]
    assert len(bars) == 2 * 2 and [t.get_text() for t in ax.get_xticklabels()] == ["M0", "M4"]
    assert all(c.errorbar is not None for c in ax.containers if hasattr(c, "patches"))
    assert np.isclose(bars[0].get_height(), np.mean([3 * s + t + 1 for s in range(3) for t in range(2)]))
    dots = [c for c in ax.collections if isinstance(c, PathCollection)]
    assert len(dots) == 2 * 2 and all(len(d.get_offsets()) == 3 for d in dots)      # one per track
    assert sorted(dots[0].get_offsets()[:, 1]) == [1.5, 4.5, 7.5]
    assert ax.get_ylabel() == "gates passed" and any("trial limit" in ln.get_label() for ln in ax.get_lines())

    track = cp.trial_track(1, 0)
    t = np.linspace(0, 2 * np.pi, 50)
    path = np.column_stack([t, 8 * np.cos(t), 8 * np.sin(t), -2 + 0 * t, t, *(0 * t,) * 4])
    fig = cp.report.topview_figure(track, {"M0": path, "M4": path[:20]}, {"M0": "8 gates; end: miss"}, "top")
    axes = [a for a in fig.get_axes() if a.get_visible() and a.lines]
    assert len(axes) == 2 and axes[0].get_title() == "M0\n8 gates; end: miss"
    for a, n in zip(axes, (50, 20)):
        gates = [ln for ln in a.get_lines() if ln.get_label() == "gates"]
        assert len(gates) == 1 and np.isfinite(gates[0].get_xdata()).sum() == 2 * len(track.gates)
        flown = [ln for ln in a.get_lines() if ln.get_label() == "flown path"]
        assert len(flown) == 1 and np.allclose(flown[0].get_xdata(), path[:n, 2])          # east across
        assert a.get_xlabel() == "east (m)" and a.get_ylabel() == "north (m)"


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
    for threads in (0, 65):
        with pytest.raises(MissionError, match=r"\[campaign.threads\]"):
            cp.load_campaign(bad({"campaign": {"threads": threads}}))
    with pytest.raises(MissionError, match=r"\[gating.action\]"):
        cp.load_campaign(bad({"gating": {"action": "panic"}}))
    with pytest.raises(MissionError, match=r"\[faults.moved.gate\[1\]\] gate move: gate 40"):   # its entry named
        cp.load_campaign(bad({"faults": {"moved": {"gate": [{"gate": 1, "start_s": 2.0}, {"gate": 40, "start_s": 2.0}]}}}))
    with pytest.raises(MissionError, match="file not found"):
        cp.load_campaign(tmp_path / "none.toml")
    parser = argparse.ArgumentParser()
    cp.add_arguments(parser)
    with pytest.raises(ValueError, match="--models: unknown pilot 'M7'"):
        cp.config_from_args(parser.parse_args(["--models", "M7"]))
    with pytest.raises(ValueError, match="--levels"):
        cp.config_from_args(parser.parse_args(["--levels", "1", "1"]))
    for argv, match in ((["--seeds", "3000000000"], r"--seeds: distinct integers in \[0, 2147483647\]"),
                        (["--trials", "100000000"], r"--trials must be in \[1, 1000\]"),
                        (["--workers", "100000"], r"--workers must be in \[0, 256\]"),
                        (["--out", ""], "--out must name a results folder")):
        with pytest.raises(ValueError, match=match):
            cp.config_from_args(parser.parse_args(argv))
    with pytest.raises(MissionError, match=r"\[campaign.out\] must name a results folder"):
        cp.load_campaign(bad({"campaign": {"out": " "}}))
    with pytest.raises(MissionError, match=r"\[flight.takeoff_altitude_m\] the take-off altitude 90.00 m must lie"):
        cp.load_campaign(bad({"flight": {"takeoff_altitude_m": 90.0}}))
    narrow = {"campaign": {"levels": [0]}, "limits": {"altitude_m": [2.5, 10.0]}}     # the circle's gates: 2 m
    with pytest.raises(MissionError, match=r"2.00 m \(level 0 seed 0's first gate height\) must lie"):
        cp.load_campaign(bad(narrow))
    high = cp.load_campaign(bad({**narrow, "flight": {"takeoff_altitude_m": 4.0}}))   # [link]'s 2.5 m is not it
    assert high.flight.takeoff_altitude_m == 4.0
    late = {"faults": {"late": {"camera": [{"kind": "blackout", "start_s": 500.0, "duration_s": 1.0}]}}}
    with pytest.raises(MissionError, match=r"\[faults.late.camera\[0\]\] starts at or after .* never fire"):
        cp.load_campaign(bad(late))


def test_missing_weights_fail_before_flying(tmp_path, capsys):
    empty = tmp_path / "weights"
    empty.mkdir()
    cfg = tiny(tmp_path, models=["M0"], weights=str(empty))
    assert cp.main(["--config", cfg, "--no-progress"]) == 2
    assert "weights file missing" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()                      # refused before any results folder was made


def test_a_results_folder_that_cannot_be_made_fails_before_flying_with_its_name(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    out = tmp_path / "file" / "out"
    assert cp.main(["--config", tiny(tmp_path), "--out", str(out), "--no-progress"]) == 2
    assert f"results folder {out}: {tmp_path / 'file'} is not a writable folder" in capsys.readouterr().err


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
    assert doc["model"]["threads"] == cfg.threads
    comp = load_config(write_mission(tmp_path / "trial.toml", doc))
    assert comp.model.name == "M4" and comp.lockstep.enabled and comp.gating == cfg.thresholds
    assert comp.limits.command == cfg.limits and comp.link.takeoff_altitude_m == track.gates[0].height_m
    assert comp.model.threads == cfg.threads and comp.limits.max_duration_s == cfg.flight.time_limit_s


def test_a_campaigns_failsafe_and_camera_timeouts_reach_both_modes_and_per_trial_fields_are_refused(tmp_path):
    """[failsafe] and [camera_feed]'s stale/hold times are the companion's own: the in-process pilot flies by
    them and the SITL trial's companion is given them; what the campaign sets per trial is refused, named."""
    from companion.config import load_config

    doc = {"campaign": {"models": ["M0"], "seeds": [900]},
           "failsafe": {"camera_lost": "land", "uncertain": "hold", "mission_end": "hold"},
           "camera_feed": {"stale_after_s": 0.25, "hold_after_s": 1.25}}
    cfg = cp.load_campaign(write_mission(tmp_path / "c.toml", doc))
    rules = cp.trial_pilot(cfg, "expert", 1, 900, 0).rules
    assert (rules.camera_lost_action, rules.uncertain_action, rules.mission_end_action) == ("land", "hold", "hold")
    assert (rules.camera_stale_s, rules.camera_lost_s) == (0.25, 1.25)
    comp = load_config(write_mission(tmp_path / "trial.toml", cp.trial_mission(cfg, "M0", 1, 900, 0)))
    assert comp.failsafe == cfg.failsafe and comp.pilot_rules().camera_lost_action == "land"
    assert (comp.camera_feed.stale_after_s, comp.camera_feed.hold_after_s) == (0.25, 1.25)

    for table, fields, why in (("link", {"takeoff_altitude_m": 3.0}, r"\[flight\] takeoff_altitude_m"),
                               ("lockstep", {"enabled": False}, "always fly in lockstep"),
                               ("logging", {"rrd": ""}, "results folder"),
                               ("model", {"name": "M4"}, r"\[campaign\] models"),
                               ("model", {"seed": 3}, "track seed"),
                               ("camera_feed", {"connect": ["tcp/127.0.0.1:1"]}, "endpoints"),
                               ("failsafe", {"pipeline_hold_s": 0.9}, "only off lockstep")):
        name = table if table in ("link", "lockstep", "logging") else f"{table}.{next(iter(fields))}"
        with pytest.raises(MissionError, match=rf"\[{name}\] is not read from a campaign file: .*{why}"):
            cp.load_campaign(write_mission(tmp_path / "bad.toml", {**doc, table: fields}))


def test_one_campaign_per_folder(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / ".lock").write_text(str(os.getpid()))           # a live owner
    assert cp.main(["--config", tiny(tmp_path), "--no-progress"]) == 2
    assert "another campaign" in capsys.readouterr().err
    (out / ".lock").write_text("999999999")                              # a dead owner: taken over
    with cp.FolderLock(out):
        assert (out / ".lock").read_text() == str(os.getpid())
    assert not (out / ".lock").exists()


def test_mission_table_writers_round_trip_through_the_readers(tmp_path):
    """A program writes a mission (a SITL trial's) with the tables the readers read back into the same values."""
    from companion.config import FailsafeConfig, MissionLimits, failsafe_table, gating_table, limits_table, load_config
    from companion.gating import Limits, Thresholds
    from companion.missionfile import Section, load_toml
    from sim_bridge.camera import CameraConfig, Randomization, camera_from_mission, camera_table

    gating = Thresholds((0.9, 1.1, 0.7, 0.3), 2.5, "hold", 0.25, 3.0, "epistemic")
    limits = MissionLimits(7, 45.5, Limits((-0.5, -1.0, -2.0, -0.4), (4.0, 1.5, 2.5, 0.6), (1.0, 8.0)))
    failsafe = FailsafeConfig("land", "return", 1.5, "hold")
    for g, lim, f in ((gating, limits, failsafe), (Thresholds(), MissionLimits(), FailsafeConfig())):
        doc = {"gating": gating_table(g), "limits": limits_table(lim), "failsafe": failsafe_table(f)}
        comp = load_config(write_mission(tmp_path / "tables.toml", doc))
        assert (comp.gating, comp.limits, comp.failsafe) == (g, lim, f)

    noisy = Randomization(ground_colors=False, sky_colors=True, lighting=False, gate_jitter=True, blur=False,
                          noise=True, per_frame=False, brightness=(0.8, 1.2), gate_jitter_std=12.0,
                          blur_sigma_max=0.5, noise_std=4.0)
    for cam in (CameraConfig(), CameraConfig(96, 72, 75.0, 30.0, noisy), CameraConfig(randomization=Randomization())):
        path = write_mission(tmp_path / "camera.toml", {"camera": camera_table(cam)})
        assert camera_from_mission(Section(path, "camera", load_toml(path)["camera"])) == cam


def test_a_fault_campaign_flies_each_case_and_tabulates_survival_and_detection(tmp_path, capsys):
    """[faults.NAME] cases (in-process, the expert, which sees ground truth, so only what reaches the companion
    matters): dropped frames are noticed by the camera-stale rule 0.5 s in, a lost uplink by PX4's offboard
    failsafe after COM_OF_LOSS_T; each case in its own folder, the per-fault table at the top."""
    doc = {"name": "faults",
           "campaign": {"models": ["expert"], "levels": [1], "seeds": [0], "trials": 1, "weights": "untrained",
                        "out": str(tmp_path / "out")},
           "limits": {"max_gates": 3, "max_duration_s": 30.0},
           "faults": {"none": {}, "dropped": {"camera": [{"kind": "dropped", "start_s": 8.0, "duration_s": 1.0}]},
                      "uplink": {"link": [{"kind": "loss", "direction": "up", "start_s": 8.0, "duration_s": 2.0}]}}}
    path = write_mission(tmp_path / "faults.toml", doc)
    assert cp.main(["--config", str(path), "--workers", "1", "--no-progress"]) == 0
    out = tmp_path / "out"
    rows = {name: rows_of(out / name / "trials.csv")[0] for name in ("none", "dropped", "uplink")}
    assert rows["none"]["fault"] == "none" and rows["none"]["detected_by"] == "" and rows["none"]["gates_passed"] == "3"
    assert rows["dropped"]["detected_by"] == "camera stale"
    assert 0.45 <= float(rows["dropped"]["detect_s"]) <= 0.6, rows["dropped"]
    assert rows["uplink"]["detected_by"] == "failsafe" and 0.9 <= float(rows["uplink"]["detect_s"]) <= 1.2
    md = (out / "results.md").read_text()
    assert "| fault | trials | survived | detected | first noticed by |" in md
    assert "| dropped | 1 | 1/1 | 1/1 | camera stale (1) |" in md and "| uplink | 1 |" in md
    assert (out / "dropped" / "results.md").is_file() and (out / "uplink" / "campaign.json").is_file()
    capsys.readouterr()
    assert cp.main(["--config", str(path), "--workers", "1", "--no-progress"]) == 0      # resumes: nothing left
    said = capsys.readouterr().out
    assert "0 trials flown, 3 already done" in said
    assert said.rstrip().endswith("results.md, none/results.md, dropped/results.md, uplink/results.md"), said
    with pytest.raises(MissionError, match=r"faults.none.*baseline"):
        cp.load_campaign(write_mission(tmp_path / "bad.toml", {"faults": {"none": {"wind": [{"north_mps": 3.0}]}}}))


def test_the_shipped_fault_campaign_names_every_fault_kind():
    from pathlib import Path

    from sim_bridge.faults import CAMERA_FAULTS

    cfg = cp.load_campaign(Path(__file__).resolve().parents[2] / "missions" / "faults.toml")
    plans = dict(cfg.faults)
    assert next(iter(plans)) == "none" and not plans["none"] and cfg.dependability.enabled
    kinds = {f.kind for p in plans.values() for f in p.camera} | {f"link_{f.kind}" for p in plans.values()
                                                                     for f in p.link}
    assert kinds == set(CAMERA_FAULTS) | {"link_loss", "link_latency"}
    assert any(p.wind for p in plans.values()) and any(p.gates for p in plans.values())
