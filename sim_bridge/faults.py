"""Faults a mission injects (its [faults] table; fault campaigns fly one case each): seeded and time-windowed
camera faults, and world faults (a wind gust, MAVLink loss or latency, a moved gate), below.

Camera faults change the rendered frame (the shifts an out-of-distribution monitor must notice) or its delivery:

| kind | what the frame becomes |
|---|---|
| blackout | black |
| noise_burst | strong additive Gaussian noise (std 40) |
| brightness | overexposed: pixels x 1.8 |
| contrast | washed out: pulled 70 % toward mid-grey |
| occlusion | a grey block over 40 % of the frame (a soiled or blocked lens) |
| freeze | the frame of the fault's start, repeated |
| dropped | not delivered at all (the companion's camera timers see the gap) |
| delayed | delivered ``delay_s`` late: the newest frame at least that old, if newer than the last one delivered |

A mission lists them in its [faults] table; the bridge applies them to the frames it publishes, by sim time
from arming, and reports each start and end on the referee topic (``faults_from_mission``):

    [[faults.camera]]
    kind = "blackout"      # one of CAMERA_FAULTS (delay_s for "delayed")
    start_s = 12.0         # sim s from arming
    duration_s = 1.5

World faults, applied by the bridge and the in-process loop alike (``FlightFaults``, ticked every physics step):

    [[faults.wind]]        # a gust: JSBSim's atmosphere wind, a 1 - cos profile up to the peak and back
    start_s = 10.0
    duration_s = 2.0
    north_mps = 6.0        # peak wind, NED (m/s)
    east_mps = 0.0
    down_mps = 0.0

    [[faults.link]]        # MAVLink between companion and vehicle, by sim time (so the same in lockstep)
    kind = "loss"          # "loss" (datagrams dropped) | "latency" (held latency_s, in order)
    direction = "up"       # "up" (companion -> vehicle: setpoints, commands) | "down" (telemetry) | "both"
    start_s = 15.0
    duration_s = 2.0
    latency_s = 0.2        # latency only

    [[faults.gate]]        # a gate moved during the flight (for good: the track changes under the pilot)
    gate = 3               # the mission track's gate index
    start_s = 20.0
    north_m = 0.0          # offset of its centre, NED (m)
    east_m = 1.0
    down_m = 0.0
    yaw_deg = 0.0          # turn about the vertical
"""
from __future__ import annotations

import collections
import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from companion.missionfile import Section, finite_number
from sim_bridge.control import wrap_pi
from sim_bridge.world import Gate, Track, validate_track

IMAGE_FAULTS = ("blackout", "noise_burst", "brightness", "contrast", "occlusion", "freeze")
FRAME_FAULTS = ("dropped", "delayed")          # what reaches the companion, and when, rather than what it shows
CAMERA_FAULTS = IMAGE_FAULTS + FRAME_FAULTS


@dataclass(frozen=True)
class ImageFault:
    kind: str
    start_s: float          # sim time from arming
    duration_s: float
    seed: int = 0
    delay_s: float = 0.0    # "delayed" only

    def __post_init__(self) -> None:
        if self.kind not in CAMERA_FAULTS:
            raise ValueError(f"camera fault kind must be one of {CAMERA_FAULTS}, got {self.kind!r}")
        if not (math.isfinite(self.delay_s) and self.delay_s >= 0):
            raise ValueError(f"camera fault delay_s must be a finite number >= 0, got {self.delay_s!r}")
        _window("camera fault", self.start_s, self.duration_s)

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.start_s + self.duration_s


