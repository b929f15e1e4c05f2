"""The engines (the spawn pool, Ray) and the settings check shared by data generation and the campaign runner."""
from __future__ import annotations

import json
import sys

import pytest

from experiments.pool import check_engine, check_settings, map_unordered, ray_session


def threads_of(job: int) -> tuple[int, int, int]:
    import cv2
    import torch

    if job < 0:
        raise ValueError(f"bad job {job}")
    return job, torch.get_num_threads(), cv2.getNumThreads()


def test_workers_run_every_job_on_the_set_thread_count():
    out = sorted(map_unordered(threads_of, range(5), workers=2, threads=3))
    assert out == [(j, 3, 3) for j in range(5)]


def test_a_worker_error_is_raised_here():
    with pytest.raises(ValueError, match="bad job -1"):
        list(map_unordered(threads_of, [0, -1, 2], workers=2))


def test_ray_gives_the_pools_results_and_raises_a_task_error(monkeypatch):
    ray = pytest.importorskip("ray")
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])   # Ray's workers cannot import tests
    with ray_session(2):                                 # one Ray start for both maps, on 127.0.0.1
        assert {n["NodeManagerAddress"] for n in ray.nodes()} == {"127.0.0.1"}
        out = sorted(map_unordered(threads_of, range(5), workers=2, threads=3, engine="ray"))
        assert out == [(j, 3, 3) for j in range(5)], "each task on the pool's thread count"
        with pytest.raises(ValueError, match="bad job -1"):
            list(map_unordered(threads_of, [0, -1, 2], workers=2, engine="ray"))
        assert ray.is_initialized(), "a Ray the caller has is left as it is"
    assert not ray.is_initialized()


def test_engine_errors_name_what_is_wrong(monkeypatch):
    with pytest.raises(ValueError, match="engine: unknown engine 'spark'; known: local, ray"):
        map_unordered(abs, [1], 1, engine="spark")
    with pytest.raises(ValueError, match="--address: 'head:6379' is a Ray cluster's address; it needs engine 'ray'"):
        check_engine("local", "head:6379", ("--engine", "--address"))
    with pytest.raises(ValueError, match="address: 'head' is not HOST:PORT"):
        check_engine("ray", "head")
    check_engine("ray", "auto")
    monkeypatch.setitem(sys.modules, "ray", None)          # not installed
    with pytest.raises(RuntimeError, match=r"needs the ray package.*pip install 'ray>=2.40,<3'"):
        list(map_unordered(abs, [1], 1, engine="ray"))


def test_settings_are_written_once_then_compared_by_key(tmp_path):
    path = tmp_path / "settings.json"
    assert check_settings(path, {"a": (1, 2), "b": {"c": 1}}) == []
    assert json.loads(path.read_text()) == {"a": [1, 2], "b": {"c": 1}}
    assert check_settings(path, {"a": [1, 2], "b": {"c": 1}}) == [], "tuples are read back as lists"
    assert check_settings(path, {"a": [1, 3], "b": {"c": 1}, "new": 0}) == ["a", "new"]
    assert check_settings(path, {"a": [1, 2]}) == ["b"]
