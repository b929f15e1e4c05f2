"""Renderer frames/s on one core, against a naive renderer of the same scene measured in the same run.

The naive baseline draws what Renderer draws, the straightforward way: a numpy fill of the sky, a bilinear
warp of the ground, and for every gate, far to near, its four bars one quad at a time with corners
projected point by point (no culling, no batching). Rates are frames per second of this process's CPU
time with OpenCV on one thread (the machine may be shared). Targets: >= 2000 frames/s at 64x64 and >= 200 at
640x480 without randomisation.

    .venv/bin/python bench/bench_render.py
"""
from __future__ import annotations

import math
import time

import cv2
import numpy as np

from sim_bridge.camera import (
    GATE_RGB,
    NEAR_M,
    SKY_RGB,
    CameraConfig,
    Randomization,
    Renderer,
    _clip_near,
    quat_to_matrix,
)
from sim_bridge.world import GATE_INNER_M, GATE_OUTER_M, make_track

R_BC = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def euler_to_quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr, cp, sp = math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def flight_poses(n: int = 64) -> list[tuple[np.ndarray, tuple]]:
    """Around the 8 m circle at 2 m, looking along the track, with some roll and pitch."""
    poses = []
    for k in range(n):
        a = 2 * math.pi * k / n
        pos = np.array([7.5 * math.cos(a), 7.5 * math.sin(a), -2.0 - 0.3 * math.sin(3 * a)])
        poses.append((pos, euler_to_quat(0.2 * math.sin(5 * a), 0.15 * math.cos(4 * a), a + math.pi / 2 + 0.2)))
    return poses


class NaiveRenderer:
    def __init__(self, renderer: Renderer):
        self.r = renderer
        a, b = GATE_OUTER_M / 2, GATE_INNER_M / 2
        bars = [[(-a, b), (a, b), (a, a), (-a, a)], [(-a, -a), (a, -a), (a, -b), (-a, -b)],
                [(-a, -b), (-b, -b), (-b, b), (-a, b)], [(b, -b), (a, -b), (a, b), (b, b)]]
        self.quads = []
        for g in renderer.track.gates:
            c, right, up = np.asarray(g.center_ned), g.right, np.array([0.0, 0.0, -1.0])
            self.quads.append([[c + x * right + y * up for x, y in bar] for bar in bars])

    def render(self, pos, quat) -> np.ndarray:
        r = self.r
        w, h = r.size
        r_nc = quat_to_matrix(quat) @ R_BC
        img = np.empty((h, w, 3), np.uint8)
        img[:] = SKY_RGB
        line = r.K_inv.T @ r_nc[2]
        if np.any(r._rect @ line[:2] + line[2] > 0):
            ground = img.copy()
            r._draw_ground(ground, pos, r_nc, r._texture)
            u, v = np.meshgrid(np.arange(w), np.arange(h))
            below = line[0] * u + line[1] * v + line[2] > 0
            img[below] = ground[below]
        order = sorted(range(len(self.quads)), key=lambda i: -np.linalg.norm(self.quads[i][0][0] - pos))
        f, cx, cy = r.K[0, 0], r.K[0, 2], r.K[1, 2]
        for i in order:
            for quad in self.quads[i]:
                pc = np.array([r_nc.T @ (p - pos) for p in quad])
                pc = _clip_near(pc, NEAR_M)
                if len(pc) < 3:
                    continue
                pts = [(f * x / z + cx, f * y / z + cy) for x, y, z in pc]
                cv2.fillPoly(img, [np.rint(np.array(pts) * 16).astype(np.int32)], GATE_RGB, cv2.LINE_8, 4)
        return img


def fps(render, poses, seconds: float) -> float:
    render(*poses[0])
    n, t0 = 0, time.process_time()
    while True:
        for pose in poses:
            render(*pose)
        n += len(poses)
        dt = time.process_time() - t0
        if dt >= seconds:
            return n / dt


def main() -> None:
    cv2.setNumThreads(1)
    track, poses = make_track("circle"), flight_poses()
    print(f"bench_render: one core (cv2 threads = {cv2.getNumThreads()}), circle track, {len(poses)} poses")
    for (w, h), target in (((64, 64), 2000.0), ((640, 480), 200.0)):
        plain = Renderer(track, CameraConfig(w, h), seed=0)
        rand = Renderer(track, CameraConfig(w, h, randomization=Randomization()), seed=0)
        naive = NaiveRenderer(plain)
        secs = 1.5
        f_naive = fps(naive.render, poses, secs)
        f_plain = fps(plain.render, poses, secs)
        f_rand = fps(rand.render, poses, secs)
        verdict = "meets" if f_plain >= target else "MISSES"
        print(f"  {w}x{h}: Renderer {f_plain:8.0f} frames/s ({f_plain / f_naive:4.1f}x naive), "
              f"randomised {f_rand:7.0f} frames/s ({f_rand / f_naive:4.1f}x naive), "
              f"naive {f_naive:7.0f} frames/s; target {target:.0f}: {verdict}")


if __name__ == "__main__":
    main()
