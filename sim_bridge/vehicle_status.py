"""What every autopilot module reads about the vehicle's condition (PX4's vehicle_status): mode, armed, crash, home.

The commander is the only writer; the navigator, offboard and the Autopilot facade read it.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np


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


@dataclass
class VehicleStatus:
    """Mode and arming state; ``home_ned`` (m, NED) is where the vehicle last armed on the ground."""
    mode: Mode = Mode.AUTO_LOITER
    armed: bool = False
    crashed: bool = False
    crash_reason: str = ""
    home_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))
