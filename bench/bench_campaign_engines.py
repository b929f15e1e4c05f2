"""Campaign engines: the same small campaign flown by the local process pool and by Ray on this machine.

Baseline (measured in this run): `sim-bridge campaign --engine local`, the spawn pool of one process per core.
Then `--engine ray`, Ray started here on as many CPUs, into a fresh folder: its start and shutdown are counted,
as a user waits for them, and measured alone too (a map of one job: Ray's fixed cost, which a longer campaign
spreads thinner). Both must give the same trials.csv rows (checked; wall time aside). The campaign: the expert,
M1 and M4 on the six level-1 tracks of the default campaign, 2 trials each, at most 32 gates a trial.
Target: Ray within 20 % of the pool.

Weights: the shipped ones when present, else untrained networks of the same architecture (same cost).
Run: .venv/bin/python bench/bench_campaign_engines.py [--quick]
"""
from __future__ import annotations

import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_campaign import weights_choice  # noqa: E402

from experiments import campaign as cp  # noqa: E402
from experiments.pool import map_unordered  # noqa: E402

TARGET = 1.2


def fly(cfg: cp.CampaignConfig, out: Path) -> tuple[float, list[tuple]]:
    """(wall s of the whole campaign, its trials.csv rows without the wall-clock column, in key order)."""
    cfg = replace(cfg, out=str(out))
    t0 = time.perf_counter()
    cp.run_campaign(cfg, out, progress=False)
    wall = time.perf_counter() - t0
    rows = cp.read_trials(out / "trials.csv")
    return wall, sorted(tuple(v for k, v in r.items() if k != "wall_s") for r in rows)


def main() -> None:
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    quick = "--quick" in sys.argv
    workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    weights = weights_choice()
    cfg = replace(cp.load_campaign(), models=("expert", "M1", "M4"), levels=(1,),
                  seeds=(0, 1) if quick else (0, 1, 2, 3, 4, 5), trials=2, weights=weights, workers=workers)
    print(f"campaign: {len(cp.trial_keys(cfg))} trials ({', '.join(cfg.models)}; level 1; seeds "
          f"{' '.join(map(str, cfg.seeds))}; {cfg.trials} trials per track), {workers} workers on "
          f"{os.cpu_count()} cores; weights: {weights or 'shipped'}")
    with tempfile.TemporaryDirectory() as tmp:
        wall_local, rows_local = fly(cfg, Path(tmp) / "local")
        print(f"baseline local pool: {wall_local:.1f} s")
        wall_ray, rows_ray = fly(replace(cfg, engine="ray"), Path(tmp) / "ray")
        print(f"ray on this machine: {wall_ray:.1f} s (Ray's start and shutdown included)")
    t0 = time.perf_counter()
    list(map_unordered(abs, [0], workers, engine="ray"))
    print(f"Ray's fixed cost: {time.perf_counter() - t0:.1f} s (start, one job, shutdown)")
    if rows_ray != rows_local:
        raise SystemExit("the engines' trials.csv rows differ")
    ratio = wall_ray / wall_local
    print(f"ray / local: {ratio:.2f} (target <= {TARGET:.2f}: {'met' if ratio <= TARGET else 'missed'}); "
          "the same trials.csv rows")


if __name__ == "__main__":
    main()
