"""PX4-style commander and multicopter controller running in-process on the F450, one call per physics tick.

It does what a companion computer expects from PX4 over MAVLink: modes with PX4 custom_mode numbers, arming
with pre-arm checks and auto-disarm, takeoff / Hold / Land / RTL, an offboard setpoint stream with its loss
failsafe, and crash detection. The MAVLink endpoint maps messages onto these methods; nothing here knows MAVLink.
Position and velocity loops run at about 50 Hz, attitude and rates at the physics rate.
"""
from __future__ import annotations

import math
from enum import IntEnum
from typing import Callable

import numpy as np

from sim_bridge import control
from sim_bridge.params import Params
from sim_bridge.vehicle import F450, RATE_SCALE, VehicleState

NAN = math.nan
OUTER_HZ = 50.0
IDLE_THROTTLE = 0.1            # armed on the ground: props spinning, no lift
CRASH_IMPACT_MPS = 2.0
CRASH_TILT_DEG = 80.0
STREAM_MIN_HZ = 2.0            # offboard needs setpoints faster than this
HOLD_CAPTURE_MPS = 0.3         # Hold brakes first and fixes its point once slower than this
LAND_DETECT_S = 0.3

FRAME_LOCAL_NED = 1
FRAME_BODY_NED = 8
_IGNORE_POS, _IGNORE_VEL, _IGNORE_ACC = 0b111, 0b111 << 3, 0b111 << 6
_IGNORE_YAW, _IGNORE_YAW_RATE = 1 << 10, 1 << 11


class Mode(IntEnum):
    """PX4 custom_mode = main_mode << 16 | sub_mode << 24."""
    MANUAL = 1 << 16
    ALTCTL = 2 << 16
    POSCTL = 3 << 16
    AUTO_READY = 4 << 16 | 1 << 24
    AUTO_TAKEOFF = 4 << 16 | 2 << 24
    AUTO_LOITER = 4 << 16 | 3 << 24
    AUTO_MISSION = 4 << 16 | 4 << 24
    AUTO_RTL = 4 << 16 | 5 << 24
    AUTO_LAND = 4 << 16 | 6 << 24
    OFFBOARD = 6 << 16
    STABILIZED = 7 << 16


_REFUSED_MODES = {Mode.MANUAL: "needs an RC link", Mode.ALTCTL: "needs an RC link",
                  Mode.STABILIZED: "needs an RC link", Mode.AUTO_MISSION: "no mission uploaded",
                  Mode.AUTO_READY: "not selectable"}
_LOSS_ACTIONS = {0: Mode.POSCTL, 1: Mode.POSCTL, 2: Mode.POSCTL, 3: Mode.AUTO_RTL, 4: Mode.AUTO_LAND,
                 5: Mode.AUTO_LOITER}


def _vec3(name: str, v) -> tuple[float, float, float] | None:
    """Three finite floats, or None with the problem left to the caller."""
    try:
        a = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        return None
    if len(a) != 3 or not all(math.isfinite(x) for x in a):
        return None
    return a


