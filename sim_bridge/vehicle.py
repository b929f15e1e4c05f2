"""JSBSim's F450 quadrotor behind a small interface: body-rate and collective commands in, NED state out.

The F450 ships inside the jsbsim wheel. Its flight-control file closes only a body-rate loop
(``fcs/ScasEngage``); everything above it (attitude, velocity, position) lives in ``control.py``.
Positions are NED metres from home on the ground, where home is the spot the vehicle rests on.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import jsbsim
import numpy as np

FT = 0.3048                   # metres per foot
RATE_SCALE = 0.75             # rad/s per unit of fcs/*-cmd-norm (FlightControl.xml pure gains)
REST_AGL_M = 0.1507           # CG height above terrain when resting on its gear (gear at 0.1524 m, springs settled)
MIN_RATE_HZ = 250.0

_WGS84_A = 6378137.0
_WGS84_E2 = 6.69437999014e-3


@dataclass(frozen=True)
class Home:
    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_m: float = 488.0      # ground altitude AMSL


@dataclass
class VehicleState:
    time_s: float
    pos_ned: np.ndarray
    vel_ned: np.ndarray
    quat_wxyz: np.ndarray
    euler_rpy: np.ndarray
    rates_frd: np.ndarray
    lat_deg: float
    lon_deg: float
    alt_msl_m: float
    on_ground: bool


def euler_to_quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """ZYX Euler angles to the body->NED quaternion (w, x, y, z)."""
    cr, sr = math.cos(roll * 0.5), math.sin(roll * 0.5)
    cp, sp = math.cos(pitch * 0.5), math.sin(pitch * 0.5)
    cy, sy = math.cos(yaw * 0.5), math.sin(yaw * 0.5)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def _finite3(name: str, v) -> tuple[float, float, float]:
    try:
        a = [float(x) for x in v]
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 3 numbers, got {v!r}") from None
    if len(a) != 3 or not all(math.isfinite(x) for x in a):
        raise ValueError(f"{name} must be 3 finite numbers, got {v!r}")
    return a[0], a[1], a[2]


def _clip(x: float, lo: float, hi: float, nan_to: float) -> float:
    """Clip to [lo, hi]; NaN (or anything that is not a number) becomes nan_to, +-inf the nearest bound."""
    try:
        x = float(x)
    except (TypeError, ValueError):
        return nan_to
    if x != x:
        return nan_to
    return lo if x < lo else hi if x > hi else x


class F450:
    """One JSBSim F450 at a fixed physics rate; ``set_controls`` then ``step``; ``state`` reads it back."""

    def __init__(self, home: Home = Home(), rate_hz: float = 250.0, start_ned=(0.0, 0.0, 0.0),
                 start_yaw_rad: float = 0.0):
        if not isinstance(rate_hz, (int, float)) or not math.isfinite(rate_hz) or rate_hz < MIN_RATE_HZ:
            raise ValueError(f"rate_hz must be a finite number >= {MIN_RATE_HZ}, got {rate_hz!r}")
        for name in ("lat_deg", "lon_deg", "alt_m"):
            if not math.isfinite(getattr(home, name)):
                raise ValueError(f"home.{name} must be finite, got {getattr(home, name)!r}")
        if not -89.0 <= home.lat_deg <= 89.0 or not -180.0 <= home.lon_deg <= 180.0:
            raise ValueError(f"home must have lat in [-89, 89] and lon in [-180, 180], got {home}")
        self.home = home
        self.rate_hz = float(rate_hz)
        self.dt = 1.0 / self.rate_hz
        self._steps = 0
        # local flat-earth radii at home: metres per radian of latitude / longitude
        lat0 = math.radians(home.lat_deg)
        s = 1.0 - _WGS84_E2 * math.sin(lat0) ** 2
        self._m_per_rad_lat = _WGS84_A * (1.0 - _WGS84_E2) / s ** 1.5
        self._m_per_rad_lon = _WGS84_A / math.sqrt(s) * math.cos(lat0)
        self._lat0, self._lon0 = lat0, math.radians(home.lon_deg)

        jsbsim.set_logger(jsbsim.DefaultLogger(jsbsim.LogLevel.FATAL))   # its load warnings are harmless noise
        fdm = jsbsim.FGFDMExec(jsbsim.get_default_root_dir())
        fdm.set_debug_level(0)
        if not fdm.load_model("F450"):
            raise RuntimeError("JSBSim could not load the F450 model from the jsbsim package data")
        fdm.set_dt(self.dt)
        self.fdm = fdm
        pm = fdm.get_property_manager()

        def get(path: str):
            node = pm.get_node(path)
            if node is None:
                raise RuntimeError(f"JSBSim F450 has no property {path}")
            return node.get_double_value

        def put(path: str):
            return pm.get_node(path, True).set_double_value

        self._g = tuple(get(p) for p in (
            "position/lat-geod-rad", "position/long-gc-rad", "position/h-agl-ft",
            "velocities/v-north-fps", "velocities/v-east-fps", "velocities/v-down-fps",
            "attitude/phi-rad", "attitude/theta-rad", "attitude/psi-rad",
            "velocities/p-rad_sec", "velocities/q-rad_sec", "velocities/r-rad_sec"))
        self._wow = tuple(get(f"gear/unit[{i}]/WOW") for i in range(3))
        self._set_roll = put("fcs/aileron-cmd-norm")
        self._set_pitch = put("fcs/elevator-cmd-norm")
        self._set_yaw = put("fcs/rudder-cmd-norm")
        self._set_thr = put("fcs/throttle-cmd-norm")
        self._set_scas = put("fcs/ScasEngage")
        self._set_wind = tuple(put(f"atmosphere/wind-{a}-fps") for a in ("north", "east", "down"))
        self._first = True
        self.reset(start_ned, start_yaw_rad)

    # -- commands ---------------------------------------------------------------------------------

    def reset(self, pos_ned=(0.0, 0.0, 0.0), yaw_rad: float = 0.0, vel_ned=(0.0, 0.0, 0.0)) -> None:
        """Put the vehicle level at pos_ned (z <= 0; on the ground when z == 0), motors idle; time runs on."""
        n, e, d = _finite3("pos_ned", pos_ned)
        vn, ve, vd = _finite3("vel_ned", vel_ned)
        if not isinstance(yaw_rad, (int, float)) or not math.isfinite(yaw_rad):
            raise ValueError(f"yaw_rad must be a finite number, got {yaw_rad!r}")
        if d > 0.0:
            raise ValueError(f"pos_ned z must be <= 0 (the ground is at 0, down positive), got {d}")
        if max(abs(n), abs(e)) > 50_000.0 or d < -10_000.0:
            raise ValueError(f"pos_ned must stay within 50 km of home and 10 km above it, got {pos_ned!r}")
        fdm = self.fdm
        fdm["ic/lat-geod-rad"] = self._lat0 + n / self._m_per_rad_lat
        fdm["ic/long-gc-rad"] = self._lon0 + e / self._m_per_rad_lon
        fdm["ic/terrain-elevation-ft"] = self.home.alt_m / FT
        fdm["ic/h-agl-ft"] = (REST_AGL_M - d) / FT
        fdm["ic/phi-rad"] = 0.0
        fdm["ic/theta-rad"] = 0.0
        fdm["ic/psi-true-rad"] = math.atan2(math.sin(yaw_rad), math.cos(yaw_rad)) % (2 * math.pi)
        fdm["ic/vn-fps"], fdm["ic/ve-fps"], fdm["ic/vd-fps"] = vn / FT, ve / FT, vd / FT
        fdm["ic/p-rad_sec"] = fdm["ic/q-rad_sec"] = fdm["ic/r-rad_sec"] = 0.0
        self.set_controls(0.0, 0.0, 0.0, 0.0)
        if self._first:
            if not fdm.run_ic():
                raise RuntimeError("JSBSim rejected the F450 initial conditions")
            self._first = False
        else:
            fdm.reset_to_initial_conditions(0)
        self._set_scas(1.0)

    def set_wind_ned(self, wind_ned) -> None:
        """The air's velocity, m/s NED (JSBSim's atmosphere): the airframe's drag acts on its speed through it."""
        for put, w in zip(self._set_wind, _finite3("wind_ned", wind_ned)):
            put(w / FT)

    def set_controls(self, roll_rate: float, pitch_rate: float, yaw_rate: float, throttle: float) -> None:
        """Normalised F450 inputs: body-rate demands in [-1, 1] (x 0.75 rad/s), collective in [0, 1].

        Out-of-range values are clipped; NaN becomes 0 so that nothing non-finite reaches JSBSim.
        """
        self._set_roll(_clip(roll_rate, -1.0, 1.0, 0.0))
        self._set_pitch(_clip(pitch_rate, -1.0, 1.0, 0.0))
        self._set_yaw(_clip(yaw_rate, -1.0, 1.0, 0.0))
        self._set_thr(_clip(throttle, 0.0, 1.0, 0.0))

    def step(self, n: int = 1) -> None:
        run = self.fdm.run
        for _ in range(n):
            run()
        self._steps += n

    # -- state ------------------------------------------------------------------------------------

    @property
    def time_s(self) -> float:
        return self._steps * self.dt

    def raw(self) -> tuple[float, ...]:
        """Fast read for controllers: (n, e, d, vn, ve, vd, roll, pitch, yaw, p, q, r), SI units, yaw in (-pi, pi]."""
        g = self._g
        yaw = g[8]()
        if yaw > math.pi:
            yaw -= 2.0 * math.pi
        return (*self.position_ned(), g[3]() * FT, g[4]() * FT, g[5]() * FT,
                g[6](), g[7](), yaw, g[9](), g[10](), g[11]())

    def position_ned(self) -> tuple[float, float, float]:
        """(n, e, d) m from home: raw()'s first three, and the one read a physics tick needs beyond the controllers'."""
        g = self._g
        return ((g[0]() - self._lat0) * self._m_per_rad_lat, (g[1]() - self._lon0) * self._m_per_rad_lon,
                REST_AGL_M - g[2]() * FT)

    def on_ground(self) -> bool:
        """Any gear contact touching the terrain (JSBSim weight-on-wheels)."""
        w = self._wow
        return w[0]() > 0.5 or w[1]() > 0.5 or w[2]() > 0.5

    def state(self) -> VehicleState:
        n, e, d, vn, ve, vd, roll, pitch, yaw, p, q, r = self.raw()
        lat = self._g[0]()
        lon = self._g[1]()
        return VehicleState(
            time_s=self.time_s,
            pos_ned=np.array((n, e, d)), vel_ned=np.array((vn, ve, vd)),
            quat_wxyz=np.array(euler_to_quat(roll, pitch, yaw)),
            euler_rpy=np.array((roll, pitch, yaw)), rates_frd=np.array((p, q, r)),
            lat_deg=math.degrees(lat), lon_deg=math.degrees(lon), alt_msl_m=self.home.alt_m - d,
            on_ground=self.on_ground())
