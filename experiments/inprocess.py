"""One trial flown in one process: world, autopilot, camera, referee and pilot, no Zenoh and no MAVLink.

It flies the sequence the SITL companion flies, on the same sim clock as the lockstep bridge, so that both
modes give the same results for the same seed:

1. the vehicle rests on the ground at the track's start pose plus the trial's seeded offset;
2. arm, then AUTO.TAKEOFF to the first gate's height (or ``takeoff_altitude_m``) at sim time 0;
3. every camera frame (``camera.rate_hz`` of sim time, published after the physics tick that reaches the
   frame time, as the bridge does) goes to the companion's own ``MissionPilot`` (companion/pilot.py), the
   state machine the daemon runs: it waits for the take-off, starts offboard, sends body-velocity setpoints
   (float32, as MAVLink carries them; held until the next frame, as MAVSDK resends the last one) and may end
   the mission (uncertain, its limits);
4. the referee scores every physics tick; the trial ends at the first miss or crash, at ``max_gates``, at
   ``time_limit_s`` of sim time, or when the pilot ends the mission.

The pilot's decisions come from a decider: ``model_decider`` (companion/pilot.py: the Bayesian pipeline behind
the gating) or ``ExpertReference`` (ground truth). A decider with a ``bind(state_fn)`` method gets a function
returning the vehicle's ``VehicleState`` before the flight; the model pilot sees only the altitude, as the
companion reads it from telemetry.

Per-trial perturbation (from ``(seed, level, trial)``, see ``perturbation``): start position offset on the
ground, start yaw offset, and additive Gaussian image noise through the renderer's seeded noise tile.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from companion.gating import Decision, Limits, Thresholds
from companion.pilot import (OFFBOARD_AFTER_S, Command, MissionPilot, Phase, PilotRules, Step, as_received,
                             model_decider)
from sim_bridge.autopilot import Autopilot, Mode
from sim_bridge.camera import CameraConfig, Randomization, Renderer
from sim_bridge.expert import ExpertPilot
from sim_bridge.faults import DelayLine, FaultPlan, FlightFaults
from sim_bridge.params import Params
from sim_bridge.referee import Referee
from sim_bridge.setpoints import VelocityBody
from sim_bridge.vehicle import F450, Home, VehicleState
from sim_bridge.world import Track, validate_track

MAVSDK_MODES = {Mode.AUTO_LOITER: "HOLD", Mode.AUTO_TAKEOFF: "TAKEOFF", Mode.AUTO_LAND: "LAND",   # the names
                Mode.AUTO_RTL: "RETURN_TO_LAUNCH", Mode.AUTO_READY: "READY", Mode.AUTO_MISSION: "MISSION"}  # it shows
TRAJECTORY_COLUMNS = ("t_s", "north_m", "east_m", "down_m", "yaw_rad", "vx_sp", "vy_sp", "vz_sp", "yaw_rate_sp")
GATING_HOLD = "gating hold"     # the reaction of an uncertain phase, in process and in SITL alike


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
    offboard_after_s: float = OFFBOARD_AFTER_S  # sim time from arming to the OFFBOARD switch (the pilot's rule)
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
    reason: str              # "miss", "crash", "max_gates", "time_limit", or the pilot's end ("uncertain", ...)
    detail: str
    sim_time_s: float        # sim time at the end, from arming
    frames: int              # frame slots a setpoint went out at (a gap in the frames: MAVSDK's stream)
    gate_times_s: list[float]
    trajectory: np.ndarray   # [K, 9] every frame from arming, columns TRAJECTORY_COLUMNS (setpoint NaN before
    #                          the OFFBOARD switch)
    fault_events: list[dict] = field(default_factory=list)   # each fault's start and end, as the bridge reports
    vehicle_events: list[tuple[float, str]] = field(default_factory=list)   # the autopilot's (sim s, text)
    reactions: list[tuple[float, str]] = field(default_factory=list)   # (sim s, text): the companion's WARN and
    #                                  ERROR events and its uncertain phase ("gating hold"): a fault's detection
    log: str = ""                      # SITL: "ok" when the companion's .rrd reads back, else what is wrong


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


def _lap_time(gate_times: list[float], t_start: float, n_gates: int) -> float:
    """Mean duration of completed laps (lap k ends at pass k * n_gates)."""
    ends = [gate_times[k * n_gates - 1] for k in range(1, len(gate_times) // n_gates + 1)]
    if not ends:
        return math.nan
    return float(np.mean(np.diff([t_start] + ends)))


def takeoff_altitude(track: Track, config: FlightConfig) -> float:
    """The AUTO.TAKEOFF altitude: the config's, or the first gate's centre height."""
    return config.takeoff_altitude_m if config.takeoff_altitude_m is not None else track.gates[0].height_m


def fly_trial(track: Track, pilot: MissionPilot, config: FlightConfig = FlightConfig(),
              perturb: Perturbation = Perturbation(),
              frame_filter: Callable[[np.ndarray, float], np.ndarray] | None = None,
              on_frame: Callable[[float, VehicleState, Step], None] | None = None,
              faults: FaultPlan = FaultPlan()) -> TrialResult:
    """Fly one trial in-process and score it (see the module doc for the sequence). ``faults``: a mission's
    [faults] (camera, wind, moved gates, by sim time from arming), run as the bridge runs them;
    ``frame_filter(image, t)`` changes each rendered frame (t in sim s from arming); ``on_frame(t, state, step)``
    sees every frame's pilot step (data collection)."""
    validate_track(track)
    if not isinstance(pilot, MissionPilot):
        raise ValueError(f"pilot must be a companion.pilot.MissionPilot, got {type(pilot).__name__}")
    if not isinstance(config, FlightConfig):
        raise ValueError(f"config must be a FlightConfig, got {type(config).__name__}")
    pos0, yaw0 = start_pose(track, perturb)
    vehicle = F450(config.home, config.physics_hz, pos0, yaw0)
    ap = Autopilot(vehicle, Params(config.params))
    renderer = Renderer(track, noise_camera(config.camera, perturb.image_noise_std), seed=perturb.seed)
    referee = Referee(track, max_gates=config.max_gates)
    world_faults = FlightFaults(faults, track) if faults else None
    fault_events: list[dict] = []
    up, down = DelayLine(), DelayLine()     # MAVLink in each direction, as the bridge's endpoint runs it
    telemetry: tuple[float | None, str | None, bool | None] = (None, None, None)   # altitude, flight mode, armed,
    #                                                                                as the companion has them
    last_frame_t = 0.0                      # stamp of the last frame the companion got
    last_setpoint: list[float] | None = None
    if hasattr(pilot.decide, "bind"):
        pilot.decide.bind(ap.state)

    def arm_and_take_off() -> None:
        ok, why = ap.arm()
        if not ok:
            raise RuntimeError(f"in-process trial: arming refused: {why}")
        # as in SITL: MAVSDK sets MIS_TAKEOFF_ALT, a float32 parameter, and takes off to it
        ok, why = ap.takeoff(float(np.float32(takeoff_altitude(track, config))))
        if not ok:
            raise RuntimeError(f"in-process trial: {why}")

    def command(ok_why: tuple[bool, str]) -> None:
        if not ok_why[0]:
            raise RuntimeError(f"in-process trial: {ok_why[1]}")

    reactions: list[tuple[float, str]] = []

    def react(t: float, step: Step) -> None:
        """What the companion reports (its WARN / ERROR events, its uncertain phase: the gating holds), as
        the SITL companion reports it on its status topic."""
        text = next((text for text, level in step.events if level in ("WARN", "ERROR")), None)
        if text is None and step.phase is Phase.UNCERTAIN:
            text = GATING_HOLD
        if text is not None:
            reactions.append((t, text))

    def link(t: float, direction: str) -> tuple[bool, float]:
        """(drop, delay_s) of the MAVLink link in ``direction`` at sim time t ([faults.link])."""
        return faults.link_now(t - t_arm, direction) if faults.link else (False, 0.0)

    def deliver(items: list) -> None:
        """Setpoints (and the OFFBOARD switch) reaching the autopilot, in the order they were sent."""
        for setpoint, start_offboard in items:
            command(ap.set_offboard_setpoint(VelocityBody(*as_received(setpoint))))
            if start_offboard:
                command(ap.set_mode(Mode.OFFBOARD))

    period = 1.0 / config.camera.rate_hz
    next_frame_t = 0.0
    t_arm = math.inf                 # the SITL bridge steps once, publishes frame 0, and the companion arms then
    gate_times: list[float] = []
    rows: list[tuple[float, ...]] = []
    frames = 0
    t = t_arm
    while not referee.done:
        ap.step()
        t = vehicle.time_s
        if world_faults is not None and t_arm != math.inf:
            changes = world_faults.tick(t - t_arm)
            if changes.wind_ned is not None:
                vehicle.set_wind_ned(changes.wind_ned)
            if changes.track is not None:
                renderer.set_track(changes.track)
                referee.set_track(changes.track)
            fault_events += [referee.note(t, "fault", detail, data).to_dict() for detail, data in changes.events]
        n, e, d = vehicle.raw()[:3]
        for ev in referee.update(t, (n, e, d)):
            if ev.kind == "gate_passed":
                gate_times.append(ev.stamp_s)
                pilot.referee_event(ev.kind)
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
            # Every frame is rendered and decided from the first one on, as the bridge and the companion do:
            # the renderer's noise and the model's sampling then stay in step with SITL.
            image = renderer.render(s.pos_ned, s.quat_wxyz)
            got = world_faults.camera_frame(t - t_arm, t, image) if world_faults is not None else (t, image)
            arrived = down.send(t, (-float(s.pos_ned[2]), MAVSDK_MODES.get(ap.mode, ap.mode.name), ap.armed),
                                *link(t, "down"))
            telemetry = arrived[-1] if arrived else telemetry
            deliver(up.due(t))
            if got is None:                     # no frame reaches the companion: its camera timers run
                step = pilot.no_frame(t - last_frame_t)
                if step is not None:
                    react(t, step)
                    if on_frame is not None:
                        on_frame(t - t_arm, s, step)
                sent = None
                if step is None or step.command is Command.SETPOINT:       # MAVSDK streams the last setpoint
                    last_setpoint = sent = step.setpoint if step is not None else last_setpoint
                    if last_setpoint is not None:
                        deliver(up.send(t, (last_setpoint, False), *link(t, "up")))
                elif step.command is Command.STOP_OFFBOARD:
                    command(ap.hold())
                    last_setpoint = None
                if step is not None and step.end is not None:
                    referee.finish(t, step.end.reason)
                    break
                frames += sent is not None                      # the slot's setpoint, as SITL acks it
                rows.append((t, s.pos_ned[0], s.pos_ned[1], s.pos_ned[2], s.euler_rpy[2],
                             *(sent if sent is not None else (math.nan,) * 4)))
                continue
            stamp, image = got
            last_frame_t = stamp
            if frame_filter is not None:
                image = frame_filter(image, t - t_arm)
            step = pilot.frame(image, stamp, telemetry[0], flight_mode=telemetry[1], armed=telemetry[2])
            react(t, step)
            if on_frame is not None:
                on_frame(t - t_arm, s, step)
            frames += step.command is not Command.NONE
            if step.end is not None:            # the companion's own rules end the mission (e.g. uncertain)
                referee.finish(t, "time_limit" if step.end.reason == "max_duration" else step.end.reason)
                break
            if step.command is Command.NONE:
                rows.append((t, s.pos_ned[0], s.pos_ned[1], s.pos_ned[2], s.euler_rpy[2], *(math.nan,) * 4))
                continue
            last_setpoint = step.setpoint
            deliver(up.send(t, (step.setpoint, step.command is Command.START_OFFBOARD), *link(t, "up")))
            rows.append((t, s.pos_ned[0], s.pos_ned[1], s.pos_ned[2], s.euler_rpy[2], *step.setpoint))

    final = referee.summary(t)
    summ = final.data
    t_start = final.stamp_s - float(summ["time_s"])
    traj = np.array(rows, dtype=float).reshape(-1, len(TRAJECTORY_COLUMNS))
    return TrialResult(
        gates_passed=int(summ["gates_passed"]), laps=int(summ["laps"]), time_s=float(summ["time_s"]),
        mean_speed_mps=float(summ["mean_speed_mps"]),
        lap_time_s=_lap_time(gate_times, float(t_start), len(track.gates)),
        reason=str(summ["reason"]), detail=str(summ["reason_detail"]), sim_time_s=float(t - t_arm),
        frames=frames, gate_times_s=gate_times, trajectory=traj, fault_events=fault_events,
        vehicle_events=list(ap.events), reactions=reactions)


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

