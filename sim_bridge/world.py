"""Gates and tracks: the paper's circular track, its seeded noisy variants, and explicit gate lists.

Geometry, fixed here so the renderer, referee and expert agree:

- A gate is a vertical square ring, zero thickness. Its opening is ``GATE_INNER_M`` = 1.5 m square; the
  frame bars are ``GATE_FRAME_M`` = 0.2 m wide, so the outer edge is ``GATE_OUTER_M`` = 1.9 m square.
  Gates float (no posts). ``center_ned`` is the centre of the opening.
- ``yaw_rad`` is the direction of travel through the gate (its normal), NED heading: 0 north, pi/2 east.
- Circular tracks are flown clockwise seen from above (the heading increases, the vehicle turns right,
  positive yaw rate). Gate i sits at bearing 2*pi*i/n from the circle centre (the NED origin unless
  ``center_ne`` is given), so gate 0 is due north of the centre and faces east.
- Gate centres are ``GATE_HEIGHT_M`` = 2.0 m above the ground; height noise is added upward only.
- The default start pose is on the ground ``START_BEFORE_M`` = 4 m before gate 0 along its normal,
  facing through it.

Noisy tracks draw from ``numpy.random.default_rng(seed)``: first n radius offsets ``uniform(lo, hi, n)``,
then n height offsets ``uniform(0, ghn, n)``, in gate order; gate yaw stays the nominal circle's tangent.
The same seed gives the same track on any machine.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.missionfile import MissionError, Section
from sim_bridge.control import wrap_pi

GATE_INNER_M = 1.5          # side of the square opening
GATE_FRAME_M = 0.2          # width of each frame bar
GATE_OUTER_M = GATE_INNER_M + 2 * GATE_FRAME_M   # 1.9 m outer side
GATE_HEIGHT_M = 2.0         # default centre height above ground
START_BEFORE_M = 4.0        # default start distance before gate 0


def _vec3(v, what: str) -> tuple[float, float, float]:
    try:
        a = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be 3 numbers, got {v!r}") from None
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be 3 finite numbers, got {v!r}")
    return (float(a[0]), float(a[1]), float(a[2]))


def _finite(x, what: str) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float, np.floating, np.integer)) or not math.isfinite(x):
        raise ValueError(f"{what} must be a finite number, got {x!r}")
    return float(x)


@dataclass(frozen=True)
class Gate:
    center_ned: tuple[float, float, float]
    yaw_rad: float      # direction of travel through the gate (its normal)

    def __post_init__(self):
        object.__setattr__(self, "center_ned", _vec3(self.center_ned, "gate center_ned"))
        object.__setattr__(self, "yaw_rad", _finite(self.yaw_rad, "gate yaw_rad"))

    @property
    def normal(self) -> np.ndarray:
        return np.array([math.cos(self.yaw_rad), math.sin(self.yaw_rad), 0.0])

    @property
    def right(self) -> np.ndarray:
        """In-plane axis to the right of the travel direction (horizontal)."""
        return np.array([-math.sin(self.yaw_rad), math.cos(self.yaw_rad), 0.0])

    @property
    def height_m(self) -> float:
        return -self.center_ned[2]


@dataclass(frozen=True)
class Track:
    gates: tuple[Gate, ...]
    name: str = "custom"
    start_ned: tuple[float, float, float] | None = None   # None: on the ground before gate 0
    start_yaw_rad: float | None = None                     # None: facing through gate 0

    def __post_init__(self):
        gates = tuple(self.gates)
        for i, g in enumerate(gates):
            if not isinstance(g, Gate):
                raise ValueError(f"track gate {i} must be a Gate, got {type(g).__name__}")
        object.__setattr__(self, "gates", gates)
        if self.start_ned is None:
            if gates:
                g0 = gates[0]
                s = np.asarray(g0.center_ned) - START_BEFORE_M * g0.normal
                start = (float(s[0]), float(s[1]), 0.0)
            else:
                start = (0.0, 0.0, 0.0)
            object.__setattr__(self, "start_ned", start)
        else:
            object.__setattr__(self, "start_ned", _vec3(self.start_ned, "track start_ned"))
        if self.start_yaw_rad is None:
            object.__setattr__(self, "start_yaw_rad", gates[0].yaw_rad if gates else 0.0)
        else:
            object.__setattr__(self, "start_yaw_rad", _finite(self.start_yaw_rad, "track start_yaw_rad"))

    def __len__(self) -> int:
        return len(self.gates)

    def starting_at(self, first: int, start: tuple[float, float, float] | None = None) -> "Track":
        """The same gates flown from gate ``first`` on (it becomes gate 0), starting at ``start`` (north m, east m,
        yaw deg, on the ground) or, without one, before that gate as any track starts before its gate 0: how a
        second vehicle flies the same course elsewhere in the world."""
        if not 0 <= first < len(self.gates):
            raise ValueError(f"first gate {first} is not a gate of this {len(self.gates)}-gate track")
        if start is not None:
            n, e, yaw_deg = start
            return Track(self.gates[first:] + self.gates[:first], self.name, (n, e, 0.0), math.radians(yaw_deg))
        if first == 0:
            return self
        return Track(self.gates[first:] + self.gates[:first], self.name)

    def translated(self, d_ned) -> "Track":
        """The same track moved by d_ned (e.g. to put the start pose at home)."""
        d = np.asarray(_vec3(d_ned, "translation"))
        gates = tuple(Gate(tuple(np.asarray(g.center_ned) + d), g.yaw_rad) for g in self.gates)
        return Track(gates, self.name, tuple(np.asarray(self.start_ned) + d), self.start_yaw_rad)


@dataclass(frozen=True)
class TrackArrays:
    """The track as arrays for hot paths; row i is gate i."""
    centers: np.ndarray   # (G, 3)
    normals: np.ndarray   # (G, 3) travel direction
    rights: np.ndarray    # (G, 3) in-plane horizontal axis
    ups: np.ndarray       # (G, 3) in-plane vertical axis, (0, 0, -1)


def track_arrays(track: Track) -> TrackArrays:
    g = len(track.gates)
    centers = np.array([gt.center_ned for gt in track.gates], dtype=float).reshape(g, 3)
    yaw = np.array([gt.yaw_rad for gt in track.gates], dtype=float)
    z = np.zeros(g)
    normals = np.stack([np.cos(yaw), np.sin(yaw), z], axis=1)
    rights = np.stack([-np.sin(yaw), np.cos(yaw), z], axis=1)
    ups = np.tile([0.0, 0.0, -1.0], (g, 1))
    return TrackArrays(centers, normals, rights, ups)


def circular_track(n_gates: int = 8, radius_m: float = 8.0, height_m: float = GATE_HEIGHT_M,
                   center_ne: tuple[float, float] = (0.0, 0.0), name: str = "circle",
                   radius_offsets: np.ndarray | None = None,
                   height_offsets: np.ndarray | None = None) -> Track:
    """The paper's track: n equally spaced gates on a circle, flown clockwise seen from above."""
    if isinstance(n_gates, bool) or not isinstance(n_gates, (int, np.integer)) or n_gates < 1:
        raise ValueError(f"n_gates must be a positive integer, got {n_gates!r}")
    radius_m = _finite(radius_m, "radius_m")
    height_m = _finite(height_m, "height_m")
    if radius_m <= 0:
        raise ValueError(f"radius_m must be > 0, got {radius_m}")
    dr = np.zeros(n_gates) if radius_offsets is None else np.asarray(radius_offsets, float)
    dh = np.zeros(n_gates) if height_offsets is None else np.asarray(height_offsets, float)
    if dr.shape != (n_gates,) or dh.shape != (n_gates,):
        raise ValueError(f"radius/height offsets must have {n_gates} values each")
    gates = []
    for i in range(n_gates):
        r = radius_m + dr[i]
        if not r > 0:
            raise ValueError(f"gate {i}: radius {r:.3f} m must be > 0 (radius_m {radius_m} + noise {dr[i]:.3f})")
        a = 2 * math.pi * i / n_gates
        c = (center_ne[0] + r * math.cos(a), center_ne[1] + r * math.sin(a), -(height_m + dh[i]))
        gates.append(Gate(c, wrap_pi(a + math.pi / 2)))
    track = Track(tuple(gates), name)
    validate_track(track)
    return track


