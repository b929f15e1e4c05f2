"""Scores a trial: gates passed in order, misses, crashes, and a closing summary.

Rules (positions are the vehicle centre; the vehicle is a sphere of ``vehicle_radius_m``, 0.25 m default,
about the F450's motor-to-motor half span plus a propeller):

- pass: the path segment since the last update crosses the NEXT gate's plane in the travel direction
  with the whole vehicle inside the opening;
- crash: the vehicle touches a frame bar of any gate (the segment crosses a gate plane, either way, with the
  vehicle overlapping the ring, or a position lies within the radius of the ring); or ``report_crash``;
- miss: crossing the next gate's plane forward outside its frame (within ``miss_distance_m`` of its centre);
  crossing another gate's opening forward first (wrong order); going farther than ``miss_distance_m`` from
  the next gate after having come within ``approach_m`` of it; ``gate_timeout_s`` without passing it
  (counted from the trial start, then from the last pass).

The trial clock (timeouts, time, mean speed) starts at ``start(t)``, or by itself once the vehicle is
``START_MOVE_M`` = 0.5 m away from where the first update saw it (lift-off), so time spent on the ground
waiting for the companion does not count. Crashes are scored from the first update.

A trial ends at the first miss or crash (the update or ``report_crash`` returns that event), after
``max_gates`` passes, or at ``finish``; afterwards ``done`` is true, updates return nothing and
``summary`` returns the final score (stamped at the end) for the caller to publish once.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sim_bridge.world import GATE_INNER_M, GATE_OUTER_M, Track, track_arrays, validate_track

VEHICLE_RADIUS_M = 0.25
START_MOVE_M = 0.5


@dataclass
class RefereeEvent:
    stamp_s: float
    kind: str            # "gate_passed", "miss", "crash", "summary"
    gate: int            # the gate concerned (for a summary: the next gate when it ended)
    lap: int             # 1-based lap in progress when it happened (for a summary: completed laps)
    detail: str = ""
    data: dict = field(default_factory=dict)   # extra fields, merged into to_dict()

    def to_dict(self) -> dict:
        d = {"stamp_s": self.stamp_s, "stamp_ns": int(round(self.stamp_s * 1e9)), "kind": self.kind,
             "gate": self.gate, "lap": self.lap, "detail": self.detail}
        d.update(self.data)
        return d


def _ring_distance(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """In-plane distance from (x, y) to the frame ring (0 on the bars)."""
    a, b = GATE_OUTER_M / 2, GATE_INNER_M / 2
    ax, ay = np.abs(x), np.abs(y)
    m = np.maximum(ax, ay)
    outside = np.hypot(np.maximum(ax - a, 0.0), np.maximum(ay - a, 0.0))
    return np.where(m < b, b - m, np.where(m > a, outside, 0.0))


class Referee:
    def __init__(self, track: Track, max_gates: int = 32, miss_distance_m: float = 4.0,
                 gate_timeout_s: float = 15.0, approach_m: float = 2.0,
                 vehicle_radius_m: float = VEHICLE_RADIUS_M):
        validate_track(track)
        if isinstance(max_gates, bool) or not isinstance(max_gates, (int, np.integer)) or max_gates < 1:
            raise ValueError(f"max_gates must be a positive integer, got {max_gates!r}")
        for k, v in (("miss_distance_m", miss_distance_m), ("gate_timeout_s", gate_timeout_s),
                     ("approach_m", approach_m), ("vehicle_radius_m", vehicle_radius_m)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{k} must be a finite number >= 0, got {v!r}")
        if not approach_m < miss_distance_m:
            raise ValueError(f"approach_m ({approach_m}) must be below miss_distance_m ({miss_distance_m})")
        if not vehicle_radius_m < GATE_INNER_M / 2:
            raise ValueError(f"vehicle_radius_m ({vehicle_radius_m}) must be below half the opening "
                             f"({GATE_INNER_M / 2} m)")
        self.track, self.max_gates = track, int(max_gates)
        self.miss_distance_m, self.gate_timeout_s = float(miss_distance_m), float(gate_timeout_s)
        self.approach_m, self.vehicle_radius_m = float(approach_m), float(vehicle_radius_m)
        self._ta = track_arrays(track)
        self._plane_offsets = np.einsum("ij,ij->i", self._ta.centers, self._ta.normals)
        self._s_last: np.ndarray | None = None
        self._centers_t = [tuple(float(x) for x in c) for c in self._ta.centers]
        self.next_gate = 0
        self.gates_passed = 0
        self.done = False
        self.end_reason = ""
        self._t_start: float | None = None
        self._t_gate = 0.0            # when the next gate became next
        self._t_last: float | None = None
        self._t_end: float | None = None
        self._last: np.ndarray | None = None
        self._first: np.ndarray | None = None
        self._approached = False
        self._path_m = 0.0
        self._final: RefereeEvent | None = None
        self._end_detail = ""

    def set_track(self, track: Track) -> None:
        """The same gates, some of them moved (a fault during the flight): scored against from the next update."""
        validate_track(track)
        if len(track.gates) != self.n_gates:
            raise ValueError(f"set_track needs the same {self.n_gates} gates, got {len(track.gates)}")
        self.track = track
        self._ta = track_arrays(track)
        self._plane_offsets = np.einsum("ij,ij->i", self._ta.centers, self._ta.normals)
        self._centers_t = [tuple(float(x) for x in c) for c in self._ta.centers]
        if self._last is not None:
            self._s_last = self._ta.normals @ self._last - self._plane_offsets

    @property
    def n_gates(self) -> int:
        return len(self.track.gates)

    def _lap(self) -> int:
        return self.gates_passed // self.n_gates + 1

    def note(self, t: float, kind: str, detail: str, data: dict | None = None) -> RefereeEvent:
        """An event from outside the scoring (an injected fault), at the gate and lap the trial is at."""
        return RefereeEvent(t, kind, self.next_gate, self._lap(), detail, dict(data or {}))

    def start(self, t: float) -> None:
        """Start the trial clock (timeouts, time, mean speed) now, if lift-off has not started it."""
        t = _time(t)
        if self._t_start is None:
            self._t_start = self._t_gate = t

    def update(self, t: float, pos_ned) -> list[RefereeEvent]:
        """Score the path since the last call; call every physics tick (so the no-event path is cheap)."""
        t = _time(t)
        p = _pos(pos_ned)
        if self.done:
            return []
        if self._t_last is not None and t < self._t_last:
            raise ValueError(f"time went backwards: {t} after {self._t_last}")
        if self._first is None:
            self._first = p
            self._first_t = tuple(float(x) for x in p)
        pt = (float(p[0]), float(p[1]), float(p[2]))        # math.dist is fast on tuples, slow on arrays
        if self._t_start is None and math.dist(pt, self._first_t) > START_MOVE_M:
            self.start(t)
        self._t_last = t
        events: list[RefereeEvent] = []
        s1 = self._ta.normals @ p - self._plane_offsets      # signed distance to every gate plane
        if self._last is not None:
            if self._t_start is not None:
                self._path_m += math.dist(pt, self._last_t)
            if ((self._s_last < 0) != (s1 < 0)).any():
                self._crossings(t, self._last, p, self._s_last, s1, events)
        self._last, self._last_t, self._s_last = p, pt, s1
        if not self.done and (np.abs(s1) < self.vehicle_radius_m).any():
            self._proximity(t, p, events)
        if not self.done and self._t_start is not None:
            self._progress(t, pt, events)
        return events

    def _crossings(self, t: float, p0: np.ndarray, p1: np.ndarray, s0: np.ndarray, s1: np.ndarray,
                   events: list) -> None:
        ta = self._ta
        crossed = np.flatnonzero((s0 < 0) != (s1 < 0))
        if len(crossed) == 0:
            return
        frac = s0[crossed] / (s0[crossed] - s1[crossed])
        for k in np.argsort(frac, kind="stable"):
            i = int(crossed[k])
            q = p0 + frac[k] * (p1 - p0)
            d = q - ta.centers[i]
            x, y = float(d @ ta.rights[i]), float(d @ ta.ups[i])
            forward = s1[i] >= 0
            ring = float(_ring_distance(np.array(x), np.array(y)))
            inside = max(abs(x), abs(y)) < GATE_INNER_M / 2
            where = f"at ({x:+.2f}, {y:+.2f}) m right/up of its centre"
            if ring < self.vehicle_radius_m:
                self._end(t, events, "crash", i, f"hit the frame of gate {i} {where}")
            elif inside and forward and i == self.next_gate:
                self._pass(t, i, x, y, events)
            elif inside and forward:
                self._end(t, events, "miss", self.next_gate,
                          f"wrong order: flew through gate {i} before gate {self.next_gate}")
            elif forward and not inside and i == self.next_gate and np.linalg.norm(d) <= self.miss_distance_m:
                self._end(t, events, "miss", i, f"passed beside gate {i} {where}")
            if self.done:
                return

    def _proximity(self, t: float, p: np.ndarray, events: list) -> None:
        ta = self._ta
        d = p - ta.centers
        s = np.einsum("ij,ij->i", d, ta.normals)
        near = np.flatnonzero(np.abs(s) < self.vehicle_radius_m)
        if len(near) == 0:
            return
        x = np.einsum("ij,ij->i", d[near], ta.rights[near])
        y = np.einsum("ij,ij->i", d[near], ta.ups[near])
        dist = np.hypot(s[near], _ring_distance(x, y))
        hit = np.flatnonzero(dist < self.vehicle_radius_m)
        if len(hit):
            i = int(near[hit[0]])
            self._end(t, events, "crash", i, f"touched the frame of gate {i} ({dist[hit[0]]:.2f} m from it)")

    def _progress(self, t: float, p: tuple[float, float, float], events: list) -> None:
        g = self.next_gate
        dist = math.dist(p, self._centers_t[g])
        if dist < self.approach_m:
            self._approached = True
        if self._approached and dist > self.miss_distance_m:
            self._end(t, events, "miss", g, f"flew away from gate {g} ({dist:.1f} m) without passing it")
        elif t - self._t_gate > self.gate_timeout_s:
            self._end(t, events, "miss", g, f"timeout: gate {g} not reached within {self.gate_timeout_s:g} s")

    def _pass(self, t: float, i: int, x: float, y: float, events: list) -> None:
        events.append(RefereeEvent(t, "gate_passed", i, self._lap(), f"gate {i} offset {math.hypot(x, y):.2f} m",
                                   {"offset_m": [x, y]}))
        self.gates_passed += 1
        self.next_gate = self.gates_passed % self.n_gates
        self._t_gate = t
        self._approached = False
        if self.gates_passed >= self.max_gates:
            self._end(t, events, "max_gates", i, f"{self.gates_passed} gates passed", event=False)

    def _end(self, t: float, events: list, kind: str, gate: int, detail: str, event: bool = True) -> None:
        if event:
            events.append(RefereeEvent(t, kind, gate, self._lap(), detail))
        self.done, self.end_reason, self._t_end = True, kind, t
        self._end_detail = detail
        self._final = self.summary(t)

    def report_crash(self, t: float, reason: str) -> list[RefereeEvent]:
        """A crash seen elsewhere (the autopilot's crash detector, ground impact): ends the trial."""
        t = _time(t)
        if self.done:
            return []
        events: list[RefereeEvent] = []
        self._end(t, events, "crash", self.next_gate, str(reason))
        return events

    def finish(self, t: float, reason: str = "stopped") -> None:
        """End the trial for an outside reason (time limit, shutdown); summary() then reports it."""
        t = _time(t)
        if not self.done:
            self._end(t, [], str(reason), self.next_gate, str(reason), event=False)

    def summary(self, t: float) -> RefereeEvent:
        """The score so far (or at the end, once done); fields in to_dict()."""
        if self.done and self._final is not None:
            return self._final
        t = _time(t)
        t_end = self._t_end if self.done else t
        start = self._t_start if self._t_start is not None else t_end
        time_s = max(t_end - start, 0.0)
        speed = self._path_m / time_s if time_s > 0 else 0.0
        laps = self.gates_passed // self.n_gates
        reason = self.end_reason if self.done else "running"
        why = self._end_detail if self.done else "running"
        detail = f"{self.gates_passed} gates, {laps} laps, {time_s:.1f} s, {speed:.2f} m/s; {reason}: {why}"
        return RefereeEvent(t_end, "summary", self.next_gate, laps, detail, {
            "gates_passed": self.gates_passed, "laps": laps, "time_s": time_s, "mean_speed_mps": speed,
            "path_m": self._path_m, "reason": reason, "reason_detail": why, "track": self.track.name,
            "n_gates": self.n_gates})


def _time(t) -> float:
    if isinstance(t, bool) or not isinstance(t, (int, float, np.floating, np.integer)) or not math.isfinite(t):
        raise ValueError(f"t must be a finite number of seconds, got {t!r}")
    return float(t)


def _pos(pos_ned) -> np.ndarray:
    try:
        p = np.asarray(pos_ned, dtype=float).ravel()
    except (TypeError, ValueError):
        raise ValueError(f"pos_ned must be 3 finite numbers, got {pos_ned!r}") from None
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"pos_ned must be 3 finite numbers, got {pos_ned!r}")
    return p
