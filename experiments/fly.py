"""`sim-bridge fly`: the SITL bridge and the companion as two processes, one mission, one summary.

The companion is `companion run` (the mission's model, or --model) when its weights exist, otherwise
`companion demo` (a scripted offboard square) with a message saying which files are missing. Both processes'
output is echoed with a prefix for the person watching; what fly decides comes over Zenoh (a
``FlightRecorder``, to which the bridge connects): the bridge is ready when it says so, and the summary printed
is the referee's. The .rrd path printed is the one the companion reports on its status topic.
"""
from __future__ import annotations

import json
import socket
import sys
from pathlib import Path

from companion.config import load_config, with_model
from experiments.processes import Process, free_port
from experiments.recorder import FlightRecorder
from models.catalog import missing_weights
from sim_bridge.mission import DEFAULT_MISSION, load_bridge_mission

BRIDGE_START_TIMEOUT_S = 30.0


def companion_command(mission_path: str, model: str | None = None) -> tuple[list[str], str]:
    """(the companion's `python -m` arguments, a line saying what it will fly and why)."""

    config = with_model(load_config(mission_path), model)
    name, weights = config.model.name, config.model.weights
    missing = missing_weights(name, weights)
    if missing:
        return (["companion", "demo", "--mission", mission_path],
                f"fly: no weights for {name} in {weights} (missing {', '.join(p.name for p in missing)}): "
                "flying the scripted demo square instead (train the models to fly the gates)")
    args = ["companion", "run", "--mission", mission_path]
    if model:
        args += ["--model", model]
    return args, f"fly: companion flies {name} from {weights}"


def fly(mission_path: str | None = None, model: str | None = None, realtime: bool = False,
        companion_args: list[str] | None = None, timeout_s: float = 600.0) -> int:
    """Fly one mission end to end; returns 0 when both processes ended cleanly."""
    mission_path = str(Path(mission_path) if mission_path else DEFAULT_MISSION)
    mission = load_bridge_mission(mission_path)          # fail early, with the file's own error
    if not mission.zenoh.enabled:
        print(f"fly: {mission_path}: [zenoh] enabled = false: the companion would get no camera frames",
              file=sys.stderr)
        return 1
    if companion_args:
        comp_args = companion_args
    else:
        comp_args, note = companion_command(mission_path, model)
        print(note, flush=True)
    listen = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    recorder = FlightRecorder(mission.vehicle, listen)    # before the bridge, which connects to it
    bridge_args = ["sim_bridge", "run", "--mission", mission_path, "--zenoh-connect", listen]
    if realtime:
        bridge_args.append("--realtime")
    bridge = Process(bridge_args, echo="[bridge]")
    companion = None
    try:
        if not recorder.wait(lambda: recorder.ready, BRIDGE_START_TIMEOUT_S, bridge.running):
            print("fly: sim-bridge did not start", file=sys.stderr)
            return 1
        companion = Process(comp_args, echo="[companion]")
        try:
            if companion.wait(timeout_s) is None:
                print(f"fly: companion still running after {timeout_s:.0f} s; stopping it", file=sys.stderr)
        except KeyboardInterrupt:
            pass
    finally:                                   # both processes end with fly, whatever happened
        comp_rc = companion.stop() if companion is not None else 1
        bridge_rc = bridge.stop()
        summary = recorder.summary()
        logs = [d for d in recorder.companion_status() if d.get("kind") == "flight_log"]
        recorder.close()
    print(f"fly: mission {mission.name} ({'realtime' if realtime else mission.clock.mode})")
    print("fly: referee summary: " + (json.dumps(summary) if summary else "none (no trial ended)"))
    for d in logs:
        print(f"fly: companion: {d.get('text', '')}")
    print(f"fly: companion exit {comp_rc}, sim-bridge exit {bridge_rc}")
    return 0 if comp_rc == 0 and bridge_rc == 0 else 1
