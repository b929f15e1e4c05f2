"""Multicopter position control (PX4 mc_pos_control) at the outer-loop rate: setpoint -> velocity -> attitude.

A navigator mode or offboard gives a ControlSetpoint and its Constraints every outer step; this turns them into
the attitude setpoint the attitude loop flies. NED, SI units; NaN in a setpoint axis means "not controlled at this
level" (see control.py). The arithmetic is control.py's plain functions; this module owns their state: the
velocity integrators and the last velocity, from which the acceleration (the D term) is differenced.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from sim_bridge import control
from sim_bridge.params import Params

Vec3 = tuple[float, float, float]
NAN3: Vec3 = (math.nan, math.nan, math.nan)


@dataclass(slots=True)
class ControlSetpoint:
    """What to fly this outer step (PX4 trajectory_setpoint), NED: a NaN position passes the velocity through as
    feed-forward, a NaN velocity the acceleration; a NaN yaw flies on the yaw rate alone."""
    position: Vec3
    velocity: Vec3
    acceleration: Vec3
    yaw: float
    yaw_rate: float


@dataclass(slots=True)
class Constraints:
    """Speed limits for this outer step (PX4 vehicle_constraints): m/s horizontally, up and down; rad/s yaw."""
    speed_xy: float
    speed_up: float
    speed_down: float
    yaw_rate: float


@dataclass(slots=True)
class PositionControlStates:
    """The vehicle as position control sees it (PX4 PositionControlStates), NED, SI units."""
    position: Vec3
    velocity: Vec3
    acceleration: Vec3
    yaw: float


class PositionControl:
    """Position P and velocity PID with the tilt limit; ``dt`` is the outer-loop period in seconds."""

    def __init__(self, params: Params, dt: float, velocity: Vec3):
        self.params = params
        self.dt = dt
        self._vel_i: Vec3 = (0.0, 0.0, 0.0)
        self._prev_vel = velocity

    def reset(self) -> None:
        """Integrators to zero (arming, disarmed, touchdown)."""
        self._vel_i = (0.0, 0.0, 0.0)

    def rest(self, velocity: Vec3) -> None:
        """Standing on the ground: integrators off, and the acceleration estimate starts again from here."""
        self._vel_i = (0.0, 0.0, 0.0)
        self._prev_vel = velocity

    def velocity_setpoint(self, position: Vec3, sp: ControlSetpoint, lim: Constraints) -> Vec3:
        """The velocity to fly: P on the position error plus feed-forward, within the constraints."""
        get = self.params.get
        vel_sp = control.position_to_velocity(position, sp.position, sp.velocity, get("MPC_XY_P"), get("MPC_Z_P"))
        return control.limit_velocity(vel_sp, lim.speed_xy, lim.speed_up, lim.speed_down)

    def states(self, s: tuple) -> PositionControlStates:
        """The states from a raw vehicle tuple; the acceleration is the velocity difference since the last call."""
        vel = (s[3], s[4], s[5])
        prev, dt = self._prev_vel, self.dt
        self._prev_vel = vel
        return PositionControlStates((s[0], s[1], s[2]), vel,
                                     ((vel[0] - prev[0]) / dt, (vel[1] - prev[1]) / dt, (vel[2] - prev[2]) / dt),
                                     s[8])

    def update(self, states: PositionControlStates, vel_sp: Vec3, acc_ff: Vec3,
               on_ground: bool) -> tuple[float, float, float]:
        """Roll and pitch (rad) and the vertical specific thrust (m/s^2) for vel_sp plus acc_ff."""
        get = self.params.get
        acc, vi = control.velocity_to_accel(
            vel_sp, states.velocity, states.acceleration, acc_ff, self._vel_i, self.dt,
            get("MPC_XY_VEL_P_ACC"), get("MPC_XY_VEL_I_ACC"), get("MPC_XY_VEL_D_ACC"),
            get("MPC_Z_VEL_P_ACC"), get("MPC_Z_VEL_I_ACC"), get("MPC_Z_VEL_D_ACC"))
        if on_ground:
            vi = (0.0, 0.0, vi[2])                 # friction, not wind: do not integrate it
        self._vel_i = vi
        return control.accel_to_attitude(acc, states.yaw, math.radians(get("MPC_TILTMAX_AIR")),
                                         get("MPC_ACC_HOR") * 1.5)
