"""The PX4-style autopilot flying the real JSBSim F450 in sim time: modes, offboard, failsafes, crashes, params."""
import math

import numpy as np
import pytest

from sim_bridge.autopilot import Autopilot, LandedState, Mode
from sim_bridge.params import Params
from sim_bridge.setpoints import Frame, PositionNed, TrajectorySetpoint, VelocityBody, VelocityNed
from sim_bridge.vehicle import F450


def fly(ap, seconds, setpoint=None, every=0.05, until=None):
    """Step ap for seconds of sim time, calling setpoint() every `every` s; stop early once until() holds."""
    n, k = int(round(seconds / ap.vehicle.dt)), int(round(every / ap.vehicle.dt))
    for i in range(n):
        if setpoint is not None and i % k == 0:
            ok, why = setpoint()
            assert ok, why
        ap.step()
        if until is not None and until():
            return True
    return False


def body_velocity(ap, vx, vy=0.0, vz=0.0, yaw_rate=0.0):
    return lambda: ap.set_offboard_setpoint(VelocityBody(vx, vy, vz, yaw_rate))


def fwd_lat(state):
    c, s = math.cos(state.euler_rpy[2]), math.sin(state.euler_rpy[2])
    vn, ve = state.vel_ned[0], state.vel_ned[1]
    return c * vn + s * ve, -s * vn + c * ve


def hovering(params=None, alt=2.5, start_ned=(0.0, 0.0, 0.0)):
    events = []
    ap = Autopilot(F450(start_ned=start_ned), Params(params), on_event=lambda t, m: events.append(m))
    ap.events_seen = events
    assert ap.arm() == (True, "armed")
    assert ap.takeoff(alt)[0]
    assert fly(ap, 10.0, until=lambda: ap.mode == Mode.AUTO_LOITER)
    fly(ap, 1.0)
    return ap


def start_offboard(ap, setpoint):
    for _ in range(3):
        assert setpoint()[0]
        fly(ap, 0.05)
    assert ap.set_mode(Mode.OFFBOARD) == (True, "OFFBOARD")


def test_takeoff_reaches_the_takeoff_altitude_and_holds():
    ap = Autopilot(F450())
    assert ap.landed_state == LandedState.ON_GROUND and not ap.armed
    assert ap.arm()[0]
    assert ap.takeoff() == (True, "taking off to 2.5 m")
    fly(ap, 0.5)
    assert ap.landed_state == LandedState.TAKEOFF
    reached = fly(ap, 9.5, until=lambda: abs(-ap.state().pos_ned[2] - 2.5) < 0.2)
    assert reached, ap.state().pos_ned
    fly(ap, 2.0)
    assert ap.mode == Mode.AUTO_LOITER and ap.landed_state == LandedState.IN_AIR
    heights, xy = [], []
    for _ in range(50):
        fly(ap, 0.1)
        s = ap.state()
        heights.append(-s.pos_ned[2])
        xy.append(np.hypot(*s.pos_ned[:2]))
    assert max(abs(h - 2.5) for h in heights) < 0.2
    assert max(xy) < 0.2
    assert ap.armed and not ap.crashed


def test_takeoff_altitude_comes_from_mis_takeoff_alt():
    ap = Autopilot(F450(), Params({"MIS_TAKEOFF_ALT": 4.0}))
    ap.arm()
    ap.takeoff()
    assert fly(ap, 10.0, until=lambda: ap.mode == Mode.AUTO_LOITER)
    fly(ap, 2.0)
    assert -ap.state().pos_ned[2] == pytest.approx(4.0, abs=0.2)


def test_offboard_body_velocity_is_rotated_by_yaw_and_tracked():
    ap = hovering()
    yaw60 = math.radians(60)
    turn = lambda: ap.set_offboard_setpoint(PositionNed(0.0, 0.0, -2.5, yaw60))
    start_offboard(ap, turn)
    fly(ap, 3.0, turn)
    assert ap.state().euler_rpy[2] == pytest.approx(yaw60, abs=math.radians(3))
    fly(ap, 3.0, body_velocity(ap, 1.5))
    for _ in range(10):
        fly(ap, 0.1, body_velocity(ap, 1.5))
        s = ap.state()
        fwd, lat = fwd_lat(s)
        assert fwd == pytest.approx(1.5, rel=0.10)
        assert abs(lat) < 0.3
        # forward at 60 deg heading means north-east in the world frame
        assert s.vel_ned[0] == pytest.approx(1.5 * math.cos(yaw60), abs=0.2)
        assert s.vel_ned[1] == pytest.approx(1.5 * math.sin(yaw60), abs=0.2)
        assert abs(-s.pos_ned[2] - 2.5) < 0.3


