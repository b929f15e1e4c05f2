"""The pinhole renderer: projection, gate pixels, clipping, horizon, randomisation, mission config."""
import math

import cv2
import numpy as np
import pytest

from companion.missionfile import MissionError, Section, load_toml
from sim_bridge.camera import GATE_RGB, SKY_RGB, CameraConfig, Randomization, Renderer, camera_from_mission
from sim_bridge.world import GATE_INNER_M, GATE_OUTER_M, Gate, Track, make_track


def euler_to_quat(roll, pitch, yaw):
    """ZYX Euler angles to the body -> NED quaternion (w, x, y, z)."""
    cr, sr, cp, sp = math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


LEVEL_NORTH = euler_to_quat(0.0, 0.0, 0.0)
EYE = (0.0, 0.0, -2.0)


def one_gate(north=4.0, east=0.0, down=-2.0, yaw=0.0):
    return Track((Gate((north, east, down), yaw),))


def expected_span(center_px, half_px):
    """Pixel indices whose centres lie inside [c - h, c + h]."""
    return math.ceil(center_px - half_px), math.floor(center_px + half_px)


@pytest.mark.parametrize("w, h, dist", [(64, 64, 4.0), (64, 64, 9.0), (640, 480, 4.0), (640, 480, 12.0)])
def test_gate_straight_ahead_covers_the_expected_box(w, h, dist):
    r = Renderer(one_gate(north=dist), CameraConfig(w, h))
    mask = r.gate_mask(EYE, LEVEL_NORTH)
    f = (w / 2) / math.tan(math.radians(45))
    cx, cy = (w - 1) / 2, (h - 1) / 2
    ys, xs = np.nonzero(mask)
    out_half = f * GATE_OUTER_M / 2 / dist
    for got, want in ((xs.min(), expected_span(cx, out_half)[0]), (xs.max(), expected_span(cx, out_half)[1]),
                      (ys.min(), expected_span(cy, out_half)[0]), (ys.max(), expected_span(cy, out_half)[1])):
        assert abs(got - want) <= 1
    # the opening is empty, and as wide as expected
    in_half = f * GATE_INNER_M / 2 / dist
    row = mask[int(round(cy))]
    hole = np.flatnonzero(~row[xs.min():xs.max() + 1]) + xs.min()
    lo, hi = expected_span(cx, in_half)
    assert abs(hole.min() - lo) <= 1 and abs(hole.max() - hi) <= 1
    # the rendered frame shows the gate colour exactly on the mask
    img = r.render(EYE, LEVEL_NORTH)
    assert np.all(img[mask] == GATE_RGB)
    assert not np.any(np.all(img[~mask] == GATE_RGB, axis=1))
    assert r.visible_gates(EYE, LEVEL_NORTH) == [0]


def test_project_known_points():
    r = Renderer(one_gate(), CameraConfig(64, 48))
    pts = [(5.0, 0.0, -2.0), (5.0, 5.0, -2.0), (5.0, 0.0, 3.0), (-5.0, 0.0, -2.0)]
    uv, depth = r.project(pts, EYE, LEVEL_NORTH)
    assert uv[0] == pytest.approx((31.5, 23.5))
    assert uv[1, 0] == pytest.approx(63.5)          # 45 deg right: the right image edge
    assert uv[2, 1] == pytest.approx(23.5 + 32.0)   # 45 deg down
    assert depth[:3] == pytest.approx([5.0, 5.0, 5.0])
    assert depth[3] == pytest.approx(-5.0) and np.all(np.isnan(uv[3]))
    # yawed 90 deg right, the camera looks east
    uv, depth = r.project([(0.0, 5.0, -2.0)], EYE, euler_to_quat(0, 0, math.pi / 2))
    assert uv[0] == pytest.approx((31.5, 23.5)) and depth[0] == pytest.approx(5.0)


def test_no_gate_in_view_has_no_gate_pixels():
    r = Renderer(one_gate(north=4.0), CameraConfig())
    back = euler_to_quat(0, 0, math.pi)
    assert not r.gate_mask(EYE, back).any()
    assert r.visible_gates(EYE, back) == []
    assert not np.any(np.all(r.render(EYE, back) == GATE_RGB, axis=2))


