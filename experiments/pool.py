"""Resumable work split over processes: the settings check that guards a resume, and the spawn pool.

Data generation (experiments/datagen.py) and the campaign runner both write a folder item by item from many
processes, and may be resumed: ``check_settings`` refuses to mix items made with other settings, and
``map_unordered`` runs the items on a pool of spawned processes (never forked: torch and Zenoh threads do not
survive a fork), each set once to a fixed number of torch and OpenCV threads, since the pool is the parallelism.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable, Iterable, Iterator


def check_settings(path: str | Path, settings: dict) -> list[str]:
    """Compare ``settings`` with those a folder was made with (the JSON file ``path``, written when absent).

    Returns the top-level keys that differ ([] when none, or when the file was just written)."""
    path = Path(path)
    new = json.loads(json.dumps(settings))              # tuples become lists, as they are read back
    if not path.is_file():
        path.write_text(json.dumps(new, indent=1, sort_keys=True) + "\n")
        return []
    old = json.loads(path.read_text())
    if not isinstance(old, dict):
        raise ValueError(f"{path}: not a settings file (expected a JSON object)")
    keys = list(new) + [k for k in old if k not in new]
    return [k for k in keys if json.dumps(new.get(k), sort_keys=True) != json.dumps(old.get(k), sort_keys=True)]


def _init_worker(threads: int, initializer: Callable[[], None] | None) -> None:
    from models.navigation import set_threads

    set_threads(threads)
    if initializer is not None:
        initializer()


def map_unordered(fn: Callable, jobs: Iterable, workers: int, threads: int = 1,
                  initializer: Callable[[], None] | None = None) -> Iterator:
    """``fn(job)`` for every job, results as they finish. ``workers`` > 1: a pool of spawned processes, each
    set to ``threads`` threads, then ``initializer()``; a worker's error, an interrupt or leaving the loop
    early terminates the pool. One worker: the jobs run in this process, which keeps its own settings."""
    if workers <= 1:
        for job in jobs:
            yield fn(job)
        return
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(workers, initializer=_init_worker, initargs=(threads, initializer)) as pool:
        try:
            yield from pool.imap_unordered(fn, jobs)
        except BaseException:              # KeyboardInterrupt and GeneratorExit too: no worker outlives us
            pool.terminate()
            raise