def test_offboard_yaw_rate_is_tracked():
    ap = hovering()
    rate = math.radians(30)
    start_offboard(ap, body_velocity(ap, 0.0, yaw_rate=rate))
    fly(ap, 1.0, body_velocity(ap, 0.0, yaw_rate=rate))
    yaw0, t0 = ap.state().euler_rpy[2], ap.state().time_s
    fly(ap, 2.0, body_velocity(ap, 0.0, yaw_rate=rate))
    s = ap.state()
    measured = ((s.euler_rpy[2] - yaw0 + math.pi) % (2 * math.pi) - math.pi) / (s.time_s - t0)
    assert measured == pytest.approx(rate, rel=0.15)
    assert np.hypot(*s.vel_ned[:2]) < 0.3


def test_offboard_local_ned_velocity_and_position():
    ap = hovering()
    east = lambda: ap.set_offboard_setpoint(VelocityNed(0.0, 1.0, 0.0, 0.0))
    start_offboard(ap, east)
    fly(ap, 3.0, east)
    s = ap.state()
    assert s.vel_ned[1] == pytest.approx(1.0, rel=0.10)
    assert abs(s.vel_ned[0]) < 0.1
    goto = lambda: ap.set_offboard_setpoint(PositionNed(2.0, 1.0, -3.0, 0.0))
    fly(ap, 8.0, goto)
    np.testing.assert_allclose(ap.state().pos_ned, (2.0, 1.0, -3.0), atol=0.15)


def test_offboard_stop_to_hold_keeps_position():
    ap = hovering()
    start_offboard(ap, body_velocity(ap, 1.5))
    fly(ap, 3.0, body_velocity(ap, 1.5))
    assert ap.hold() == (True, "AUTO_LOITER")     # MAVSDK offboard.stop() asks for AUTO.LOITER
    fly(ap, 1.0)
    p0 = ap.state().pos_ned.copy()
    drift = 0.0
    for _ in range(50):
        fly(ap, 0.1)
        drift = max(drift, np.linalg.norm(ap.state().pos_ned - p0))
    assert drift < 0.5
    assert ap.mode == Mode.AUTO_LOITER and ap.armed


def test_offboard_is_refused_without_a_live_stream():
    ap = hovering()
    ok, why = ap.set_mode(Mode.OFFBOARD)
    assert not ok and "stream" in why
    assert ap.set_offboard_setpoint(VelocityBody(0.0, 0.0, 0.0, 0.0))[0]
    fly(ap, 0.6)                                      # older than 0.5 s: no 2 Hz stream
    assert not ap.set_mode(Mode.OFFBOARD)[0]
    assert ap.mode == Mode.AUTO_LOITER
    start_offboard(ap, body_velocity(ap, 0.0))
    assert ap.mode == Mode.OFFBOARD
    ap.hold()
    fly(ap, 1.0)                                      # stream went stale
    assert not ap.set_mode(Mode.OFFBOARD)[0]
    assert ap.mode == Mode.AUTO_LOITER
    assert ap.set_offboard_setpoint(VelocityBody(0.0, 0.0, 0.0, 0.0))[0]
    assert ap.set_mode(Mode.OFFBOARD)[0]              # a fresh setpoint, as MAVSDK's start() sends first


@pytest.mark.parametrize("action, mode", [(5, Mode.AUTO_LOITER), (4, Mode.AUTO_LAND), (3, Mode.AUTO_RTL)])
def test_stream_silence_triggers_com_obl_rc_act(action, mode):
    ap = hovering({"COM_OBL_RC_ACT": action, "COM_OF_LOSS_T": 1.0})
    start_offboard(ap, body_velocity(ap, 0.5))
    fly(ap, 1.0, body_velocity(ap, 0.5))
    assert ap.mode == Mode.OFFBOARD
    ap.set_offboard_setpoint(VelocityBody(0.5, 0.0, 0.0, 0.0))
    t_last = ap.state().time_s
    assert fly(ap, 3.0, until=lambda: ap.mode != Mode.OFFBOARD)
    dt = ap.state().time_s - t_last
    assert ap.mode == mode
    assert 1.0 <= dt <= 1.2
    assert any("failsafe" in e for e in ap.events_seen)
    if mode == Mode.AUTO_LAND:
        assert fly(ap, 10.0, until=lambda: not ap.armed)
        assert ap.state().on_ground and not ap.crashed
    else:
        fly(ap, 2.0)
        assert ap.armed and -ap.state().pos_ned[2] > 2.0


