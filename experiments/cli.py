"""`sim-bridge`: run the SITL vehicle, check or fly a mission end to end, or run a campaign."""
from __future__ import annotations

import argparse
import sys

from companion.missionfile import MissionError
from experiments import campaign
from experiments.check import check
from experiments.fly import fly
from models.catalog import MODEL_NAMES
from sim_bridge import cli as bridge_cli


def _check(args: argparse.Namespace) -> int:
    lines = check(args.mission, args.model)
    for line in lines:
        print(line, file=sys.stdout if line.startswith("#") else sys.stderr)
    return 1 if any(line.startswith("error:") for line in lines) else 0


def _fly(args: argparse.Namespace) -> int:
    return fly(args.mission, model=args.model, realtime=args.realtime, pin=not args.no_pin)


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
                                     "tables), or a campaign file")
    p.add_argument("--mission", help="mission or campaign TOML (default missions/default.toml)")
    p.add_argument("--model", default=None, choices=MODEL_NAMES, help="as for fly")
    p.set_defaults(func=_check)
    p = sub.add_parser("fly", help="start the bridge and the companion and fly the mission")
    p.add_argument("--mission", help="mission TOML (default missions/default.toml)")
    p.add_argument("--model", default=None, choices=MODEL_NAMES, help="navigation model (default from the mission)")
    p.add_argument("--realtime", action="store_true", help="real time instead of lockstep")
    p.add_argument("--no-pin", action="store_true",
                   help="leave the processes to the scheduler (by default, in lockstep with enough CPUs, the bridge "
                        "and each companion run on CPUs of their own)")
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
