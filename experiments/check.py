"""`sim-bridge check`: a mission file as `sim-bridge fly` reads it, both processes' tables, before anything runs
(or a campaign file as `sim-bridge campaign` reads it). Lines starting "warning:" say what would fly otherwise
than the file seems to say, "error:" what fly refuses; a MissionError names the first field that is wrong."""
from __future__ import annotations

from companion import wire
from companion.config import load_config, with_model
from companion.daemon import preflight
from companion.demo import square_problem
from companion.missionfile import load_toml
from experiments.fly import companion_command
from sim_bridge.mission import DEFAULT_MISSION, load_bridge_mission


def check(path: str | None = None, model: str | None = None) -> list[str]:
    path = str(DEFAULT_MISSION if path is None else path)
    if isinstance(load_toml(path).get("campaign"), dict):
        return _check_campaign(path, model)
    m = load_bridge_mission(path)
    cam = m.camera
    lines = [f"# bridge: {m.path}: {m.clock.mode} clock, track {m.track.name!r} ({len(m.track.gates)} gates), camera "
             f"{cam.width}x{cam.height} at {cam.rate_hz:g} Hz, {len(m.vehicles)} vehicle(s), "
             f"faults: {'yes' if m.faults else 'none'}, zenoh {'on' if m.zenoh.enabled else 'off'}"]
    if not m.zenoh.enabled:
        lines.append("error: [zenoh] enabled = false: a companion gets no camera frames (fly refuses it)")
    if cam.randomization is None or not cam.randomization.noise:
        lines.append("warning: the camera renders noise-free frames (no [camera.randomization] noise): the shipped "
                     "policies were trained on frames with pixel noise (missions/default.toml adds it)")
    several = len(m.vehicles) > 1
    for v in m.vehicles:
        pick = v.name if several else None
        c = with_model(load_config(m.path, vehicle=pick), model)
        args, note = companion_command(c, model, pick)
        if args[1] != "demo":
            preflight(c)                   # the weights and fitted files as the companion loads them
        elif problem := square_problem(c):
            lines.append(f"error: {v.name}: fly would fly the demo square, which refuses it: {problem}")
        how = f"{'lockstep' if c.lockstep.enabled else 'real time'}, link {c.link.url}"
        lines.append(f"warning: {v.name}: {note}; {how}" if args[1] == "demo" else f"# {v.name}: {note}; {how}")
        lines += [f"warning: {w}" for w in c.exposure_warnings()]
        for key, theirs, ours in (("camera_feed.key", wire.camera_key(v.name), c.camera_feed.key),
                                  ("lockstep.ack_key", wire.ack_key(v.name), c.lockstep.ack_key)):
            if ours != theirs and (key != "lockstep.ack_key" or c.lockstep.enabled):
                lines.append(f"warning: {v.name}'s [{key}] is {ours!r}, the bridge uses {theirs!r}")
        if c.lockstep.enabled and m.clock.mode == "realtime":
            lines.append(f"warning: {v.name}'s [lockstep] enabled = true on a real-time bridge: its acks are "
                         "ignored and it flies without the pipeline deadline (hover, then Hold, on a hung pipeline)")
    lines.append("# each companion's resolved values and weights: companion check --mission " + str(m.path)
                 + (" --vehicle NAME" if several else ""))
    return lines


def _check_campaign(path: str, model: str | None) -> list[str]:
    from experiments.campaign.config import load_campaign
    from experiments.campaign.runner import preflight

    c = load_campaign(path)
    cases = len(c.faults) or 1
    n = len(c.models) * len(c.levels) * len(c.seeds) * c.trials * cases
    faults = f", {cases} fault cases ({', '.join(name for name, _ in c.faults)})" if c.faults else ""
    lines = [f"# campaign: {path}: models {' '.join(c.models)}, levels {list(c.levels)}, seeds {list(c.seeds)}, "
             f"{c.trials} trial(s) each{faults}: {n} trials, {c.mode}, results in {c.out}"]
    if model is not None:
        lines.append("error: --model: a campaign file names its pilots ([campaign] models; sim-bridge campaign "
                     "--models picks among them)")
    try:
        preflight(c)                               # as the campaign refuses before flying
    except (ValueError, RuntimeError, OSError) as e:
        lines.append(f"error: {e}")
    return lines + [f"# a campaign file: fly it with sim-bridge campaign --config {path}"]
