"""The campaign's two modes fly one trial alike: in-process, and SITL (real bridge and companion processes,
real Zenoh and MAVSDK, in lockstep).

One (model, level, seed, trial) is flown both ways. The pilot is M4 from the shipped weights when they exist,
otherwise the campaign's seeded "untrained" networks (written out for the companion by the campaign itself)
with wide gating and small command limits, so that the random pilot drifts slowly but visibly (1 m/s forward,
turning) until the referee's gate timeout ends the trial. What must agree:

- gates passed within 1, and the same end reason;
- the OFFBOARD switch on the same frame, and the end within two frames;
- trajectories: RMS position difference over the frames both flew, below ``TOLERANCE_M``.

Tolerance. Both modes step the physics once, publish or render frame 0, and arm and take off on it; both
render every frame and the pilot sees every one (the companion predicts on take-off frames too), so the
image-noise and model-sampling random streams stay in step and the OFFBOARD switch falls on the same frame.
Measured with the shipped M4 over three gates (about 14 m): 0.0055 m RMS, the same end time; with random
weights about 0.01 m. ``TOLERANCE_M`` = 0.05 m leaves room for float and message timing and still fails for any
real disagreement: a different take-off altitude, start pose, switch frame (0.07 m at 1 m/s), limits, gating
or random stream.
"""
from __future__ import annotations

import math
import re

import numpy as np
import pytest
from conftest import lockstep_timed_out, write_mission

from companion.config import DEFAULT_WEIGHTS
from experiments import campaign as cp
from experiments.inprocess import trajectory_difference
from models.catalog import missing_weights

MODEL, LEVEL, SEED, TRIAL = "M4", 1, 0, 0
SHIPPED = not missing_weights(MODEL, DEFAULT_WEIGHTS)
TOLERANCE_M = 0.05
FRAME_S = 1 / 15
END_TOLERANCE_S = 2 * FRAME_S


def campaign_file(tmp_path, **campaign) -> str:
    """A one-trial campaign: shipped M4 to 3 gates, or the random pilot, slow and loosely gated."""
    doc = {"name": "agree",
           "campaign": {"models": [MODEL], "levels": [LEVEL], "seeds": [SEED], "trials": 1,
                        "weights": "" if SHIPPED else "untrained", "out": str(tmp_path / "out"), **campaign}}
    if SHIPPED:
        doc["limits"] = {"max_gates": 3, "max_duration_s": 30.0}
    else:
        doc["limits"] = {"max_gates": 3, "max_duration_s": 10.0, "vx": [-1.0, 1.0], "vy": [-0.5, 0.5],
                         "vz": [-0.3, 0.3], "yaw_rate": [-0.3, 0.3]}
        doc["gating"] = {"std": [100.0, 100.0, 100.0, 100.0], "latent_dispersion": 1e6}
    return str(write_mission(tmp_path / "campaign.toml", doc))


def first_setpoint_time(traj: np.ndarray) -> float:
    return float(traj[np.isfinite(traj[:, 5]), 0][0])


