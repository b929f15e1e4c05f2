"""`sim-bridge fly`: the SITL bridge and a companion per vehicle as processes, one mission, a summary per vehicle.

The companion is `companion run` (the mission's model, or --model) when its weights exist, otherwise
`companion demo` (a scripted offboard square) with a message saying which files are missing. Both processes'
output is echoed with a prefix for the person watching; what fly decides comes over Zenoh (a
``FlightRecorder`` per vehicle, to which the bridge connects): the bridge is ready when it says so, and each
summary printed is the referee's for that vehicle. The .rrd paths printed are the ones the companions report on
their status topics.
"""
from __future__ import annotations

import json
import socket
import sys
import time

from companion.config import CompanionConfig, load_config, with_model
from experiments.processes import Process, cpu_groups, free_port
from experiments.recorder import FlightRecorder
from models.catalog import missing_weights
from sim_bridge.mission import DEFAULT_MISSION, load_bridge_mission

BRIDGE_START_TIMEOUT_S = 30.0
COMPANION_POLL_S = 0.2           # how often fly looks whether a companion has exited


def companion_command(config: CompanionConfig, model: str | None = None, vehicle: str | None = None,
                      realtime: bool = False) -> tuple[list[str], str]:
    """(the companion's `python -m` arguments, what it will fly and why) for a companion config read with
    ``vehicle`` (one of a [[vehicles]] mission's) and ``--model`` applied; ``realtime``: as the bridge is (fly
    --realtime), whatever the file's clock says."""
    name, weights, mission_path = config.model.name, config.model.weights, str(config.path)
    picked = ["--vehicle", vehicle] if vehicle else []
    picked += ["--realtime"] if realtime else []
    missing = missing_weights(name, weights)
    if missing:
        return (["companion", "demo", "--mission", mission_path, *picked],
                f"no weights for {name} in {weights} (missing {', '.join(p.name for p in missing)}): "
                "flying the scripted demo square instead (train the models to fly the gates)")
    args = ["companion", "run", "--mission", mission_path, *picked]
    if model:
        args += ["--model", model]
    return args, f"companion flies {name} from {weights}"


def _no_summary(r: FlightRecorder) -> str:
    """What fly says of a vehicle whose trial the referee did not end (the companion ended its mission first, as at
    its max_duration_s, or the flight was stopped): the gates it passed and why it ended."""
    gates = sum(1 for e in r.referee_events() if e.get("kind") == "gate_passed")
    end = r.mission_end()
    why = f"; the companion ended the mission: {end.get('text') or end.get('reason')}" if end else ""
    return f"none for {r.vehicle} (the referee did not end its trial): {gates} gates passed{why}"


def lockstep_cpus(threads: list[int]) -> list[set[int]] | None:
    """The CPUs of a lockstep flight's bridge and of each companion (running ``threads[i]`` torch threads), or None
    where they cannot have their own (too few CPUs for the processes or for a companion's threads)."""
    groups = cpu_groups(1 + len(threads))
    if groups is None or any(t > len(g) for t, g in zip(threads, groups[1:])):
        return None
    return groups


def _cpus_text(cpus: set[int]) -> str:
    """'CPU 3', 'CPUs 0-7', 'CPUs 0,2,4'."""
    c = sorted(cpus)
    if len(c) == 1:
        return f"CPU {c[0]}"
    return f"CPUs {c[0]}-{c[-1]}" if c[-1] - c[0] == len(c) - 1 else "CPUs " + ",".join(map(str, c))


def _summary_json(vehicle: str, summary: dict) -> str:
    """The referee's summary as one JSON line for programs, its sim times in whole nanoseconds (the referee's
    clock is a sum of physics steps: 53.800000000000004 reads 53.8)."""
    clock = {k: round(v, 9) for k in ("stamp_s", "time_s") if isinstance(v := summary.get(k), float)}
    return json.dumps({"vehicle": vehicle, **summary, **clock})


