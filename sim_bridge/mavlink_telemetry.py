"""Telemetry encoders: the vehicle's state as the MAVLink messages PX4 SITL streams; no socket, no schedule.

Each encoder takes a VehicleState and returns one pymavlink message; the endpoint owns the link, the stream
rates and HEARTBEAT. Integer fields are clipped to their range; times are sim time (``time_boot_ms`` wraps at
2^32 as in PX4). Home is where the autopilot armed, made geodetic by its offset from the vehicle's origin.
"""
from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.autopilot import Autopilot
from sim_bridge.land_detector import LandedState

SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY)
PREARM = mavlink.MAV_SYS_STATUS_PREARM_CHECK
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED)
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255     # reported as PX4 1.15.0 release
_LANDED_STATES = {s: getattr(mavlink, f"MAV_LANDED_STATE_{s.name}") for s in LandedState}
_WGS84_A = 6378137.0
_WGS84_E2 = 6.69437999014e-3


def _clip_int(x: float, lo: int, hi: int) -> int:
    return int(min(max(round(x), lo), hi))


class Telemetry:
    """The encoders for one autopilot, through the endpoint's pymavlink encoder ``mav``."""

    def __init__(self, mav: mavlink.MAVLink, autopilot: Autopilot, sysid: int):
        self._mav = mav
        self.autopilot = autopilot
        self.sysid = sysid

    def sys_status(self, _state) -> mavlink.MAVLink_message:
        health = SENSORS | (0 if self.autopilot.prearm_failures else PREARM)
        mv, pct = self._battery()
        # voltage mV, current cA (-1: not measured), remaining %
        return self._mav.sys_status_encode(SENSORS | PREARM, SENSORS | PREARM, health, 0, mv, -1, pct,
                                           0, 0, 0, 0, 0, 0)

    def battery_status(self, _state) -> mavlink.MAVLink_message:
        """BATTERY_STATUS of battery 0 as PX4 sends it: the cells' voltage in the first of ten cell fields (the rest
        UINT16_MAX), current and consumption not measured."""
        mv, pct = self._battery()
        return self._mav.battery_status_encode(0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO,
                                               32767, [mv] + [65535] * 9, -1, -1, -1, pct,
                                               0, mavlink.MAV_BATTERY_CHARGE_STATE_OK)

    def _battery(self) -> tuple[int, int]:
        """(pack voltage in mV, below UINT16_MAX which means "not sent"; remaining in whole percent)."""
        b = self.autopilot.battery
        return _clip_int(b.voltage_v * 1000.0, 0, 65534), _clip_int(b.remaining * 100.0, 0, 100)

    @staticmethod
    def boot_ms(state) -> int:
        return int(state.time_s * 1000.0) & 0xFFFFFFFF

    def attitude(self, s) -> mavlink.MAVLink_message:
        r, p, y = s.euler_rpy
        wx, wy, wz = s.rates_frd
        return self._mav.attitude_encode(self.boot_ms(s), r, p, y, wx, wy, wz)

    def attitude_quaternion(self, s) -> mavlink.MAVLink_message:
        w, x, y, z = s.quat_wxyz
        wx, wy, wz = s.rates_frd
        return self._mav.attitude_quaternion_encode(self.boot_ms(s), w, x, y, z, wx, wy, wz)

    def local_position(self, s) -> mavlink.MAVLink_message:
        n, e, d = s.pos_ned
        vn, ve, vd = s.vel_ned
        return self._mav.local_position_ned_encode(self.boot_ms(s), n, e, d, vn, ve, vd)

    def global_position(self, s) -> mavlink.MAVLink_message:
        vn, ve, vd = s.vel_ned
        hdg = _clip_int(math.degrees(s.euler_rpy[2]) % 360.0 * 100.0, 0, 35999)
        rel = s.alt_msl_m - self.autopilot.vehicle.home.alt_m
        return self._mav.global_position_int_encode(
            self.boot_ms(s), _clip_int(s.lat_deg * 1e7, -900000000, 900000000),
            _clip_int(s.lon_deg * 1e7, -1800000000, 1800000000), _clip_int(s.alt_msl_m * 1000, -2**31, 2**31 - 1),
            _clip_int(rel * 1000, -2**31, 2**31 - 1), _clip_int(vn * 100, -32768, 32767),
            _clip_int(ve * 100, -32768, 32767), _clip_int(vd * 100, -32768, 32767), hdg)

    def home_geo(self) -> tuple[float, float, float, np.ndarray]:
        """Home as lat, lon, alt AMSL and NED: NED from the autopilot, geodetic by offset from the origin."""
        origin = self.autopilot.vehicle.home
        ned = np.asarray(self.autopilot.home_ned, dtype=float).reshape(3)
        lat0 = math.radians(origin.lat_deg)
        k = 1.0 - _WGS84_E2 * math.sin(lat0) ** 2
        r_meridian = _WGS84_A * (1.0 - _WGS84_E2) / k ** 1.5
        r_normal = _WGS84_A / math.sqrt(k)
        lat = origin.lat_deg + math.degrees(ned[0] / r_meridian)
        lon = origin.lon_deg + math.degrees(ned[1] / (r_normal * math.cos(lat0)))
        return lat, lon, origin.alt_m - ned[2], ned

    def home_position(self, s) -> mavlink.MAVLink_message:
        lat, lon, alt, ned = self.home_geo()
        return self._mav.home_position_encode(_clip_int(lat * 1e7, -900000000, 900000000),
                                              _clip_int(lon * 1e7, -1800000000, 1800000000),
                                              _clip_int(alt * 1000, -2**31, 2**31 - 1),
                                              ned[0], ned[1], ned[2], [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                              int(s.time_s * 1e6))

    def extended_sys_state(self, _s) -> mavlink.MAVLink_message:
        return self._mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED,
                                                   _LANDED_STATES[self.autopilot.landed_state])

    def gps_raw(self, s) -> mavlink.MAVLink_message:
        vn, ve, _ = s.vel_ned
        speed = math.hypot(vn, ve)
        cog = _clip_int(math.degrees(math.atan2(ve, vn)) % 360.0 * 100.0, 0, 35999) if speed > 0.1 else 65535
        return self._mav.gps_raw_int_encode(int(s.time_s * 1e6), mavlink.GPS_FIX_TYPE_3D_FIX,
                                            _clip_int(s.lat_deg * 1e7, -900000000, 900000000),
                                            _clip_int(s.lon_deg * 1e7, -1800000000, 1800000000),
                                            _clip_int(s.alt_msl_m * 1000, -2**31, 2**31 - 1), 70, 100,
                                            _clip_int(speed * 100, 0, 65534), cog, 12)

    def altitude(self, s) -> mavlink.MAVLink_message:
        home_alt = self.autopilot.vehicle.home.alt_m
        agl = -float(s.pos_ned[2])
        # monotonic, AMSL, local, relative to home, above terrain, bottom clearance (flat ground: AGL twice)
        return self._mav.altitude_encode(int(s.time_s * 1e6), s.alt_msl_m, s.alt_msl_m, agl,
                                         s.alt_msl_m - home_alt, agl, agl)

    def autopilot_version(self, _s) -> mavlink.MAVLink_message:
        return self._mav.autopilot_version_encode(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8,
                                                  [0] * 8, 0, 0, 0x5349544C00000000 | self.sysid)
