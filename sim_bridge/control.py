"""Cascaded multicopter control as plain functions: position -> velocity -> acceleration -> attitude -> body rates.

Vectors are 3-tuples of floats in NED (scalar math beats numpy at this size). A NaN in a setpoint axis means
"this axis is not controlled at this level": a NaN position passes the velocity feed-forward through, a NaN
velocity passes the acceleration feed-forward through. The caller (the autopilot) owns all integrator state.
"""
from __future__ import annotations

import math

G = 9.80665
Vec3 = tuple[float, float, float]


def wrap_pi(a: float) -> float:
    """Angle to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def position_to_velocity(pos: Vec3, pos_sp: Vec3, vel_ff: Vec3, kp_xy: float, kp_z: float) -> Vec3:
    """P on the position error plus velocity feed-forward (PX4 MPC_XY_P / MPC_Z_P)."""
    out = []
    for i, k in ((0, kp_xy), (1, kp_xy), (2, kp_z)):
        sp, ff = pos_sp[i], vel_ff[i]
        if sp == sp:
            out.append(k * (sp - pos[i]) + (ff if ff == ff else 0.0))
        else:
            out.append(ff)
    return out[0], out[1], out[2]


def limit_velocity(vel: Vec3, vxy_max: float, vup_max: float, vdn_max: float) -> Vec3:
    """Horizontal speed to vxy_max keeping direction; climb to vup_max, descent to vdn_max (NaN axes pass)."""
    vn, ve, vd = vel
    if vn == vn and ve == ve:
        h = math.hypot(vn, ve)
        if h > vxy_max:
            s = vxy_max / h
            vn, ve = vn * s, ve * s
    if vd == vd:
        vd = -vup_max if vd < -vup_max else vdn_max if vd > vdn_max else vd
    return vn, ve, vd


def velocity_to_accel(vel_sp: Vec3, vel: Vec3, acc_meas: Vec3, acc_ff: Vec3, integ: Vec3, dt: float,
                      kp_xy: float, ki_xy: float, kd_xy: float, kp_z: float, ki_z: float, kd_z: float,
                      i_max_xy: float = 3.0, i_max_z: float = 4.0, i_band_xy: float = 0.3) -> tuple[Vec3, Vec3]:
    """PID on the velocity error (D on the measured acceleration, as PX4); returns (acceleration, integrators).

    The horizontal integrators only run within i_band_xy of the setpoint: the F450 has next to no drag, so
    integrating through an acceleration phase only buys overshoot.

    An axis with a NaN velocity setpoint is flown on its acceleration feed-forward alone and its integrator is
    reset.
    """
    acc, new_i = [], []
    for i in range(3):
        kp, ki, kd, imax, band = ((kp_z, ki_z, kd_z, i_max_z, math.inf) if i == 2
                                  else (kp_xy, ki_xy, kd_xy, i_max_xy, i_band_xy))
        ff = acc_ff[i]
        ff = ff if ff == ff else 0.0
        sp = vel_sp[i]
        if sp != sp:
            acc.append(ff)
            new_i.append(0.0)
            continue
        err = sp - vel[i]
        it = integ[i] + ki * err * dt if -band < err < band else integ[i]
        it = -imax if it < -imax else imax if it > imax else it
        acc.append(kp * err + it - kd * acc_meas[i] + ff)
        new_i.append(it)
    return (acc[0], acc[1], acc[2]), (new_i[0], new_i[1], new_i[2])


def accel_to_attitude(acc: Vec3, yaw: float, tilt_max: float, acc_xy_max: float = math.inf) -> tuple[float, float, float]:
    """Roll and pitch (rad) for an NED acceleration at heading yaw, and the vertical specific thrust (m/s^2).

    The thrust vector must be acc - g; its horizontal part is cut so that the tilt stays within tilt_max (rad):
    vertical authority comes first.
    """
    an, ae, ad = acc
    up = G - ad                                   # vertical specific thrust needed, must stay positive
    up = 0.1 * G if up < 0.1 * G else up
    h = math.hypot(an, ae)
    h_max = min(up * math.tan(tilt_max), acc_xy_max)
    if h > h_max:
        s = h_max / h
        an, ae = an * s, ae * s
    c, s = math.cos(yaw), math.sin(yaw)
    a_fwd = c * an + s * ae
    a_right = -s * an + c * ae
    norm = math.sqrt(an * an + ae * ae + up * up)
    pitch = math.atan2(-a_fwd, up)
    roll = math.asin(max(-1.0, min(1.0, a_right / norm)))
    return roll, pitch, up


def collective(up: float, roll: float, pitch: float, thr_hover: float, thr_min: float, thr_max: float,
               tilt_max: float) -> float:
    """Throttle giving the vertical specific thrust `up` at the attitude the vehicle has now.

    Using the actual tilt (not the setpoint's) keeps the height while the attitude loop catches up. The F450's
    thrust is close to linear in throttle around hover, so throttle = hover * thrust / g.
    """
    tilt_cos = math.cos(roll) * math.cos(pitch)
    lo = math.cos(tilt_max)
    thr = thr_hover * up / (G * (tilt_cos if tilt_cos > lo else lo))
    return thr_min if thr < thr_min else thr_max if thr > thr_max else thr


def attitude_to_rates(roll_sp: float, pitch_sp: float, yaw_sp: float, yaw_rate_ff: float,
                      roll: float, pitch: float, yaw: float, k_roll: float, k_pitch: float, k_yaw: float,
                      rp_rate_max: float, yaw_rate_max: float) -> Vec3:
    """Body rates (p, q, r) from P control on the Euler-angle errors; a NaN yaw_sp flies on yaw_rate_ff alone.

    Euler-angle rates are mapped to body rates through the kinematic relation, so a commanded yaw rate stays a
    yaw rate about the vertical when the vehicle is tilted.
    """
    droll = k_roll * (roll_sp - roll)
    dpitch = k_pitch * (pitch_sp - pitch)
    ff = yaw_rate_ff if yaw_rate_ff == yaw_rate_ff else 0.0
    dyaw = ff if yaw_sp != yaw_sp else k_yaw * wrap_pi(yaw_sp - yaw) + ff
    dyaw = -yaw_rate_max if dyaw < -yaw_rate_max else yaw_rate_max if dyaw > yaw_rate_max else dyaw
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    p = droll - sp * dyaw
    q = cr * dpitch + sr * cp * dyaw
    r = -sr * dpitch + cr * cp * dyaw
    p = -rp_rate_max if p < -rp_rate_max else rp_rate_max if p > rp_rate_max else p
    q = -rp_rate_max if q < -rp_rate_max else rp_rate_max if q > rp_rate_max else q
    return p, q, r
