"""`sim-bridge campaign`: fly every (model, noise level, seed, trial) of a campaign and write a results folder."""
from __future__ import annotations

import argparse
import os
import sys

from companion.missionfile import MissionError
from experiments.campaign.config import MODES, PILOTS, UNTRAINED, config_from_args
from experiments.campaign.runner import run_campaign
from experiments.pool import add_engine_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=None, help="campaign TOML (default missions/campaign.toml)")
    parser.add_argument("--models", nargs="+", default=None, help=f"pilots to fly, from {' '.join(PILOTS)}")
    parser.add_argument("--levels", nargs="+", type=int, default=None, help="noise levels (0 circle, 1, 2)")
    parser.add_argument("--seeds", nargs="+", type=int, default=None, help="track seeds")
    parser.add_argument("--trials", type=int, default=None, help="trials per track")
    parser.add_argument("--out", default=None, help="results folder (default from the config)")
    parser.add_argument("--mode", choices=MODES, default=None,
                        help="inprocess (one process per trial, fast) or sitl (bridge and companion processes "
                             "in lockstep); default from the config")
    parser.add_argument("--workers", type=int, default=None,
                        help="processes, or the CPUs of a Ray started here (default: one per core)")
    add_engine_arguments(parser, None, "; default from the config ([campaign] engine, address)")
    parser.add_argument("--weights", default=None, help=f"weights directory, or '{UNTRAINED}'")
    parser.add_argument("--ece", default=None, help="a `models evaluate` ece.csv for the table")
    parser.add_argument("--dependability", choices=("on", "off"), default=None,
                        help="the runtime dependability framework (monitors, risk network, behaviour tree); "
                             "default from the config's [dependability] enabled (the paper's protocol: off)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """The command; its exit code (2: a bad config or folder, 130: interrupted, resumable)."""
    try:
        cfg = config_from_args(args)
        res = run_campaign(cfg, cfg.out, progress=not args.no_progress)
    except (MissionError, ValueError, OSError, RuntimeError) as e:
        print(f"sim-bridge campaign: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("sim-bridge campaign: interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    where = f"{res['workers']} worker{'s' if res['workers'] != 1 else ''}"
    if cfg.engine == "ray":
        where = f"Ray at {cfg.address}" if cfg.address else f"{where} on Ray"
    print(f"sim-bridge campaign: {res['flown']} trials flown, {res['skipped']} already done, "
          f"{where}, {res['wall_s']:.1f} s; results in {cfg.out}: "
          + ", ".join(os.path.relpath(p, cfg.out) for p in res["paths"]))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="sim-bridge campaign", description=__doc__.split(": ", 1)[1])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
