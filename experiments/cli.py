"""`sim-bridge`: run the SITL vehicle, fly a mission end to end, or run a campaign."""
from __future__ import annotations

import argparse
import sys

from companion.missionfile import MissionError
from experiments import campaign
from experiments.fly import fly
from models.catalog import MODEL_NAMES
from sim_bridge import cli as bridge_cli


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
