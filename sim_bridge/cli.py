"""`python -m sim_bridge run`: the SITL vehicle alone. The `sim-bridge` command (experiments/cli.py) adds `fly`
and `campaign`, which run experiments on top of it."""
from __future__ import annotations

import argparse
import dataclasses
import signal
import sys

from companion.missionfile import MissionError


def run(args: argparse.Namespace) -> int:
    """`sim-bridge run`: the vehicle until SIGINT / SIGTERM; the exit code."""
    from sim_bridge.bridge import Bridge
    from sim_bridge.mission import load_bridge_mission

    mission = load_bridge_mission(args.mission)
    if args.realtime:
        mission = dataclasses.replace(mission, clock=dataclasses.replace(mission.clock, mode="realtime"))
    extra = list(getattr(args, "zenoh_connect", None) or [])
    if extra:
        from companion import wire

        bad = next((wire.endpoint_problem(e) for e in extra if wire.endpoint_problem(e)), "")
        if bad:
            print(f"sim-bridge: --zenoh-connect: {bad}", file=sys.stderr)
            return 2
        zenoh_cfg = mission.zenoh
        mission = dataclasses.replace(mission, zenoh=dataclasses.replace(
            zenoh_cfg, connect=tuple(zenoh_cfg.connect) + tuple(e for e in extra if e not in zenoh_cfg.connect)))
    stop = {"flag": False}

    def on_signal(signum, _frame):
        stop["flag"] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    import cv2
    import zenoh

    cv2.setNumThreads(1)        # the renderer's 64x64 frames: a pool would spin on the companion's cores
    try:
        bridge = Bridge(mission, log=lambda s: print(s, flush=True))
    except (OSError, zenoh.ZError) as e:     # a port in use
        print(f"sim-bridge: cannot open the mission's links ([mavlink] bind {mission.mavlink.bind[0]}:"
              f"{mission.mavlink.bind[1]}, [zenoh] listen {', '.join(mission.zenoh.listen)}): {e}",
              file=sys.stderr)
        return 1
    links = ", ".join(f"udp {v.endpoint.local_port} -> {v.endpoint.target[0]}:{v.endpoint.target[1]} ({v.name})"
                      for v in bridge.vehicles)
    print(f"sim-bridge: mission {mission.path} ({mission.clock.mode}); MAVLink {links}; zenoh "
          f"{','.join(mission.zenoh.listen) if mission.zenoh.enabled else 'off'}", flush=True)
    print(f"sim-bridge: {bridge.clock_line()}", flush=True)
    try:
        bridge.run(lambda: stop["flag"])
    finally:
        bridge.close()
    print(f"sim-bridge: stopped at sim time {bridge.time_s:.2f} s", flush=True)
    return 0


def router(args: argparse.Namespace) -> int:
    """`sim-bridge router`: a Zenoh router until SIGINT / SIGTERM, for a bridge and companions on other hosts."""
    import threading

    from companion import wire

    try:
        session = wire.open_router(args.listen)
    except ValueError as e:
        print(f"sim-bridge router: {e}", file=sys.stderr)
        return 2
    except Exception as e:                  # noqa: BLE001 - zenoh's error for a port in use
        print(f"sim-bridge router: cannot listen on {', '.join(args.listen)}: {e}", file=sys.stderr)
        return 1
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print(f"sim-bridge router: listening on {', '.join(args.listen)} (connect the bridge's [zenoh] connect and "
          "the companion's [camera_feed] connect here)", flush=True)
    stop.wait()
    session.close()
    return 0


def add_router_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", action="append", metavar="ENDPOINT", required=True,
                        help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--mission", help="mission TOML (default missions/default.toml)")
    parser.add_argument("--realtime", action="store_true", help="real time whatever the mission's clock says")
    parser.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT",
                        help="also connect to this Zenoh endpoint, e.g. a recorder's that waits for the bridge's "
                             "'ready' status (repeatable)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim_bridge", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("run", help="run the SITL vehicle until SIGINT/SIGTERM")
    add_run_arguments(p)
    p.set_defaults(func=run)
    p = sub.add_parser("router", help="a Zenoh router for a bridge and companions on several hosts")
    add_router_arguments(p)
    p.set_defaults(func=router)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except MissionError as e:
        print(f"sim-bridge: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
