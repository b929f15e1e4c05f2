"""Offboard control: the companion's setpoint stream, checked and clamped on arrival, flown in OFFBOARD.

Contracts (PX4's, as MAVSDK relies on them):

- Setpoints are accepted while disarmed and in any mode, so the stream can exist before OFFBOARD is selected;
  they move nothing until then. The newest one is flown until the next.
- The stream is alive while the newest setpoint is at most 0.5 s old (faster than 2 Hz), judged by age as PX4
  does, so one fresh setpoint before the mode switch is enough. ``lost()`` says when the silence has passed
  COM_OF_LOSS_T; the commander picks the action (COM_OBL_RC_ACT). Times are sim seconds.
- Refused: NaN/inf in a used field, nothing to control, a position beyond 50 km / 10 km of the origin or below
  the ground. Clamped (and said so): velocity to MPC_XY_VEL_MAX / MPC_Z_VEL_MAX_UP / MPC_Z_VEL_MAX_DN,
  acceleration to MPC_ACC_HOR, yaw rate to MC_YAWRATE_MAX.
- Body-frame velocity and acceleration stay in the body frame and are rotated by the current yaw at every
  control step, so a command means the same whenever it arrives (lockstep flights repeat exactly). A body-frame
  position is an offset from where the vehicle is when it arrives.
"""
from __future__ import annotations

import math
from typing import Callable

from sim_bridge import control
from sim_bridge.params import Params
from sim_bridge.position_control import NAN3, Constraints, ControlSetpoint
from sim_bridge.setpoints import (Frame, OffboardSetpoint, PositionNed, TrajectorySetpoint, VelocityBody,
                                  VelocityNed)

NAN = math.nan
STREAM_MIN_HZ = 2.0            # offboard needs setpoints faster than this
_NONE = ControlSetpoint(NAN3, NAN3, NAN3, NAN, NAN)


def _fields(sp) -> tuple | None:
    """(position, velocity, acceleration, yaw, yaw_rate, frame) of any setpoint, None unused, as a
    TrajectorySetpoint holds them (without making one: this runs for every setpoint of the stream)."""
    if isinstance(sp, VelocityBody):
        return None, (sp.vx, sp.vy, sp.vz), None, None, sp.yaw_rate, Frame.BODY
    if isinstance(sp, VelocityNed):
        return None, (sp.north, sp.east, sp.down), None, None, sp.yaw_rate, Frame.NED
    if isinstance(sp, PositionNed):
        return (sp.north, sp.east, sp.down), None, None, sp.yaw, None, Frame.NED
    if isinstance(sp, TrajectorySetpoint):
        return sp.position, sp.velocity, sp.acceleration, sp.yaw, sp.yaw_rate, sp.frame
    return None


def setpoint_body(sp) -> tuple[float, float, float, float] | None:
    """(vx, vy, vz, yaw_rate) of a setpoint in its own frame (yaw_rate NaN when unused); None when it carries
    no velocity: what ``Offboard.last_body`` keeps, and what a lockstep frame compares with its ack's."""
    fields = _fields(sp)
    if fields is None or fields[1] is None:
        return None
    (vx, vy, vz), rate = fields[1], fields[4]
    return float(vx), float(vy), float(vz), NAN if rate is None else float(rate)


def _vec3(v) -> tuple[float, float, float] | None:
    """Three finite floats, or None."""
    try:
        a = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        return None
    if len(a) != 3 or not all(math.isfinite(x) for x in a):
        return None
    return a