def flight_rules(track: Track, config: FlightConfig, thresholds: Thresholds | None = None,
                 limits: Limits | None = None, setpoint: str = "mean", **failsafe) -> PilotRules:
    """The companion's rules for an in-process trial: its take-off altitude, gates and duration (the trial's
    time limit counts from arming, as the companion's max_duration_s counts from its first frame); ``failsafe``:
    PilotRules' failsafe keywords (companion.config.failsafe_rules), by default an uncertain pilot never ends it."""
    failsafe.setdefault("uncertain_action", "hold")
    return PilotRules(thresholds if thresholds is not None else Thresholds(),
                      limits if limits is not None else Limits(), setpoint, takeoff_altitude(track, config),
                      config.offboard_after_s, max_duration_s=config.time_limit_s, max_gates=config.max_gates,
                      **failsafe)


def model_pilot(model, rules: PilotRules, dependability=None) -> MissionPilot:
    """The companion's pipeline as it flies in the daemon: model.predict -> gating -> the mission pilot, with the
    dependability framework (companion/dependability/) when one is given."""
    return MissionPilot(rules, model_decider(model, rules), dependability=dependability)


class ExpertReference:
    """The ground-truth expert as a decider (reference only: it ignores the image and reads the true state)."""

    def __init__(self, track: Track, **expert_kwargs):
        self.expert = ExpertPilot(track, **expert_kwargs)
        self._state: Callable[[], VehicleState] | None = None

    def bind(self, state_fn: Callable[[], VehicleState]) -> None:
        self._state = state_fn
        self.expert.reset()

    def __call__(self, image: np.ndarray, altitude_m: float | None) -> tuple[Decision, None]:
        if self._state is None:
            raise RuntimeError("ExpertReference needs bind(state_fn) before flying (it sees ground truth)")
        return Decision(np.asarray(self.expert.command(self._state()), dtype=float), "pass"), None


