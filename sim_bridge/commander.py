"""The commander (PX4 commander): modes, arming with pre-arm checks, auto-disarm, failsafes, crash detection.

Every command answers ``(ok, reason)``. Contracts:

- Arming needs: no crash, a finite level-enough state (COM_ARM_TILT_MAX), the vehicle on the ground (unless
  forced: arming in the air) and, in OFFBOARD, a live setpoint stream. Home is where it arms on the ground.
- Auto-disarm: landed for COM_DISARM_LAND after a flight, or COM_DISARM_PRFLT after arming without taking off
  (negative disables).
- Offboard loss: silence for COM_OF_LOSS_T in OFFBOARD triggers COM_OBL_RC_ACT (0-2 hold position in POSCTL,
  3 Return, 4 Land, 5 Hold).
- Crash: ground impact faster than 2 m/s, tilt beyond 80 deg, or a non-finite state (the vehicle is put back
  where it last was finite). It disarms and blocks arming until the Autopilot is reset.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from sim_bridge.land_detector import LandDetector
from sim_bridge.navigator import Navigator
from sim_bridge.offboard import Offboard
from sim_bridge.params import Params
from sim_bridge.vehicle import F450
from sim_bridge.vehicle_status import Mode, VehicleStatus

CRASH_IMPACT_MPS = 2.0
CRASH_TILT_DEG = 80.0
_CRASH_TILT_COS = math.cos(math.radians(CRASH_TILT_DEG))
HAS_FLOWN_M = 0.2              # in the air and this high above the origin: a flight, for auto-disarm

_REFUSED_MODES = {Mode.MANUAL: "needs an RC link", Mode.ALTCTL: "needs an RC link",
                  Mode.STABILIZED: "needs an RC link", Mode.AUTO_MISSION: "no mission uploaded",
                  Mode.AUTO_READY: "not selectable"}
_LOSS_ACTIONS = {0: Mode.POSCTL, 1: Mode.POSCTL, 2: Mode.POSCTL, 3: Mode.AUTO_RTL, 4: Mode.AUTO_LAND,
                 5: Mode.AUTO_LOITER}
_NOT_ON_GROUND = "vehicle is not on the ground"


class FailureDetector:
    """Crash checks once per physics tick on the raw vehicle tuple (PX4 commander/failure_detector)."""

    def __init__(self, vehicle: F450, s: tuple, on_ground: bool):
        self.vehicle = vehicle
        self._prev_on_ground = on_ground
        self._prev_vd = s[5]
        self._last_good = s

    def update(self, s: tuple, on_ground: bool, check: bool) -> str | None:
        """The crash reason if this tick is a crash (only when check), else None."""
        reason = None
        if check:
            if not math.isfinite(sum(s)):
                g = self._last_good
                self.vehicle.reset((g[0], g[1], min(0.0, g[2])), g[8])
                s = self.vehicle.raw()
                reason = "non-finite vehicle state"
            else:
                self._last_good = s
                tilt_cos = math.cos(s[6]) * math.cos(s[7])
                if tilt_cos < _CRASH_TILT_COS:
                    reason = f"tilt {math.degrees(math.acos(max(-1.0, tilt_cos))):.0f} deg"
                elif on_ground and not self._prev_on_ground and self._prev_vd > CRASH_IMPACT_MPS:
                    reason = f"ground impact at {self._prev_vd:.1f} m/s"
        self._prev_on_ground, self._prev_vd = on_ground, s[5]
        return reason


class Commander:
    """Owns ``status``; switches the navigator's modes and offboard on and off."""

    def __init__(self, vehicle: F450, params: Params, status: VehicleStatus, navigator: Navigator,
                 offboard: Offboard, land_detector: LandDetector, event: Callable[[str], None],
                 reset_control: Callable[[], None]):
        self.vehicle = vehicle
        self.params = params
        self.status = status
        self.navigator = navigator
        self.offboard = offboard
        self.land_detector = land_detector
        self._event = event
        self._reset_control = reset_control
        self._armed_t = 0.0
        self._has_flown = False

    # -- checks ---------------------------------------------------------------------------------

    def prearm_failures(self) -> list[str]:
        st = self.status
        out = []
        if st.crashed:
            out.append(f"crashed ({st.crash_reason}); reset the vehicle first")
        s = self.vehicle.raw()
        if not all(math.isfinite(x) for x in s):
            out.append("vehicle state is not finite")
        else:
            tilt = math.degrees(math.acos(max(-1.0, min(1.0, math.cos(s[6]) * math.cos(s[7])))))
            limit = self.params.get("COM_ARM_TILT_MAX")
            if tilt > limit:
                out.append(f"tilt {tilt:.0f} deg exceeds COM_ARM_TILT_MAX {limit:g} deg")
        if not self.vehicle.on_ground():
            out.append(f"{_NOT_ON_GROUND} (arm with force to arm in the air)")
        if st.mode == Mode.OFFBOARD and not self.offboard.alive(self.vehicle.time_s):
            out.append("OFFBOARD selected but no setpoint stream")
        return out

    # -- commands -------------------------------------------------------------------------------

    def arm(self, force: bool = False) -> tuple[bool, str]:
        """Arm after the pre-arm checks; force only skips the on-the-ground check (arming in the air)."""
        st, v, nav = self.status, self.vehicle, self.navigator
        if st.armed:
            return True, "already armed"
        fails = self.prearm_failures()
        if force:
            fails = [f for f in fails if not f.startswith(_NOT_ON_GROUND)]
        if fails:
            return False, "arming refused: " + "; ".join(fails)
        if st.mode in (Mode.AUTO_LAND, Mode.AUTO_RTL) and v.on_ground():
            self._set_mode(Mode.AUTO_LOITER)       # a finished Land / RTL must not launch on arming
        st.armed = True
        s = v.raw()
        if v.on_ground():                          # PX4 sets home where it arms on the ground
            st.home_ned = np.array([s[0], s[1], 0.0])
        self._armed_t = v.time_s
        self._has_flown = False
        self.land_detector.reset(v.on_ground(), self._armed_t)
        self._reset_control()
        self._event("armed")
        if st.mode in (Mode.AUTO_LOITER, Mode.POSCTL):
            nav.loiter.on_activation(s, pending=not self.land_detector.landed)
        elif st.mode == Mode.AUTO_TAKEOFF:
            nav.takeoff.on_activation(s)
        return True, "armed"

    def disarm(self, force: bool = False) -> tuple[bool, str]:
        if not self.status.armed:
            return True, "already disarmed"
        if not self.land_detector.landed and not force:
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
        if mode in (Mode.AUTO_LOITER, Mode.POSCTL):
            return self._enter_hold(mode)
        # OFFBOARD
        if self.status.crashed:
            return False, "mode OFFBOARD refused: crashed"
        if not self.offboard.alive(self.vehicle.time_s):
            return False, "mode OFFBOARD refused: no offboard setpoint stream (> 2 Hz)"
        if self.status.mode != Mode.OFFBOARD:
            self.offboard.on_activation(self.vehicle.raw()[8])
            self._set_mode(Mode.OFFBOARD)
        return True, "OFFBOARD"

    def takeoff(self, altitude_m: float | None = None) -> tuple[bool, str]:
        """AUTO.TAKEOFF to altitude_m above home (MIS_TAKEOFF_ALT by default), then Hold."""
        if self.status.crashed:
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
        self.navigator.takeoff.altitude = alt
        self._set_mode(Mode.AUTO_TAKEOFF)
        if self.status.armed:
            self.navigator.takeoff.on_activation(self.vehicle.raw())
        return True, f"taking off to {alt:g} m"

    def land(self) -> tuple[bool, str]:
        if self.status.crashed:
            return False, "land refused: crashed"
        if self.status.mode != Mode.AUTO_LAND:
            self._set_mode(Mode.AUTO_LAND)
            self.navigator.land.on_activation(self.vehicle.raw())
        return True, "landing"

    def return_to_launch(self) -> tuple[bool, str]:
        if self.status.crashed:
            return False, "RTL refused: crashed"
        if self.status.mode != Mode.AUTO_RTL:
            s = self.vehicle.raw()
            self._set_mode(Mode.AUTO_RTL)
            self.navigator.rtl.on_activation(s)
        return True, "returning"

    def hold(self) -> tuple[bool, str]:
        return self._enter_hold(Mode.AUTO_LOITER)

    def _enter_hold(self, mode: Mode) -> tuple[bool, str]:
        if self.status.crashed:
            return False, f"mode {mode.name} refused: crashed"
        if self.status.mode != mode:
            self._set_mode(mode)
            self.navigator.loiter.on_activation(self.vehicle.raw())
        return True, mode.name

    # -- reactions ------------------------------------------------------------------------------

    def takeoff_done(self) -> None:
        """The navigator reached the takeoff altitude: Hold right there (PX4 switches to AUTO_LOITER)."""
        nav = self.navigator
        self._set_mode(Mode.AUTO_LOITER)
        nav.loiter.hold_at(nav.takeoff.target, nav.takeoff.yaw)

    def crash(self, reason: str) -> None:
        st = self.status
        st.crashed = True
        st.crash_reason = reason
        self._event(f"crash: {reason}")
        if st.armed:
            self._disarm("crash")

    def update(self, s: tuple, on_ground: bool, t: float) -> bool:
        """Once per outer step while armed: failsafes and auto-disarm. False when it disarmed."""
        p = self.params
        if not on_ground and s[2] < -HAS_FLOWN_M:
            self._has_flown = True
        if self.status.mode == Mode.OFFBOARD and self.offboard.lost(t):
            act = _LOSS_ACTIONS[int(p.get("COM_OBL_RC_ACT"))]
            self._event(f"failsafe: offboard setpoints lost for {t - self.offboard.t_last:.2f} s -> {act.name}")
            if act == Mode.AUTO_LAND:
                self.land()
            elif act == Mode.AUTO_RTL:
                self.return_to_launch()
            else:
                self._enter_hold(act)
        ld = self.land_detector
        if ld.landed:
            if self._has_flown:
                limit, why = p.get("COM_DISARM_LAND"), "landed"
            else:
                limit, why = p.get("COM_DISARM_PRFLT"), "no takeoff after arming"
            if limit >= 0.0 and t - max(ld.landed_t, self._armed_t) >= limit:
                self._disarm(f"auto: {why}")
                return False
        return True

    def _set_mode(self, mode: Mode) -> None:
        if mode != self.status.mode:
            self.status.mode = mode
            self._event(f"mode {mode.name}")

    def _disarm(self, why: str) -> None:
        self.status.armed = False
        self._reset_control()
        self.vehicle.set_controls(0.0, 0.0, 0.0, 0.0)
        self._event(f"disarmed: {why}")
