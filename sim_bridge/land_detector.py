"""Land detection (PX4 land_detector): is the armed vehicle standing on the ground, or flying?

Landed when on the gear, not asked to climb and slower than 0.3 m/s vertically and 0.5 m/s horizontally for
LAND_DETECT_S; it leaves the ground as soon as position control asks for a climb. While landed nothing is
controlled (motors idle). Times are sim seconds. The commander's auto-disarm reads ``landed`` and ``landed_t``.
"""
from __future__ import annotations

import math
from enum import Enum
from typing import Callable

LAND_DETECT_S = 0.3
CLIMB_VEL_MPS = 0.2            # a velocity setpoint faster up than this is a climb
CLIMB_ACC_MPS2 = 0.5           # without one, an acceleration setpoint stronger up than this is


class LandedState(Enum):
    """What telemetry reports (MAVLink's MAV_LANDED_STATE, mapped by the endpoint)."""
    ON_GROUND = "on ground"
    IN_AIR = "in air"
    TAKEOFF = "taking off"
    LANDING = "landing"


class LandDetector:
    """``update()`` once per outer step while armed; ``event(text)`` reports the transitions."""

    def __init__(self, landed: bool, t: float, event: Callable[[str], None]):
        self._event = event
        self.landed = landed
        self.landed_t = t                  # sim time of the last touchdown (or of arming)
        self._maybe_since = math.nan       # sim time the landed conditions started to hold

    def reset(self, landed: bool, t: float) -> None:
        """Start afresh (arming): landed or not as the gear says, timers from t."""
        self.landed = landed
        self.landed_t = t
        self._maybe_since = math.nan

    def disarmed(self, on_ground: bool) -> None:
        """Disarmed, landed is simply the gear's contact."""
        self.landed = on_ground

    def update(self, t: float, on_ground: bool, vel_sp_down: float, acc_sp_down: float, s: tuple) -> bool:
        """True while landed (no control this step). vel_sp_down / acc_sp_down: position control's vertical
        setpoints (NaN when not controlled); s: the raw vehicle tuple."""
        climb = (vel_sp_down < -CLIMB_VEL_MPS) if vel_sp_down == vel_sp_down else \
            (acc_sp_down == acc_sp_down and acc_sp_down < -CLIMB_ACC_MPS2)
        if self.landed:
            if not climb:
                return True
            self.landed = False
            self._maybe_since = math.nan
            self._event("takeoff: leaving the ground")
        elif on_ground and not climb and abs(s[5]) < 0.3 and math.hypot(s[3], s[4]) < 0.5:
            if self._maybe_since != self._maybe_since:
                self._maybe_since = t
            elif t - self._maybe_since >= LAND_DETECT_S:
                self.landed = True
                self.landed_t = t
                self._event("landed")
                return True
        else:
            self._maybe_since = math.nan
        return False
