"""PX4 parameters of the simulated autopilot: one table of names, units, defaults and ranges, and a checked store.

Names follow PX4 wherever PX4 has the parameter, so that ground stations and MAVSDK calls such as
``set_takeoff_altitude`` (PARAM_SET MIS_TAKEOFF_ALT) just work. Defaults are PX4's unless a comment says
why not. Rate limits stop at 42 deg/s because the F450's own rate loop saturates at 0.75 rad/s.
"""
from __future__ import annotations

import difflib
import math
import numbers
from dataclasses import dataclass


@dataclass(frozen=True)
class ParamSpec:
    name: str
    default: float
    lo: float
    hi: float
    unit: str
    description: str
    is_int: bool = False


PARAM_SPECS: tuple[ParamSpec, ...] = (
    # commander
    ParamSpec("MIS_TAKEOFF_ALT", 2.5, 0.5, 100.0, "m", "Takeoff altitude above home"),
    ParamSpec("COM_OF_LOSS_T", 1.0, 0.1, 60.0, "s", "Offboard setpoint silence before the loss failsafe"),
    ParamSpec("COM_OBL_RC_ACT", 5, 0, 5, "", "Offboard loss action: 0 Position, 1 Altitude, 2 Manual "
              "(all three hold position here), 3 Return, 4 Land, 5 Hold", is_int=True),
    ParamSpec("COM_DISARM_LAND", 2.0, -1.0, 20.0, "s", "Disarm this long after landing; negative disables"),
    ParamSpec("COM_DISARM_PRFLT", 10.0, -1.0, 60.0, "s", "Disarm when armed on the ground this long without "
              "taking off; negative disables"),
    ParamSpec("COM_ARM_TILT_MAX", 20.0, 5.0, 60.0, "deg", "Pre-arm check: largest tilt allowed for arming"),
    # multicopter position control (limits)
    ParamSpec("MPC_XY_VEL_MAX", 5.0, 0.5, 20.0, "m/s", "Horizontal speed limit (PX4 12; 5 suits the F450)"),
    ParamSpec("MPC_XY_CRUISE", 3.0, 0.5, 20.0, "m/s", "Horizontal speed in RTL (PX4 5)"),
    ParamSpec("MPC_Z_VEL_MAX_UP", 3.0, 0.5, 8.0, "m/s", "Climb speed limit"),
    ParamSpec("MPC_Z_VEL_MAX_DN", 1.5, 0.5, 4.0, "m/s", "Descent speed limit"),
    ParamSpec("MPC_TKO_SPEED", 1.5, 0.3, 5.0, "m/s", "Takeoff climb speed"),
    ParamSpec("MPC_LAND_SPEED", 0.7, 0.2, 2.0, "m/s", "Landing descent speed"),
    ParamSpec("MPC_ACC_HOR", 3.0, 0.5, 10.0, "m/s^2", "Horizontal acceleration limit (offboard acceleration "
              "setpoints and the velocity loop output)"),
    ParamSpec("MPC_TILTMAX_AIR", 35.0, 5.0, 60.0, "deg", "Largest tilt in flight (PX4 45; the F450's slow "
              "rate loop flies better at 35)"),
    ParamSpec("MPC_YAWRAUTO_MAX", 40.0, 5.0, 42.0, "deg/s", "Yaw rate limit in auto modes"),
    ParamSpec("MC_YAWRATE_MAX", 42.0, 5.0, 42.0, "deg/s", "Yaw rate limit, offboard setpoints included "
              "(PX4 200; the F450 rate loop tops out at 43)"),
    ParamSpec("MC_ROLLRATE_MAX", 42.0, 5.0, 42.0, "deg/s", "Roll rate limit (PX4 220)"),
    ParamSpec("MC_PITCHRATE_MAX", 42.0, 5.0, 42.0, "deg/s", "Pitch rate limit (PX4 220)"),
    ParamSpec("RTL_RETURN_ALT", 5.0, 1.0, 100.0, "m", "RTL climbs to at least this height above home (PX4 60)"),
    ParamSpec("NAV_ACC_RAD", 0.5, 0.05, 50.0, "m", "Horizontal acceptance radius (RTL arrival; PX4 10)"),
    ParamSpec("NAV_MC_ALT_RAD", 0.2, 0.05, 5.0, "m", "Vertical acceptance radius (takeoff, RTL climb; PX4 0.8)"),
    # controller gains
    ParamSpec("MPC_XY_P", 0.95, 0.0, 2.0, "1/s", "Horizontal position gain"),
    ParamSpec("MPC_Z_P", 1.0, 0.0, 2.0, "1/s", "Vertical position gain"),
    ParamSpec("MPC_XY_VEL_P_ACC", 1.8, 0.0, 5.0, "1/s", "Horizontal velocity P gain"),
    ParamSpec("MPC_XY_VEL_I_ACC", 0.4, 0.0, 5.0, "1/s^2", "Horizontal velocity I gain"),
    ParamSpec("MPC_XY_VEL_D_ACC", 0.2, 0.0, 2.0, "", "Horizontal velocity D gain"),
    ParamSpec("MPC_Z_VEL_P_ACC", 4.0, 0.0, 15.0, "1/s", "Vertical velocity P gain"),
    ParamSpec("MPC_Z_VEL_I_ACC", 2.0, 0.0, 5.0, "1/s^2", "Vertical velocity I gain"),
    ParamSpec("MPC_Z_VEL_D_ACC", 0.0, 0.0, 2.0, "", "Vertical velocity D gain"),
    ParamSpec("MPC_THR_HOVER", 0.418, 0.1, 0.8, "", "Hover collective (the F450 hovers at about 0.418)"),
    ParamSpec("MPC_THR_MIN", 0.12, 0.05, 0.5, "", "Lowest collective in flight"),
    ParamSpec("MPC_THR_MAX", 1.0, 0.5, 1.0, "", "Highest collective"),
    ParamSpec("MC_ROLL_P", 5.0, 0.0, 12.0, "1/s", "Roll angle gain (PX4 6.5)"),
    ParamSpec("MC_PITCH_P", 5.0, 0.0, 12.0, "1/s", "Pitch angle gain (PX4 6.5)"),
    ParamSpec("MC_YAW_P", 2.8, 0.0, 5.0, "1/s", "Yaw angle gain"),
    ParamSpec("MC_YAWRATE_I", 2.0, 0.0, 10.0, "1/s", "Yaw rate integrator on top of the F450's slow yaw loop"),
    # battery (PX4 SITL's battery_simulator; sim_bridge/battery.py)
    ParamSpec("BAT1_N_CELLS", 4, 1, 14, "", "Number of cells in series (PX4 SITL: 4)", is_int=True),
    ParamSpec("BAT1_V_CHARGED", 4.05, 3.0, 4.5, "V", "Cell voltage when full"),
    ParamSpec("BAT1_V_EMPTY", 3.6, 2.5, 4.0, "V", "Cell voltage when empty"),
    ParamSpec("SIM_BAT_DRAIN", 60.0, 1.0, 86400.0, "s", "Armed time to drain the simulated battery from full to "
              "SIM_BAT_MIN_PCT"),
    ParamSpec("SIM_BAT_MIN_PCT", 50.0, 0.0, 100.0, "%", "The simulated battery drains no lower than this"),
)