def apply_image_fault(image: np.ndarray, kind: str, rng: np.random.Generator, held: dict | None = None
                      ) -> np.ndarray:
    """The faulty version of one uint8 HxWx3 frame (a new array). ``held``: one fault's state over its window,
    kept by the caller (the frame a freeze repeats, the block an occlusion keeps); None for a single frame."""
    img = np.asarray(image)
    held = {} if held is None else held
    if kind == "blackout":
        return np.zeros_like(img)
    if kind == "noise_burst":
        return np.clip(img + rng.normal(0.0, 40.0, img.shape), 0, 255).astype(np.uint8)
    if kind == "brightness":
        return np.clip(img.astype(np.float32) * 1.8, 0, 255).astype(np.uint8)
    if kind == "contrast":
        return np.clip(128.0 + (img.astype(np.float32) - 128.0) * 0.3, 0, 255).astype(np.uint8)
    if kind == "occlusion":
        if "block" not in held:                 # drawn at the fault's first frame
            h, w = img.shape[:2]
            bh, bw = int(round(h * 0.63)), int(round(w * 0.63))         # 0.63^2 = 40 % of the frame
            y, x = int(rng.integers(0, h - bh + 1)), int(rng.integers(0, w - bw + 1))
            held["block"] = (slice(y, y + bh), slice(x, x + bw))
        out = img.copy()
        out[held["block"]] = 110
        return out
    if kind == "freeze":
        return held.setdefault("frame", img.copy()).copy()
    raise ValueError(f"image fault kind must be one of {IMAGE_FAULTS}, got {kind!r}")


class ImageFaults:
    """The frame filter of one flight: ``__call__(image, t)`` applies whichever fault is active at ``t``
    (sim s from arming). Seeded per fault, so a flight's faulty frames are the same on every run."""

    def __init__(self, faults: tuple[ImageFault, ...] | list[ImageFault]):
        self.faults = tuple(faults)
        self._rngs = [np.random.default_rng([f.seed, 11]) for f in self.faults]
        self._held: list[dict] = [{} for _ in self.faults]

    def active(self, t: float) -> ImageFault | None:
        for f in self.faults:
            if f.active(t):
                return f
        return None

    def __call__(self, image: np.ndarray, t: float) -> np.ndarray:
        for f, rng, held in zip(self.faults, self._rngs, self._held):
            if f.active(t) and f.kind not in FRAME_FAULTS:
                return apply_image_fault(image, f.kind, rng, held)
        return image


def _window(kind: str, start_s: float, duration_s: float) -> None:
    for k, v in (("start_s", start_s), ("duration_s", duration_s)):
        if not finite_number(v) or v < 0:
            raise ValueError(f"{kind} {k} must be a finite number >= 0, got {v!r}")


@dataclass(frozen=True)
class WindGust:
    start_s: float           # sim time from arming
    duration_s: float
    peak_ned: tuple[float, float, float]   # m/s at the middle of the window

    def __post_init__(self) -> None:
        _window("wind gust", self.start_s, self.duration_s)
        if len(self.peak_ned) != 3 or not all(math.isfinite(x) for x in self.peak_ned):
            raise ValueError(f"wind gust peak_ned must be 3 finite numbers, got {self.peak_ned!r}")

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.start_s + self.duration_s

    def wind_ned(self, t: float) -> np.ndarray:
        """The gust at t: 0 outside the window, (1 - cos) / 2 of the peak inside (the classic discrete gust)."""
        if not self.active(t) or self.duration_s == 0:
            return np.zeros(3)
        return np.asarray(self.peak_ned) * 0.5 * (1.0 - math.cos(2 * math.pi * (t - self.start_s) / self.duration_s))


@dataclass(frozen=True)
class GateMove:
    gate: int                # index in the mission's track
    start_s: float           # sim time from arming
    offset_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_deg: float = 0.0

    def __post_init__(self) -> None:
        _window("gate move", self.start_s, 0.0)
        if not all(math.isfinite(x) for x in (*self.offset_ned, self.yaw_deg)):
            raise ValueError(f"gate move offset and yaw must be finite, got {self.offset_ned!r}, {self.yaw_deg!r}")

    def moved(self, track: Track) -> Track:
        """The track with this gate moved (the start pose stays)."""
        if not 0 <= self.gate < len(track.gates):
            raise ValueError(f"gate move: gate {self.gate} is not a gate of this {len(track.gates)}-gate track")
        g = track.gates[self.gate]
        new = Gate(tuple(np.asarray(g.center_ned) + np.asarray(self.offset_ned)),
                   wrap_pi(g.yaw_rad + math.radians(self.yaw_deg)))
        gates = track.gates[:self.gate] + (new,) + track.gates[self.gate + 1:]
        moved = Track(gates, track.name, track.start_ned, track.start_yaw_rad)
        validate_track(moved)
        return moved


LINK_FAULTS = ("loss", "latency")
LINK_DIRECTIONS = ("up", "down", "both")