def test_land_touches_down_and_disarms_after_com_disarm_land():
    ap = hovering()
    assert ap.land() == (True, "landing")
    fly(ap, 1.0)
    assert ap.landed_state == LandedState.LANDING
    assert ap.state().vel_ned[2] == pytest.approx(0.7, abs=0.15)    # MPC_LAND_SPEED
    assert fly(ap, 10.0, until=lambda: ap.landed)
    t_landed = ap.state().time_s
    assert ap.armed and ap.landed_state == LandedState.ON_GROUND
    assert fly(ap, 4.0, until=lambda: not ap.armed)
    assert ap.state().time_s - t_landed == pytest.approx(2.0, abs=0.1)   # COM_DISARM_LAND
    s = ap.state()
    assert s.on_ground and np.hypot(*s.pos_ned[:2]) < 0.3 and not ap.crashed
    assert "landed" in ap.events_seen and "disarmed: auto: landed" in ap.events_seen
    assert ap.arm()[0] and ap.mode == Mode.AUTO_LOITER      # re-arming after Land does not relaunch
    fly(ap, 1.0)
    assert ap.landed and ap.state().on_ground


@pytest.mark.parametrize("start", [(0.0, 0.0, 0.0), (3.0, -2.0, 0.0)])
def test_rtl_climbs_returns_home_and_lands(start):
    """Home is where the vehicle armed on the ground, wherever that is in the local frame."""
    ap = hovering(start_ned=start)
    assert ap.home_ned[:2] == pytest.approx(start[:2], abs=0.01)
    away = lambda: ap.set_offboard_setpoint(PositionNed(6.0, -4.0, -2.5, 1.0))
    start_offboard(ap, away)
    fly(ap, 8.0, away)
    assert np.hypot(*(ap.state().pos_ned[:2] - start[:2])) > 3.0
    assert ap.return_to_launch() == (True, "returning")
    top = 0.0
    for _ in range(400):
        fly(ap, 0.1)
        top = max(top, -ap.state().pos_ned[2])
        if not ap.armed:
            break
    s = ap.state()
    assert not ap.armed and not ap.crashed and s.on_ground
    assert top == pytest.approx(5.0, abs=0.3)            # RTL_RETURN_ALT
    assert np.hypot(*(s.pos_ned[:2] - start[:2])) < 0.7


def test_armed_on_the_ground_without_takeoff_disarms_itself():
    ap = Autopilot(F450(), Params({"COM_DISARM_PRFLT": 1.0}))
    assert ap.arm()[0]
    assert fly(ap, 2.0, until=lambda: not ap.armed)
    assert ap.state().time_s == pytest.approx(1.0, abs=0.1)


def test_bad_setpoints_are_refused_or_clamped_and_never_make_a_nan():
    ap = hovering()
    sp = ap.set_offboard_setpoint
    assert sp(VelocityBody(math.nan, 0.0, 0.0, 0.0)) == \
        (False, "setpoint refused: velocity must be 3 finite numbers, got (nan, 0.0, 0.0)")
    assert not sp(VelocityBody(math.inf, 0.0, 0.0, 0.0))[0]
    assert sp(VelocityNed(0.0, 0.0, 0.0, math.nan)) == \
        (False, "setpoint refused: yaw_rate must be a finite number, got nan")
    assert not sp(TrajectorySetpoint(velocity=(1.0, 2.0)))[0]
    assert not sp(TrajectorySetpoint(yaw=0.0))[0]                          # nothing to control
    assert not sp(PositionNed(0.0, 0.0, 50.0, 0.0))[0]                    # underground
    assert "expected VelocityBody" in sp((1.0, 0.0, 0.0, 0.0))[1]          # not a setpoint
    assert ap.last_setpoint_body() is None                                 # nothing refused was kept
    huge = lambda: sp(VelocityBody(1e6, 0.0, -1e6, 1e3))
    ok, why = huge()
    assert ok and "velocity clamped" in why and "yaw rate clamped" in why
    start_offboard(ap, huge)
    speeds = []
    for _ in range(30):
        fly(ap, 0.1, huge)
        s = ap.state()
        for a in (s.pos_ned, s.vel_ned, s.quat_wxyz, s.euler_rpy, s.rates_frd):
            assert np.all(np.isfinite(a))
        speeds.append((np.hypot(*s.vel_ned[:2]), -s.vel_ned[2], abs(s.rates_frd[2])))
    p = ap.params
    assert max(v[0] for v in speeds) < p.get("MPC_XY_VEL_MAX") + 0.3
    assert max(v[1] for v in speeds) < p.get("MPC_Z_VEL_MAX_UP") + 0.3
    assert max(v[2] for v in speeds) < math.radians(p.get("MC_YAWRATE_MAX")) * 1.2
    assert not ap.crashed


