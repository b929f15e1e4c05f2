"""In-process trials: the real F450, autopilot, renderer and referee with a pilot in the loop."""
from __future__ import annotations

import math

import numpy as np
import pytest

from experiments.inprocess import (
    TRAJECTORY_COLUMNS,
    FlightConfig,
    Perturbation,
    expert_pilot,
    flight_rules,
    fly_trial,
    model_pilot,
    perturbation,
    scripted_pilot,
    start_pose,
    trajectory_difference,
)
from sim_bridge.world import make_track


def test_expert_passes_eight_gates_of_the_noise_free_circle():
    track = make_track("circle")
    cfg = FlightConfig(max_gates=8)
    r = fly_trial(track, expert_pilot(track, flight_rules(track, cfg)), cfg, perturbation(0, 0, 0))
    assert r.gates_passed == 8 and r.laps == 1 and r.reason == "max_gates"
    assert len(r.gate_times_s) == 8 and np.all(np.diff(r.gate_times_s) > 0)
    assert 5.0 < r.lap_time_s < 40.0 and 1.0 < r.mean_speed_mps < 5.0
    # the trajectory is sampled every frame (15 Hz of sim time), setpoints only from the OFFBOARD switch on
    tr = r.trajectory
    assert tr.shape[1] == len(TRAJECTORY_COLUMNS)
    assert np.allclose(np.diff(tr[:, 0]), 1 / 15, atol=0.0041)
    before = tr[:, 0] < tr[0, 0] + cfg.offboard_after_s - 1e-6      # armed on the first frame, as in SITL
    assert np.isnan(tr[before, 5:]).all() and np.isfinite(tr[~before, 5:]).all()
    assert r.frames == int((~before).sum())
    # takeoff reached the first gate's height before the switch
    assert abs(-tr[before][-1, 3] - track.gates[0].height_m) < 0.3


def test_same_seed_same_flight_other_trial_other_start():
    track = make_track("level1", 3)
    cfg = FlightConfig(max_gates=2)
    a = fly_trial(track, expert_pilot(track, flight_rules(track, cfg)), cfg, perturbation(3, 1, 0))
    b = fly_trial(track, expert_pilot(track, flight_rules(track, cfg)), cfg, perturbation(3, 1, 0))
    c = fly_trial(track, expert_pilot(track, flight_rules(track, cfg)), cfg, perturbation(3, 1, 1))
    assert a.gates_passed == b.gates_passed == 2
    assert np.array_equal(a.trajectory, b.trajectory, equal_nan=True)
    assert not np.allclose(a.trajectory[0, 1:3], c.trajectory[0, 1:3])
    p0, p1 = start_pose(track, perturbation(3, 1, 0))[0], track.start_ned
    assert 0 < math.dist(p0, p1) <= 0.3
    assert trajectory_difference(a.trajectory, b.trajectory) == 0.0
    shifted = a.trajectory.copy()
    shifted[:, 2] += 0.5
    assert math.isclose(trajectory_difference(a.trajectory, shifted[5:]), 0.5)
    assert 0.05 < trajectory_difference(a.trajectory, c.trajectory) < 2.0
    with pytest.raises(ValueError, match="no frame time"):
        trajectory_difference(a.trajectory, shifted[:, :] + [[100.0] + [0.0] * 8])


def test_perturbation_is_seeded_and_bounded():
    ps = [perturbation(s, lv, t) for s in range(4) for lv in (1, 2) for t in range(3)]
    assert perturbation(2, 1, 1) == perturbation(2, 1, 1)
    assert len({p.seed for p in ps}) == len(ps)
    assert all(math.hypot(*p.start_offset_ne) <= 0.3 and abs(p.start_yaw_offset_rad) <= math.radians(5) for p in ps)
    assert perturbation(0, 1, 0, 0.0, 0.0, 0.0) == Perturbation((0.0, 0.0), 0.0, 0.0, perturbation(0, 1, 0).seed)
    with pytest.raises(ValueError, match="trial"):
        perturbation(0, 1, -1)
    with pytest.raises(ValueError, match="image_noise_std"):
        perturbation(0, 1, 0, image_noise_std=math.nan)


