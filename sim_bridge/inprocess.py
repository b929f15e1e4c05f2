"""One trial flown in one process: world, autopilot, camera, referee and pilot, no Zenoh and no MAVLink.

It flies the sequence the SITL companion flies, on the same sim clock as the lockstep bridge, so that both
modes give the same results for the same seed:

1. the vehicle rests on the ground at the track's start pose plus the trial's seeded offset;
2. arm, then AUTO.TAKEOFF to the first gate's height (or ``takeoff_altitude_m``) at sim time 0;
3. at ``offboard_after_s`` after arming (a fixed sim time, so both modes switch at the same tick) the
   pilot's first setpoint is sent and the mode switched to OFFBOARD with body-velocity setpoints;
4. every camera frame (``camera.rate_hz`` of sim time, published after the physics tick that reaches the
   frame time, as the bridge does): render -> pilot -> setpoint, held until the next frame (as MAVSDK resends
   the last one); before the offboard switch frames are rendered and only observed (``pilot.observe``);
5. the referee scores every physics tick; the trial ends at the first miss or crash, at ``max_gates``, or at
   ``time_limit_s`` of sim time.

A pilot is any ``Callable[[image_uint8_HxWx3, stamp_s], setpoint[4]]`` ([vx, vy, vz, yaw_rate], body frame,
m/s and rad/s). A pilot with a ``bind(state_fn)`` method gets a function returning the vehicle's
``VehicleState`` before the flight: the expert uses it as ground truth, the model pilot only for the altitude
that the companion reads from telemetry.

Per-trial perturbation (from ``(seed, level, trial)``, see ``perturbation``): start position offset on the
ground, start yaw offset, and additive Gaussian image noise through the renderer's seeded noise tile.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Protocol, Sequence

import numpy as np

from sim_bridge.autopilot import FRAME_BODY_NED, Autopilot, Mode
from sim_bridge.camera import CameraConfig, Randomization, Renderer
from sim_bridge.params import Params
from sim_bridge.referee import Referee
from sim_bridge.vehicle import F450, Home, VehicleState
from sim_bridge.world import Track, validate_track

TYPE_MASK_VELOCITY_YAW_RATE = 1479    # MAVSDK set_velocity_body: velocity + yaw rate used
TRAJECTORY_COLUMNS = ("t_s", "north_m", "east_m", "down_m", "yaw_rad", "vx_sp", "vy_sp", "vz_sp", "yaw_rate_sp")


class Pilot(Protocol):
    def __call__(self, image: np.ndarray, stamp_s: float) -> Sequence[float]: ...


@dataclass(frozen=True)
class Perturbation:
    """What makes trials of one track differ; drawn by ``perturbation``."""
    start_offset_ne: tuple[float, float] = (0.0, 0.0)   # m, added to the track's start position
    start_yaw_offset_rad: float = 0.0
    image_noise_std: float = 0.0                        # 0..255 units; 0 = no noise
    seed: int = 0                                       # renderer noise and pilot sampling


@dataclass(frozen=True)
class FlightConfig:
    physics_hz: float = 250.0
    camera: CameraConfig = field(default_factory=CameraConfig)
    takeoff_altitude_m: float | None = None   # None: the first gate's centre height
    offboard_after_s: float = 6.0             # sim time from arming to the OFFBOARD switch
    max_gates: int = 32
    time_limit_s: float = 150.0               # sim time from arming
    params: dict[str, float] = field(default_factory=dict)
    home: Home = field(default_factory=Home)

    def __post_init__(self):
        if not isinstance(self.camera, CameraConfig):
            raise ValueError(f"camera must be a CameraConfig, got {type(self.camera).__name__}")
        for k in ("physics_hz", "offboard_after_s", "time_limit_s"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{k} must be a finite number > 0, got {v!r}")
        if self.physics_hz < 250.0:
            raise ValueError(f"physics_hz must be >= 250, got {self.physics_hz!r}")
        if self.takeoff_altitude_m is not None and not (
                isinstance(self.takeoff_altitude_m, (int, float)) and 0.5 <= self.takeoff_altitude_m <= 100.0):
            raise ValueError(f"takeoff_altitude_m must be None or in [0.5, 100] m, got {self.takeoff_altitude_m!r}")
        if isinstance(self.max_gates, bool) or not isinstance(self.max_gates, int) or self.max_gates < 1:
            raise ValueError(f"max_gates must be a positive integer, got {self.max_gates!r}")
        if self.time_limit_s <= self.offboard_after_s:
            raise ValueError(f"time_limit_s ({self.time_limit_s}) must exceed offboard_after_s "
                             f"({self.offboard_after_s})")
        Params(self.params)                    # unknown names / out-of-range values fail here, named


@dataclass
class TrialResult:
    gates_passed: int
    laps: int
    time_s: float            # the referee's trial time (from lift-off to the end)
    mean_speed_mps: float    # path length / time_s
    lap_time_s: float        # mean duration of the completed laps; NaN without one
    reason: str              # "miss", "crash", "max_gates", "time_limit", or the pilot's stop_reason
    detail: str
    sim_time_s: float        # sim time at the end, from arming
    frames: int              # pilot calls
    gate_times_s: list[float]
    trajectory: np.ndarray   # [K, 9] every frame from arming, columns TRAJECTORY_COLUMNS (setpoint NaN before
    #                          the OFFBOARD switch)


def _seed_int(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0])


def perturbation(seed: int, level: int, trial: int, start_position_m: float = 0.3,
                 start_yaw_deg: float = 5.0, image_noise_std: float = 4.0) -> Perturbation:
    """Seeded per-trial perturbation: offset uniform in a disc of start_position_m, yaw U[-d, d), noise std."""
    for k, v in (("seed", seed), ("level", level), ("trial", trial)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"{k} must be a non-negative integer, got {v!r}")
    for k, v in (("start_position_m", start_position_m), ("start_yaw_deg", start_yaw_deg),
                 ("image_noise_std", image_noise_std)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ValueError(f"{k} must be a finite number >= 0, got {v!r}")
    rng = np.random.default_rng([int(seed), int(level), int(trial), 7])
    r = start_position_m * math.sqrt(rng.uniform())
    a = rng.uniform(0.0, 2 * math.pi)
    dyaw = math.radians(rng.uniform(-start_yaw_deg, start_yaw_deg)) if start_yaw_deg > 0 else 0.0
    return Perturbation((r * math.cos(a), r * math.sin(a)), dyaw, float(image_noise_std),
                        _seed_int(seed, level, trial))


def noise_camera(camera: CameraConfig, noise_std: float) -> CameraConfig:
    """The camera with additive Gaussian pixel noise only (no colour, light or blur randomisation)."""
    if noise_std <= 0:
        return CameraConfig(camera.width, camera.height, camera.hfov_deg, camera.rate_hz, None)
    rnd = Randomization(ground_colors=False, sky_colors=False, lighting=False, gate_jitter=False, blur=False,
                        noise=True, per_frame=True, noise_std=float(noise_std))
    return CameraConfig(camera.width, camera.height, camera.hfov_deg, camera.rate_hz, rnd)


def start_pose(track: Track, p: Perturbation) -> tuple[tuple[float, float, float], float]:
    """The perturbed start pose on the ground: (pos_ned, yaw_rad)."""
    s = track.start_ned
    return ((s[0] + p.start_offset_ne[0], s[1] + p.start_offset_ne[1], 0.0),
            track.start_yaw_rad + p.start_yaw_offset_rad)


def _setpoint(sp) -> tuple[float, float, float, float]:
    try:
        a = np.asarray(sp, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"pilot must return 4 numbers [vx, vy, vz, yaw_rate], got {sp!r}") from None
    if a.shape != (4,):
        raise ValueError(f"pilot must return 4 numbers [vx, vy, vz, yaw_rate], got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"pilot returned a non-finite setpoint {a.tolist()}")
    return float(a[0]), float(a[1]), float(a[2]), float(a[3])


def _lap_time(gate_times: list[float], t_start: float, n_gates: int) -> float:
    """Mean duration of completed laps (lap k ends at pass k * n_gates)."""
    ends = [gate_times[k * n_gates - 1] for k in range(1, len(gate_times) // n_gates + 1)]
    if not ends:
        return math.nan
    return float(np.mean(np.diff([t_start] + ends)))


def fly_trial(track: Track, pilot: Pilot, config: FlightConfig = FlightConfig(),
              perturb: Perturbation = Perturbation()) -> TrialResult:
    """Fly one trial in-process and score it (see the module doc for the sequence)."""
    validate_track(track)
    if not callable(pilot):
        raise ValueError(f"pilot must be callable (image, stamp_s) -> setpoint, got {type(pilot).__name__}")
    if not isinstance(config, FlightConfig):
        raise ValueError(f"config must be a FlightConfig, got {type(config).__name__}")
    pos0, yaw0 = start_pose(track, perturb)
    vehicle = F450(config.home, config.physics_hz, pos0, yaw0)
    ap = Autopilot(vehicle, Params(config.params))
    renderer = Renderer(track, noise_camera(config.camera, perturb.image_noise_std), seed=perturb.seed)
    referee = Referee(track, max_gates=config.max_gates)
    if hasattr(pilot, "bind"):
        pilot.bind(ap.state)

    alt = config.takeoff_altitude_m if config.takeoff_altitude_m is not None else track.gates[0].height_m

    def arm_and_take_off() -> None:
        ok, why = ap.arm()
        if not ok:
            raise RuntimeError(f"in-process trial: arming refused: {why}")
        ok, why = ap.takeoff(alt)
        if not ok:
            raise RuntimeError(f"in-process trial: {why}")

    period = 1.0 / config.camera.rate_hz
    next_frame_t = 0.0
    t_arm = math.inf                 # the SITL bridge steps once, publishes frame 0, and the companion arms then
    offboard = False
    gate_times: list[float] = []
    rows: list[tuple[float, ...]] = []
    sp = (0.0, 0.0, 0.0, 0.0)
    frames = 0
    t = t_arm
    while not referee.done:
        ap.step()
        t = vehicle.time_s
        n, e, d = vehicle.raw()[:3]
        for ev in referee.update(t, (n, e, d)):
            if ev.kind == "gate_passed":
                gate_times.append(ev.stamp_s)
        if ap.crashed and not referee.done:
            referee.report_crash(t, ap.crash_reason)
        if referee.done:
            break
        if t - t_arm >= config.time_limit_s:
            referee.finish(t, "time_limit")
            break
        if t + 1e-9 >= next_frame_t:
            next_frame_t += period
            if t_arm == math.inf:
                arm_and_take_off()
                t_arm = t
            s = vehicle.state()
            # Every frame is rendered, and seen by the pilot, from the first one on, as the bridge and the
            # companion do: the renderer's noise and the model's sampling then stay in step with SITL.
            image = renderer.render(s.pos_ned, s.quat_wxyz)
            if not offboard and t - t_arm + 1e-9 < config.offboard_after_s:
                observe = getattr(pilot, "observe", None)
                if observe is not None:
                    observe(image, t)
                rows.append((t, s.pos_ned[0], s.pos_ned[1], s.pos_ned[2], s.euler_rpy[2], *(math.nan,) * 4))
                continue
            sp = _setpoint(pilot(image, t))
            frames += 1
            stop = getattr(pilot, "stop_reason", "")
            if stop:                           # the companion's own failsafe ended the mission (e.g. uncertain)
                referee.finish(t, stop)
                break
            ok, why = ap.set_offboard_setpoint(FRAME_BODY_NED, TYPE_MASK_VELOCITY_YAW_RATE,
                                               velocity=sp[:3], yaw_rate=sp[3])
            if not ok:
                raise RuntimeError(f"in-process trial: {why}")
            if not offboard:
                ok, why = ap.set_mode(Mode.OFFBOARD)
                if not ok:
                    raise RuntimeError(f"in-process trial: {why}")
                offboard = True
            rows.append((t, s.pos_ned[0], s.pos_ned[1], s.pos_ned[2], s.euler_rpy[2], *sp))

    final = referee.summary(t)
    summ = final.data
    t_start = final.stamp_s - float(summ["time_s"])
    traj = np.array(rows, dtype=float).reshape(-1, len(TRAJECTORY_COLUMNS))
    return TrialResult(
        gates_passed=int(summ["gates_passed"]), laps=int(summ["laps"]), time_s=float(summ["time_s"]),
        mean_speed_mps=float(summ["mean_speed_mps"]),
        lap_time_s=_lap_time(gate_times, float(t_start), len(track.gates)),
        reason=str(summ["reason"]), detail=str(summ["reason_detail"]), sim_time_s=float(t - t_arm),
        frames=frames, gate_times_s=gate_times, trajectory=traj)


def trajectory_difference(a: np.ndarray, b: np.ndarray, tol_s: float = 1e-3) -> float:
    """RMS distance (m) between two trajectories' positions at the frames stamped alike in both (columns as
    TRAJECTORY_COLUMNS); the measure by which in-process and SITL flights of one trial are compared."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] < 4 or b.shape[1] < 4:
        raise ValueError(f"trajectories must be [K, >=4] arrays (t, n, e, d, ...), got {a.shape} and {b.shape}")
    if len(a) == 0 or len(b) == 0:
        raise ValueError("a trajectory is empty")
    j = np.clip(np.searchsorted(b[:, 0], a[:, 0]), 0, len(b) - 1)
    j = np.where((j > 0) & (np.abs(b[j - 1, 0] - a[:, 0]) < np.abs(b[j, 0] - a[:, 0])), j - 1, j)
    same = np.abs(b[j, 0] - a[:, 0]) <= tol_s
    if not same.any():
        raise ValueError("the trajectories share no frame time")
    d = a[same, 1:4] - b[j[same], 1:4]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


