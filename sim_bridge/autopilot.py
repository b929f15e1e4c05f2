"""PX4-style autopilot running in-process on the F450, one call per physics tick: the facade over its modules.

It does what a companion computer expects from PX4 over MAVLink: modes with PX4 custom_mode numbers, arming
with pre-arm checks and auto-disarm, takeoff / Hold / Land / RTL, an offboard setpoint stream with its loss
failsafe, and crash detection. The MAVLink endpoint maps messages onto these methods; nothing here knows MAVLink.

The work is split as PX4 splits it: ``commander`` (modes, arming, failsafes, crashes), ``navigator`` (the auto
modes), ``offboard`` (the setpoint stream), ``land_detector``, ``position_control`` (outer loops, about 50 Hz)
and ``attitude_control`` (every physics tick). ``step()`` runs them in PX4's order.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from sim_bridge.attitude_control import AttitudeControl, AttitudeSetpoint
from sim_bridge.battery import Battery
from sim_bridge.commander import Commander, FailureDetector
from sim_bridge.land_detector import LandDetector, LandedState
from sim_bridge.navigator import Navigator, RtlPhase
from sim_bridge.offboard import Offboard
from sim_bridge.params import Params
from sim_bridge.position_control import PositionControl
from sim_bridge.setpoints import OffboardSetpoint
from sim_bridge.vehicle import F450, VehicleState
from sim_bridge.vehicle_status import Mode, VehicleStatus

__all__ = ["Autopilot", "LandedState", "Mode"]

OUTER_HZ = 50.0
IDLE_THROTTLE = 0.1            # armed on the ground: props spinning, no lift


class Autopilot:
    """Commander + position/attitude control for one F450; ``step()`` advances physics by one tick."""

    def __init__(self, vehicle: F450, params: Params | None = None,
                 on_event: Callable[[float, str], None] | None = None):
        self.vehicle = vehicle
        self.params = params if params is not None else Params()
        self.on_event = on_event
        self.events: list[tuple[float, str]] = []
        self._div = max(1, round(vehicle.rate_hz / OUTER_HZ))
        self._odt = self._div * vehicle.dt
        self._clear(VehicleStatus())

    def _clear(self, status: VehicleStatus) -> None:
        """Fresh modules for the vehicle as it is now (construction and reset)."""
        v, p = self.vehicle, self.params
        s = v.raw()
        og = v.on_ground()
        self._tick = 0
        self._status = status
        self._failure = FailureDetector(v, s, og)
        self._land = LandDetector(og, v.time_s, self._event)
        self._offboard = Offboard(p)
        self._position = PositionControl(p, self._odt, (s[3], s[4], s[5]))
        self._attitude = AttitudeControl(p, v.dt, s[8])
        self._navigator = Navigator(p, status, self._event, lambda: self._commander.takeoff_done())
        self._navigator.loiter.hold_here(s, pending=False)
        self._commander = Commander(v, p, status, self._navigator, self._offboard, self._land, self._event,
                                    self._reset_control)
        self.battery = Battery(p)          # full again after reset(), as every module here

    # -- public state -----------------------------------------------------------------------------

    def state(self) -> VehicleState:
        return self.vehicle.state()

    @property
    def mode(self) -> Mode:
        return self._status.mode

    @property
    def armed(self) -> bool:
        return self._status.armed

    @property
    def crashed(self) -> bool:
        return self._status.crashed

    @property
    def crash_reason(self) -> str:
        return self._status.crash_reason

    @property
    def home_ned(self) -> np.ndarray:
        """Where it armed on the ground (NED, m); RTL and HOME_POSITION use it."""
        return self._status.home_ned

    @property
    def landed(self) -> bool:
        return self._land.landed

    @property
    def landed_state(self) -> LandedState:
        st = self._status
        if self._land.landed or (not st.armed and self.vehicle.on_ground()):
            return LandedState.ON_GROUND
        if st.mode == Mode.AUTO_TAKEOFF:
            return LandedState.TAKEOFF
        if st.mode == Mode.AUTO_LAND or (st.mode == Mode.AUTO_RTL and self._navigator.rtl.phase is RtlPhase.LAND):
            return LandedState.LANDING
        return LandedState.IN_AIR

    @property
    def prearm_failures(self) -> list[str]:
        return self._commander.prearm_failures()

    def last_setpoint_body(self) -> tuple[float, float, float, float] | None:
        """(vx, vy, vz, yaw_rate) of the last accepted setpoint exactly as received (its own frame, before
        rotation and clamping; yaw_rate NaN when unused); None before any, or when it carried no velocity."""
        return self._offboard.last_body()

    # -- commands ---------------------------------------------------------------------------------

    def arm(self, force: bool = False) -> tuple[bool, str]:
        """Arm after the pre-arm checks; force only skips the on-the-ground check (arming in the air)."""
        return self._commander.arm(force)

    def disarm(self, force: bool = False) -> tuple[bool, str]:
        """Disarm on the ground; force disarms in the air too (it falls)."""
        return self._commander.disarm(force)

    def set_mode(self, custom_mode: int) -> tuple[bool, str]:
        """Switch to a PX4 custom_mode (``Mode``); modes that need an RC link or a mission are refused."""
        return self._commander.set_mode(custom_mode)

    def takeoff(self, altitude_m: float | None = None) -> tuple[bool, str]:
        """AUTO.TAKEOFF to altitude_m above home (MIS_TAKEOFF_ALT by default), then Hold."""
        return self._commander.takeoff(altitude_m)

    def land(self) -> tuple[bool, str]:
        return self._commander.land()

    def return_to_launch(self) -> tuple[bool, str]:
        return self._commander.return_to_launch()

    def hold(self) -> tuple[bool, str]:
        return self._commander.hold()

    def set_offboard_setpoint(self, setpoint: OffboardSetpoint) -> tuple[bool, str]:
        """Keep an offboard setpoint (``sim_bridge.setpoints``), stamped with sim time; see ``offboard`` for what
        is refused and clamped. Accepted while disarmed so the stream can exist before OFFBOARD is selected."""
        return self._offboard.accept(setpoint, self.vehicle.raw, self.vehicle.time_s)

    def reset(self, pos_ned=(0.0, 0.0, 0.0), yaw_rad: float = 0.0, vel_ned=(0.0, 0.0, 0.0),
              armed: bool = False) -> None:
        """Put the vehicle somewhere new and start the commander afresh (crash cleared, Hold).

        With armed=True the vehicle is armed at once and holds where it was put (data generation in the air).
        """
        self.vehicle.reset(pos_ned, yaw_rad, vel_ned)
        self._clear(VehicleStatus(home_ned=self._status.home_ned))
        self._event(f"reset at {tuple(round(float(x), 2) for x in pos_ned)}")
        if armed:
            ok, why = self.arm(force=True)
            if not ok:
                raise RuntimeError(why)

    # -- the tick ---------------------------------------------------------------------------------

    def step(self) -> None:
        """One physics tick: crash checks, (every few ticks) commander, navigator or offboard and position
        control, then the attitude loop and the F450."""
        v = self.vehicle
        st = self._status
        s = v.raw()
        og = v.on_ground()
        reason = self._failure.update(s, og, not st.crashed)
        if reason is not None:
            self._commander.crash(reason)
            s = v.raw()
        if self._tick % self._div == 0:
            self._outer(s, og)
        self._tick += 1
        if st.armed:
            if not self._land.landed:
                roll, pitch, yaw, thr = self._attitude.update(s)
                v.set_controls(roll, pitch, yaw, thr)
            else:
                v.set_controls(0.0, 0.0, 0.0, IDLE_THROTTLE)
        else:
            v.set_controls(0.0, 0.0, 0.0, 0.0)
        self.battery.update(v.dt, st.armed)
        v.step()

    def _outer(self, s: tuple, og: bool) -> None:
        """Commander, then the active mode's setpoint, land detection and position control (PX4's order)."""
        st, ld, pc = self._status, self._land, self._position
        if not st.armed:
            ld.disarmed(og)
            self._reset_control()
            return
        t = self.vehicle.time_s
        if not self._commander.update(s, og, t):
            return
        if st.mode == Mode.OFFBOARD:
            sp, lim = self._offboard.on_active(s)
        else:
            sp, lim = self._navigator.on_active(st.mode, s)
        att = self._attitude
        att.update_parameters(lim.yaw_rate)
        vel_sp = pc.velocity_setpoint((s[0], s[1], s[2]), sp, lim)
        was_landed = ld.landed
        if ld.update(t, og, vel_sp[2], sp.acceleration[2], s):     # on the ground: nothing to control
            att.reset()
            if was_landed:
                pc.rest((s[3], s[4], s[5]))
            else:                                                    # touchdown: keeps the last flying velocity
                pc.reset()
            return
        roll, pitch, up = pc.update(pc.states(s), vel_sp, sp.acceleration, og)
        att.setpoint = AttitudeSetpoint._make((roll, pitch, sp.yaw, sp.yaw_rate, up))

    def _reset_control(self) -> None:
        """Integrators to zero (arming, disarming, on the ground)."""
        self._position.reset()
        self._attitude.reset()

    def _event(self, text: str) -> None:
        t = self.vehicle.time_s
        self.events.append((t, text))
        if self.on_event is not None:
            self.on_event(t, text)
