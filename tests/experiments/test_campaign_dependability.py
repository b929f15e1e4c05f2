"""The campaign with the dependability framework on: per-frame risk kept by in-process trials, and the risk
estimator's section of results.md (AUROC, false alarms, interventions) from those files."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.dependability import DependabilityConfig, framework_files
from experiments import campaign as cp
from experiments.campaign import report
from experiments.campaign.trial import RISK_COLUMNS, keep_risk, risk_path


def row(model, trial, reason, sim_time_s, time_s, interventions="", peak_risk="", gates=1):
    return {"model": model, "level": "1", "seed": "0", "trial": str(trial), "gates_passed": str(gates),
            "laps": "0", "time_s": str(time_s), "mean_speed_mps": "1.5", "lap_time_s": "", "reason": reason,
            "detail": "", "sim_time_s": str(sim_time_s), "frames": "5", "holds": "", "slows": "",
            "interventions": str(interventions), "peak_risk": str(peak_risk), "wall_s": "1", "threads": "1",
            "mode": "inprocess", "weights": "x"}


def frames(t, p_critical, total, intervening):
    return np.column_stack([t, p_critical, total, intervening]).astype(np.float32)


@pytest.fixture
def folder(tmp_path):
    """M0: P(critical) separates the critical frames perfectly, the total risk inverts them; M1: ties only;
    the expert has no risk file."""
    out = tmp_path / "out"
    rows = [row("M0", 0, "crash", 10.0, 8.0, 1, 0.9),          # critical: t = 9.0, 9.5, 10.0 (10 - t <= 1)
            row("M0", 1, "time_limit", 62.0, 60.0, 2, 0.4),
            row("M0", 2, "safe_stop", 32.0, 30.0, 1, 0.7),
            row("M1", 0, "miss", 5.0, 4.0, 0, 0.2),             # critical: t = 4.0, 4.5, 5.0
            row("expert", 0, "max_gates", 40.0, 38.0)]
    keep_risk(out, "M0", 1, 0, 0, frames([8.0, 8.5, 9.0, 9.5, 10.0], [0.1, 0.2, 0.9, 0.8, 0.95],
                                         [0.5, 0.5, 0.1, 0.1, 0.1], [1, 0, 0, 0, 1]))
    keep_risk(out, "M0", 1, 0, 1, frames([1.0, 2.0, 3.0, 4.0], [0.3, 0.1, 0.2, 0.3], [0.6, 0.5, 0.5, 0.7],
                                         [0, 1, 1, 0]))
    keep_risk(out, "M0", 1, 0, 2, frames([1.0, 2.0, 3.0], [0.2, 0.1, 0.1], [0.5, 0.9, 0.6], [0, 0, 0]))
    keep_risk(out, "M1", 1, 0, 0, frames([3.0, 3.5, 4.0, 4.5, 5.0], [0.5] * 5, [0.3] * 5, [0] * 5))
    return rows, out


def test_risk_summary_scores_are_known(folder):
    rows, out = folder
    s = report.risk_summary(rows, out)
    assert sorted(s) == ["M0", "M1"], "only trials with a risk file count"
    m0 = s["M0"]
    assert m0["trials"] == 3 and m0["frames"] == 12 and m0["critical_frames"] == 3
    assert m0["auroc_p_critical"] == pytest.approx(1.0)       # perfectly separating
    assert m0["auroc_total"] == pytest.approx(0.0)            # inverted
    assert m0["false_alarm_rate"] == pytest.approx(3 / 9)     # the intervening critical frame is no false alarm
    assert m0["interventions_per_min"] == pytest.approx((2 + 1) / 1.5)     # 60 s + 30 s without crash or miss
    assert (m0["safe_stops"], m0["crashes"], m0["misses"]) == (1, 1, 0)
    m1 = s["M1"]
    assert m1["frames"] == 5 and m1["critical_frames"] == 3
    assert m1["auroc_p_critical"] == pytest.approx(0.5) and m1["auroc_total"] == pytest.approx(0.5)   # ties: half
    assert m1["false_alarm_rate"] == 0.0 and math.isnan(m1["interventions_per_min"])
    assert (m1["safe_stops"], m1["crashes"], m1["misses"]) == (0, 0, 1)


def test_results_md_has_the_risk_section_and_framework_columns(folder):
    rows, out = folder
    cfg = cp.load_campaign()
    md = report.results_markdown(rows, {}, cfg, out=out)
    assert "## Risk estimator (dependability framework on)" in md
    assert "| M0 | 3 | 12 | 3 | 1.000 | 0.000 | 0.333 | 2.00 | 1 | 1 | 0 |" in md
    assert "| M1 | 1 | 5 | 3 | 0.500 | 0.500 | 0.000 | - | 0 | 0 | 1 |" in md
    assert "| expert | 1 |" not in md.split("## Risk estimator")[1]
    table = md.split("How trials ended")[0]
    assert "| trials | interventions | peak risk |" in table
    assert "| 1.50 | - | 3 | 4 | 0.900 |" in table                # M0: 1 + 2 + 1 interventions, max peak
    assert "| 1.50 | - | 1 | - | - |" in table                    # the expert flies without the framework

    written = report.write_results(rows, out, cfg)                 # results.md of a folder has the section
    assert "| M0 | 3 | 12 | 3 | 1.000 | 0.000 |" in (out / "results.md").read_text()
    assert out / "results.md" in written


def test_without_the_framework_results_md_is_unchanged(folder, tmp_path):
    rows, _ = folder
    off = [dict(r, interventions="", peak_risk="") for r in rows]
    md = report.results_markdown(off, {}, None, out=tmp_path / "empty")
    assert "Risk estimator" not in md and "interventions" not in md
    assert "| model | ECE | gates L1 | mean speed m/s | lap time s | trials |" in md
    assert md == report.results_markdown(off, {}, None)
    assert "Risk estimator" not in report.results_markdown(rows, {}, None)   # no folder: no section


def test_keep_risk_is_atomic_float32(tmp_path):
    p = keep_risk(tmp_path, "M2", 2, 3, 1, [[1.0, 0.5, 0.25, 1.0]])
    assert p == risk_path(tmp_path, "M2", 2, 3, 1) == tmp_path / "risk" / "M2_L2_s3_t1.npy"
    a = np.load(p)
    assert a.dtype == np.float32 and a.shape == (1, len(RISK_COLUMNS))
    assert [q.name for q in p.parent.iterdir()] == [p.name], "no temporary file left"


def test_inprocess_trial_with_the_framework_keeps_one_risk_row_per_commanded_frame(tmp_path):
    fw = DependabilityConfig(enabled=True)
    missing = [str(f) for f in framework_files(fw, "M0") if not f.is_file()]
    if missing:
        pytest.skip(f"the fitted dependability framework for M0 is not there (being refitted?): {missing}")
    cfg = cp.load_campaign()
    cfg = dataclasses.replace(cfg, out=str(tmp_path / "out"), dependability=fw,
                              flight=dataclasses.replace(cfg.flight, time_limit_s=cfg.flight.offboard_after_s + 2.5))
    r = cp.run_trial(cfg, "M0", 1, 0, 0)
    assert r["interventions"] != "" and r["peak_risk"] != ""
    a = np.load(risk_path(cfg.out, "M0", 1, 0, 0))
    assert a.dtype == np.float32 and a.shape == (int(r["frames"]), len(RISK_COLUMNS)) and len(a) > 10
    traj = np.load(tmp_path / "out" / "trajectories" / "M0_L1_s0_t0.npy")
    commanded = traj[np.isfinite(traj[:, 5])]                       # the frames a setpoint was sent on
    assert len(commanded) in (len(a), len(a) - 1)      # the frame on which the pilot ends the flight is not flown
    assert np.all(np.diff(a[:, 0]) > 0) and 0 < a[0, 0] and a[-1, 0] <= float(r["sim_time_s"]) + 1e-3
    assert np.all((a[:, 1:3] >= 0) & (a[:, 1:3] <= 1)) and set(np.unique(a[:, 3])) <= {0.0, 1.0}
    assert float(r["peak_risk"]) == pytest.approx(float(a[:, 2].max()), abs=1e-4)

    e = cp.run_trial(cfg, "expert", 1, 0, 0)                        # no framework for the expert: no file
    assert e["interventions"] == "" and not risk_path(cfg.out, "expert", 1, 0, 0).exists()


def test_every_image_fault_kind_is_in_the_fitting_flights_or_said_why_not():
    """The fitting flights draw their fault by index into COLLECT_FAULTS, so a kind added to the camera faults
    must not join them by itself (every seeded trial's draw would change under the shipped fitted files)."""
    from experiments.dependability import COLLECT_FAULTS, NOT_COLLECTED, CollectConfig, trial_faults
    from sim_bridge.faults import IMAGE_FAULTS

    assert set(COLLECT_FAULTS) | set(NOT_COLLECTED) == set(IMAGE_FAULTS)
    assert not set(COLLECT_FAULTS) & set(NOT_COLLECTED)
    drawn = [f.kind for s in range(100, 140) for f in trial_faults(s, 1, 0, CollectConfig())]
    assert set(drawn) == set(COLLECT_FAULTS)
