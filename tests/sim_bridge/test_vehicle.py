"""The JSBSim F450 wrapper: where it sits, what its inputs do, and that bad inputs never reach JSBSim."""
import math

import numpy as np
import pytest

from sim_bridge.vehicle import F450, RATE_SCALE, Home


@pytest.fixture(scope="module")
def f450():
    return F450()


def test_rests_on_the_ground_at_home_without_drifting(f450):
    f450.reset()
    home = Home()
    s0 = f450.state()
    f450.step(int(10.0 / f450.dt))
    s = f450.state()
    assert s.on_ground and s0.on_ground
    assert abs(s.alt_msl_m - home.alt_m) < 0.1
    assert abs(s.lat_deg - home.lat_deg) < 1e-6 and abs(s.lon_deg - home.lon_deg) < 1e-6
    assert np.linalg.norm(s.pos_ned - s0.pos_ned) < 0.01
    assert np.linalg.norm(s.vel_ned) < 0.01
    assert s.time_s == pytest.approx(s0.time_s + 10.0)


def test_reset_in_the_air_sets_position_heading_and_velocity(f450):
    f450.reset((3.0, -4.0, -6.0), math.radians(60), (1.0, 0.5, 0.0))
    s = f450.state()
    assert not s.on_ground
    np.testing.assert_allclose(s.pos_ned, (3.0, -4.0, -6.0), atol=1e-3)
    np.testing.assert_allclose(s.vel_ned, (1.0, 0.5, 0.0), atol=1e-3)
    assert s.euler_rpy[2] == pytest.approx(math.radians(60), abs=1e-6)
    assert s.alt_msl_m == pytest.approx(Home().alt_m + 6.0, abs=1e-3)
    w, x, y, z = s.quat_wxyz
    assert (w, x, y, z) == pytest.approx((math.cos(math.radians(30)), 0.0, 0.0, math.sin(math.radians(30))), abs=1e-6)
    # motors off: it falls
    f450.step(int(0.5 / f450.dt))
    assert f450.state().vel_ned[2] > 3.0


def test_hover_throttle_holds_height_and_rate_inputs_turn_the_right_way(f450):
    f450.reset((0.0, 0.0, -50.0))
    f450.set_controls(0.0, 0.0, 0.0, 0.418)
    f450.step(int(1.0 / f450.dt))           # the motors spin up from rest
    vd0 = f450.state().vel_ned[2]
    f450.step(int(1.0 / f450.dt))
    assert abs(f450.state().vel_ned[2] - vd0) < 0.3      # less than 0.3 m/s^2 off balance
    for axis in range(3):
        f450.reset((0.0, 0.0, -20.0))
        cmd = [0.0, 0.0, 0.0]
        cmd[axis] = 0.5
        f450.set_controls(*cmd, 0.418)
        f450.step(int(0.3 / f450.dt))
        rate = f450.state().rates_frd[axis]
        assert 0.5 * 0.5 * RATE_SCALE < rate < 1.6 * 0.5 * RATE_SCALE, (axis, rate)


def test_position_ned_is_the_states_position_bit_for_bit(f450):
    # the bridge's ticks read position_ned, the in-process loop raw(), frames the state: one referee for all three
    f450.reset((3.0, -4.0, -6.0), math.radians(60), (1.0, 0.5, -0.3))
    f450.set_controls(0.2, -0.1, 0.3, 0.6)
    for _ in range(20):
        f450.step(7)
        assert f450.position_ned() == f450.raw()[:3] == tuple(f450.state().pos_ned.tolist())


def test_non_finite_controls_never_reach_jsbsim(f450):
    f450.reset((0.0, 0.0, -5.0))
    f450.set_controls(math.nan, math.inf, -math.inf, math.nan)
    fdm = f450.fdm
    assert fdm["fcs/aileron-cmd-norm"] == 0.0
    assert fdm["fcs/elevator-cmd-norm"] == 1.0
    assert fdm["fcs/rudder-cmd-norm"] == -1.0
    assert fdm["fcs/throttle-cmd-norm"] == 0.0
    f450.set_controls(5.0, -5.0, 0.2, 7.0)
    assert (fdm["fcs/aileron-cmd-norm"], fdm["fcs/elevator-cmd-norm"], fdm["fcs/throttle-cmd-norm"]) == (1.0, -1.0, 1.0)
    f450.step(int(0.5 / f450.dt))
    s = f450.state()
    for a in (s.pos_ned, s.vel_ned, s.quat_wxyz, s.euler_rpy, s.rates_frd):
        assert np.all(np.isfinite(a))


@pytest.mark.parametrize("kwargs, word", [
    ({"rate_hz": 100.0}, "rate_hz"), ({"rate_hz": math.nan}, "rate_hz"),
    ({"start_ned": (0.0, 0.0, 1.0)}, "pos_ned"), ({"start_ned": (math.nan, 0.0, 0.0)}, "pos_ned"),
    ({"start_yaw_rad": math.inf}, "yaw_rad"), ({"home": Home(lat_deg=95.0)}, "lat"),
])
def test_bad_construction_is_refused_with_a_clear_error(kwargs, word):
    with pytest.raises(ValueError, match=word):
        F450(**kwargs)


def test_reset_refuses_bad_input(f450):
    with pytest.raises(ValueError, match="vel_ned"):
        f450.reset((0.0, 0.0, -1.0), 0.0, (1.0, 2.0))
    with pytest.raises(ValueError, match="pos_ned"):
        f450.reset((0.0, 0.0, 0.5))
