"""Multicopter attitude control (PX4 mc_att_control) at the physics rate: attitude setpoint -> F450 inputs.

Euler-angle P control to body rates, a small yaw-rate integrator on top of the F450's slow yaw loop, and the
collective from the actual tilt (control.py). Output is the F450's normalised inputs: body rates / RATE_SCALE
and collective in [0, 1]. Gains are read from the parameters once per outer step, not per tick.
"""
from __future__ import annotations

import math
from typing import NamedTuple

from sim_bridge import control
from sim_bridge.params import Params
from sim_bridge.vehicle import RATE_SCALE

YAW_I_MAX = 0.3                # rad/s the yaw integrator may add


class AttitudeSetpoint(NamedTuple):
    """Roll, pitch, yaw (rad; NaN yaw: rate only), yaw-rate feed-forward (rad/s), vertical specific thrust (m/s^2)."""
    roll: float
    pitch: float
    yaw: float
    yaw_rate: float
    thrust_up: float


class AttitudeGains(NamedTuple):
    """The attitude loop's parameters, as read once per outer step (rad/s limits, radian tilt limit)."""
    k_roll: float
    k_pitch: float
    k_yaw: float
    rate_rp_max: float
    rate_yaw_max: float
    k_yaw_i: float
    thr_hover: float
    thr_min: float
    thr_max: float
    tilt_limit: float


class AttitudeControl:
    """One physics tick of attitude control; ``dt`` is the physics period in seconds."""

    def __init__(self, params: Params, dt: float, yaw: float):
        self.params = params
        self.dt = dt
        self.setpoint = AttitudeSetpoint(0.0, 0.0, yaw, 0.0, 0.0)
        self.gains = self._read_gains(0.0)
        self._yaw_i = 0.0

    def reset(self) -> None:
        self._yaw_i = 0.0

    def update_parameters(self, yaw_rate_max: float) -> None:
        """Read the gains again (once per outer step); yaw_rate_max (rad/s) is the current mode's yaw-rate limit."""
        self.gains = self._read_gains(yaw_rate_max)

    def _read_gains(self, yaw_rate_max: float) -> AttitudeGains:
        get = self.params.get
        rp_max = min(RATE_SCALE, math.radians(min(get("MC_ROLLRATE_MAX"), get("MC_PITCHRATE_MAX"))))
        return AttitudeGains._make((get("MC_ROLL_P"), get("MC_PITCH_P"), get("MC_YAW_P"), rp_max,
                                    min(RATE_SCALE, yaw_rate_max), get("MC_YAWRATE_I"), get("MPC_THR_HOVER"),
                                    get("MPC_THR_MIN"), get("MPC_THR_MAX"),
                                    math.radians(get("MPC_TILTMAX_AIR") + 10.0)))   # _make: 3x faster than a call

    def update(self, s: tuple) -> tuple[float, float, float, float]:
        """Normalised (roll rate, pitch rate, yaw rate, collective) for the raw vehicle tuple s."""
        roll_sp, pitch_sp, yaw_sp, rate_ff, up = self.setpoint
        k_roll, k_pitch, k_yaw, rp_max, yaw_max, k_yaw_i, hover, thr_min, thr_max, tilt_lim = self.gains
        thr = control.collective(up, s[6], s[7], hover, thr_min, thr_max, tilt_lim)
        pr, qr, rr = control.attitude_to_rates(roll_sp, pitch_sp, yaw_sp, rate_ff, s[6], s[7], s[8],
                                               k_roll, k_pitch, k_yaw, rp_max, yaw_max)
        yi = self._yaw_i + k_yaw_i * (rr - s[11]) * self.dt
        self._yaw_i = yi = -YAW_I_MAX if yi < -YAW_I_MAX else YAW_I_MAX if yi > YAW_I_MAX else yi
        return pr / RATE_SCALE, qr / RATE_SCALE, (rr + yi) / RATE_SCALE, thr
