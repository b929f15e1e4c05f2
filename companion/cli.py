"""`companion`: the companion-computer daemon (camera -> Bayesian pipeline -> MAVSDK offboard).

Exit codes: 0 the flight ended (normally or by SIGTERM / SIGINT), 1 it could not start or go on,
2 the mission file (or an argument) is wrong; the message names the file, the field and what is allowed.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from companion.missionfile import MissionError
from models.catalog import MODEL_NAMES

DEFAULT_MISSION = Path(__file__).resolve().parent.parent / "missions" / "default.toml"


def _config(args: argparse.Namespace):
    from companion.config import load_config, with_model

    config = load_config(DEFAULT_MISSION if args.mission is None else args.mission, vehicle=args.vehicle)
    for w in config.exposure_warnings():
        print(f"companion: warning: {w}", file=sys.stderr, flush=True)
    if args.realtime:
        config = replace(config, lockstep=replace(config.lockstep, enabled=False))
    return with_model(config, getattr(args, "model", None))


def _check(args: argparse.Namespace) -> int:
    """Resolve what run resolves (the tables, the log path, the endpoints, the model's weights and their cards)."""
    from companion.daemon import preflight

    config = _config(args)
    model = preflight(config)       # as run loads it: cards read, sha256 and shapes checked, networks built
    print(config.describe())
    print(f"# model {model.describe()}: weights in {config.model.weights} loaded and verified against their cards")
    print(f"# the bridge's tables are not read here: sim-bridge check --mission {config.path}")
    if problem := config.log_problem():
        print(f"companion: warning: {problem}; run would fly without a log", file=sys.stderr)
    if config.lockstep.enabled:
        print("companion: warning: lockstep ([clock] mode or [lockstep] enabled): each frame waits for this "
              "companion's ack, and the pipeline deadline (a hover, then Hold, when the pipeline hangs) is off; a "
              "vehicle's companion runs real time ([clock] mode = \"realtime\", or --realtime)", file=sys.stderr)
    return 0


def _run(args: argparse.Namespace) -> int:
    from companion import daemon

    config = _config(args)
    model = daemon.preflight(config)    # weights or fitted files missing: the mission's fault, exit 2 as check
    return daemon.run(config, model)    # (systemd's RestartPreventExitStatus=2: no restart can fix it)


def _demo(args: argparse.Namespace) -> int:
    from companion import demo

    return demo.run(_config(args), speed=args.speed, side_s=args.side_s, sides=args.sides)


def _mission_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mission", help="mission TOML (default missions/default.toml)")
    p.add_argument("--vehicle", help="which of the mission's [[vehicles]] to fly (required when it lists several)")
    p.add_argument("--realtime", action="store_true",
                   help="real time whatever the file's [clock] / [lockstep] say: no acks, the pipeline deadline on "
                        "(as a bridge run with --realtime)")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="companion", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command")
    run = sub.add_parser("run", help="fly the mission (see missions/)")
    _mission_arguments(run)
    run.add_argument("--model", choices=MODEL_NAMES, help="navigation model (default: the mission's [model] name)")
    run.set_defaults(func=_run)
    check = sub.add_parser("check", help="validate a mission file and print the resolved config")
    _mission_arguments(check)
    check.add_argument("--model", choices=MODEL_NAMES, help="as for run")
    check.set_defaults(func=_check)
    demo = sub.add_parser("demo", help="a scripted offboard square (no model needed)")
    _mission_arguments(demo)
    demo.add_argument("--speed", type=float, default=2.0, help="forward speed along each side, m/s")
    demo.add_argument("--side-s", type=float, default=3.0, help="seconds along each side")
    demo.add_argument("--sides", type=int, default=4, help="number of sides (a 90 degree turn after each)")
    demo.set_defaults(func=_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    p = parser()
    args = p.parse_args(argv)
    if args.command is None:
        p.print_help(sys.stderr)
        return 2
    try:
        return args.func(args)
    except MissionError as e:
        print(f"companion: {e}", file=sys.stderr)
        return 2
    except ValueError as e:                   # a bad argument value (e.g. demo --speed)
        print(f"companion {args.command}: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