def test_two_gates_one_behind_the_other_are_two_blobs():
    track = Track((Gate((4.0, -1.2, -2.0), 0.0), Gate((8.0, 1.5, -2.0), 0.0)))
    r = Renderer(track, CameraConfig())
    mask = r.gate_mask(EYE, LEVEL_NORTH)
    n, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    assert n - 1 == 2
    assert r.visible_gates(EYE, LEVEL_NORTH) == [0, 1]
    # the near gate is the bigger blob, on the left
    sizes = [(labels == k).sum() for k in (1, 2)]
    left = 1 if np.nonzero(labels == 1)[1].mean() < np.nonzero(labels == 2)[1].mean() else 2
    assert sizes[left - 1] == max(sizes)


def test_near_gate_in_front_occludes_the_far_one():
    # the far gate straight behind the near one's bar: painter's order keeps the near colour on top
    track = Track((Gate((8.0, 2.3, -2.0), 0.0), Gate((3.0, 0.0, -2.0), 0.0)))
    cfg = CameraConfig(randomization=Randomization(ground_colors=False, sky_colors=False, lighting=False,
                                                   gate_jitter=True, blur=False, noise=False))
    r = Renderer(track, cfg, seed=2)
    img = r.render(EYE, LEVEL_NORTH)
    colors = [np.array(c).round().astype(np.uint8) for c in r.last_look["gates"]]
    near, far = (Renderer(Track((g,)), CameraConfig()).gate_mask(EYE, LEVEL_NORTH) for g in track.gates[::-1])
    assert (near & far).any(), "the two gates must overlap in the image, or the order decides nothing"
    assert np.all(img[near] == colors[1])


def test_gate_beside_and_behind_is_clipped_not_smeared():
    r0 = Renderer(Track((Gate((-30.0, 30.0, -2.0), 0.0),)), CameraConfig())   # behind, out of view
    # the gate plane contains the camera's right axis: half of it is behind the camera, the rest is
    # beyond the 45 deg edge of the field of view, so nothing may be drawn
    beside = Renderer(one_gate(north=0.0, east=1.0, yaw=math.pi / 2), CameraConfig())
    assert not beside.gate_mask(EYE, LEVEL_NORTH).any()
    assert beside.visible_gates(EYE, LEVEL_NORTH) == []
    assert np.array_equal(beside.render(EYE, LEVEL_NORTH), r0.render(EYE, LEVEL_NORTH))
    # slightly closer, a sliver enters at the right edge only
    sliver = Renderer(one_gate(north=0.0, east=0.9, yaw=math.pi / 2), CameraConfig())
    m = sliver.gate_mask(EYE, LEVEL_NORTH)
    assert m.any() and np.nonzero(m)[1].min() >= 58
    assert sliver.visible_gates(EYE, LEVEL_NORTH) == [0]
    # directly behind
    behind = Renderer(one_gate(north=-3.0), CameraConfig())
    assert not behind.gate_mask(EYE, LEVEL_NORTH).any()
    # flying through a gate: camera in the opening plane, the frame around it
    inside = Renderer(one_gate(north=0.0), CameraConfig())
    m = inside.gate_mask(EYE, LEVEL_NORTH)
    assert not m[16:48, 16:48].any()
    assert inside.visible_gates(EYE, LEVEL_NORTH) == []


def raycast_mask(track, w, h, pos, quat):
    """Reference: cast every pixel centre's ray and test it against each gate's ring."""
    from sim_bridge.camera import quat_to_matrix
    f = (w / 2) / math.tan(math.radians(45))
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays_c = np.stack([(u - (w - 1) / 2) / f, (v - (h - 1) / 2) / f, np.ones_like(u, float)], -1)
    r_nc = quat_to_matrix(quat) @ np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]])
    rays = rays_c @ r_nc.T
    mask = np.zeros((h, w), bool)
    for g in track.gates:
        n, right = g.normal, g.right
        c = np.asarray(g.center_ned) - np.asarray(pos)
        denom = rays @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (c @ n) / denom
        hit = rays * t[..., None] - c
        x, y = np.abs(hit @ right), np.abs(hit[..., 2])
        m = np.maximum(x, y)
        mask |= (t > 0) & (m <= GATE_OUTER_M / 2) & (m >= GATE_INNER_M / 2)
    return mask


