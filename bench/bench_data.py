"""Data generation throughput (images/s, wall clock, files written) against baselines in the same run.

D_p: `generate_perception` over a pool of one process per core, against the naive sampler (one draw at a
time, a new Renderer per sample, one process) and against the same generator on one process.
D_c: `generate_control` with the JSBSim F450 under the autopilot (the default) and with the kinematic
stand-in, a pool against one process. The JSBSim flight (250 Hz physics, about 17 ticks per 15 Hz frame)
costs about 40 % of a D_c frame, the renderer most of the rest.
Targets (2 cores): D_p >= 2000 images/s; D_c >= 1000 frames/s with JSBSim, >= 2000 with the kinematic vehicle.

    .venv/bin/python bench/bench_data.py [--count 12000]
"""
from __future__ import annotations

import argparse
import math
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from experiments import datagen as data  # noqa: E402


def naive_perception(cfg: data.PerceptionData, n: int, seed: int = 0) -> np.ndarray:
    """The reference sampler taken literally: per draw a rotation, a Track, a Renderer and a visibility clip."""
    from sim_bridge.camera import Renderer
    from sim_bridge.vehicle import euler_to_quat
    from sim_bridge.world import GATE_OUTER_M, Gate, Track
    rng = np.random.default_rng(seed)
    cam = data._camera(True)
    a, tilt = data._A, math.radians(cfg.tilt_deg)
    images = np.empty((n, 64, 64, 3), np.uint8)
    k = 0
    while k < n:
        h, yaw = rng.uniform(*cfg.height_m), rng.uniform(-math.pi, math.pi)
        roll, pitch = rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt)
        r, th, ps, phi = (rng.uniform(*cfg.range_m), rng.uniform(-a, a), rng.uniform(math.pi / 2 - a, math.pi / 2 + a),
                          rng.uniform(-math.pi, 0.0))
        quat = euler_to_quat(roll, pitch, yaw)
        w, x, y, z = quat
        rot = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
        pos = np.array([0.0, 0.0, -h])
        center = pos + rot @ (r * np.array([math.cos(th) * math.sin(ps), math.sin(th) * math.sin(ps), math.cos(ps)]))
        if -center[2] < GATE_OUTER_M / 2 + 0.05:
            continue
        ren = Renderer(Track(gates=(Gate(tuple(center), yaw + phi + math.pi / 2),)), cam, int(rng.integers(0, 2**31)))
        if 0 not in ren.visible_gates(pos, quat):
            continue
        images[k] = ren.render(pos, quat)
        k += 1
    return images


def rate(generate, count: int) -> float:
    folder = Path(tempfile.mkdtemp(prefix="bench_data_"))
    try:
        t0 = time.perf_counter()
        generate(folder)
        return count / (time.perf_counter() - t0)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=12000,
                    help="images per pooled run (a sixth, at least 1000, on one process)")
    args = ap.parse_args()
    workers = data.default_workers()
    n, one = args.count, max(1000, args.count // 6)
    print(f"bench_data: {workers} workers (one per core), {n} images per pooled run, {one} on one process; "
          "wall clock, including process start and writing the .npz chunks")
    dp = replace(data.PerceptionData(), count=n, chunk=1000)
    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    naive_perception(dp, 500)
    f_naive = 500 / (time.perf_counter() - t0)
    f_one = rate(lambda d: data.generate_perception(d, replace(dp, count=one), progress=False, workers=1), one)
    f_pool = rate(lambda d: data.generate_perception(d, dp, progress=False, workers=workers), n)
    print(f"  D_p: {f_pool:6.0f} images/s ({f_pool / f_naive:4.1f}x naive, {f_pool / f_one:3.1f}x one process); "
          f"one process {f_one:5.0f}, naive {f_naive:5.0f}; target 2000: {'meets' if f_pool >= 2000 else 'MISSES'}")
    for vehicle, target in (("jsbsim", 1000.0), ("kinematic", 2000.0)):
        dc = replace(data.ControlData(), count=n, chunk=1000, vehicle=vehicle)
        f_one = rate(lambda d: data.generate_control(d, replace(dc, count=one), progress=False, workers=1), one)
        f_pool = rate(lambda d: data.generate_control(d, dc, progress=False, workers=workers), n)
        print(f"  D_c {vehicle:9s}: {f_pool:6.0f} frames/s ({f_pool / f_one:3.1f}x one process {f_one:5.0f}); "
              f"target {target:.0f}: {'meets' if f_pool >= target else 'MISSES'}")


if __name__ == "__main__":
    main()
