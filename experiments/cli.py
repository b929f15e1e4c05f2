"""`sim-bridge`: run the SITL vehicle, check or fly a mission end to end, or run a campaign."""
from __future__ import annotations

import argparse
import sys

from companion import wire
from companion.config import load_config
from companion.missionfile import MissionError
from experiments import campaign
from experiments.fly import companion_command, fly
from models.catalog import MODEL_NAMES
from sim_bridge import cli as bridge_cli
from sim_bridge.mission import load_bridge_mission


def check(mission_path: str | None) -> list[str]:
    """What `sim-bridge fly` reads of a mission file, both processes' tables (the bridge's, then each vehicle's
    companion's), as lines; a MissionError names the first field that is wrong. Lines starting "warning:" say
    what would fly otherwise than the file seems to say."""
    m = load_bridge_mission(mission_path)
    lines = [f"# bridge: {m.path}: {m.clock.mode} clock, track {m.track.name!r} ({len(m.track.gates)} gates), camera "
             f"{m.camera.width}x{m.camera.height} at {m.camera.rate_hz:g} Hz, {len(m.vehicles)} vehicle(s), "
             f"faults: {'yes' if m.faults else 'none'}, zenoh {'on' if m.zenoh.enabled else 'off'}"]
    if not m.zenoh.enabled:
        lines.append("warning: [zenoh] enabled = false: no camera frames for a companion (fly refuses it)")
    several = len(m.vehicles) > 1
    for v in m.vehicles:
        pick = v.name if several else None
        c = load_config(m.path, vehicle=pick)
        note = companion_command(m.path, vehicle=pick)[1].removeprefix("fly: ").removeprefix(f"{v.name}: ")
        lines.append(f"# {v.name}: {note}; {'lockstep' if c.lockstep.enabled else 'real time'}, link {c.link.url}")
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


def _check(args: argparse.Namespace) -> int:
    lines = check(args.mission)
    for line in lines:
        print(line, file=sys.stderr if line.startswith("warning") else sys.stdout)
    return 0


def _fly(args: argparse.Namespace) -> int:
    return fly(args.mission, model=args.model, realtime=args.realtime)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="sim-bridge", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("run", help="run the SITL vehicle until SIGINT/SIGTERM")
    bridge_cli.add_run_arguments(p)
    p.set_defaults(func=bridge_cli.run)
    p = sub.add_parser("router", help="a Zenoh router for a bridge and companions on several hosts")
    bridge_cli.add_router_arguments(p)
    p.set_defaults(func=bridge_cli.router)
    p = sub.add_parser("check", help="validate a mission file as fly reads it (the bridge's and the companions' "
                                     "tables)")
    p.add_argument("--mission", help="mission TOML (default missions/default.toml)")
    p.set_defaults(func=_check)
    p = sub.add_parser("fly", help="start the bridge and the companion and fly the mission")
    p.add_argument("--mission", help="mission TOML (default missions/default.toml)")
    p.add_argument("--model", default=None, choices=MODEL_NAMES, help="navigation model (default from the mission)")
    p.add_argument("--realtime", action="store_true", help="real time instead of lockstep")
    p.set_defaults(func=_fly)
    p = sub.add_parser("campaign", help="fly every (model, level, seed, trial) of a campaign and tabulate")
    campaign.add_arguments(p)
    p.set_defaults(func=campaign.run)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except MissionError as e:
        print(f"sim-bridge: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
