"""One benchmark alternated between two source trees, to compare the code before a change with the code after it.

On a shared machine whose speed drifts by 2x within minutes, one run of each side misleads; rounds of A then B
in the same minutes, each printed with its side, show whether a change holds across the drift. Each tree runs
its own copy of the benchmark from its own root (the benchmarks put their tree first on sys.path, and
subprocesses started with `python -m` from there import that tree too; the installed `sim-bridge` and
`companion` scripts always import the checkout they were installed from, so they cannot be compared this way).

    git worktree add ../before HEAD~1          # the code before, beside this checkout
    python bench/ab_trees.py ../before --rounds 4 --grep ratio -- bench_lockstep.py --repeat 1

A is the other tree, B this one; --grep keeps the lines that contain any of its words (all lines without it).
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def run_once(tree: Path, bench: list[str]) -> list[str]:
    """The benchmark's output lines, run from ``tree`` with this interpreter."""
    out = subprocess.run([sys.executable, str(Path("bench") / bench[0]), *bench[1:]], cwd=tree, text=True,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, errors="replace")
    if out.returncode != 0:
        raise RuntimeError(f"{bench[0]} in {tree} exited {out.returncode}:\n{out.stdout[-3000:]}")
    return out.stdout.splitlines()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--" not in argv:
        sys.exit("usage: ab_trees.py OTHER_TREE [--rounds N] [--grep WORD ...] -- BENCH.py [ARGS]")
    split = argv.index("--")
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("other", type=Path, help="the source tree to compare with (A); this checkout is B")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--grep", nargs="*", default=[], help="print only lines containing one of these")
    args, bench = p.parse_args(argv[:split]), argv[split + 1:]
    if not bench or not (args.other / "bench" / bench[0]).is_file():
        sys.exit(f"no bench/{bench[0] if bench else '?'} in {args.other}")
    if args.rounds < 1:
        sys.exit("--rounds must be >= 1")
    for r in range(1, args.rounds + 1):
        for side, tree in (("A", args.other.resolve()), ("B", ROOT)):
            for line in run_once(tree, bench):
                if not args.grep or any(w in line for w in args.grep):
                    print(f"round {r} {side}: {line}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