@pytest.mark.parametrize("gate, pose", [
    (Gate((0.3, 0.6, -2.0), math.pi / 4), (EYE, LEVEL_NORTH)),               # straddles the camera plane
    (Gate((0.5, -0.4, -2.3), -math.pi / 3), (EYE, LEVEL_NORTH)),
    (Gate((3.0, 1.0, -2.5), 0.4), (EYE, euler_to_quat(0.3, -0.2, 0.2))),
    (Gate((1.0, 0.2, -1.0), 0.0), (EYE, euler_to_quat(0.0, 0.6, 0.0))),     # above, camera pitched up
])
def test_mask_matches_ray_casting_up_to_edge_pixels(gate, pose):
    track = Track((gate,))
    got = Renderer(track, CameraConfig()).gate_mask(*pose)
    want = raycast_mask(track, 64, 64, *pose)
    assert want.sum() > 20
    k = np.ones((3, 3), np.uint8)
    edge = cv2.dilate(want.astype(np.uint8), k) != cv2.erode(want.astype(np.uint8), k)
    wrong = got != want
    assert not np.any(wrong & ~edge), f"{np.sum(wrong & ~edge)} pixels wrong away from the gate's edges"


def horizon_rows(img):
    """Per column, the first row that is not sky (the ground starts)."""
    sky = np.all(img == SKY_RGB, axis=2)
    return np.argmin(sky, axis=0).astype(float)


def test_horizon_follows_roll_and_pitch():
    r = Renderer(Track((Gate((-30.0, 0.0, -2.0), 0.0),)), CameraConfig(64, 64))   # gate behind: sky/ground only
    f = 32.0
    level = horizon_rows(r.render(EYE, LEVEL_NORTH))
    assert np.all(level == 32)                          # exactly through the image centre (31.5)
    pitch = math.radians(10)
    up = horizon_rows(r.render(EYE, euler_to_quat(0, pitch, 0)))
    assert np.mean(up) == pytest.approx(31.5 + f * math.tan(pitch) + 0.5, abs=1.0)   # nose up: horizon lower
    roll = math.radians(15)
    rows = horizon_rows(r.render(EYE, euler_to_quat(roll, 0, 0)))
    slope = np.polyfit(np.arange(64), rows, 1)[0]
    assert slope == pytest.approx(-math.tan(roll), abs=0.03)   # right wing down: horizon rises to the right
    # looking up steeply: all sky
    img = r.render(EYE, euler_to_quat(0, math.radians(80), 0))
    assert np.all(img == SKY_RGB)


def test_randomisation_off_is_fixed_and_on_is_seeded():
    track = make_track("circle")
    pose = ((8.0, -4.0, -2.0), euler_to_quat(0.05, 0.02, math.pi / 2))
    plain = [Renderer(track, CameraConfig(), seed=s).render(*pose) for s in (0, 1)]
    assert np.array_equal(plain[0], plain[1])
    cfg = CameraConfig(randomization=Randomization())
    a, b, c = (Renderer(track, cfg, seed=s) for s in (7, 7, 8))
    fa = [a.render(*pose) for _ in range(3)]
    fb = [b.render(*pose) for _ in range(3)]
    fc = c.render(*pose)
    assert all(np.array_equal(x, y) for x, y in zip(fa, fb))
    assert not np.array_equal(fa[0], fc)
    assert not np.array_equal(fa[0], fa[1])            # per-frame looks
    assert not np.array_equal(fa[0], plain[0])
    # one look per renderer, no noise: frames repeat
    once = Renderer(track, CameraConfig(randomization=Randomization(noise=False, per_frame=False)), seed=3)
    assert np.array_equal(once.render(*pose), once.render(*pose))
    # only the sky changes colour when only sky colours are randomised
    sky_only = Renderer(track, CameraConfig(randomization=Randomization(
        ground_colors=False, lighting=False, gate_jitter=False, blur=False, noise=False)), seed=3)
    img = sky_only.render(*pose)
    changed = np.any(img != plain[0], axis=2)
    assert changed[:20].mean() > 0.9 and changed[40:].mean() == 0


def test_noise_has_the_configured_std_in_every_channel():
    cfg = CameraConfig(randomization=Randomization(ground_colors=False, sky_colors=False, lighting=False,
                                                   gate_jitter=False, blur=False, noise_std=6.0))
    pose = (EYE, euler_to_quat(0, math.radians(80), 0))             # all sky: one flat colour
    noisy = Renderer(one_gate(), cfg, seed=4)
    diff = np.stack([noisy.render(*pose) for _ in range(4)]).astype(float) - np.array(SKY_RGB)
    assert np.all(np.abs(diff.mean(axis=(0, 1, 2))) < 0.2)
    assert np.all(np.abs(diff.std(axis=(0, 1, 2)) - 6.0) < 0.2)
    assert np.all(diff == np.rint(diff))