def test_bad_commands_are_refused():
    ap = Autopilot(F450())
    assert not ap.takeoff(math.nan)[0]
    assert not ap.takeoff(5000.0)[0]
    assert ap.set_mode(Mode.MANUAL) == (False, "mode MANUAL refused: needs an RC link")
    assert not ap.set_mode(12345)[0]
    ap = hovering()
    ok, why = ap.disarm()
    assert not ok and "in the air" in why and ap.armed


def test_a_fall_is_a_crash_and_blocks_arming():
    ap = hovering(alt=5.0)
    assert ap.disarm(force=True) == (True, "disarmed")
    assert fly(ap, 3.0, until=lambda: ap.crashed)
    assert "ground impact" in ap.crash_reason
    assert any(e.startswith("crash:") for e in ap.events_seen)
    assert not ap.armed
    ok, why = ap.arm()
    assert not ok and "crashed" in why and ap.prearm_failures
    assert not ap.takeoff()[0]
    ap.reset()
    assert not ap.crashed and ap.prearm_failures == [] and ap.arm()[0]


def test_impact_faster_than_2_mps_is_a_crash_slower_is_not():
    ap = Autopilot(F450())
    ap.reset((0.0, 0.0, -0.15))              # free fall from 0.15 m: touches at 1.7 m/s
    fly(ap, 1.0)
    assert not ap.crashed and ap.state().on_ground
    ap.reset((0.0, 0.0, -0.3))               # from 0.3 m: 2.4 m/s
    assert fly(ap, 1.0, until=lambda: ap.crashed)
    assert ap.crash_reason.startswith("ground impact at 2.")


def test_tipping_over_is_a_crash():
    ap = Autopilot(F450())
    ap.reset((0.0, 0.0, -20.0))
    v = ap.vehicle
    v.set_controls(1.0, 0.0, 0.0, 0.5)         # something outside the autopilot rolls it hard
    for _ in range(int(3.0 / v.dt)):
        v.step()
        if abs(v.state().euler_rpy[0]) > math.radians(85):
            break
    ap.step()
    assert ap.crashed and ap.crash_reason.startswith("tilt")


def test_last_setpoint_is_kept_as_received():
    ap = Autopilot(F450())
    assert ap.last_setpoint_body() is None
    ap.set_offboard_setpoint(VelocityBody(9.0, -0.5, 0.25, 0.1))
    assert ap.last_setpoint_body() == (9.0, -0.5, 0.25, 0.1)       # before clamping and rotation
    ap.set_offboard_setpoint(TrajectorySetpoint(velocity=(1.0, 0.0, 0.0)))
    assert ap.last_setpoint_body()[:3] == (1.0, 0.0, 0.0) and math.isnan(ap.last_setpoint_body()[3])
    ap.set_offboard_setpoint(PositionNed(0.0, 0.0, -2.0, 0.0))
    assert ap.last_setpoint_body() is None                         # no velocity in it


