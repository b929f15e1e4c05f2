"""Resumable work split over processes: the settings check that guards a resume, and the map over an engine.

Data generation (experiments/datagen.py) and the campaign runner both write a folder item by item from many
processes, and may be resumed: ``check_settings`` refuses to mix items made with other settings, and
``map_unordered`` runs the items on an engine: "local", a pool of spawned processes (never forked: torch and
Zenoh threads do not survive a fork), or "ray", Ray's tasks on this machine or on a cluster. Either way every
job runs on a fixed number of torch and OpenCV threads, since the workers are the parallelism, and the results
come back to this process, which writes them.
"""
from __future__ import annotations

import importlib
import json
import logging
import os
import signal
import socket
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterable, Iterator

from models.files import write_text

ENGINES = ("local", "ray")
RAY_REQUIREMENT = "ray>=2.40,<3"
# A Ray started here sends no usage statistics, and its workers run at this process's priority, as a pool's do
# (Ray's default, niceness 15, loses the cores to any other work on the machine); either is kept when set
RAY_HERE_ENV = {"RAY_USAGE_STATS_ENABLED": "0", "RAY_worker_niceness": "0"}


def check_settings(path: str | Path, settings: dict) -> list[str]:
    """Compare ``settings`` with those a folder was made with (the JSON file ``path``, written when absent).

    Returns the top-level keys that differ ([] when none, or when the file was just written)."""
    path = Path(path)
    new = json.loads(json.dumps(settings))              # tuples become lists, as they are read back
    if not path.is_file():
        write_text(path, json.dumps(new, indent=1, sort_keys=True) + "\n")
        return []
    try:
        old = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not a settings file ({e}); delete the folder or choose another") from None
    if not isinstance(old, dict):
        raise ValueError(f"{path}: not a settings file (expected a JSON object)")
    keys = list(new) + [k for k in old if k not in new]
    return [k for k in keys if json.dumps(new.get(k), sort_keys=True) != json.dumps(old.get(k), sort_keys=True)]


def check_engine(engine: str, address: str | None = None, names: tuple[str, str] = ("engine", "address")) -> None:
    """ValueError, starting with the name of the value at fault (``names``), unless ``engine`` is one of
    ENGINES and an ``address`` (a Ray cluster's: HOST:PORT, "auto" or ray://HOST:PORT) comes with "ray"."""
    if engine not in ENGINES:
        raise ValueError(f"{names[0]}: unknown engine {engine!r}; known: {', '.join(ENGINES)}")
    if address and engine != "ray":
        raise ValueError(f"{names[1]}: {address!r} is a Ray cluster's address; it needs engine 'ray', "
                         f"not {engine!r}")
    if address:
        try:
            _ray_head(address)
        except ValueError as e:
            raise ValueError(f"{names[1]}: {e}") from None


def add_engine_arguments(parser, default: str | None = "local", note: str = "") -> None:
    """The commands' --engine and --address options (sim-bridge campaign, python -m models generate)."""
    parser.add_argument("--engine", choices=ENGINES, default=default,
                        help="local (a pool of processes here) or ray (Ray tasks: Ray started here, or the cluster "
                             f"at --address){note}")
    parser.add_argument("--address", default=None, metavar="HOST:PORT",
                        help="--engine ray: join the Ray cluster whose head is there (`ray start --head`)")


def _ray_head(address: str) -> tuple[str, int] | None:
    """(host, port) of a HOST:PORT address, None for "auto" and ray://HOST:PORT; ValueError for anything else."""
    if address == "auto" or address.startswith("ray://"):
        return None
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"{address!r} is not HOST:PORT (the port `ray start --head` printed, 6379 by default), "
                         "'auto' or ray://HOST:PORT")
    return host.strip("[]"), int(port)


def _init_worker(threads: int, initializer: Callable[[], None] | None) -> None:
    from models.navigation import set_threads

    set_threads(threads)
    if initializer is not None:
        initializer()


def map_unordered(fn: Callable, jobs: Iterable, workers: int, threads: int = 1,
                  initializer: Callable[[], None] | None = None, engine: str = "local",
                  address: str | None = None) -> Iterator:
    """``fn(job)`` for every job, results as they finish, every worker process set to ``threads`` threads,
    then ``initializer()``; a job's error is raised here, and an error, an interrupt or leaving the loop early
    stops the jobs still running.

    engine "local": ``workers`` > 1, a pool of that many spawned processes; one worker, the jobs run in this
    process, which keeps its own settings. engine "ray": one task per job (one CPU each) on the Ray this process
    already has (left as it is), else on the cluster at ``address`` (disconnected at the end), else on a Ray
    started here with ``workers`` CPUs (shut down at the end); ``fn``, the jobs and ``initializer`` must be
    importable or picklable there, as for the pool."""
    check_engine(engine, address)                        # at the call, before any job runs
    if engine == "ray":
        return _map_ray(fn, jobs, workers, threads, initializer, address)
    return _map_local(fn, jobs, workers, threads, initializer)


