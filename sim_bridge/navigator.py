"""The navigator (PX4 navigator): the auto modes Takeoff, Hold, Land and RTL as small classes.

As in PX4 (navigator/land.h: ``class Land : public MissionBlock``), each mode is a MissionBlock with
``on_activation()`` (the commander switched to it) and ``on_active()`` (once per outer step while it flies; it
returns the ControlSetpoint and Constraints for position control). Hold brakes first and fixes its point where
the vehicle stopped (PX4 Hold does not snap back). NED metres, sim seconds; ``s`` is the raw vehicle tuple
(n, e, d, vn, ve, vd, roll, pitch, yaw, p, q, r).
"""
from __future__ import annotations

import math
from enum import Enum
from typing import Callable

from sim_bridge.params import Params
from sim_bridge.position_control import NAN3, Constraints, ControlSetpoint, Vec3
from sim_bridge.vehicle_status import Mode, VehicleStatus

NAN = math.nan
HOLD_CAPTURE_MPS = 0.3         # Hold brakes first and fixes its point once slower than this


class MissionBlock:
    """What the modes share: parameters, events, and a hold point that can wait for the vehicle to brake."""

    def __init__(self, params: Params, event: Callable[[str], None]):
        self.params = params
        self._event = event
        self.target: Vec3 = NAN3           # the hold point (NED)
        self.yaw = 0.0                     # the heading held (rad)
        self.pending = False               # braking: the hold point is fixed once slow

    def hold_here(self, s: tuple, pending: bool) -> None:
        self.target = (s[0], s[1], s[2])
        self.yaw = s[8]
        self.pending = pending

    def update_hold(self, s: tuple) -> None:
        if self.pending and math.hypot(s[3], s[4]) < HOLD_CAPTURE_MPS and abs(s[5]) < HOLD_CAPTURE_MPS:
            self.target = (s[0], s[1], s[2])
            self.pending = False

    def constraints(self, speed_xy: float | None = None, speed_up: float | None = None,
                    speed_down: float | None = None) -> Constraints:
        """The auto-mode limits, with any of the three speeds replaced."""
        get = self.params.get
        return Constraints(get("MPC_XY_VEL_MAX") if speed_xy is None else speed_xy,
                           get("MPC_Z_VEL_MAX_UP") if speed_up is None else speed_up,
                           get("MPC_Z_VEL_MAX_DN") if speed_down is None else speed_down,
                           math.radians(get("MPC_YAWRAUTO_MAX")))

    def on_active(self, s: tuple) -> tuple[ControlSetpoint, Constraints]:
        raise NotImplementedError


class Takeoff(MissionBlock):
    """Climb straight up to ``altitude`` (m above the origin) at MPC_TKO_SPEED; ``on_done`` when within
    NAV_MC_ALT_RAD."""

    def __init__(self, params: Params, event: Callable[[str], None], on_done: Callable[[], None]):
        super().__init__(params, event)
        self.altitude = params.get("MIS_TAKEOFF_ALT")
        self._on_done = on_done

    def on_activation(self, s: tuple) -> None:
        self.target = (s[0], s[1], min(-self.altitude, 0.0))
        self.yaw = s[8]
        self.pending = False

    def on_active(self, s: tuple) -> tuple[ControlSetpoint, Constraints]:
        if abs(s[2] - self.target[2]) < self.params.get("NAV_MC_ALT_RAD"):
            self._event("takeoff complete")
            self._on_done()
        return (ControlSetpoint(self.target, NAN3, NAN3, self.yaw, 0.0),
                self.constraints(speed_up=self.params.get("MPC_TKO_SPEED")))


class Loiter(MissionBlock):
    """Hold (AUTO_LOITER, and POSCTL without an RC link): brake, then keep the point and heading."""

    def on_activation(self, s: tuple, pending: bool = True) -> None:
        self.hold_here(s, pending)

    def hold_at(self, target: Vec3, yaw: float) -> None:
        """Hold a known point at once (where a takeoff ended)."""
        self.target, self.yaw, self.pending = target, yaw, False

    def on_active(self, s: tuple) -> tuple[ControlSetpoint, Constraints]:
        self.update_hold(s)
        if self.pending:
            return ControlSetpoint(NAN3, (0.0, 0.0, 0.0), NAN3, self.yaw, 0.0), self.constraints()
        return ControlSetpoint(self.target, NAN3, NAN3, self.yaw, 0.0), self.constraints()


