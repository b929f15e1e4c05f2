"""Ground-truth pilot toward the next gate: it labels the control data set D_c.

It sees the true pose and the track (the companion never does). Guidance is a vector field around the line
through the next gate's centre along its normal: the desired direction is ``L * normal - lateral_error``
with a lookahead ``L`` proportional to the distance before the gate plane (never below
``min_lookahead_m``). With L = k |s| the error shrinks like |s|^(1/k), so the vehicle reaches the centre
aligned with the normal from any start in front of the gate; k = 0.8 keeps the final turn gentle enough
for a vehicle that lags its command by a few tenths of a second (k = 1 would aim straight at the centre).
It does not steer around other gates' frames (starts on the track never need it). The speed is ``cruise_speed_mps``; the
commanded velocity changes by at most ``max_accel`` per second; yaw turns toward the desired travel
direction. The pilot switches to the next gate after crossing the current gate's plane near the gate or
when within ``switch_radius_m`` of its centre. A vehicle behind the next gate's plane (pushed past it) first
steps sideways clear of the frame, then flies back to a point ``recover_back_m`` in front of the gate.

Commands are body-frame [vx, vy, vz, yaw_rate] rotated by yaw only (MAVLink BODY_NED: vx forward, vy right,
vz down; m/s, rad/s), clipped to the label ranges of the paper's policy.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from sim_bridge.control import wrap_pi
from sim_bridge.world import GATE_OUTER_M, Track, track_arrays, validate_track

if TYPE_CHECKING:
    from sim_bridge.vehicle import VehicleState

# [vx, vy, vz, yaw_rate] label ranges (lo, hi)
LABEL_LOW = np.array([-1.0, -3.0, -3.0, -1.0])
LABEL_HIGH = np.array([7.0, 3.0, 3.0, 1.0])


def yaw_of(quat_wxyz) -> float:
    w, x, y, z = (float(v) for v in quat_wxyz)
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))



class ExpertPilot:
    def __init__(self, track: Track, cruise_speed_mps: float = 3.0, max_accel: float = 3.0,
                 switch_radius_m: float = 0.5, lookahead_gain: float = 0.8, min_lookahead_m: float = 0.8,
                 yaw_gain: float = 2.0, recover_back_m: float = 4.0, switch_lateral_m: float = 3.0):
        validate_track(track)
        for k, v in (("cruise_speed_mps", cruise_speed_mps), ("max_accel", max_accel),
                     ("lookahead_gain", lookahead_gain), ("min_lookahead_m", min_lookahead_m),
                     ("yaw_gain", yaw_gain), ("recover_back_m", recover_back_m),
                     ("switch_lateral_m", switch_lateral_m)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{k} must be a finite number > 0, got {v!r}")
        if not (isinstance(switch_radius_m, (int, float)) and 0 <= switch_radius_m < 5):
            raise ValueError(f"switch_radius_m must be in [0, 5), got {switch_radius_m!r}")
        if cruise_speed_mps > LABEL_HIGH[0]:
            raise ValueError(f"cruise_speed_mps must be <= {LABEL_HIGH[0]} (the label range), got {cruise_speed_mps}")
        self.track = track
        self.cruise, self.max_accel = float(cruise_speed_mps), float(max_accel)
        self.switch_radius = float(switch_radius_m)
        self.k_look, self.min_look, self.k_yaw = float(lookahead_gain), float(min_lookahead_m), float(yaw_gain)
        self.recover_back, self.switch_lateral = float(recover_back_m), float(switch_lateral_m)
        self._ta = track_arrays(track)
        self.reset()

    def reset(self, next_gate: int = 0) -> None:
        """Forget the flight so far (a new trial), aiming at next_gate."""
        if not 0 <= next_gate < len(self.track.gates):
            raise ValueError(f"next_gate must be in [0, {len(self.track.gates)}), got {next_gate}")
        self.next_gate = int(next_gate)
        self.recovering = False
        self._prev_s: float | None = None
        self._v_cmd: np.ndarray | None = None
        self._t: float | None = None

    def _gate_frame(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
        c, n = self._ta.centers[self.next_gate], self._ta.normals[self.next_gate]
        d = p - c
        s = float(d @ n)
        return c, n, s, d - s * n

    def _advance(self) -> None:
        self.next_gate = (self.next_gate + 1) % len(self.track.gates)
        self.recovering = False

    def desired_velocity_ned(self, p: np.ndarray) -> np.ndarray:
        """Where the pilot wants to go now, at cruise speed (updates gate switching)."""
        c, n, s, e = self._gate_frame(p)
        crossed = self._prev_s is not None and self._prev_s < 0 <= s and np.linalg.norm(e) < self.switch_lateral
        if crossed or np.linalg.norm(p - c) < self.switch_radius:
            self._advance()
            c, n, s, e = self._gate_frame(p)
        self._prev_s = s
        if s >= 0 and not self.recovering:
            self.recovering = True
        if self.recovering:
            if s < -self.recover_back + 0.5:
                self.recovering = False
            else:
                return self._recover_velocity(c, n, s, e)
        look = max(self.min_look, self.k_look * abs(s))
        v = look * n - e
        return self.cruise * v / np.linalg.norm(v)

    def _recover_velocity(self, c: np.ndarray, n: np.ndarray, s: float, e: np.ndarray) -> np.ndarray:
        right = self._ta.rights[self.next_gate]
        lat = float(e @ right)
        side = right * (1.0 if lat >= 0 else -1.0)
        clear = GATE_OUTER_M / 2 + 1.0
        if abs(lat) < clear - 0.2 and s > -0.5:
            v = side * clear - e - 0.3 * n          # step sideways, clear of the frame, drifting back
            speed = self.cruise
        else:                                       # back in front of the gate, arriving slowly
            target = c - self.recover_back * n + side * max(abs(lat), clear)
            v = target - (c + s * n + e)
            speed = min(self.cruise, 0.5 + 0.8 * float(np.linalg.norm(v)))
        norm = float(np.linalg.norm(v))
        return speed * (v / norm if norm > 1e-6 else -n)

    def command(self, state: "VehicleState") -> np.ndarray:
        """Body-frame [vx, vy, vz, yaw_rate] label for this state."""
        p = np.asarray(state.pos_ned, dtype=float).ravel()
        q = np.asarray(state.quat_wxyz, dtype=float).ravel()
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"state.pos_ned must be 3 finite numbers, got {state.pos_ned!r}")
        if q.shape != (4,) or not np.all(np.isfinite(q)) or float(q @ q) < 1e-12:
            raise ValueError(f"state.quat_wxyz must be 4 finite numbers, not all zero, got {state.quat_wxyz!r}")
        t = float(state.time_s)
        yaw = yaw_of(q)
        v_des = self.desired_velocity_ned(p)
        if self._v_cmd is None:
            v0 = np.asarray(getattr(state, "vel_ned", np.zeros(3)), dtype=float).ravel()
            self._v_cmd = v0 if v0.shape == (3,) and np.all(np.isfinite(v0)) else np.zeros(3)
            dt = 0.0
        else:
            dt = min(max(t - self._t, 0.0), 0.5) if self._t is not None else 0.0
        self._t = t
        dv = v_des - self._v_cmd
        step = self.max_accel * dt
        nd = float(np.linalg.norm(dv))
        v = v_des if nd <= step else self._v_cmd + dv * (step / nd)
        # yaw toward the desired travel direction (or the gate normal when hovering vertically)
        if math.hypot(v_des[0], v_des[1]) > 0.3:
            yaw_des = math.atan2(v_des[1], v_des[0])
        else:
            yaw_des = self.track.gates[self.next_gate].yaw_rad
        cy, sy = math.cos(yaw), math.sin(yaw)
        body = np.array([cy * v[0] + sy * v[1], -sy * v[0] + cy * v[1], v[2], self.k_yaw * wrap_pi(yaw_des - yaw)])
        body = np.clip(body, LABEL_LOW, LABEL_HIGH)
        self._v_cmd = np.array([cy * body[0] - sy * body[1], sy * body[0] + cy * body[1], body[2]])
        return body