@pytest.mark.timeout(240)
def test_inprocess_and_sitl_fly_the_same_trial_alike(tmp_path, one_torch_thread):
    cfg = cp.load_campaign(campaign_file(tmp_path))
    a, _ = cp.fly_trial_inprocess(cfg, MODEL, LEVEL, SEED, TRIAL)
    work = tmp_path / "sitl"
    b = cp.fly_trial_sitl(cfg, MODEL, LEVEL, SEED, TRIAL, work)

    # both processes ran the whole way and were stopped
    bridge_log, comp_log = (work / "bridge.log").read_text(), (work / "companion.log").read_text()
    assert "sim-bridge: stopped at sim time" in bridge_log, bridge_log[-2000:]
    assert "flight log:" in comp_log and "take-off done: offboard" in comp_log, comp_log[-2000:]
    assert not lockstep_timed_out(bridge_log), "every frame waited for its ack and setpoint"

    assert abs(a.gates_passed - b.gates_passed) <= 1, (a.gates_passed, b.gates_passed)
    assert a.reason == b.reason, (a.reason, a.detail, b.reason, b.detail)
    if not SHIPPED:
        assert a.reason == "miss" and a.sim_time_s > 10.0, "the random pilot flies until the gate timeout"
    assert abs(a.sim_time_s - b.sim_time_s) <= END_TOLERANCE_S, (a.sim_time_s, b.sim_time_s)
    assert abs(a.frames - b.frames) <= END_TOLERANCE_S / FRAME_S + 1, (a.frames, b.frames)

    # the same switch frame, after the same take-off
    t_off = first_setpoint_time(a.trajectory)
    assert math.isclose(t_off, first_setpoint_time(b.trajectory), abs_tol=1e-3)
    at_switch = [tr[np.argmin(np.abs(tr[:, 0] - t_off)), 3] for tr in (a.trajectory, b.trajectory)]
    assert abs(at_switch[0] - at_switch[1]) < 0.02, at_switch
    gate_height = cp.trial_track(LEVEL, SEED).gates[0].height_m
    assert abs(-at_switch[1] - gate_height) < 0.3, "took off to the first gate's height"

    # trajectories: the frames both flew cover nearly all of the flight; RMS within the stated tolerance
    common = np.intersect1d(np.round(a.trajectory[:, 0], 3), np.round(b.trajectory[:, 0], 3))
    assert len(common) >= len(a.trajectory) - 3, (len(common), len(a.trajectory), len(b.trajectory))
    offboard = [tr[tr[:, 0] >= t_off - 1e-6] for tr in (a.trajectory, b.trajectory)]
    takeoff = [tr[tr[:, 0] < t_off - 1e-6] for tr in (a.trajectory, b.trajectory)]
    rms = {"all": trajectory_difference(a.trajectory, b.trajectory),
           "takeoff": trajectory_difference(*takeoff), "offboard": trajectory_difference(*offboard)}
    moved = float(np.linalg.norm(offboard[0][-1, 1:3] - offboard[0][0, 1:3]))
    print(f"gates {a.gates_passed}/{b.gates_passed}, reason {a.reason}/{b.reason}, sim time "
          f"{a.sim_time_s:.3f}/{b.sim_time_s:.3f} s, frames {a.frames}/{b.frames}, offboard moved {moved:.2f} m, "
          "RMS m: " + ", ".join(f"{k} {v:.4f}" for k, v in rms.items()))
    assert moved > 2.0, f"the pilot must move for the comparison to mean something ({moved:.2f} m)"
    assert all(v < TOLERANCE_M for v in rms.values()), rms
    sp_a = offboard[0][: len(offboard[1]), 5:]
    sp_b = offboard[1][: len(offboard[0]), 5:]
    assert np.nanmax(np.abs(sp_a - sp_b)) < 0.1, "the same pilot commands alike (up to its random streams)"


@pytest.mark.timeout(240)
def test_sitl_campaign_from_the_command_line_writes_the_same_row(tmp_path, capsys, one_torch_thread):
    path = campaign_file(tmp_path, workers=1)
    assert cp.main(["--config", path, "--no-progress", "--mode", "sitl"]) == 0, capsys.readouterr().err
    rows = cp.read_trials(tmp_path / "out" / "trials.csv")
    assert len(rows) == 1 and rows[0]["mode"] == "sitl", rows
    work = cp.sitl_workdir(cp.load_campaign(path), MODEL, LEVEL, SEED, TRIAL)
    assert list(work.glob("*.rrd")) and (work / "trial.toml").is_file()
    a, _ = cp.fly_trial_inprocess(cp.load_campaign(path), MODEL, LEVEL, SEED, TRIAL)
    assert abs(int(rows[0]["gates_passed"]) - a.gates_passed) <= 1 and rows[0]["reason"] == a.reason, rows[0]
    # the folder now holds a SITL campaign: resuming it in-process would mix modes and is refused
    assert cp.main(["--config", path, "--no-progress", "--mode", "inprocess"]) == 2
    assert "other settings (mode)" in capsys.readouterr().err


def test_sitl_refuses_what_it_cannot_fly_before_flying(tmp_path, capsys):
    path = campaign_file(tmp_path, models=["expert", MODEL])
    assert cp.main(["--config", path, "--no-progress", "--mode", "sitl"]) == 2
    err = capsys.readouterr().err
    assert "'expert'" in err and "inprocess" in err, err
    assert not (tmp_path / "out" / "sitl").exists()
    text = open(path).read() + "[flight]\noffboard_after_s = 4.0\n"
    open(path, "w").write(text)
    cfg = cp.load_campaign(path)
    with pytest.raises(ValueError, match=re.escape("offboard_after_s must be the companion's 6 s")):
        cp.fly_trial_sitl(cfg, MODEL, LEVEL, SEED, TRIAL, tmp_path / "w")