def _visible_by_clipping(r, pos, quat):
    """Reference: clip every gate's outer square against the five frustum planes."""
    from sim_bridge.camera import NEAR_M, _clip_plane, quat_to_matrix
    th, tv = r._tan
    planes = [((0, 0, 1), -NEAR_M), ((-1, 0, th), 0), ((1, 0, th), 0), ((0, -1, tv), 0), ((0, 1, tv), 0)]
    r_nc = quat_to_matrix(quat) @ np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    vis = []
    for i, corners in enumerate(r._gate_pts[:, :4]):
        poly = (corners - np.asarray(pos)) @ r_nc
        for n, d in planes:
            poly = _clip_plane(poly, np.array(n, float), d)
        if len(poly) >= 3:
            vis.append(i)
    return vis


def test_visible_gates_agrees_with_clipping_every_gate():
    rng = np.random.default_rng(5)
    r = Renderer(make_track("level2", seed=3), CameraConfig(64, 48))
    for _ in range(1500):
        pos = (rng.uniform(-12, 12), rng.uniform(-12, 12), -rng.uniform(0.3, 4.0))
        quat = euler_to_quat(rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(-math.pi, math.pi))
        assert r.visible_gates(pos, quat) == _visible_by_clipping(r, pos, quat)


def test_set_track_renders_like_a_new_renderer():
    pose = (EYE, LEVEL_NORTH)
    r = Renderer(one_gate(north=30.0), CameraConfig())
    assert r.visible_gates(*pose) == [0]
    r.set_track(one_gate(north=4.0, east=1.0))
    assert np.array_equal(r.render(*pose), Renderer(one_gate(north=4.0, east=1.0)).render(*pose))
    r.set_track(Track(()))
    assert r.visible_gates(*pose) == [] and not r.gate_mask(*pose).any()
    with pytest.raises(ValueError, match="track must be a Track"):
        r.set_track("circle")


def test_inputs_are_checked():
    r = Renderer(one_gate(), CameraConfig())
    with pytest.raises(ValueError, match="pos_ned"):
        r.render((0, float("nan"), -2), LEVEL_NORTH)
    with pytest.raises(ValueError, match="pos_ned"):
        r.render((0, 0), LEVEL_NORTH)
    with pytest.raises(ValueError, match="quat_wxyz must not be zero"):
        r.render(EYE, (0, 0, 0, 0))
    with pytest.raises(ValueError, match="points_ned"):
        r.project(np.zeros((3, 2)), EYE, LEVEL_NORTH)
    with pytest.raises(ValueError, match="width"):
        CameraConfig(15, 16)
    with pytest.raises(ValueError, match="height"):
        CameraConfig(64, 961)


def _camera(tmp_path, text):
    p = tmp_path / "m.toml"
    p.write_text(text)
    return camera_from_mission(Section(p, "camera", load_toml(p).get("camera", {})))


def test_camera_from_mission(tmp_path):
    c = _camera(tmp_path, "[camera]\nwidth = 640\nheight = 480\nrate_hz = 30.0\n")
    assert (c.width, c.height, c.hfov_deg, c.rate_hz, c.randomization) == (640, 480, 90.0, 30.0, None)
    assert _camera(tmp_path, "").width == 64
    c = _camera(tmp_path, "[camera]\n[camera.randomization]\nenabled = true\nblur = false\nnoise_std = 3.0\n")
    assert c.randomization == Randomization(blur=False, noise_std=3.0)
    assert _camera(tmp_path, "[camera.randomization]\nenabled = false\n").randomization is None
    for text, field in (("[camera]\nwidth = 8", "camera.width"), ("[camera]\nheight = 2000", "camera.height"),
                        ("[camera]\nwidht = 64", "camera.widht"), ("[camera]\nhfov_deg = 200", "camera.hfov_deg"),
                        ("[camera.randomization]\nenabled = true\nbrightness = [2.0, 1.0]",
                         "camera.randomization")):
        with pytest.raises(MissionError) as e:
            _camera(tmp_path, text)
        assert e.value.field == field
