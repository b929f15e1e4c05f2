"""The spawn pool and the settings check shared by data generation and the campaign runner."""
from __future__ import annotations

import json

import pytest

from experiments.pool import check_settings, map_unordered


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


def test_settings_are_written_once_then_compared_by_key(tmp_path):
    path = tmp_path / "settings.json"
    assert check_settings(path, {"a": (1, 2), "b": {"c": 1}}) == []
    assert json.loads(path.read_text()) == {"a": [1, 2], "b": {"c": 1}}
    assert check_settings(path, {"a": [1, 2], "b": {"c": 1}}) == [], "tuples are read back as lists"
    assert check_settings(path, {"a": [1, 3], "b": {"c": 1}, "new": 0}) == ["a", "new"]
    assert check_settings(path, {"a": [1, 2]}) == ["b"]
