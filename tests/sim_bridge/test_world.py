"""Tracks: the paper's circle, seeded noisy presets, explicit mission lists, and their validation."""
import math

import numpy as np
import pytest

from companion.missionfile import MissionError, Section, load_toml
from sim_bridge.world import (
    GATE_HEIGHT_M,
    GATE_OUTER_M,
    PRESETS,
    Gate,
    Track,
    circular_track,
    make_track,
    noisy_circular_track,
    track_from_mission,
    validate_track,
)


def test_circle_is_the_papers_track_flown_clockwise():
    t = make_track("circle")
    assert len(t.gates) == 8
    for i, g in enumerate(t.gates):
        n, e, d = g.center_ned
        assert math.hypot(n, e) == pytest.approx(8.0)
        assert d == pytest.approx(-GATE_HEIGHT_M)
        bearing = math.atan2(e, n)
        assert bearing == pytest.approx(math.remainder(2 * math.pi * i / 8, 2 * math.pi), abs=1e-9)
        # the normal is the clockwise tangent (seen from above): heading = bearing + 90 deg
        assert math.remainder(g.yaw_rad - bearing - math.pi / 2, 2 * math.pi) == pytest.approx(0, abs=1e-9)
    g0 = t.gates[0]
    assert g0.center_ned == pytest.approx((8.0, 0.0, -2.0))
    # the start pose is on the ground before gate 0, facing through it
    assert t.start_ned[2] == 0.0
    to_gate = np.array(g0.center_ned[:2]) - np.array(t.start_ned[:2])
    assert math.atan2(to_gate[1], to_gate[0]) == pytest.approx(g0.yaw_rad)
    assert t.start_yaw_rad == pytest.approx(g0.yaw_rad)


def test_same_seed_same_track_and_documented_draw_order():
    a, b = make_track("level2", seed=3), make_track("level2", seed=3)
    assert a == b
    assert make_track("level2", seed=4) != a
    # draw order: 8 radius offsets, then 8 height offsets, from default_rng(seed)
    rng = np.random.default_rng(3)
    dr, dh = rng.uniform(-1.5, 1.5, 8), rng.uniform(0.0, 3.0, 8)
    for g, r, h in zip(a.gates, dr, dh):
        assert math.hypot(g.center_ned[0], g.center_ned[1]) == pytest.approx(8.0 + r)
        assert g.height_m == pytest.approx(GATE_HEIGHT_M + h)
    # pinned values: numpy's PCG64 stream is the same on every machine
    g0 = make_track("level1", seed=0).gates[0]
    assert g0.center_ned == pytest.approx((8.273923374642909, 0.0, -3.087249982930846), abs=1e-12)


@pytest.mark.parametrize("preset", ["level1", "level2"])
def test_presets_respect_their_ranges_over_many_seeds(preset):
    p = PRESETS[preset]
    radii, heights = [], []
    for seed in range(300):
        for g in make_track(preset, seed).gates:
            radii.append(math.hypot(g.center_ned[0], g.center_ned[1]) - 8.0)
            heights.append(g.height_m - GATE_HEIGHT_M)
    radii, heights = np.array(radii), np.array(heights)
    assert radii.min() >= p.grn[0] and radii.max() < p.grn[1]
    assert heights.min() >= 0.0 and heights.max() < p.ghn
    # and the noise actually spans its range
    assert radii.min() < p.grn[0] + 0.05 and radii.max() > p.grn[1] - 0.05
    assert heights.max() > p.ghn - 0.05


def test_validation_errors_name_the_problem():
    with pytest.raises(ValueError, match="no gates"):
        validate_track(Track(()))
    with pytest.raises(ValueError, match="gate 1 is underground"):
        validate_track(Track((Gate((0, 0, -2), 0), Gate((5, 0, -0.5), 0))))
    with pytest.raises(ValueError, match="gates 0 and 2 overlap"):
        validate_track(Track((Gate((0, 0, -2), 0), Gate((5, 0, -2), 0), Gate((1.0, 0, -2), 0))))
    with pytest.raises(ValueError, match="radius_m must be > 0"):
        circular_track(radius_m=0.0)
    with pytest.raises(ValueError, match="radius_m must be > 0"):
        circular_track(radius_m=-3.0)
    with pytest.raises(ValueError, match="gate .*radius .* must be > 0"):
        noisy_circular_track(0, (-9.0, -8.5), 0.0)
    with pytest.raises(ValueError, match="unknown track preset 'level9'"):
        make_track("level9")
    with pytest.raises(ValueError, match="overlap"):
        circular_track(n_gates=40, radius_m=8.0)      # 1.26 m apart
    with pytest.raises(ValueError, match="center_ned must be 3 finite"):
        Gate((0, float("nan"), -2), 0)


def _track(tmp_path, text):
    p = tmp_path / "m.toml"
    p.write_text(text)
    return track_from_mission(Section(p, "track", load_toml(p).get("track", {})))


def test_mission_preset_and_explicit_gates(tmp_path):
    t = _track(tmp_path, "[track]\npreset = 'level1'\nseed = 5\n")
    assert t.gates == make_track("level1", 5).gates
    t = _track(tmp_path, """
[track]
name = "two"
[[track.gates]]
north = 5.0
east = 0.0
height = 2.5
yaw_deg = 0
[[track.gates]]
north = 10.0
east = 3.0
down = -3.0
yaw_deg = 90
[track.start]
north = -1.0
east = 0.5
yaw_deg = 10
""")
    assert t.name == "two"
    assert t.gates[0].center_ned == (5.0, 0.0, -2.5)
    assert t.gates[1].center_ned == (10.0, 3.0, -3.0) and t.gates[1].yaw_rad == pytest.approx(math.pi / 2)
    assert t.start_ned == (-1.0, 0.5, 0.0) and t.start_yaw_rad == pytest.approx(math.radians(10))


@pytest.mark.parametrize("text, field, words", [
    ("[track]\npreset = 'spiral'", "track.preset", "must be one of"),
    ("[track]\npresett = 'circle'", "track.presett", "unknown field"),
    ("[track]\npreset = 'circle'\n[[track.gates]]\nnorth = 1\neast = 0\nheight = 2", "track.preset", "not both"),
    ("[track]\n[[track.gates]]\neast = 0\nheight = 2", "track.gates[0].north", "is required"),
    ("[track]\n[[track.gates]]\nnorth = 1\neast = 0\nheight = 2\ndown = -2", "track.gates[0].height", "not both"),
    ("[track]\n[[track.gates]]\nnorth = 1\neast = 0\nheight = 0.3", "track", "underground"),
    ("[track]\n[[track.gates]]\nnorth = 1\neast = 0\nheight = 2\n[[track.gates]]\nnorth = 1.5\neast = 0\nheight = 2",
     "track", "overlap"),
    ("[track]\nradius_m = -1", "track.radius_m", "must be in"),
])
def test_mission_errors_name_the_field(tmp_path, text, field, words):
    with pytest.raises(MissionError) as e:
        _track(tmp_path, text)
    assert e.value.field == field and words in str(e.value)


def test_translated_moves_everything():
    t = make_track("circle").translated((-8.0, 4.0, 0.0))
    assert t.start_ned == pytest.approx((0.0, 0.0, 0.0))
    assert t.gates[0].center_ned == pytest.approx((0.0, 4.0, -2.0))
    assert GATE_OUTER_M == pytest.approx(1.9)
