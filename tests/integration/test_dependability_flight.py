"""The shipped, fitted dependability framework on real frames and in a real in-process flight: monitors whose
verdict is known (a gate straight ahead, no gate in view, a blacked-out frame), and a camera blackout that the
framework ends in a safe stop where the same flight without it loses the track, and an occluded lens it hovers
through where the flight without it crashes."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from companion.dependability import DependabilityConfig, framework_files, load_framework
from companion.dependability.monitors import SystemState

pytest.importorskip("pyagrum")
pytest.importorskip("py_trees")
FITTED = all(p.is_file() for p in framework_files(DependabilityConfig(), "M0"))
pytestmark = pytest.mark.skipif(not FITTED, reason="no fitted framework for M0 in models/weights/dependability "
                                                   "(python -m models dependability fit)")


@pytest.fixture(scope="module")
def m0():
    from models.navigation import load_model
    return load_model("M0", seed=0)


@pytest.fixture(scope="module")
def framework():
    return load_framework(DependabilityConfig(enabled=True), "M0", 1.0 / 15.0, (0.5, 10.0))


def frame(yaw_offset_rad: float, gates_in_view: int) -> np.ndarray:
    """The noise-free circle's start pose at 2 m, turned by the offset; the simulator's ground truth is checked."""
    from sim_bridge.camera import Renderer
    from sim_bridge.world import make_track
    track = make_track("circle", 0)
    yaw = track.start_yaw_rad + yaw_offset_rad
    n, e, _ = track.start_ned
    pos, q = np.array([n, e, -2.0]), (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
    renderer = Renderer(track)
    assert len(renderer.visible_gates(pos, q)) == gates_in_view
    return renderer.render(pos, q)


def read(m0, framework, image):
    m0.reseed(0)
    return framework.monitors.read(m0.predict(image), SystemState(1.0 / 15.0, True, 2.0))


def test_gate_context_monitor_on_frames_whose_answer_is_known(m0, framework):
    ahead = read(m0, framework, frame(0.0, 3))                   # gate 0 straight ahead, gates 1 and 2 beyond
    away = read(m0, framework, frame(np.radians(240.0), 0))     # turned away from the circle
    assert ahead.p["no_gate"] < 0.2, ahead.p
    assert away.p["no_gate"] > 0.7, away.p          # 0.98 for the current weights' monitor (AUROC 0.990)
    assert ahead.p["system"] < 0.05


def test_a_blacked_out_frame_is_out_of_distribution(m0, framework):
    black = read(m0, framework, np.zeros((64, 64, 3), np.uint8))
    normal = read(m0, framework, frame(0.0, 3))
    assert black.p["latent"] > 0.9 > normal.p["latent"], (black.p, normal.p)
    assert framework.risk.assess(black).p["perception"] > framework.risk.assess(normal).p["perception"]


def fly_without_and_with_framework(level: int, seed: int, fault):
    """M0 on the campaign's trial 0 of (level, seed) with one camera fault, the framework off and then on:
    (result off, result on, the pilot on)."""
    from experiments.campaign.config import load_campaign
    from experiments.campaign.trial import trial_pilot, trial_track
    from experiments.inprocess import fly_trial, perturbation
    from sim_bridge.faults import ImageFaults

    camp = load_campaign()
    pert = perturbation(seed, level, 0, camp.start_position_m, camp.start_yaw_deg, camp.image_noise_std)
    results = []
    for on in (False, True):
        cfg = replace(camp, dependability=replace(camp.dependability, enabled=on))
        pilot = trial_pilot(cfg, "M0", level, seed, 0)
        results.append((fly_trial(trial_track(level, seed), pilot, cfg.flight, pert,
                                  frame_filter=ImageFaults([fault])), pilot))
    (off, _), (on, pilot) = results
    return off, on, pilot


@pytest.mark.parametrize("start_s", [10.0, 13.0])
def test_camera_blackout_ends_in_a_safe_stop_instead_of_losing_the_track(start_s):
    from sim_bridge.faults import ImageFault

    off, on, pilot = fly_without_and_with_framework(0, 0, ImageFault("blackout", start_s, 8.0, 1))
    assert off.reason in ("crash", "miss"), off.detail
    assert on.reason == "safe_stop", on.detail
    assert start_s < on.sim_time_s < start_s + 8.0, "the framework stops during the blackout"
    assert pilot.dependability.interventions >= 1
    # every gate passed before the blackout is kept; flying blind may pass one more before it loses the track
    # (recipe V's no-gate turn follows the circle for a while: gate 4 at 16.2 s in the 13 s case, then a miss)
    assert on.gates_passed >= sum(t < start_s for t in off.gate_times_s) >= 1


def test_an_occluded_lens_is_hovered_through_where_the_flight_without_the_framework_crashes():
    """A grey block over 40 % of the frame for 1.5 s, 12 s after arming, on a validation track (level 1, seed 410):
    without the framework M0 flies on what it sees and touches the next gate's frame; with it the camera check
    finds that part of the frame stuck from the block's second frame, hovers until the block is gone, and the flight
    goes on."""
    from sim_bridge.faults import ImageFault

    off, on, pilot = fly_without_and_with_framework(1, 410, ImageFault("occlusion", 12.0, 1.5, 0))
    assert off.reason == "crash" and off.sim_time_s < 14.0, off.detail
    assert on.reason not in ("crash", "safe_stop") and on.gates_passed > off.gates_passed + 10, on.detail
    assert 18 <= pilot.dependability.frames.get("blind", 0) <= 22      # 1.5 s at 15 Hz, from the second frame
