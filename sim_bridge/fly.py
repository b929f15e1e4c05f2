"""`sim-bridge fly`: the SITL bridge and the companion as two processes, one mission, one summary.

The companion is `companion run` (the mission's model, or --model) when its weights exist, otherwise
`companion demo` (a scripted offboard square) with a message saying which files are missing.
The bridge's stdout carries its referee events (``referee: {json}``); the companion prints its .rrd path.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from sim_bridge.mission import DEFAULT_MISSION, load_bridge_mission


def _pump(proc: subprocess.Popen, prefix: str, lines: list[str]) -> None:
    for line in proc.stdout:
        line = line.rstrip("\n")
        lines.append(line)
        print(f"{prefix} {line}", flush=True)


def _start(args: list[str], prefix: str, lines: list[str]) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=env)
    threading.Thread(target=_pump, args=(proc, prefix, lines), daemon=True).start()
    return proc


def stop_process(proc: subprocess.Popen, timeout: float = 10.0) -> int:
    """SIGTERM, then SIGKILL after timeout; returns the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def referee_events(lines: list[str]) -> list[dict]:
    return [json.loads(l.split("referee: ", 1)[1]) for l in lines if l.startswith("referee: ")]


def companion_command(mission_path: str, model: str | None = None) -> tuple[list[str], str]:
    """(the companion's `python -m` arguments, a line saying what it will fly and why)."""
    from companion.config import load_config
    from companion.daemon import missing_weights, with_model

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
    bridge_args = ["sim_bridge", "run", "--mission", mission_path]
    if realtime:
        bridge_args.append("--realtime")
    if companion_args:
        comp_args = companion_args
    else:
        comp_args, note = companion_command(mission_path, model)
        print(note, flush=True)
    bridge_lines: list[str] = []
    comp_lines: list[str] = []
    bridge = _start(bridge_args, "[bridge]", bridge_lines)
    companion = None
    try:
        deadline = time.monotonic() + 30
        while not any(l.startswith("sim-bridge: mission") for l in bridge_lines):
            if bridge.poll() is not None or time.monotonic() > deadline:
                print("fly: sim-bridge did not start", file=sys.stderr)
                return 1
            time.sleep(0.05)
        companion = _start(comp_args, "[companion]", comp_lines)
        try:
            companion.wait(timeout_s)
        except subprocess.TimeoutExpired:
            print(f"fly: companion still running after {timeout_s:.0f} s; stopping it", file=sys.stderr)
        except KeyboardInterrupt:
            pass
    finally:                                   # both processes end with fly, whatever happened
        comp_rc = stop_process(companion) if companion is not None else 1
        time.sleep(0.2)
        bridge_rc = stop_process(bridge)
    summary = [e for e in referee_events(bridge_lines) if e.get("kind") == "summary"]
    print(f"fly: mission {mission.name} ({'realtime' if realtime else mission.clock.mode})")
    print("fly: referee summary: " + (json.dumps(summary[-1]) if summary else "none (no trial ended)"))
    for line in comp_lines:
        if ".rrd" in line:
            print(f"fly: {line}")
    print(f"fly: companion exit {comp_rc}, sim-bridge exit {bridge_rc}")
    return 0 if comp_rc == 0 and bridge_rc == 0 else 1