def _wait_for_companions(names: list[str], companions: list[Process], timeout_s: float) -> None:
    """Until every companion has exited, one has failed (the others would wait for it: in lockstep the clock
    stands at t = 0 until every vehicle's companion has acked a frame) or ``timeout_s`` has passed."""
    deadline = time.monotonic() + timeout_s
    while any(c.running() for c in companions):
        failed = [(n, c.returncode) for n, c in zip(names, companions) if c.returncode not in (None, 0)]
        if failed:
            who = ", ".join(f"{n}'s exited {rc}" for n, rc in failed)
            print(f"fly: a companion failed ({who}; its output is above): stopping the flight", file=sys.stderr)
            return
        if time.monotonic() > deadline:
            print(f"fly: a companion is still running after {timeout_s:.0f} s; stopping it", file=sys.stderr)
            return
        time.sleep(COMPANION_POLL_S)


def fly(mission_path: str | None = None, model: str | None = None, realtime: bool = False,
        companion_args: list[str] | None = None, timeout_s: float = 600.0, pin: bool = True) -> int:
    """Fly one mission end to end, one companion per vehicle; returns 0 when every process ended cleanly.
    ``pin``: in lockstep, the bridge and each companion on CPUs of their own where there are enough
    (``lockstep_cpus``)."""
    mission_path = str(DEFAULT_MISSION if mission_path is None else mission_path)
    mission = load_bridge_mission(mission_path)          # fail early, with the file's own error
    if not mission.zenoh.enabled:
        print(f"fly: {mission_path}: [zenoh] enabled = false: the companion would get no camera frames",
              file=sys.stderr)
        return 1
    names = [v.name for v in mission.vehicles]
    several = len(names) > 1
    commands, threads = [], []            # threads: each companion's [model] threads
    for name in names:
        pick = name if several else None
        if companion_args:
            commands.append(companion_args + (["--vehicle", pick] if pick else []))
            threads.append(1)
        else:
            config = with_model(load_config(mission_path, vehicle=pick), model)
            args, note = companion_command(config, model, pick, realtime)
            print(f"fly: {pick}: {note}" if pick else f"fly: {note}", flush=True)
            commands.append(args)
            threads.append(config.model.threads)
    lockstep = mission.clock.mode == "lockstep" and not realtime
    groups = lockstep_cpus(threads) if pin and lockstep else None
    if groups is not None:
        who = ["the bridge", *([f"{n}'s companion" for n in names] if several else ["the companion"])]
        where = ", ".join(f"{w} on {_cpus_text(c)}" for w, c in zip(who, groups))
        print(f"fly: lockstep: {where} (--no-pin: anywhere)", flush=True)
    groups = groups or [None] * (1 + len(names))
    recorders: list[FlightRecorder] = []
    bridge = None
    companions: list[Process] = []
    try:
        for name in names:                    # before the bridge, which connects to them
            recorders.append(FlightRecorder(name, f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"))
        bridge_args = ["sim_bridge", "run", "--mission", mission_path]
        for r in recorders:
            bridge_args += ["--zenoh-connect", r.listen]
        if realtime:
            bridge_args.append("--realtime")
        bridge = Process(bridge_args, echo="[bridge]", cpus=groups[0])
        ready = all(r.wait(lambda r=r: r.ready, BRIDGE_START_TIMEOUT_S, bridge.running) for r in recorders)
        if not ready:
            print("fly: sim-bridge did not start", file=sys.stderr)
            return 1
        for name, args, cpus in zip(names, commands, groups[1:]):
            companions.append(Process(args, echo=f"[{name}]" if several else "[companion]", cpus=cpus))
        try:
            _wait_for_companions(names, companions, timeout_s)
        except KeyboardInterrupt:
            pass
    finally:                                   # every process ends with fly, whatever happened
        comp_rcs = [c.stop() for c in companions] or [1]
        bridge_rc = bridge.stop() if bridge is not None else 1
        ends = [(r.vehicle, r.summary(), _no_summary(r), [d for d in r.companion_status()
                                                           if d.get("kind") == "flight_log"]) for r in recorders]
        for r in recorders:
            r.close()
    print(f"fly: mission {mission.name} ({'lockstep' if lockstep else 'realtime'})")
    for name, summary, instead, logs in ends:
        print("fly: referee summary: " + (_summary_json(name, summary) if summary else instead))
        for d in logs:
            print(f"fly: companion{f' {name}' if several else ''}: {d.get('text', '')}")
    print(f"fly: companion exit {', '.join(map(str, comp_rcs))}, sim-bridge exit {bridge_rc}")
    return 0 if all(rc == 0 for rc in comp_rcs) and bridge_rc == 0 else 1
