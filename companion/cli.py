"""`companion`: the companion-computer daemon (camera -> Bayesian pipeline -> MAVSDK offboard)."""
from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="companion", description=__doc__)
    sub = parser.add_subparsers(dest="command")
    sub.add_parser("run", help="fly the mission (see missions/)").add_argument("--mission")
    sub.add_parser("check", help="validate a mission file and print the resolved config").add_argument("--mission")
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    print(f"companion {args.command}: not available yet", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