_BY_NAME = {s.name: s for s in PARAM_SPECS}


def unknown_parameter(name: str) -> str:
    """The error for a name not in PARAM_SPECS, with the nearest names."""
    near = difflib.get_close_matches(name, list(_BY_NAME), n=3)
    hint = f"; did you mean {' or '.join(near)}?" if near else "; sim_bridge/params.py lists them"
    return f"unknown parameter {name!r}{hint}"


class Params:
    """Parameter store: every write is checked against PARAM_SPECS; reads are plain dict lookups."""

    def __init__(self, overrides: dict[str, float] | None = None):
        self._values = {s.name: float(s.default) for s in PARAM_SPECS}
        for name, value in (overrides or {}).items():
            if name not in _BY_NAME:
                raise ValueError(unknown_parameter(name))
            self.set(name, value)

    def spec(self, name: str) -> ParamSpec:
        try:
            return _BY_NAME[name]
        except KeyError:
            raise KeyError(unknown_parameter(name)) from None

    def get(self, name: str) -> float:
        try:
            return self._values[name]
        except KeyError:
            raise KeyError(unknown_parameter(name)) from None

    def set(self, name: str, value: float) -> float:
        spec = self.spec(name)
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ValueError(f"parameter {name} must be a number, got {value!r}")
        v = float(value)
        if not math.isfinite(v):
            raise ValueError(f"parameter {name} must be finite, got {value!r}")
        if spec.is_int:
            if v != round(v):
                raise ValueError(f"parameter {name} must be an integer, got {value!r}")
            v = float(round(v))
        if not spec.lo <= v <= spec.hi:
            unit = f" {spec.unit}" if spec.unit else ""
            raise ValueError(f"parameter {name} must be in [{spec.lo:g}, {spec.hi:g}]{unit}, got "
                             f"{f'{v:g}' if spec.is_int else repr(v)}")
        self._values[name] = v
        return v

    def names(self) -> list[str]:
        return [s.name for s in PARAM_SPECS]