@dataclass(frozen=True)
class LinkFault:
    kind: str                # "loss" | "latency"
    direction: str           # "up" (companion -> vehicle) | "down" (vehicle -> companion) | "both"
    start_s: float           # sim time from arming
    duration_s: float
    latency_s: float = 0.0   # latency: how long each datagram is held (sim s)

    def __post_init__(self) -> None:
        if self.kind not in LINK_FAULTS:
            raise ValueError(f"link fault kind must be one of {LINK_FAULTS}, got {self.kind!r}")
        if self.direction not in LINK_DIRECTIONS:
            raise ValueError(f"link fault direction must be one of {LINK_DIRECTIONS}, got {self.direction!r}")
        _window("link fault", self.start_s, self.duration_s)
        if not (math.isfinite(self.latency_s) and self.latency_s >= 0):
            raise ValueError(f"link fault latency_s must be a finite number >= 0, got {self.latency_s!r}")

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.start_s + self.duration_s


class DelayLine:
    """One direction of the MAVLink link under faults: items pass, are dropped, or are held (in order) until a
    sim time. The bridge's endpoint and the in-process loop both send through one, so a fault is the same."""

    def __init__(self):
        self._held: collections.deque = collections.deque()
        self.dropped = 0

    def send(self, t: float, item, drop: bool, delay_s: float) -> list:
        """Offer ``item`` at sim time t; returns what comes out now, oldest first (the item itself when nothing
        is held and no fault applies)."""
        if drop:
            self.dropped += 1
        elif delay_s > 0 or self._held:
            self._held.append((t + delay_s, item))
        else:
            return [item]
        return self.due(t)

    def __len__(self) -> int:
        """Items held."""
        return len(self._held)

    def due(self, t: float) -> list:
        out = []
        while self._held and self._held[0][0] <= t + 1e-9:
            out.append(self._held.popleft()[1])
        return out


@dataclass(frozen=True)
class FaultPlan:
    """A mission's [faults] table: what goes wrong in a flight and when (sim s from arming)."""
    camera: tuple[ImageFault, ...] = ()
    wind: tuple[WindGust, ...] = ()
    gates: tuple[GateMove, ...] = ()
    link: tuple[LinkFault, ...] = ()

    def __bool__(self) -> bool:
        return bool(self.camera or self.wind or self.gates or self.link)

    @property
    def start_s(self) -> float | None:
        """When the first fault begins (sim s from arming); None for no fault."""
        starts = [f.start_s for group in (self.camera, self.wind, self.gates, self.link) for f in group]
        return min(starts) if starts else None

    def link_now(self, t: float, direction: str) -> tuple[bool, float]:
        """(drop, delay_s) for a datagram sent at t (sim s from arming) in direction "up" or "down"."""
        drop, delay = False, 0.0
        for f in self.link:
            if f.active(t) and f.direction in (direction, "both"):
                drop |= f.kind == "loss"
                delay = max(delay, f.latency_s if f.kind == "latency" else 0.0)
        return drop, delay


@dataclass
class FaultChanges:
    """What one tick changed: fault events (referee notes: detail, data), the wind to set, a moved track."""
    events: list[tuple[str, dict]]
    wind_ned: np.ndarray | None         # None: no wind faults in the plan
    track: Track | None                 # the whole track after a gate moved this tick


def _fault_name(group: str, f) -> tuple[str, str]:
    """(the event's "fault" field, the words for its detail)."""
    if group == "camera":
        return f.kind, f"camera {f.kind}"
    if group == "wind":
        return "wind_gust", "wind gust (peak N/E/D " + "/".join(f"{x:g}" for x in f.peak_ned) + " m/s)"
    extra = f" {f.latency_s:g} s" if f.kind == "latency" else ""
    return f"link_{f.kind}", f"MAVLink {f.kind}{extra} ({f.direction})"


class GateMoveError(ValueError):
    """A gate move that cannot be made on the track; ``index`` is its place in the plan's (the file's) list."""

    def __init__(self, index: int, message: str):
        super().__init__(message)
        self.index = index


