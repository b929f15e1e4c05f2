"""The track message (sim/<vehicle>/track): what the bridge renders, for the companion's log only."""
import numpy as np
import pytest

from companion import wire


def test_track_round_trip():
    payload = wire.encode_track("circle", [((8.0, 0.0, -2.0), 1.57), ((0.0, 8.0, -2.5), 3.14)], 1.5, 1.9,
                                {"width": 64, "height": 48, "hfov_deg": 90})
    t = wire.decode_track(payload)
    assert t.name == "circle" and t.centers_ned.shape == (2, 3)
    assert np.allclose(t.centers_ned[1], [0.0, 8.0, -2.5]) and np.allclose(t.yaws_rad, [1.57, 3.14])
    assert np.allclose(t.inner_m, 1.5) and np.allclose(t.outer_m, 1.9)
    assert t.camera_hfov_deg == 90.0 and t.camera_size == (64, 48)
    assert wire.track_key("f450") == "sim/f450/track"


def test_track_without_camera_or_gates():
    t = wire.decode_track(wire.encode_track("empty", [], 1.5, 1.9))
    assert t.centers_ned.shape == (0, 3) and t.camera_hfov_deg is None


@pytest.mark.parametrize("payload, why", [
    (b"[]", "JSON object"),
    (b'{"name": "x"}', "bad track"),
    (b'{"gates": [{"center_ned": [1, 2], "yaw_rad": 0, "inner_m": 1.5, "outer_m": 1.9}]}', "bad track"),
    (b'{"gates": [{"center_ned": [1, 2, NaN], "yaw_rad": 0, "inner_m": 1.5, "outer_m": 1.9}]}', "finite"),
    (b'{"gates": [{"center_ned": [1, 2, 3], "yaw_rad": 0, "inner_m": 2.0, "outer_m": 1.9}]}', "inner_m < outer_m"),
    (b'{"gates": [], "camera": {"width": 64, "height": 64, "hfov_deg": 200}}', "bad camera"),
])
def test_bad_track_names_what_is_wrong(payload, why):
    with pytest.raises(wire.WireError, match=why):
        wire.decode_track(payload)