def _rotate_yaw(yaw: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """Body (yaw-only) to NED, as PX4 reads BODY_NED offboard setpoints."""
    c, sn = math.cos(yaw), math.sin(yaw)
    return c * x - sn * y, sn * x + c * y, z


class Autopilot:
    """Commander + position/attitude control for one F450; ``step()`` advances physics by one tick."""

    def __init__(self, vehicle: F450, params: Params | None = None,
                 on_event: Callable[[float, str], None] | None = None):
        self.vehicle = vehicle
        self.params = params if params is not None else Params()
        self.on_event = on_event
        self.events: list[tuple[float, str]] = []
        self.home_ned = np.zeros(3)                # where it armed on the ground; RTL and HOME_POSITION use it
        self._div = max(1, round(vehicle.rate_hz / OUTER_HZ))
        self._odt = self._div * vehicle.dt
        self._clear()

    def _clear(self) -> None:
        s = self.vehicle.raw()
        self.mode = Mode.AUTO_LOITER
        self.armed = False
        self.crashed = False
        self.crash_reason = ""
        self._tick = 0
        self._landed = self.vehicle.on_ground()
        self._prev_on_ground = self._landed
        self._prev_vd = s[5]
        self._last_good = s
        self._land_cond_t = NAN
        self._landed_t = self.vehicle.time_s
        self._armed_t = 0.0
        self._has_flown = False
        self._reset_integrators()
        self._prev_vel = (s[3], s[4], s[5])
        self._att_sp = (0.0, 0.0, s[8], 0.0, 0.0)     # roll, pitch, yaw_sp, yaw_rate_ff, vertical thrust
        self._inner = self._inner_gains(0.0)
        self._target = (s[0], s[1], s[2])
        self._target_yaw = s[8]
        self._hold_pending = False
        self._rtl_phase = ""
        self._rtl_alt = 0.0
        self._takeoff_alt = self.params.get("MIS_TAKEOFF_ALT")
        # offboard setpoint, already in NED: position, velocity, acceleration, yaw, yaw rate (NaN = unused)
        self._sp = ((NAN,) * 3, (NAN,) * 3, (NAN,) * 3, NAN, NAN)
        self._sp_body = False
        self._sp_t = -math.inf
        self._sp_raw: tuple[float, float, float, float] | None = None

    def _reset_integrators(self) -> None:
        self._vel_i = (0.0, 0.0, 0.0)
        self._yaw_i = 0.0

    # -- public state -----------------------------------------------------------------------------

    def state(self) -> VehicleState:
        return self.vehicle.state()

    @property
    def landed(self) -> bool:
        return self._landed

    @property
    def landed_state(self) -> int:
        """MAV_LANDED_STATE: 1 ON_GROUND, 2 IN_AIR, 3 TAKEOFF, 4 LANDING."""
        if self._landed or (not self.armed and self.vehicle.on_ground()):
            return 1
        if self.mode == Mode.AUTO_TAKEOFF:
            return 3
        if self.mode == Mode.AUTO_LAND or (self.mode == Mode.AUTO_RTL and self._rtl_phase == "land"):
            return 4
        return 2

    def stream_alive(self) -> bool:
        """A setpoint came within the last 0.5 s of sim time (a stream faster than 2 Hz, judged as PX4 does: by
        the age of the newest setpoint, so one fresh setpoint before the mode switch is enough)."""
        return self.vehicle.time_s - self._sp_t <= 1.0 / STREAM_MIN_HZ

    @property
    def prearm_failures(self) -> list[str]:
        out = []
        if self.crashed:
            out.append(f"crashed ({self.crash_reason}); reset the vehicle first")
        s = self.vehicle.raw()
        if not all(math.isfinite(x) for x in s):
            out.append("vehicle state is not finite")
        else:
            tilt = math.degrees(math.acos(max(-1.0, min(1.0, math.cos(s[6]) * math.cos(s[7])))))
            limit = self.params.get("COM_ARM_TILT_MAX")
            if tilt > limit:
                out.append(f"tilt {tilt:.0f} deg exceeds COM_ARM_TILT_MAX {limit:g} deg")
        if not self.vehicle.on_ground():
            out.append("vehicle is not on the ground (arm with force to arm in the air)")
        if self.mode == Mode.OFFBOARD and not self.stream_alive():
            out.append("OFFBOARD selected but no setpoint stream")
        return out

    # -- commands ---------------------------------------------------------------------------------

    def arm(self, force: bool = False) -> tuple[bool, str]:
        """Arm after the pre-arm checks; force only skips the on-the-ground check (arming in the air)."""
        if self.armed:
            return True, "already armed"
        fails = self.prearm_failures
        if force:
            fails = [f for f in fails if not f.startswith("vehicle is not on the ground")]
        if fails:
            return False, "arming refused: " + "; ".join(fails)
        if self.mode in (Mode.AUTO_LAND, Mode.AUTO_RTL) and self.vehicle.on_ground():
            self._set_mode(Mode.AUTO_LOITER)       # a finished Land / RTL must not launch on arming
        self.armed = True
        s = self.vehicle.raw()
        if self.vehicle.on_ground():                # PX4 sets home where it arms on the ground
            self.home_ned = np.array([s[0], s[1], 0.0])
        self._armed_t = self.vehicle.time_s
        self._has_flown = False
        self._landed = self.vehicle.on_ground()
        self._landed_t = self._armed_t
        self._land_cond_t = NAN
        self._reset_integrators()
        self._event("armed")
        if self.mode in (Mode.AUTO_LOITER, Mode.POSCTL):
            self._begin_hold(s, pending=not self._landed)
        elif self.mode == Mode.AUTO_TAKEOFF:
            self._begin_takeoff(s, -self._takeoff_alt)
        return True, "armed"

    def disarm(self, force: bool = False) -> tuple[bool, str]:
        if not self.armed:
            return True, "already disarmed"
        if not self._landed and not force:
            return False, "disarm refused: vehicle is in the air (use force)"
        self._disarm("commanded" + (" (forced)" if force else ""))
        return True, "disarmed"

    def set_mode(self, custom_mode: int) -> tuple[bool, str]:
        try:
            mode = Mode(int(custom_mode))
        except (ValueError, TypeError):
            return False, f"unknown custom_mode {custom_mode!r}"
        if mode in _REFUSED_MODES:
            return False, f"mode {mode.name} refused: {_REFUSED_MODES[mode]}"
        if mode == Mode.AUTO_TAKEOFF:
            return self.takeoff()
        if mode == Mode.AUTO_LAND:
            return self.land()
        if mode == Mode.AUTO_RTL:
            return self.return_to_launch()
        if mode == Mode.AUTO_LOITER:
            return self.hold()
        if mode == Mode.POSCTL:
            return self._enter_hold_like(Mode.POSCTL)
        # OFFBOARD
        if self.crashed:
            return False, "mode OFFBOARD refused: crashed"
        if not self.stream_alive():
            return False, "mode OFFBOARD refused: no offboard setpoint stream (> 2 Hz)"
        if self.mode != Mode.OFFBOARD:
            self._target_yaw = self.vehicle.raw()[8]
            self._set_mode(Mode.OFFBOARD)
        return True, "OFFBOARD"

    def takeoff(self, altitude_m: float | None = None) -> tuple[bool, str]:
        """AUTO.TAKEOFF to altitude_m above home (MIS_TAKEOFF_ALT by default), then Hold."""
        if self.crashed:
            return False, "takeoff refused: crashed"
        spec = self.params.spec("MIS_TAKEOFF_ALT")
        if altitude_m is None:
            alt = self.params.get("MIS_TAKEOFF_ALT")
        else:
            try:
                alt = float(altitude_m)
            except (TypeError, ValueError):
                return False, f"takeoff refused: altitude must be a number, got {altitude_m!r}"
            if not math.isfinite(alt) or not spec.lo <= alt <= spec.hi:
                return False, f"takeoff refused: altitude must be in [{spec.lo:g}, {spec.hi:g}] m, got {altitude_m!r}"
        self._takeoff_alt = alt
        self._set_mode(Mode.AUTO_TAKEOFF)
        if self.armed:
            self._begin_takeoff(self.vehicle.raw(), -alt)
        return True, f"taking off to {alt:g} m"

    def land(self) -> tuple[bool, str]:
        if self.crashed:
            return False, "land refused: crashed"
        if self.mode == Mode.AUTO_LAND:
            return True, "landing"
        self._set_mode(Mode.AUTO_LAND)
        self._begin_hold(self.vehicle.raw(), pending=True)
        return True, "landing"

    def return_to_launch(self) -> tuple[bool, str]:
        if self.crashed:
            return False, "RTL refused: crashed"
        if self.mode == Mode.AUTO_RTL:
            return True, "returning"
        s = self.vehicle.raw()
        self._set_mode(Mode.AUTO_RTL)
        self._begin_hold(s, pending=True)
        self._rtl_phase = "climb"
        self._rtl_alt = min(s[2], -self.params.get("RTL_RETURN_ALT"))
        return True, "returning"

    def hold(self) -> tuple[bool, str]:
        return self._enter_hold_like(Mode.AUTO_LOITER)

    def _enter_hold_like(self, mode: Mode) -> tuple[bool, str]:
        if self.crashed:
            return False, f"mode {mode.name} refused: crashed"
        if self.mode != mode:
            self._set_mode(mode)
            self._begin_hold(self.vehicle.raw(), pending=True)
        return True, mode.name

    def set_offboard_setpoint(self, frame: int, type_mask: int, position=(NAN,) * 3, velocity=(NAN,) * 3,
                              acceleration=(NAN,) * 3, yaw: float = NAN, yaw_rate: float = NAN) -> tuple[bool, str]:
        """SET_POSITION_TARGET_LOCAL_NED: store the setpoint (NED) stamped with sim time.

        Frame 1 LOCAL_NED or 8 BODY_NED (vectors rotated by the current yaw, a position taken relative to the
        current position); a set type_mask bit ignores that field. Accepted while disarmed so the stream can
        exist before OFFBOARD is selected; it moves nothing until then.
        """
        if frame not in (FRAME_LOCAL_NED, FRAME_BODY_NED):
            return False, f"setpoint refused: frame {frame!r} not supported (1 LOCAL_NED, 8 BODY_NED)"
        if isinstance(type_mask, bool) or not isinstance(type_mask, (int, np.integer)) or not 0 <= type_mask <= 0xFFFF:
            return False, f"setpoint refused: type_mask must be an integer in [0, 65535], got {type_mask!r}"
        use_pos = (type_mask & _IGNORE_POS) != _IGNORE_POS
        use_vel = (type_mask & _IGNORE_VEL) != _IGNORE_VEL
        use_acc = (type_mask & _IGNORE_ACC) != _IGNORE_ACC
        use_yaw = not type_mask & _IGNORE_YAW
        use_rate = not type_mask & _IGNORE_YAW_RATE
        if not (use_pos or use_vel or use_acc):
            return False, "setpoint refused: type_mask must use position, velocity or acceleration"
        fields = {}
        for name, used, value in (("position", use_pos, position), ("velocity", use_vel, velocity),
                                  ("acceleration", use_acc, acceleration)):
            if used:
                v = _vec3(name, value)
                if v is None:
                    return False, f"setpoint refused: {name} must be 3 finite numbers, got {value!r}"
                fields[name] = v
        scalars = {}
        for name, used, value in (("yaw", use_yaw, yaw), ("yaw_rate", use_rate, yaw_rate)):
            if used:
                try:
                    x = float(value)
                except (TypeError, ValueError):
                    x = NAN
                if not math.isfinite(x):
                    return False, f"setpoint refused: {name} must be a finite number, got {value!r}"
                scalars[name] = x
        s = self.vehicle.raw()
        p = self.params
        notes = []
        pos = fields.get("position", (NAN,) * 3)
        vel = fields.get("velocity", (NAN,) * 3)
        acc = fields.get("acceleration", (NAN,) * 3)
        # BODY_NED velocity and acceleration stay in the body frame and are rotated by the current yaw every
        # control step, so a command means the same whenever it arrives (lockstep flights repeat exactly).
        self._sp_body = frame == FRAME_BODY_NED
        if self._sp_body and use_pos:
            dn, de, dd = _rotate_yaw(s[8], *pos)
            pos = (s[0] + dn, s[1] + de, s[2] + dd)
        if use_pos and (max(abs(pos[0]), abs(pos[1])) > 50_000.0 or not -10_000.0 <= pos[2] <= 0.5):
            return False, f"setpoint refused: position {pos!r} is outside 50 km / 10 km of home or below ground"
        if use_vel:
            lim = control.limit_velocity(vel, p.get("MPC_XY_VEL_MAX"), p.get("MPC_Z_VEL_MAX_UP"),
                                         p.get("MPC_Z_VEL_MAX_DN"))
            if lim != vel:
                notes.append("velocity clamped")
            vel = lim
        if use_acc:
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
        if use_rate:
            r_max = math.radians(p.get("MC_YAWRATE_MAX"))
            if abs(rate) > r_max:
                rate = math.copysign(r_max, rate)
                notes.append("yaw rate clamped")
        yaw_sp = control.wrap_pi(scalars["yaw"]) if use_yaw else NAN
        self._sp = (pos, vel, acc, yaw_sp, rate)
        if use_vel:
            v_in = fields["velocity"]
            self._sp_raw = (v_in[0], v_in[1], v_in[2], scalars.get("yaw_rate", NAN))
        else:
            self._sp_raw = None
        self._sp_t = self.vehicle.time_s
        return True, "accepted" + (f" ({', '.join(notes)})" if notes else "")

    def last_setpoint_body(self) -> tuple[float, float, float, float] | None:
        """(vx, vy, vz, yaw_rate) of the last accepted setpoint exactly as received (its own frame, before
        rotation and clamping; yaw_rate NaN when unused); None before any, or when it carried no velocity."""
        return self._sp_raw

    def reset(self, pos_ned=(0.0, 0.0, 0.0), yaw_rad: float = 0.0, vel_ned=(0.0, 0.0, 0.0),
              armed: bool = False) -> None:
        """Put the vehicle somewhere new and start the commander afresh (crash cleared, Hold).

        With armed=True the vehicle is armed at once and holds where it was put (data generation in the air).
        """
        self.vehicle.reset(pos_ned, yaw_rad, vel_ned)
        self._clear()
        self._event(f"reset at {tuple(round(float(x), 2) for x in pos_ned)}")
        if armed:
            ok, why = self.arm(force=True)
            if not ok:
                raise RuntimeError(why)

    # -- the tick ---------------------------------------------------------------------------------

    def step(self) -> None:
        """One physics tick: crash checks, (every few ticks) failsafes, modes and the outer loops, then the
        attitude loop and the F450."""
        v = self.vehicle
        s = v.raw()
        og = v.on_ground()
        if not self.crashed:
            self._check_crash(s, og)
            if self.crashed:
                s = v.raw()
        self._prev_on_ground, self._prev_vd = og, s[5]
        if self._tick % self._div == 0:
            self._outer(s, og)
        self._tick += 1
        if self.armed and not self._landed:
            roll_sp, pitch_sp, yaw_sp, rate_ff, up = self._att_sp
            k_roll, k_pitch, k_yaw, rp_max, yaw_max, k_yaw_i, hover, thr_min, thr_max, tilt_lim = self._inner
            thr = control.collective(up, s[6], s[7], hover, thr_min, thr_max, tilt_lim)
            pr, qr, rr = control.attitude_to_rates(roll_sp, pitch_sp, yaw_sp, rate_ff, s[6], s[7], s[8],
                                                   k_roll, k_pitch, k_yaw, rp_max, yaw_max)
            yi = self._yaw_i + k_yaw_i * (rr - s[11]) * v.dt
            self._yaw_i = yi = -0.3 if yi < -0.3 else 0.3 if yi > 0.3 else yi
            v.set_controls(pr / RATE_SCALE, qr / RATE_SCALE, (rr + yi) / RATE_SCALE, thr)
        elif self.armed:
            v.set_controls(0.0, 0.0, 0.0, IDLE_THROTTLE)
        else:
            v.set_controls(0.0, 0.0, 0.0, 0.0)
        v.step()

    def _inner_gains(self, yaw_rate_max: float) -> tuple[float, ...]:
        """Attitude-loop gains, read from the parameters once per outer tick."""
        p = self.params
        rp_max = min(RATE_SCALE, math.radians(min(p.get("MC_ROLLRATE_MAX"), p.get("MC_PITCHRATE_MAX"))))
        return (p.get("MC_ROLL_P"), p.get("MC_PITCH_P"), p.get("MC_YAW_P"), rp_max, min(RATE_SCALE, yaw_rate_max),
                p.get("MC_YAWRATE_I"), p.get("MPC_THR_HOVER"), p.get("MPC_THR_MIN"), p.get("MPC_THR_MAX"),
                math.radians(p.get("MPC_TILTMAX_AIR") + 10.0))

    def _check_crash(self, s: tuple, og: bool) -> None:
        if not math.isfinite(sum(s)):
            g = self._last_good
            self.vehicle.reset((g[0], g[1], min(0.0, g[2])), g[8])
            self._crash("non-finite vehicle state")
            return
        self._last_good = s
        tilt_cos = math.cos(s[6]) * math.cos(s[7])
        if tilt_cos < math.cos(math.radians(CRASH_TILT_DEG)):
            self._crash(f"tilt {math.degrees(math.acos(max(-1.0, tilt_cos))):.0f} deg")
        elif og and not self._prev_on_ground and self._prev_vd > CRASH_IMPACT_MPS:
            self._crash(f"ground impact at {self._prev_vd:.1f} m/s")

    def _crash(self, reason: str) -> None:
        self.crashed = True
        self.crash_reason = reason
        self._event(f"crash: {reason}")
        if self.armed:
            self._disarm("crash")

    # -- outer loop: commander and position/velocity control ----------------------------------------

    def _outer(self, s: tuple, og: bool) -> None:
        p = self.params
        t = self.vehicle.time_s
        if not self.armed:
            self._landed = og
            self._reset_integrators()
            return
        if og is False and s[2] < -0.2:
            self._has_flown = True
        if self.mode == Mode.OFFBOARD and t - self._sp_t > p.get("COM_OF_LOSS_T"):
            act = _LOSS_ACTIONS[int(p.get("COM_OBL_RC_ACT"))]
            self._event(f"failsafe: offboard setpoints lost for {t - self._sp_t:.2f} s -> {act.name}")
            if act == Mode.AUTO_LAND:
                self.land()
            elif act == Mode.AUTO_RTL:
                self.return_to_launch()
            else:
                self._enter_hold_like(act)
        if self._landed:
            if self._has_flown:
                limit = p.get("COM_DISARM_LAND")
                why = "landed"
            else:
                limit = p.get("COM_DISARM_PRFLT")
                why = "no takeoff after arming"
            if limit >= 0.0 and t - max(self._landed_t, self._armed_t) >= limit:
                self._disarm(f"auto: {why}")
                return

        pos_sp, vel_ff, acc_ff, yaw_sp, rate_ff, lim = self._mode_setpoint(s)
        vxy_max, vup, vdn, yaw_rate_max = lim
        self._inner = self._inner_gains(yaw_rate_max)
        pos = (s[0], s[1], s[2])
        vel = (s[3], s[4], s[5])
        vel_sp = control.position_to_velocity(pos, pos_sp, vel_ff, p.get("MPC_XY_P"), p.get("MPC_Z_P"))
        vel_sp = control.limit_velocity(vel_sp, vxy_max, vup, vdn)
        climb = (vel_sp[2] < -0.2) if vel_sp[2] == vel_sp[2] else (acc_ff[2] == acc_ff[2] and acc_ff[2] < -0.5)

        if self._landed:
            if not climb:
                self._reset_integrators()
                self._prev_vel = vel
                return
            self._landed = False
            self._land_cond_t = NAN
            self._event("takeoff: leaving the ground")
        elif og and not climb and abs(s[5]) < 0.3 and math.hypot(s[3], s[4]) < 0.5:
            if self._land_cond_t != self._land_cond_t:
                self._land_cond_t = t
            elif t - self._land_cond_t >= LAND_DETECT_S:
                self._landed = True
                self._landed_t = t
                self._event("landed")
                self._reset_integrators()
                return
        else:
            self._land_cond_t = NAN

        odt = self._odt
        acc_meas = tuple((a - b) / odt for a, b in zip(vel, self._prev_vel))
        self._prev_vel = vel
        acc, vi = control.velocity_to_accel(
            vel_sp, vel, acc_meas, acc_ff, self._vel_i, odt,
            p.get("MPC_XY_VEL_P_ACC"), p.get("MPC_XY_VEL_I_ACC"), p.get("MPC_XY_VEL_D_ACC"),
            p.get("MPC_Z_VEL_P_ACC"), p.get("MPC_Z_VEL_I_ACC"), p.get("MPC_Z_VEL_D_ACC"))
        if og:
            vi = (0.0, 0.0, vi[2])                 # friction, not wind: do not integrate it
        self._vel_i = vi
        roll_sp, pitch_sp, up = control.accel_to_attitude(acc, s[8], math.radians(p.get("MPC_TILTMAX_AIR")),
                                                          p.get("MPC_ACC_HOR") * 1.5)
        self._att_sp = (roll_sp, pitch_sp, yaw_sp, rate_ff, up)

    def _mode_setpoint(self, s: tuple):
        """(pos_sp, vel_ff, acc_ff, yaw_sp, yaw_rate_ff, (vxy_max, vup_max, vdn_max, yaw_rate_max)) for the mode."""
        p = self.params
        lim_xy, lim_up, lim_dn = p.get("MPC_XY_VEL_MAX"), p.get("MPC_Z_VEL_MAX_UP"), p.get("MPC_Z_VEL_MAX_DN")
        yaw_auto = math.radians(p.get("MPC_YAWRAUTO_MAX"))
        none3 = (NAN, NAN, NAN)
        mode = self.mode
        if mode == Mode.OFFBOARD:
            pos, vel, acc, yaw, rate = self._sp
            if self._sp_body:
                vel, acc = _rotate_yaw(s[8], *vel), _rotate_yaw(s[8], *acc)
            if yaw != yaw and rate != rate:
                yaw = self._target_yaw
            elif yaw == yaw:
                self._target_yaw = yaw
            else:
                self._target_yaw = s[8]
            return pos, vel, acc, yaw, rate, (lim_xy, lim_up, lim_dn, math.radians(p.get("MC_YAWRATE_MAX")))
        if mode == Mode.AUTO_TAKEOFF:
            tgt = self._target
            if abs(s[2] - tgt[2]) < p.get("NAV_MC_ALT_RAD"):
                self._event("takeoff complete")
                self._set_mode(Mode.AUTO_LOITER)
                self._hold_pending = False
            return tgt, none3, none3, self._target_yaw, 0.0, (lim_xy, p.get("MPC_TKO_SPEED"), lim_dn, yaw_auto)
        self._update_hold(s)
        n, e, d = self._target if not self._hold_pending else (NAN, NAN, NAN)
        yaw = self._target_yaw
        if mode == Mode.AUTO_LAND:
            return (n, e, NAN), (0.0, 0.0, p.get("MPC_LAND_SPEED")), none3, yaw, 0.0, \
                (lim_xy, lim_up, p.get("MPC_LAND_SPEED"), yaw_auto)
        if mode == Mode.AUTO_RTL:
            return self._rtl_setpoint(s, (n, e, d), yaw, yaw_auto)
        if self._hold_pending:
            return (NAN, NAN, NAN), (0.0, 0.0, 0.0), none3, yaw, 0.0, (lim_xy, lim_up, lim_dn, yaw_auto)
        return (n, e, d), none3, none3, yaw, 0.0, (lim_xy, lim_up, lim_dn, yaw_auto)

    def _rtl_setpoint(self, s: tuple, hold: tuple, yaw: float, yaw_auto: float):
        p = self.params
        none3 = (NAN, NAN, NAN)
        lim_xy, lim_up, lim_dn = p.get("MPC_XY_VEL_MAX"), p.get("MPC_Z_VEL_MAX_UP"), p.get("MPC_Z_VEL_MAX_DN")
        if self._rtl_phase == "climb":
            if self._hold_pending:
                return (NAN, NAN, self._rtl_alt), (0.0, 0.0, NAN), none3, yaw, 0.0, (lim_xy, lim_up, lim_dn, yaw_auto)
            if abs(s[2] - self._rtl_alt) < p.get("NAV_MC_ALT_RAD"):
                self._rtl_phase = "return"
                self._event("RTL: returning home")
            return (hold[0], hold[1], self._rtl_alt), none3, none3, yaw, 0.0, (lim_xy, lim_up, lim_dn, yaw_auto)
        hn, he = float(self.home_ned[0]), float(self.home_ned[1])
        if self._rtl_phase == "return":
            if math.hypot(s[0] - hn, s[1] - he) < p.get("NAV_ACC_RAD") and math.hypot(s[3], s[4]) < HOLD_CAPTURE_MPS:
                self._rtl_phase = "land"
                self._event("RTL: landing")
            return (hn, he, self._rtl_alt), none3, none3, yaw, 0.0, \
                (min(lim_xy, p.get("MPC_XY_CRUISE")), lim_up, lim_dn, yaw_auto)
        land = p.get("MPC_LAND_SPEED")
        return (hn, he, NAN), (0.0, 0.0, land), none3, yaw, 0.0, (lim_xy, lim_up, land, yaw_auto)

    # -- helpers ----------------------------------------------------------------------------------

    def _begin_hold(self, s: tuple, pending: bool) -> None:
        self._target = (s[0], s[1], s[2])
        self._target_yaw = s[8]
        self._hold_pending = pending

    def _update_hold(self, s: tuple) -> None:
        """Brake first, then fix the hold point where the vehicle stopped (PX4 Hold does not snap back)."""
        if self._hold_pending and math.hypot(s[3], s[4]) < HOLD_CAPTURE_MPS and abs(s[5]) < HOLD_CAPTURE_MPS:
            self._target = (s[0], s[1], s[2])
            self._hold_pending = False

    def _begin_takeoff(self, s: tuple, target_d: float) -> None:
        self._target = (s[0], s[1], min(target_d, 0.0))
        self._target_yaw = s[8]
        self._hold_pending = False

    def _set_mode(self, mode: Mode) -> None:
        if mode != self.mode:
            self.mode = mode
            self._event(f"mode {mode.name}")

    def _disarm(self, why: str) -> None:
        self.armed = False
        self._reset_integrators()
        self.vehicle.set_controls(0.0, 0.0, 0.0, 0.0)
        self._event(f"disarmed: {why}")

    def _event(self, text: str) -> None:
        t = self.vehicle.time_s
        self.events.append((t, text))
        if self.on_event is not None:
            self.on_event(t, text)