class FlightFaults:
    """One flight's faults: ``image`` filters frames; ``tick(t)`` (t: sim s from arming, every physics step)
    says which faults started or ended, the wind now and the track after a gate moved. The bridge and the
    in-process loop both run it, so a fault is the same in SITL and in a campaign."""

    def __init__(self, plan: FaultPlan, track: Track):
        self.plan, self.track = plan, track
        self.image = ImageFaults(plan.camera)
        self._frame_faults = [f for f in plan.camera if f.kind in FRAME_FAULTS]
        self._keep_s = max((f.delay_s for f in self._frame_faults), default=0.0) + 0.5
        self._recent: collections.deque = collections.deque()        # (t, stamp, image) of the last _keep_s
        self._last_stamp = -math.inf
        self._on: set[tuple[str, int]] = set()
        order = sorted(range(len(plan.gates)), key=lambda i: plan.gates[i].start_s)
        self._moves = [plan.gates[i] for i in order]
        for i in order:                          # a bad move fails at start, not mid-flight
            try:
                track = plan.gates[i].moved(track)
            except ValueError as e:
                raise GateMoveError(i, str(e)) from None

    def camera_frame(self, t: float, stamp, image: np.ndarray):
        """The frame rendered at t (sim s from arming; ``stamp`` its sim time) as the companion gets it:
        (stamp, image) with the image faults applied, an older one while frames are delayed, or None (dropped,
        or nothing newer than the last one delivered yet)."""
        image = self.image(image, t)
        if not self._frame_faults:
            return stamp, image
        self._recent.append((t, stamp, image))
        while self._recent[0][0] < t - self._keep_s:
            self._recent.popleft()
        drop = any(f.kind == "dropped" and f.active(t) for f in self._frame_faults)
        delay = max((f.delay_s for f in self._frame_faults if f.kind == "delayed" and f.active(t)), default=0.0)
        if drop:
            return None
        frame = next(((s_, im) for t_, s_, im in reversed(self._recent) if t_ <= t - delay + 1e-9), None)
        if frame is None or frame[0] <= self._last_stamp:
            return None
        self._last_stamp = frame[0]
        return frame

    def tick(self, t: float) -> FaultChanges:
        events: list[tuple[str, dict]] = []
        for group, faults in (("camera", self.plan.camera), ("wind", self.plan.wind), ("link", self.plan.link)):
            for i, f in enumerate(faults):
                on, was = f.active(t), (group, i) in self._on
                if on == was:
                    continue
                what = "start" if on else "end"
                (self._on.add if on else self._on.discard)((group, i))
                name, label = _fault_name(group, f)
                events.append((f"{label} {what}s ({f.duration_s:g} s from {f.start_s:g} s after arming)",
                               {"fault": name, "state": what}))
        track = None
        while self._moves and self._moves[0].start_s <= t:
            m = self._moves.pop(0)
            self.track = track = m.moved(self.track)
            n, e, d = m.offset_ned
            events.append((f"gate {m.gate} moved by N/E/D {n:g}/{e:g}/{d:g} m, yaw {m.yaw_deg:g} deg "
                           f"({m.start_s:g} s after arming)", {"fault": "gate_moved", "state": "start",
                                                                "moved_gate": m.gate}))
        wind = sum((g.wind_ned(t) for g in self.plan.wind), np.zeros(3)) if self.plan.wind else None
        return FaultChanges(events, wind, track)


