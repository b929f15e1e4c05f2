"""A campaign trial flown by the real processes: ``sim-bridge run`` and ``companion run`` in lockstep on free
ports, on the mission ``trial_mission`` makes (the same track, start pose, image noise, parameters, camera and
limits as the in-process trial), scored like ``inprocess.fly_trial``.

The flight is followed over Zenoh by a ``FlightRecorder`` (experiments/recorder.py): the bridge's "ready" and
vehicle events, the referee's events, the companion's "mission_end", and every pose and ack. SITL cannot fly
the "expert" (no companion reads ground truth) and keeps each trial's mission, logs and .rrd under out/sitl/.
"""
from __future__ import annotations

import math
import socket
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from companion.config import (MissionLimits, dependability_table, failsafe_table, gating_table,
                              limits_table)
from companion.missionfile import write_toml
from companion.pilot import OFFBOARD_AFTER_S
from experiments.campaign.config import LEVELS, UNTRAINED, CampaignConfig
from experiments.campaign.trial import networks, trial_track
from experiments.inprocess import (GATING_HOLD, TrialResult, _lap_time, noise_camera, perturbation, start_pose,
                                  takeoff_altitude)
from experiments.processes import ROOT, Process, free_port
from experiments.recorder import FlightRecorder
from sim_bridge.camera import camera_table
from sim_bridge.faults import faults_table
from sim_bridge.referee import Referee

SITL_VEHICLE = "f450"
SITL_LOCKSTEP_TIMEOUT_S = 10.0    # wall s per ack: generous, since a timeout steps without the setpoint
SITL_START_TIMEOUT_S = 60.0       # wall s for the bridge to be ready and the companion to take off
SETTLE_S = 0.3                    # wall s for the last pose and ack to reach the recorder once decided
REFEREE_ENDS = ("referee", "max_gates")   # companion mission ends that the referee's summary decides
# companion.pilot End reasons that end a trial early
PILOT_ENDS = ("uncertain", "safe_stop", "camera_lost", "left_offboard", "disarmed")


def sitl_workdir(cfg: CampaignConfig, model: str, level: int, seed: int, trial: int) -> Path:
    """Where a SITL trial keeps its mission, process logs and .rrd (under the results folder)."""
    return Path(cfg.out) / "sitl" / f"{model}-L{level}-s{seed}-t{trial}"


def trial_mission(cfg: CampaignConfig, model: str, level: int, seed: int, trial: int,
                  mavlink_target: str = "127.0.0.1:14540", zenoh_listen: str = "tcp/127.0.0.1:7447") -> dict:
    """The mission-file tables that make the SITL processes fly this trial as ``fly_trial`` does: the same
    track, perturbed start pose, image-noise seed and std, parameters, camera, takeoff altitude, limits and
    torch threads. Tables of the companion's and the bridge's own types are written by their writers.

    The companion's ``max_duration_s`` counts from its take-off command (= arming), as the in-process
    ``time_limit_s`` does, so it is the time limit itself."""

    track = trial_track(level, seed)
    pert = perturbation(seed, level, trial, cfg.start_position_m, cfg.start_yaw_deg, cfg.image_noise_std)
    (n, e, _), yaw = start_pose(track, pert)
    f = cfg.flight
    alt = takeoff_altitude(track, f)
    doc = {
        "name": f"campaign-{model}-L{level}-s{seed}-t{trial}", "vehicle": SITL_VEHICLE, "seed": pert.seed,
        "home": asdict(f.home),
        "clock": {"mode": "lockstep", "physics_hz": f.physics_hz, "lockstep_timeout_s": SITL_LOCKSTEP_TIMEOUT_S},
        "mavlink": {"target": mavlink_target},
        "params": dict(f.params),
        "zenoh": {"listen": [zenoh_listen]},
        "track": {"preset": LEVELS[level], "seed": seed,
                  "start": {"north": n, "east": e, "height": 0.0, "yaw_deg": math.degrees(yaw)}},
        "camera": camera_table(noise_camera(f.camera, pert.image_noise_std)),
        "referee": {"max_gates": f.max_gates},
        "link": {"takeoff_altitude_m": alt},
        "camera_feed": {"connect": [zenoh_listen], "stale_after_s": cfg.camera_feed.stale_after_s,
                        "hold_after_s": cfg.camera_feed.hold_after_s},
        "model": {"name": model if model != "expert" else "M0", "seed": pert.seed, "setpoint": cfg.setpoint,
                  "threads": cfg.threads},
        "gating": gating_table(cfg.thresholds),
        "limits": limits_table(MissionLimits(f.max_gates, f.time_limit_s, cfg.limits)),
        "failsafe": failsafe_table(cfg.failsafe),
        "lockstep": {"enabled": True},
        "dependability": dependability_table(cfg.dependability),
    }
    if cfg.weights and cfg.weights != UNTRAINED:
        doc["model"]["weights"] = cfg.weights
    if cfg.fault is not None and cfg.fault[1]:
        doc["faults"] = faults_table(cfg.fault[1])    # seeded by the bridge from the mission seed, as in-process
    return doc