def _finite(x) -> float | None:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def rotate_yaw(yaw: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """Yawed body frame to NED."""
    c, sn = math.cos(yaw), math.sin(yaw)
    return c * x - sn * y, sn * x + c * y, z


class Offboard:
    """The newest accepted setpoint (NED, or the yawed body frame), its sim time, and the heading OFFBOARD holds."""

    def __init__(self, params: Params):
        self.params = params
        self.t_last = -math.inf            # sim time of the newest accepted setpoint
        self._sp = _NONE
        self._body = False
        self._raw: tuple[float, float, float, float] | None = None
        self._yaw_hold = 0.0

    # -- the stream -----------------------------------------------------------------------------

    def alive(self, t: float) -> bool:
        return t - self.t_last <= 1.0 / STREAM_MIN_HZ

    def lost(self, t: float) -> bool:
        """Silent for longer than COM_OF_LOSS_T."""
        return t - self.t_last > self.params.get("COM_OF_LOSS_T")

    def last_body(self) -> tuple[float, float, float, float] | None:
        """(vx, vy, vz, yaw_rate) of the newest setpoint exactly as received (its own frame, before rotation and
        clamping; yaw_rate NaN when unused); None before any, or when it carried no velocity."""
        return self._raw

    def accept(self, setpoint: OffboardSetpoint, state: Callable[[], tuple], t: float) -> tuple[bool, str]:
        """Check, clamp and keep a setpoint arriving at sim time t; ``state()`` is the vehicle's raw state, read
        only for a body-frame position (the stream's velocity setpoints skip the airframe's dozen reads)."""
        fields = _fields(setpoint)
        if fields is None:
            return False, ("setpoint refused: expected VelocityBody, VelocityNed, PositionNed or "
                           f"TrajectorySetpoint, got {type(setpoint).__name__}")
        position, velocity, acceleration, yaw, yaw_rate, frame = fields
        if not isinstance(frame, Frame):
            return False, f"setpoint refused: frame must be a setpoints.Frame, got {frame!r}"
        if position is None and velocity is None and acceleration is None:
            return False, "setpoint refused: it must use position, velocity or acceleration"
        vecs = {}
        for name, value in (("position", position), ("velocity", velocity), ("acceleration", acceleration)):
            if value is not None:
                v = _vec3(value)
                if v is None:
                    return False, f"setpoint refused: {name} must be 3 finite numbers, got {value!r}"
                vecs[name] = v
        scalars = {}
        for name, value in (("yaw", yaw), ("yaw_rate", yaw_rate)):
            if value is not None:
                x = _finite(value)
                if x is None:
                    return False, f"setpoint refused: {name} must be a finite number, got {value!r}"
                scalars[name] = x
        p = self.params
        notes = []
        body = frame is Frame.BODY
        pos = vecs.get("position", NAN3)
        vel = vecs.get("velocity", NAN3)
        acc = vecs.get("acceleration", NAN3)
        if "position" in vecs:
            if body:
                s = state()
                dn, de, dd = rotate_yaw(s[8], *pos)
                pos = (s[0] + dn, s[1] + de, s[2] + dd)
            if max(abs(pos[0]), abs(pos[1])) > 50_000.0 or not -10_000.0 <= pos[2] <= 0.5:
                return False, f"setpoint refused: position {pos!r} is outside 50 km / 10 km of home or below ground"
        if "velocity" in vecs:
            lim = control.limit_velocity(vel, p.get("MPC_XY_VEL_MAX"), p.get("MPC_Z_VEL_MAX_UP"),
                                         p.get("MPC_Z_VEL_MAX_DN"))
            if lim != vel:
                notes.append("velocity clamped")
            vel = lim
        if "acceleration" in vecs:
            a_max = p.get("MPC_ACC_HOR")
            h = math.hypot(acc[0], acc[1])
            an, ae, ad = acc
            if h > a_max:
                an, ae = an * a_max / h, ae * a_max / h
            ad = max(-a_max, min(a_max, ad))
            if (an, ae, ad) != acc:
                notes.append("acceleration clamped")
            acc = (an, ae, ad)
        rate = scalars.get("yaw_rate", NAN)
        if "yaw_rate" in scalars:
            r_max = math.radians(p.get("MC_YAWRATE_MAX"))
            if abs(rate) > r_max:
                rate = math.copysign(r_max, rate)
                notes.append("yaw rate clamped")
        yaw = control.wrap_pi(scalars["yaw"]) if "yaw" in scalars else NAN
        self._sp = ControlSetpoint(pos, vel, acc, yaw, rate)
        self._body = body
        self._raw = setpoint_body(setpoint)
        self.t_last = t
        return True, "accepted" + (f" ({', '.join(notes)})" if notes else "")

    # -- flying it ------------------------------------------------------------------------------

    def on_activation(self, yaw: float) -> None:
        """Entering OFFBOARD at heading yaw (rad): held while setpoints carry neither yaw nor yaw rate."""
        self._yaw_hold = yaw

    def on_active(self, s: tuple) -> tuple[ControlSetpoint, Constraints]:
        """This outer step's setpoint in NED, and the offboard speed limits."""
        p = self.params
        sp = self._sp
        vel, acc, yaw, rate = sp.velocity, sp.acceleration, sp.yaw, sp.yaw_rate
        if self._body:
            vel, acc = rotate_yaw(s[8], *vel), rotate_yaw(s[8], *acc)
        if yaw != yaw and rate != rate:
            yaw = self._yaw_hold
        elif yaw == yaw:
            self._yaw_hold = yaw
        else:
            self._yaw_hold = s[8]
        return (ControlSetpoint(sp.position, vel, acc, yaw, rate),
                Constraints(p.get("MPC_XY_VEL_MAX"), p.get("MPC_Z_VEL_MAX_UP"), p.get("MPC_Z_VEL_MAX_DN"),
                            math.radians(p.get("MC_YAWRATE_MAX"))))
