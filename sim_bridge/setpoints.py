"""Offboard setpoints by name, for the in-process API and the MAVLink endpoint alike.

Frozen dataclasses in SI units (m, m/s, m/s^2, rad, rad/s). NED is the frame of ``VehicleState.pos_ned``
(north, east, down from the vehicle's origin on the ground). The body frame is FRD yawed only: x forward along
the heading, y right, z down, rotated by the current yaw at every control step (as PX4 reads body-frame offboard
setpoints), so a command means the same whenever it arrives. Nothing is checked here:
``Autopilot.set_offboard_setpoint`` checks, clamps and answers ``(ok, reason)`` like every other command.
No MAVLink numbers here; the endpoint maps SET_POSITION_TARGET_LOCAL_NED onto these.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

Vec3 = tuple[float, float, float]


class Frame(Enum):
    """The frame of a TrajectorySetpoint's vectors."""
    NED = "ned"
    BODY = "body"          # yawed body frame; a position is an offset from where the vehicle is when it arrives


@dataclass(frozen=True)
class VelocityBody:
    """Velocity in the yawed body frame (forward, right, down; m/s) and yaw rate (rad/s, positive clockwise seen
    from above): MAVSDK's set_velocity_body."""
    vx: float
    vy: float
    vz: float
    yaw_rate: float


@dataclass(frozen=True)
class VelocityNed:
    """Velocity in NED (m/s) and yaw rate (rad/s)."""
    north: float
    east: float
    down: float
    yaw_rate: float


@dataclass(frozen=True)
class PositionNed:
    """Position in NED from the local origin (m; down is negative in the air) and heading (rad): MAVSDK's
    set_position_ned."""
    north: float
    east: float
    down: float
    yaw: float


@dataclass(frozen=True)
class TrajectorySetpoint:
    """Any mix SET_POSITION_TARGET_LOCAL_NED can carry (PX4's trajectory_setpoint); None leaves a field unused.

    A position is controlled with the velocity and acceleration as feed-forward; without a yaw or yaw rate the
    heading is held. At least one of position, velocity and acceleration must be given.
    """
    position: Vec3 | None = None
    velocity: Vec3 | None = None
    acceleration: Vec3 | None = None
    yaw: float | None = None
    yaw_rate: float | None = None
    frame: Frame = Frame.NED


OffboardSetpoint = VelocityBody | VelocityNed | PositionNed | TrajectorySetpoint