def faults_from_mission(sec: Section, seed: int) -> FaultPlan:
    """The [faults] table: ``[[faults.camera]]``, ``[[faults.wind]]``, ``[[faults.gate]]``, ``[[faults.link]]``; camera faults
    seeded from the mission's seed and their index."""
    Section(sec.path, sec.name, sec.table, ("camera", "wind", "gate", "link"))

    def tables(key: str) -> list[tuple[int, dict]]:
        raw = sec.table.get(key, [])
        if not isinstance(raw, list) or not all(isinstance(t, dict) for t in raw):
            raise sec.error(key, f"must be a list of tables [[faults.{key}]]")
        return list(enumerate(raw))

    camera = []
    for i, t in tables("camera"):
        f = Section(sec.path, sec.field_name(f"camera[{i}]"), t, ("kind", "start_s", "duration_s", "delay_s"))
        kind = f.choice("kind", "", CAMERA_FAULTS)
        if (kind == "delayed") != ("delay_s" in t):
            raise f.error("delay_s", "is required for kind = \"delayed\" (sim seconds each frame comes late)"
                          if kind == "delayed" else "only applies to kind = \"delayed\"")
        fault = ImageFault(kind, f.number("start_s", 0.0, 0.0, 1e6), f.number("duration_s", 1.0, 1e-3, 1e6),
                           delay_s=f.number("delay_s", 0.0, 1e-3, 10.0) if kind == "delayed" else 0.0)
        for j, other in enumerate(camera):       # the camera shows one fault at a time: the first would win
            if fault.start_s < other.start_s + other.duration_s and other.start_s < fault.start_s + fault.duration_s:
                raise f.error("start_s", f"overlaps camera[{j}] ({other.kind}, {other.start_s:g}-"
                                         f"{other.start_s + other.duration_s:g} s): one camera fault at a time")
        camera.append(fault)
    wind = []
    for i, t in tables("wind"):
        f = Section(sec.path, sec.field_name(f"wind[{i}]"), t, ("start_s", "duration_s", "north_mps", "east_mps",
                                                             "down_mps"))
        wind.append(WindGust(f.number("start_s", 0.0, 0.0, 1e6), f.number("duration_s", 2.0, 1e-3, 1e6),
                             tuple(f.number(k, 0.0, -30.0, 30.0) for k in ("north_mps", "east_mps", "down_mps"))))
    gates = []
    for i, t in tables("gate"):
        f = Section(sec.path, sec.field_name(f"gate[{i}]"), t, ("gate", "start_s", "north_m", "east_m", "down_m",
                                                             "yaw_deg"))
        if "gate" not in t:
            raise f.error("gate", "is required (the index of the gate that moves)")
        gates.append(GateMove(f.integer("gate", 0, 0, 10000), f.number("start_s", 0.0, 0.0, 1e6),
                              tuple(f.number(k, 0.0, -50.0, 50.0) for k in ("north_m", "east_m", "down_m")),
                              f.number("yaw_deg", 0.0, -360.0, 360.0)))
    link = []
    for i, t in tables("link"):
        f = Section(sec.path, sec.field_name(f"link[{i}]"), t, ("kind", "direction", "start_s", "duration_s",
                                                             "latency_s"))
        kind = f.choice("kind", "", LINK_FAULTS)
        if kind == "latency" and "latency_s" not in t:
            raise f.error("latency_s", "is required for a latency fault (sim seconds each datagram is held)")
        if kind == "loss" and "latency_s" in t:
            raise f.error("latency_s", "only applies to kind = \"latency\"")
        link.append(LinkFault(kind, f.choice("direction", "both", LINK_DIRECTIONS), f.number("start_s", 0.0, 0.0, 1e6),
                              f.number("duration_s", 1.0, 1e-3, 1e6),
                              f.number("latency_s", 0.0, 1e-3 if kind == "latency" else 0.0, 10.0)))
    return seeded(FaultPlan(tuple(camera), tuple(wind), tuple(gates), tuple(link)), seed)


def seeded(plan: FaultPlan, seed: int) -> FaultPlan:
    """The plan of a flight with this mission seed: camera fault i draws from seed * 1000 + i (the bridge reads
    a mission so; a campaign's in-process trial seeds its plan so, and both fly the same faulty frames)."""
    return dataclasses.replace(plan, camera=tuple(dataclasses.replace(f, seed=int(seed) * 1000 + i)
                                                  for i, f in enumerate(plan.camera)))


def faults_table(plan: FaultPlan) -> dict:
    """The [faults] table that ``faults_from_mission`` reads back as ``plan`` (missions written by campaigns)."""
    out: dict[str, list] = {}
    if plan.camera:
        out["camera"] = [{"kind": f.kind, "start_s": f.start_s, "duration_s": f.duration_s,
                          **({"delay_s": f.delay_s} if f.kind == "delayed" else {})} for f in plan.camera]
    if plan.wind:
        out["wind"] = [{"start_s": g.start_s, "duration_s": g.duration_s,
                        **dict(zip(("north_mps", "east_mps", "down_mps"), g.peak_ned))} for g in plan.wind]
    if plan.gates:
        out["gate"] = [{"gate": m.gate, "start_s": m.start_s, "yaw_deg": m.yaw_deg,
                        **dict(zip(("north_m", "east_m", "down_m"), m.offset_ned))} for m in plan.gates]
    if plan.link:
        out["link"] = [{"kind": f.kind, "direction": f.direction, "start_s": f.start_s, "duration_s": f.duration_s,
                        **({"latency_s": f.latency_s} if f.kind == "latency" else {})} for f in plan.link]
    return out