class Land(MissionBlock):
    """Brake, then descend at MPC_LAND_SPEED over the point where it stopped; the land detector ends it."""

    def on_activation(self, s: tuple) -> None:
        self.hold_here(s, pending=True)

    def on_active(self, s: tuple) -> tuple[ControlSetpoint, Constraints]:
        self.update_hold(s)
        n, e = (NAN, NAN) if self.pending else self.target[:2]
        land = self.params.get("MPC_LAND_SPEED")
        return ControlSetpoint((n, e, NAN), (0.0, 0.0, land), NAN3, self.yaw, 0.0), self.constraints(speed_down=land)


class RtlPhase(Enum):
    """Where RTL is; telemetry reports LAND as landing."""
    CLIMB = "climb"            # brake, then climb to the return altitude over the point where it stopped
    RETURN = "return"          # fly home at MPC_XY_CRUISE at that altitude
    LAND = "land"              # descend over home


class Rtl(MissionBlock):
    """Return to launch: climb to at least RTL_RETURN_ALT, fly home (``status.home_ned``), land."""

    def __init__(self, params: Params, event: Callable[[str], None], status: VehicleStatus):
        super().__init__(params, event)
        self.status = status
        self.phase = RtlPhase.CLIMB
        self.altitude_d = 0.0              # return altitude as NED down (m)

    def on_activation(self, s: tuple) -> None:
        self.hold_here(s, pending=True)
        self.phase = RtlPhase.CLIMB
        self.altitude_d = min(s[2], -self.params.get("RTL_RETURN_ALT"))

    def on_active(self, s: tuple) -> tuple[ControlSetpoint, Constraints]:
        p = self.params
        self.update_hold(s)
        if self.phase is RtlPhase.CLIMB:
            if self.pending:
                return ControlSetpoint((NAN, NAN, self.altitude_d), (0.0, 0.0, NAN), NAN3, self.yaw, 0.0), \
                    self.constraints()
            if abs(s[2] - self.altitude_d) < p.get("NAV_MC_ALT_RAD"):
                self.phase = RtlPhase.RETURN
                self._event("RTL: returning home")
            return ControlSetpoint((self.target[0], self.target[1], self.altitude_d), NAN3, NAN3, self.yaw, 0.0), \
                self.constraints()
        hn, he = float(self.status.home_ned[0]), float(self.status.home_ned[1])
        if self.phase is RtlPhase.RETURN:
            if math.hypot(s[0] - hn, s[1] - he) < p.get("NAV_ACC_RAD") and math.hypot(s[3], s[4]) < HOLD_CAPTURE_MPS:
                self.phase = RtlPhase.LAND
                self._event("RTL: landing")
            return ControlSetpoint((hn, he, self.altitude_d), NAN3, NAN3, self.yaw, 0.0), \
                self.constraints(speed_xy=min(p.get("MPC_XY_VEL_MAX"), p.get("MPC_XY_CRUISE")))
        land = p.get("MPC_LAND_SPEED")
        return ControlSetpoint((hn, he, NAN), (0.0, 0.0, land), NAN3, self.yaw, 0.0), \
            self.constraints(speed_down=land)


class Navigator:
    """The auto modes by PX4 mode; ``on_active(mode, s)`` runs the one the commander selected."""

    def __init__(self, params: Params, status: VehicleStatus, event: Callable[[str], None],
                 on_takeoff_done: Callable[[], None]):
        self.takeoff = Takeoff(params, event, on_takeoff_done)
        self.loiter = Loiter(params, event)
        self.land = Land(params, event)
        self.rtl = Rtl(params, event, status)
        self._modes: dict[Mode, MissionBlock] = {Mode.AUTO_TAKEOFF: self.takeoff, Mode.AUTO_LOITER: self.loiter,
                                                 Mode.POSCTL: self.loiter, Mode.AUTO_LAND: self.land,
                                                 Mode.AUTO_RTL: self.rtl}

    def on_active(self, mode: Mode, s: tuple) -> tuple[ControlSetpoint, Constraints]:
        return self._modes.get(mode, self.loiter).on_active(s)