# -- pilots -----------------------------------------------------------------------------------------

class ExpertReference:
    """The ground-truth expert as a pilot (reference only: it ignores the image and reads the true state)."""

    def __init__(self, track: Track, **expert_kwargs):
        from sim_bridge.expert import ExpertPilot

        self.expert = ExpertPilot(track, **expert_kwargs)
        self._state: Callable[[], VehicleState] | None = None

    def bind(self, state_fn: Callable[[], VehicleState]) -> None:
        self._state = state_fn
        self.expert.reset()

    def __call__(self, image: np.ndarray, stamp_s: float) -> np.ndarray:
        if self._state is None:
            raise RuntimeError("ExpertReference needs bind(state_fn) before flying (it sees ground truth)")
        return self.expert.command(self._state())


class ModelPilot:
    """The companion's pipeline: model.predict(image) -> gate_prediction -> setpoint.

    Altitude for the gating band comes from the bound state, as the companion reads it from telemetry.
    """

    def __init__(self, model, thresholds=None, limits=None, setpoint: str = "mean",
                 uncertain_for_s: float | None = None):
        from companion.gating import Limits, Thresholds

        self.model = model
        self.thresholds = thresholds if thresholds is not None else Thresholds()
        self.limits = limits if limits is not None else Limits()
        self.setpoint = setpoint
        self.uncertain_for_s = uncertain_for_s      # None: no failsafe; else gating "hold" this long ends it
        self.stop_reason = ""
        self._hold_since: float | None = None
        self._state: Callable[[], VehicleState] | None = None
        self.verdicts = {"pass": 0, "slow": 0, "hold": 0}

    def bind(self, state_fn: Callable[[], VehicleState]) -> None:
        self._state = state_fn

    def observe(self, image: np.ndarray, stamp_s: float) -> None:
        """A frame before the offboard switch: the companion runs its model on it too (for its log)."""
        self.model.predict(image)

    def __call__(self, image: np.ndarray, stamp_s: float) -> np.ndarray:
        from companion.gating import gate_prediction

        alt = -float(self._state().pos_ned[2]) if self._state is not None else None
        decision = gate_prediction(self.model.predict(image), self.thresholds, self.limits, self.setpoint, alt)
        self.verdicts[decision.verdict] = self.verdicts.get(decision.verdict, 0) + 1
        if decision.verdict != "hold":
            self._hold_since = None
        elif self._hold_since is None:
            self._hold_since = stamp_s
        if (self.uncertain_for_s is not None and self._hold_since is not None
                and stamp_s - self._hold_since >= self.uncertain_for_s):
            self.stop_reason = "uncertain"
        return decision.setpoint
