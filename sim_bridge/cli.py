"""`sim-bridge`: run the SITL vehicle, fly a mission end to end, or run a campaign."""
from __future__ import annotations

import argparse
import dataclasses
import signal
import sys

from companion.missionfile import MissionError


def _run(args: argparse.Namespace) -> int:
    from sim_bridge.bridge import Bridge
    from sim_bridge.mission import load_bridge_mission

    mission = load_bridge_mission(args.mission)
    if args.realtime:
        mission = dataclasses.replace(mission, clock=dataclasses.replace(mission.clock, mode="realtime"))
    stop = {"flag": False}

    def on_signal(signum, _frame):
        stop["flag"] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    import zenoh

    try:
        bridge = Bridge(mission, log=lambda s: print(s, flush=True))
    except (OSError, zenoh.ZError) as e:     # a port in use
        print(f"sim-bridge: cannot open the mission's links ([mavlink] bind {mission.mavlink.bind[0]}:"
              f"{mission.mavlink.bind[1]}, [zenoh] listen {', '.join(mission.zenoh.listen)}): {e}",
              file=sys.stderr)
        return 1
    ep = bridge.endpoint
    print(f"sim-bridge: mission {mission.path} ({mission.clock.mode}); MAVLink udp {ep.local_port} -> "
          f"{mission.mavlink.target[0]}:{mission.mavlink.target[1]}; zenoh "
          f"{','.join(mission.zenoh.listen) if mission.zenoh.enabled else 'off'}", flush=True)
    try:
        bridge.run(lambda: stop["flag"])
    finally:
        bridge.close()
    print(f"sim-bridge: stopped at sim time {bridge.vehicle.state().time_s:.2f} s", flush=True)
    return 0


def _fly(args: argparse.Namespace) -> int:
    from sim_bridge.fly import fly

    return fly(args.mission, model=args.model, realtime=args.realtime)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="sim-bridge", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("run", help="run the SITL vehicle until SIGINT/SIGTERM")
    p.add_argument("--mission", help="mission TOML (default missions/default.toml)")
    p.add_argument("--realtime", action="store_true", help="real time whatever the mission's clock says")
    p.set_defaults(func=_run)
    p = sub.add_parser("fly", help="start the bridge and the companion and fly the mission")
    p.add_argument("--mission", help="mission TOML (default missions/default.toml)")
    p.add_argument("--model", default=None, choices=("M0", "M1", "M2", "M3", "M4"),
                   help="navigation model (default from the mission)")
    p.add_argument("--realtime", action="store_true", help="real time instead of lockstep")
    p.set_defaults(func=_fly)
    from sim_bridge import campaign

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