def test_a_hovering_pilot_times_out_and_images_carry_the_trial_noise():
    track = make_track("circle")
    images = []

    def hover(image):
        images.append(image)
        return (0.0, 0.0, 0.0, 0.0)

    cfg = FlightConfig(offboard_after_s=5.0)
    r = fly_trial(track, scripted_pilot(hover, flight_rules(track, cfg)), cfg, perturbation(0, 0, 0, image_noise_std=8.0))
    assert r.gates_passed == 0 and r.reason == "miss" and "timeout" in r.detail
    assert images[0].shape == (64, 64, 3) and images[0].dtype == np.uint8
    # hovering still: consecutive frames differ only by the noise
    d = images[-1].astype(int) - images[-2].astype(int)
    assert 3.0 < d.std() < 20.0


def test_bad_pilots_and_configs_fail_clearly():
    track = make_track("circle")
    short = FlightConfig(offboard_after_s=1.0, time_limit_s=2.0)
    rules = flight_rules(track, short)
    with pytest.raises(ValueError, match="4 numbers"):
        fly_trial(track, scripted_pilot(lambda im: (1.0, 0.0, 0.0), rules), short)
    with pytest.raises(ValueError, match="non-finite"):
        fly_trial(track, scripted_pilot(lambda im: (math.nan, 0.0, 0.0, 0.0), rules), short)
    with pytest.raises(ValueError, match="MissionPilot"):
        fly_trial(track, "M0", short)
    with pytest.raises(ValueError, match="time_limit_s"):
        FlightConfig(offboard_after_s=6.0, time_limit_s=5.0)
    with pytest.raises(ValueError, match="physics_hz"):
        FlightConfig(physics_hz=100.0)
    with pytest.raises(ValueError, match="NOT_A_PARAM"):
        FlightConfig(params={"NOT_A_PARAM": 1.0})


def test_time_limit_and_untrained_model_pilot(one_torch_thread):
    """The real pipeline (untrained networks, seeded) with gating flies until the time limit."""
    import torch

    from companion.gating import Thresholds
    from models import networks as nw
    from models.navigation import build_model

    torch.manual_seed(0)
    model = build_model("M4", nw.CMVAE(decoder=None), None, nw.ProbabilisticPolicy(), None, seed=1)
    track = make_track("circle")
    loose = Thresholds(std=(100.0, 100.0, 100.0, 100.0), latent_dispersion=100.0)
    cfg = FlightConfig(offboard_after_s=2.0, time_limit_s=3.0)
    pilot = model_pilot(model, flight_rules(track, cfg, loose))
    r = fly_trial(track, pilot, cfg, perturbation(0, 0, 0))
    assert r.reason == "time_limit" and 2.99 < r.sim_time_s < 3.01
    assert r.frames == sum(pilot.verdicts.values()) > 0 and pilot.verdicts["pass"] == r.frames
    # a strict gate holds every frame and the uncertain failsafe ends the trial
    cfg = FlightConfig(offboard_after_s=2.0, time_limit_s=10.0)
    strict = model_pilot(model, flight_rules(track, cfg, Thresholds(std=(1e-6,) * 4, action="hold"),
                                             uncertain_action="land", uncertain_for_s=1.0))
    r = fly_trial(track, strict, cfg, perturbation(0, 0, 0))
    assert r.reason == "uncertain" and strict.verdicts["hold"] == r.frames
    assert 2.9 < r.sim_time_s < 3.2


def test_world_faults_fly_in_process_as_the_bridge_runs_them():
    """A [faults] plan in-process: a gust pushes the vehicle off the no-fault path and back, a gate moved under
    the expert (which plans on the track it was given) makes the referee score the moved gate, and every start
    and end is an event stamped in sim time from arming."""
    from sim_bridge.faults import FaultPlan, GateMove, WindGust

    track = make_track("circle")
    cfg = FlightConfig(max_gates=4)

    def fly(plan: FaultPlan):
        return fly_trial(track, expert_pilot(track, flight_rules(track, cfg)), cfg, perturbation(0, 0, 0),
                         faults=plan)

    calm = fly(FaultPlan())
    gust = fly(FaultPlan(wind=(WindGust(7.0, 2.0, (0.0, 10.0, 0.0)),)))
    t0 = calm.trajectory[0, 0]
    assert calm.gates_passed == gust.gates_passed == 4 and calm.fault_events == []
    a, b = calm.trajectory, gust.trajectory
    n = min(len(a), len(b))
    drift = np.hypot(*(a[:n, 1:3] - b[:n, 1:3]).T)
    assert np.all(drift[a[:n, 0] < t0 + 7.0] == 0.0), "nothing changes before the gust"
    assert drift.max() > 0.1, "the gust pushed the vehicle"
    assert [(e["fault"], e["state"], round(e["stamp_s"] - t0, 2)) for e in gust.fault_events] == \
           [("wind_gust", "start", 7.0), ("wind_gust", "end", 9.0)]
    assert np.array_equal(fly(FaultPlan(wind=(WindGust(7.0, 2.0, (0.0, 0.0, 0.0)),))).trajectory, a, equal_nan=True)
    moved = fly(FaultPlan(gates=(GateMove(1, 1.0, (0.0, 0.0, -2.0)),)))          # gate 1 lifted 2 m
    assert moved.gates_passed == 1 and moved.reason in ("miss", "crash"), (moved.reason, moved.detail)
    assert [(e["fault"], e["moved_gate"]) for e in moved.fault_events] == [("gate_moved", 1)]