def noisy_circular_track(seed: int, grn: tuple[float, float], ghn: float, n_gates: int = 8,
                         radius_m: float = 8.0, height_m: float = GATE_HEIGHT_M,
                         center_ne: tuple[float, float] = (0.0, 0.0), name: str = "noisy") -> Track:
    """Gate radius noise U[grn[0], grn[1]) and height noise U[0, ghn), seeded; draw order in the module doc."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    lo, hi = (_finite(x, "grn") for x in grn)
    ghn = _finite(ghn, "ghn")
    if hi < lo:
        raise ValueError(f"grn must be (low, high) with low <= high, got {grn!r}")
    if ghn < 0:
        raise ValueError(f"ghn must be >= 0, got {ghn}")
    if isinstance(n_gates, bool) or not isinstance(n_gates, (int, np.integer)) or n_gates < 1:
        raise ValueError(f"n_gates must be a positive integer, got {n_gates!r}")
    rng = np.random.default_rng(seed)
    dr = rng.uniform(lo, hi, n_gates)
    dh = rng.uniform(0.0, ghn, n_gates)
    return circular_track(n_gates, radius_m, height_m, center_ne, name, dr, dh)


@dataclass(frozen=True)
class Preset:
    grn: tuple[float, float] = (0.0, 0.0)   # gate radius noise U[lo, hi) m
    ghn: float = 0.0                        # gate height noise U[0, ghn) m
    description: str = ""


PRESETS: dict[str, Preset] = {
    "circle": Preset((0.0, 0.0), 0.0, "8 gates, radius 8 m, no noise"),
    "level1": Preset((-1.0, 1.0), 2.0, "GRN U[-1, 1), GHN U[0, 2)"),
    "level2": Preset((-1.5, 1.5), 3.0, "GRN U[-1.5, 1.5), GHN U[0, 3)"),
}


def make_track(preset: str, seed: int = 0, n_gates: int = 8, radius_m: float = 8.0,
               height_m: float = GATE_HEIGHT_M) -> Track:
    """A preset track; "circle" ignores the seed."""
    if preset not in PRESETS:
        raise ValueError(f"unknown track preset {preset!r}; known: {', '.join(PRESETS)}")
    p = PRESETS[preset]
    if p.grn == (0.0, 0.0) and p.ghn == 0.0:
        return circular_track(n_gates, radius_m, height_m, name=preset)
    return noisy_circular_track(seed, p.grn, p.ghn, n_gates, radius_m, height_m,
                                name=f"{preset}-seed{seed}")


def validate_track(track: Track) -> None:
    """Raise ValueError naming the first problem: empty, underground gate, overlapping gates, bad start."""
    if not isinstance(track, Track):
        raise ValueError(f"expected a Track, got {type(track).__name__}")
    if not track.gates:
        raise ValueError("track has no gates")
    half = GATE_OUTER_M / 2
    for i, g in enumerate(track.gates):
        if g.height_m - half < 0:
            raise ValueError(f"gate {i} is underground: centre {g.height_m:.2f} m above ground, "
                             f"its frame needs >= {half:.2f} m")
    c = track_arrays(track).centers
    if len(c) > 1:
        d = np.linalg.norm(c[:, None, :] - c[None, :, :], axis=2)
        d[np.diag_indices(len(c))] = np.inf
        i, j = np.unravel_index(int(np.argmin(d)), d.shape)
        if d[i, j] < GATE_OUTER_M:
            i, j = min(i, j), max(i, j)
            raise ValueError(f"gates {i} and {j} overlap: centres {d[i, j]:.2f} m apart, "
                             f"need >= {GATE_OUTER_M:.2f} m")
    if track.start_ned[2] > 0:
        raise ValueError(f"start pose is underground (down = {track.start_ned[2]} m > 0)")


def track_from_mission(section) -> Track:
    """The [track] table: ``preset`` (+ ``seed``, ``n_gates``, ``radius_m``, ``height_m``) or an explicit
    ``[[track.gates]]`` list of {north, east, height | down, yaw_deg}; optional [track.start]
    {north, east, height | down, yaw_deg}. Errors are MissionErrors naming the field."""
    known = ("preset", "seed", "n_gates", "radius_m", "height_m", "gates", "start", "name")
    sec = Section(section.path, section.name, section.table, known)
    gates_raw = sec.table.get("gates")
    try:
        if gates_raw is not None:
            if "preset" in sec.table:
                raise sec.error("preset", "give either a preset or an explicit gates list, not both")
            for k in ("seed", "n_gates", "radius_m", "height_m"):
                if k in sec.table:
                    raise sec.error(k, "only applies to a preset, not to an explicit gates list")
            if not isinstance(gates_raw, list) or not gates_raw:
                raise sec.error("gates", "must be a non-empty list of tables [[track.gates]]")
            gates = []
            for i, t in enumerate(gates_raw):
                gs = Section(sec.path, sec.field_name(f"gates[{i}]"), t, ("north", "east", "height", "down", "yaw_deg"))
                n, e, d = _pose(gs, required=True)
                gates.append(Gate((n, e, d), math.radians(gs.number("yaw_deg", 0.0, -360.0, 360.0))))
            name = sec.string("name", "custom")
            start, start_yaw = _start(sec)
            track = Track(tuple(gates), name, start, start_yaw)
        else:
            preset = sec.choice("preset", "circle", PRESETS)
            seed = sec.integer("seed", 0, 0, 2**32 - 1)
            n_gates = sec.integer("n_gates", 8, 1, 64)
            radius = sec.number("radius_m", 8.0, 0.5, 200.0)
            height = sec.number("height_m", GATE_HEIGHT_M, GATE_OUTER_M / 2, 100.0)
            try:
                track = make_track(preset, seed, n_gates, radius, height)
            except ValueError as e:
                raise sec.error("preset", str(e)) from None
            if "name" in sec.table:
                track = Track(track.gates, sec.string("name", track.name), track.start_ned, track.start_yaw_rad)
            start, start_yaw = _start(sec)
            if start is not None or start_yaw is not None:
                track = Track(track.gates, track.name, start, start_yaw)
        validate_track(track)
    except MissionError:
        raise
    except ValueError as e:
        raise MissionError(sec.path, sec.name or "track", str(e)) from None
    return track


def _pose(s, required: bool) -> tuple[float, float, float]:
    for k in ("north", "east"):
        if required and k not in s.table:
            raise s.error(k, "is required")
    if "height" in s.table and "down" in s.table:
        raise s.error("height", "give height or down, not both")
    if required and "height" not in s.table and "down" not in s.table:
        raise s.error("height", "is required (or down)")
    n = s.number("north", 0.0, -1e4, 1e4)
    e = s.number("east", 0.0, -1e4, 1e4)
    if "down" in s.table:
        d = s.number("down", 0.0, -1e3, 1e3)
    else:
        d = -s.number("height", 0.0, -1e3, 1e3)
    return n, e, d


def _start(sec) -> tuple[tuple[float, float, float] | None, float | None]:
    if "start" not in sec.table:
        return None, None
    ss = Section(sec.path, sec.field_name("start"), sec.table["start"], ("north", "east", "height", "down", "yaw_deg"))
    pos = _pose(ss, required=False) if any(k in ss.table for k in ("north", "east", "height", "down")) else None
    yaw = math.radians(ss.number("yaw_deg", 0.0, -360.0, 360.0)) if "yaw_deg" in ss.table else None
    if pos is not None and not {"north", "east"} <= set(ss.table):
        raise ss.error("north", "start needs both north and east")
    return pos, yaw