@pytest.mark.timeout(240)
def test_world_and_camera_faults_fly_alike_in_process_and_in_sitl(tmp_path, one_torch_thread):
    """A fault case (a noise burst on the camera, dropped and delayed frames, a gust, a moved gate, MAVLink latency
    both ways) flown in both modes: the same fault events at the same sim times, and the same flight within the agreement
    tolerance (in SITL a latency held each setpoint from whichever tick the bridge read it at, and the companion
    counted a gap in the frames on wall time: such flights varied run to run)."""
    from sim_bridge.faults import FaultPlan, GateMove, ImageFault, LinkFault, WindGust

    plan = FaultPlan(camera=(ImageFault("noise_burst", 7.0, 1.0), ImageFault("dropped", 8.2, 0.7),
                             ImageFault("delayed", 9.2, 0.6, delay_s=0.2)), wind=(WindGust(7.5, 2.0, (0.0, 6.0, 0.0)),),
                     gates=(GateMove(2, 8.0, (0.0, 0.4, 0.0)),), link=(LinkFault("latency", "both", 7.2, 1.5, 0.2),))
    cfg = cp.load_campaign(campaign_file(tmp_path)).for_fault("mixed", plan, str(tmp_path / "out"))
    a, _ = cp.fly_trial_inprocess(cfg, MODEL, LEVEL, SEED, TRIAL)
    b = cp.fly_trial_sitl(cfg, MODEL, LEVEL, SEED, TRIAL, tmp_path / "sitl")
    seen = [[(e["fault"], e["state"], round(e["stamp_s"], 3)) for e in r.fault_events] for r in (a, b)]
    assert len(seen[0]) == 11 and seen[0] == seen[1], seen
    assert a.reason == b.reason and abs(a.gates_passed - b.gates_passed) <= 1, (a.reason, b.reason)
    assert abs(a.sim_time_s - b.sim_time_s) <= END_TOLERANCE_S, (a.sim_time_s, b.sim_time_s)
    common = np.intersect1d(np.round(a.trajectory[:, 0], 3), np.round(b.trajectory[:, 0], 3))
    assert len(common) >= len(a.trajectory) - 3, "the RMS below is over nearly the whole flight"
    rms = trajectory_difference(a.trajectory, b.trajectory)
    print(f"faults: gates {a.gates_passed}/{b.gates_passed}, reason {a.reason}/{b.reason}, RMS {rms:.4f} m")
    assert rms < TOLERANCE_M, rms
    sp = [np.array([r[5:] for r in tr if round(r[0], 3) in set(common)]) for tr in (a.trajectory, b.trajectory)]
    assert np.array_equal(np.isnan(sp[0]), np.isnan(sp[1])), "a setpoint at the same frame slots (delayed: by slot)"
    assert b.log == "ok"


@pytest.mark.timeout(240)
def test_a_lost_uplink_ends_the_mission_alike_in_process_and_in_sitl(tmp_path, one_torch_thread):
    """1.5 s of lost uplink: PX4's offboard failsafe holds after COM_OF_LOSS_T, the companion sees the vehicle
    leave offboard by itself and ends its mission without commanding it, in both modes at about the same time."""
    from sim_bridge.faults import FaultPlan, LinkFault

    plan = FaultPlan(link=(LinkFault("loss", "up", 7.0, 1.5),))
    cfg = cp.load_campaign(campaign_file(tmp_path)).for_fault("uplink", plan, str(tmp_path / "out"))
    a, _ = cp.fly_trial_inprocess(cfg, MODEL, LEVEL, SEED, TRIAL)
    b = cp.fly_trial_sitl(cfg, MODEL, LEVEL, SEED, TRIAL, tmp_path / "sitl")
    assert a.reason == b.reason == "left_offboard", (a.reason, b.reason, b.detail)
    assert abs(a.sim_time_s - b.sim_time_s) <= END_TOLERANCE_S, (a.sim_time_s, b.sim_time_s)
    assert [cp.detection(r)[0] for r in (a, b)] == ["failsafe", "failsafe"]
    assert "mission end (vehicle left offboard by itself" in (tmp_path / "sitl" / "companion.log").read_text()