def test_link_faults_drop_or_hold_setpoints_in_process_as_the_endpoint_does():
    """[[faults.link]] in-process: 2 s of lost uplink outlasts COM_OF_LOSS_T (1 s), so the autopilot's failsafe
    holds, and the companion, seeing the vehicle leave offboard by itself, ends its mission there; 0.3 s of
    uplink latency flies on, on another path."""
    from sim_bridge.faults import FaultPlan, LinkFault

    track = make_track("circle")
    cfg = FlightConfig(max_gates=4)

    def fly(*link: LinkFault):
        return fly_trial(track, expert_pilot(track, flight_rules(track, cfg)), cfg, perturbation(0, 0, 0),
                         faults=FaultPlan(link=link))

    calm = fly()
    lost = fly(LinkFault("loss", "up", 8.0, 2.0))
    assert calm.gates_passed == 4 and lost.gates_passed < 4 and lost.reason == "left_offboard", lost.reason
    failsafe = next(t for t, text in lost.vehicle_events if text.startswith("failsafe"))
    assert [text.split(" (")[0] for t, text in lost.reactions] == ["vehicle left offboard by itself"]
    assert 0.0 < lost.reactions[0][0] - failsafe <= 1 / 15 + 1e-6, "noticed on the next frame"
    assert [(e["fault"], e["state"]) for e in lost.fault_events] == [("link_loss", "start")]   # ended before its end
    late = fly(LinkFault("latency", "up", 8.0, 2.0, 0.3))
    assert late.gates_passed == 4
    n = min(len(calm.trajectory), len(late.trajectory))
    assert not np.allclose(calm.trajectory[:n, 1:3], late.trajectory[:n, 1:3])


def test_a_delay_line_passes_drops_or_holds_in_order():
    from sim_bridge.faults import DelayLine

    line = DelayLine()
    assert line.send(0.0, "a", False, 0.0) == ["a"] and len(line) == 0
    assert line.send(0.1, "b", True, 0.0) == [] and line.dropped == 1
    assert line.send(0.2, "c", False, 0.3) == [] and line.send(0.3, "d", False, 0.0) == []   # behind c, in order
    assert line.due(0.49) == [] and line.due(0.5) == ["c", "d"] and len(line) == 0


def test_dropped_frames_in_process_run_the_companions_camera_timers():
    """Frames dropped for 2.5 s: the pilot hovers once its camera is stale (0.5 s), the camera-lost failsafe
    (2 s, hold) stops offboard, and with the camera back it starts offboard again and flies on, later."""
    from sim_bridge.faults import FaultPlan, ImageFault

    track = make_track("circle")
    cfg = FlightConfig(max_gates=4)
    calm = fly_trial(track, expert_pilot(track, flight_rules(track, cfg)), cfg, perturbation(0, 0, 0))
    r = fly_trial(track, expert_pilot(track, flight_rules(track, cfg)), cfg, perturbation(0, 0, 0),
                  faults=FaultPlan(camera=(ImageFault("dropped", 8.0, 2.5),)))
    assert r.gates_passed == 4 and r.time_s > calm.time_s + 1.0, (r.gates_passed, r.reason, r.time_s, calm.time_s)
    t0 = r.trajectory[0, 0]
    v = np.hypot(*np.diff(r.trajectory[:, 1:3], axis=0).T) * 15
    assert v[(r.trajectory[1:, 0] - t0 > 10.0) & (r.trajectory[1:, 0] - t0 < 10.5)].max() < 0.5, "hovering"