def test_velocity_ned_and_body_fly_alike_at_yaw_zero():
    """At heading 0 the yawed body frame is NED: the same numbers fly the same way (within the heading drift)."""
    a, b = hovering(), hovering()
    assert abs(a.state().euler_rpy[2]) < math.radians(2)
    np.testing.assert_array_equal(a.state().pos_ned, b.state().pos_ned)       # both flights repeat exactly
    ned = lambda: a.set_offboard_setpoint(VelocityNed(1.0, 0.5, -0.3, 0.0))
    body = lambda: b.set_offboard_setpoint(VelocityBody(1.0, 0.5, -0.3, 0.0))
    start_offboard(a, ned)
    start_offboard(b, body)
    fly(a, 3.0, ned)
    fly(b, 3.0, body)
    sa, sb = a.state(), b.state()
    np.testing.assert_allclose(sa.vel_ned, (1.0, 0.5, -0.3), atol=0.15)
    np.testing.assert_allclose(sa.pos_ned, sb.pos_ned, atol=0.05)
    np.testing.assert_allclose(sa.vel_ned, sb.vel_ned, atol=0.05)
    assert a.last_setpoint_body() == b.last_setpoint_body() == (1.0, 0.5, -0.3, 0.0)
    # the general form flies the named one bit for bit
    c = hovering()
    general = lambda: c.set_offboard_setpoint(TrajectorySetpoint(velocity=(1.0, 0.5, -0.3), yaw_rate=0.0,
                                                                 frame=Frame.BODY))
    start_offboard(c, general)
    fly(c, 3.0, general)
    np.testing.assert_array_equal(c.state().pos_ned, sb.pos_ned)
    # a non-finite setpoint is refused with a message and changes nothing
    ok, why = b.set_offboard_setpoint(VelocityBody(1.0, math.inf, 0.0, 0.0))
    assert not ok and why == "setpoint refused: velocity must be 3 finite numbers, got (1.0, inf, 0.0)"
    assert b.last_setpoint_body() == (1.0, 0.5, -0.3, 0.0)


def test_armed_reset_in_the_air_holds_there():
    ap = Autopilot(F450())
    ap.reset((5.0, 5.0, -3.0), yaw_rad=1.0, armed=True)
    assert ap.armed and ap.mode == Mode.AUTO_LOITER
    fly(ap, 5.0)
    s = ap.state()
    assert np.linalg.norm(s.pos_ned - (5.0, 5.0, -3.0)) < 0.5 and not ap.crashed


def test_the_readmes_parameter_table_is_param_specs():
    """sim_bridge/README.md shows "the one table" row for row (a parameter added to one alone fails here)."""
    import re
    from pathlib import Path

    from sim_bridge.params import PARAM_SPECS

    readme = Path(__file__).resolve().parents[2] / "sim_bridge" / "README.md"
    shown = [line for line in readme.read_text().splitlines() if re.match(r"\| `[A-Z0-9_]+` \|", line)]
    assert shown == [f"| `{s.name}` | {s.default:g} | {s.lo:g} .. {s.hi:g} | {s.unit} | {s.description} |"
                     for s in PARAM_SPECS]


def test_params_table_and_checks():
    p = Params()
    names = p.names()                       # as PARAM_VALUE carries them: its index, a param_id of <= 16 chars
    assert len(names) == len(set(names)) and all(0 < len(n) <= 16 for n in names)
    for name, value in [("MIS_TAKEOFF_ALT", 2.5), ("COM_OF_LOSS_T", 1.0), ("COM_OBL_RC_ACT", 5),
                        ("COM_DISARM_LAND", 2.0), ("RTL_RETURN_ALT", 5.0)]:
        assert p.get(name) == value
    for name in ("MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_UP", "MPC_Z_VEL_MAX_DN", "MPC_LAND_SPEED", "MPC_TILTMAX_AIR",
                 "MPC_YAWRAUTO_MAX", "MC_YAWRATE_MAX", "NAV_ACC_RAD", "MPC_XY_P", "MPC_XY_VEL_P_ACC"):
        assert p.spec(name).lo <= p.get(name) <= p.spec(name).hi
    assert p.set("MIS_TAKEOFF_ALT", 3) == 3.0 and p.get("MIS_TAKEOFF_ALT") == 3.0
    with pytest.raises(ValueError, match="MIS_TAKEOFF_ALT"):
        p.set("MIS_TAKEOFF_ALT", 1e4)
    with pytest.raises(ValueError, match="finite"):
        p.set("MIS_TAKEOFF_ALT", math.nan)
    with pytest.raises(ValueError, match="integer"):
        p.set("COM_OBL_RC_ACT", 2.5)
    with pytest.raises(ValueError, match="COM_OBL_RC_ACT"):
        p.set("COM_OBL_RC_ACT", 9)
    with pytest.raises(KeyError, match="NOPE"):
        p.get("NOPE")
    with pytest.raises(KeyError):
        p.set("NOPE", 1.0)
    with pytest.raises(ValueError, match="NOPE"):
        Params({"NOPE": 1.0})
    with pytest.raises(ValueError, match="MPC_TILTMAX_AIR"):
        Params({"MPC_TILTMAX_AIR": 90.0})
    assert p.get("MIS_TAKEOFF_ALT") == 3.0           # a refused write leaves the old value