class ScriptedDecider:
    """A plain function image -> [vx, vy, vz, yaw_rate] as a decider (scripted pilots, tests); its output is
    checked, so a broken script fails the trial with a clear error instead of flying a hover."""

    def __init__(self, fn: Callable[[np.ndarray], object]):
        self.fn = fn

    def __call__(self, image: np.ndarray, altitude_m: float | None) -> tuple[Decision, None]:
        sp = self.fn(image)
        try:
            a = np.asarray(sp, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise ValueError(f"pilot must return 4 numbers [vx, vy, vz, yaw_rate], got {sp!r}") from None
        if a.shape != (4,):
            raise ValueError(f"pilot must return 4 numbers [vx, vy, vz, yaw_rate], got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"pilot returned a non-finite setpoint {a.tolist()}")
        return Decision(a, "pass"), None


def scripted_pilot(fn: Callable[[np.ndarray], object], rules: PilotRules) -> MissionPilot:
    return MissionPilot(replace(rules, uncertain_action="hold"), ScriptedDecider(fn))


def expert_pilot(track: Track, rules: PilotRules, **expert_kwargs) -> MissionPilot:
    """The expert flown by the companion's mission pilot (same take-off and offboard switch as a model)."""
    return MissionPilot(replace(rules, uncertain_action="hold"), ExpertReference(track, **expert_kwargs))