def _map_local(fn: Callable, jobs: Iterable, workers: int, threads: int,
               initializer: Callable[[], None] | None) -> Iterator:
    if workers <= 1:
        yield from map(fn, jobs)
        return
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(workers, initializer=_init_worker, initargs=(threads, initializer)) as pool:
        try:
            yield from pool.imap_unordered(fn, jobs)
        except BaseException:              # KeyboardInterrupt and GeneratorExit too: no worker outlives us
            pool.terminate()
            raise


_ray_initialized: set = set()            # in a Ray worker process: the initializers it has run


def _ray_job(fn: Callable, job, threads: int, initializer: Callable[[], None] | None):
    """One job in a Ray worker process, which runs many: its threads are set on every job, since Ray sets
    torch to the task's CPU count before each task, and ``initializer()`` runs once, as in a pool worker."""
    from models.navigation import set_threads

    set_threads(threads)
    if initializer is not None and initializer not in _ray_initialized:
        initializer()
        _ray_initialized.add(initializer)
    return fn(job)


def _import_ray():
    try:
        import ray
    except ImportError:
        raise RuntimeError(f"engine 'ray' needs the ray package, which is not installed: "
                           f"pip install '{RAY_REQUIREMENT}'") from None
    return ray


def _start_ray_here(ray, workers: int) -> None:
    """A new Ray for this machine alone (address "local": never one found running here): every Ray process
    listens on 127.0.0.1 only (Ray's single-machine mode, the constant it reads for the node's address, set for
    the start), with RAY_HERE_ENV."""
    constants = importlib.import_module("ray._private.ray_constants")
    cluster = getattr(constants, "ENABLE_RAY_CLUSTER", True)
    added = {k: v for k, v in RAY_HERE_ENV.items() if k not in os.environ}
    constants.ENABLE_RAY_CLUSTER = False
    os.environ.update(added)
    try:
        ray.init(address="local", num_cpus=max(1, workers), include_dashboard=False, logging_level=logging.WARNING)
    finally:
        constants.ENABLE_RAY_CLUSTER = cluster
        for k in added:
            os.environ.pop(k, None)


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


@contextmanager
def sigterm_as_interrupt():
    """SIGTERM taken like Ctrl-C inside (a job's resumable stop: workers stopped, what was written kept); only the
    main thread can install a handler, elsewhere nothing changes."""
    main = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGTERM, _raise_interrupt) if main else None
    try:
        yield
    finally:
        if main:
            signal.signal(signal.SIGTERM, old)


@contextmanager
def ray_session(workers: int, address: str | None = None):
    """Ray for the maps inside: the one this process has (left as it is), the cluster at ``address`` (joined,
    then disconnected) or a Ray started here on 127.0.0.1 with ``workers`` CPUs (then shut down). Yields ray."""
    ray = _import_ray()
    if ray.is_initialized():
        yield ray
        return
    main = threading.current_thread() is threading.main_thread()
    sigterm = signal.getsignal(signal.SIGTERM) if main else None
    try:
        if address:
            head = _ray_head(address)
            if head is not None:                      # Ray itself would wait minutes for a head that is not there
                try:
                    socket.create_connection(head, timeout=10).close()
                except OSError as e:
                    raise RuntimeError(f"address {address!r}: no Ray head answers there ({e}); start one with "
                                       "`ray start --head`") from None
            ray.init(address=address, logging_level=logging.WARNING)
        else:
            _start_ray_here(ray, workers)
        if callable(sigterm):             # ray.init's handler exits at once; the caller's own (a campaign's
            signal.signal(signal.SIGTERM, sigterm)      # stops the map like Ctrl-C) stays
        yield ray
    finally:
        ray.shutdown()
        if sigterm is not None:
            signal.signal(signal.SIGTERM, sigterm)


def _map_ray(fn: Callable, jobs: Iterable, workers: int, threads: int, initializer: Callable[[], None] | None,
             address: str | None) -> Iterator:
    jobs = list(jobs)
    if not jobs:
        return
    with ray_session(workers, address) as ray:
        task = ray.remote(num_cpus=1)(_ray_job)
        pending = [task.remote(fn, job, threads, initializer) for job in jobs]
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                try:
                    result = ray.get(done[0])
                except ray.exceptions.RayTaskError as e:      # the job's own exception, as the pool raises it
                    raise (e.cause if isinstance(e.cause, Exception) else e) from e
                yield result
        finally:                           # an error, an interrupt or GeneratorExit: no task outlives the map
            for ref in pending:
                ray.cancel(ref, force=True)