def check_sitl(cfg: CampaignConfig) -> None:
    """Refuse, before flying, what the SITL companion cannot fly as the in-process loop does."""

    if "expert" in cfg.models:
        raise ValueError("campaign mode 'sitl': the 'expert' pilot reads the true state and has no companion "
                         "daemon to fly it; fly it with mode 'inprocess'")
    if not math.isclose(cfg.flight.offboard_after_s, OFFBOARD_AFTER_S):
        raise ValueError(f"campaign mode 'sitl': [flight] offboard_after_s must be the companion's "
                         f"{OFFBOARD_AFTER_S:g} s, got {cfg.flight.offboard_after_s:g}")


def untrained_weights(workdir: Path) -> str:
    """The campaign's "untrained" networks written out as weights files, for the companion to load: the same
    seeded networks as in-process, so both modes fly one pilot."""
    from models import weights as wt

    d = workdir / "weights"
    if (d / "cmvae.pt").is_file():
        return str(d)
    d.mkdir(parents=True, exist_ok=True)
    nets = networks(UNTRAINED)
    enc = nets["cmvae"].encoder.config
    configs = {"cmvae": {"dropout_rate": enc.dropout_rate, "dropout_at": list(enc.dropout_at)},
               "ensemble": {"members": nets["ensemble"].members}, "probabilistic": {}, "deterministic": {}}
    for kind, net in nets.items():
        state = wt.cmvae_state(net) if kind == "cmvae" else net.state_dict()
        wt.save_weights(state, d / f"{kind}.pt", {"kind": kind, "config": configs[kind], "seed": 0})
    return str(d)


def _fly_processes(mission: Path, workdir: Path, recorder: FlightRecorder, timeout_s: float) -> str:
    """Run bridge and companion on ``mission`` until ``recorder`` heard the trial decided (the referee's
    summary or the companion's mission end); both always stopped. Returns the companion's output."""
    bridge = Process(["sim_bridge", "run", "--mission", str(mission)], workdir / "bridge.log", cwd=ROOT)
    companion = None
    try:
        if not recorder.wait(lambda: recorder.ready, SITL_START_TIMEOUT_S, bridge.running):
            why = "exited" if not bridge.running() else "timed out"
            raise RuntimeError(f"SITL trial: sim-bridge did not start ({why}):\n{bridge.output()[-3000:]}")
        companion = Process(["companion", "run", "--mission", str(mission)], workdir / "companion.log", cwd=ROOT)
        # Decided once the referee ends the trial or the companion ends its mission: landing afterwards changes
        # nothing that is scored.
        decided = recorder.wait(lambda: recorder.summary() is not None or recorder.mission_end() is not None,
                                timeout_s, lambda: companion.running() and bridge.running())
        if not decided and (companion.running() or not bridge.running()):
            why = "bridge exited" if not bridge.running() else f"not done after {timeout_s:.0f} s"
            raise RuntimeError(f"SITL trial: {why}:\n{bridge.output()[-2000:]}\n{companion.output()[-2000:]}")
        end = recorder.mission_end()
        if recorder.summary() is None and end is not None:
            if end.get("reason") in REFEREE_ENDS:           # the referee's summary is on its way
                recorder.wait(lambda: recorder.summary() is not None, 10.0, bridge.running)
            else:                                           # its end time: the vehicle leaving OFFBOARD, next
                recorder.wait(lambda: _offboard_times(recorder.vehicle_events())[1] is not None, 10.0,
                              bridge.running)
        time.sleep(SETTLE_S)
        return companion.output()
    finally:
        if companion is not None:
            companion.stop(20.0)
        bridge.stop()


def _sitl_end(mission_end: dict | None, summary: dict | None, t_stop: float | None, t_limit: float,
              comp_out: str) -> tuple[float, str, str]:
    """(end time, reason, detail) as ``fly_trial`` names them, from the referee or the companion's end."""
    if summary is not None and summary["stamp_s"] < t_limit:
        return float(summary["stamp_s"]), str(summary["reason"]), str(summary.get("reason_detail", ""))
    why = str(mission_end.get("reason", "")) if mission_end is not None else ""
    if why.startswith("max_duration") or t_stop is None or t_stop >= t_limit:
        return t_limit, "time_limit", ""
    if why in PILOT_ENDS:                               # the companion's own rules, as in-process names them
        return t_stop, why, ""
    raise RuntimeError(f"SITL trial: the companion ended for {why or 'no stated reason'!r}:\n{comp_out[-3000:]}")


def _offboard_times(events: list[tuple[float, str]]) -> tuple[float | None, float | None]:
    """(OFFBOARD switch, the first mode change after it) in sim s, from the bridge's vehicle events."""
    t_off = next((t for t, e in events if e == "mode OFFBOARD"), None)
    t_stop = next((t for t, e in events if t_off is not None and t > t_off and e.startswith("mode ")), None)
    return t_off, t_stop


def fly_trial_sitl(cfg: CampaignConfig, model: str, level: int, seed: int, trial: int,
                   workdir: str | Path, timeout_s: float = 900.0):
    """Fly one trial with the real processes, on free ports (parallel workers never share one), both always
    stopped. Returns the in-process ``TrialResult``: the trajectory is the bridge's pose topic (every frame)
    with the setpoints the companion acked, cut at the trial's end; the score is the bridge referee's summary
    or, when the companion ends first (time limit, uncertain), the referee replayed on that trajectory (its
    time and path are then at frame rate, not physics rate)."""

    check_sitl(replace(cfg, models=(model,)))
    workdir = Path(workdir).resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    mav = free_port(socket.SOCK_DGRAM)
    endpoint, rec_endpoint = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    doc = trial_mission(cfg, model, level, seed, trial, f"127.0.0.1:{mav}", endpoint)
    doc["zenoh"]["connect"] = [rec_endpoint]
    doc["camera_feed"]["connect"].append(rec_endpoint)
    if cfg.weights == UNTRAINED:
        doc["model"]["weights"] = untrained_weights(workdir)
    doc["link"].update({"url": f"udpin://127.0.0.1:{mav}", "connect_timeout_s": SITL_START_TIMEOUT_S,
                        "health_timeout_s": SITL_START_TIMEOUT_S})
    doc["logging"] = {"rrd": str(workdir / "{mission}-{model}.rrd")}
    mission = write_toml(workdir / "trial.toml", doc)
    recorder = FlightRecorder(SITL_VEHICLE, rec_endpoint, trajectory=True)    # first: the bridge connects to it
    try:
        comp_out = _fly_processes(mission, workdir, recorder, timeout_s)
        events, ref, traj = recorder.vehicle_events(), recorder.referee_events(), recorder.trajectory()
        mission_end, summary, status = recorder.mission_end(), recorder.summary(), recorder.companion_status()
    finally:
        recorder.close()
    reactions = [(d["stamp_ns"] / 1e9, str(d.get("text", ""))) for d in status
                 if d.get("kind") == "event" and not str(d.get("text", "")).startswith("referee:")]   # not its echo
    reactions += [(d["stamp_ns"] / 1e9, GATING_HOLD) for d in status
                  if d.get("kind") == "phase" and d.get("phase") == "uncertain"]
    logs = [d.get("path", "") for d in status if d.get("kind") == "flight_log"]

    t_arm = next((t for t, e in events if e == "armed"), None)
    if t_arm is None:
        raise RuntimeError(f"SITL trial: the vehicle was never armed:\n{comp_out[-3000:]}")
    _, t_stop = _offboard_times(events)
    t_end, reason, detail = _sitl_end(mission_end, summary, t_stop, t_arm + cfg.flight.time_limit_s, comp_out)
    traj = traj[traj[:, 0] < t_end - 1e-9]          # as in-process: the frame of the ending tick is not flown
    gate_times = [float(e["stamp_s"]) for e in ref if e.get("kind") == "gate_passed" and e["stamp_s"] <= t_end]
    track = trial_track(level, seed)
    if summary is None or summary["stamp_s"] > t_end + 1e-9:
        summary = _replayed_summary(track, cfg.flight.max_gates, traj, t_end, reason)
    t_start = t_end - float(summary["time_s"])
    return TrialResult(
        gates_passed=len(gate_times), laps=len(gate_times) // len(track.gates), time_s=float(summary["time_s"]),
        mean_speed_mps=float(summary["mean_speed_mps"]),
        lap_time_s=_lap_time(gate_times, t_start, len(track.gates)), reason=reason,
        detail=detail or str(summary.get("reason_detail", "")), sim_time_s=t_end - t_arm,
        frames=int(np.isfinite(traj[:, 5]).sum()), gate_times_s=gate_times, trajectory=traj,
        fault_events=[e for e in ref if e.get("kind") == "fault"], vehicle_events=events, reactions=reactions,
        log=log_readable(logs[-1]) if logs else "no log reported")


def log_readable(path: str | Path) -> str:
    """"ok" when the flight's .rrd reads back to its end with frames in it, else what is wrong."""
    import rerun as rr

    try:
        chunks = [c for c in rr.chunk.RrdReader(str(path)).stream().to_chunks() if not c.is_static]
    except Exception as e:                       # noqa: BLE001 - whatever the reader says is the finding
        return f"unreadable: {type(e).__name__}: {e}"[:200]
    return "ok" if chunks else "no frames"


def _replayed_summary(track, max_gates: int, traj: np.ndarray, t_end: float, reason: str) -> dict:

    ref = Referee(track, max_gates=max_gates)
    for row in traj:
        ref.update(float(row[0]), tuple(row[1:4]))
    ref.finish(t_end, reason)
    return ref.summary(t_end).data
