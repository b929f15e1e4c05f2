"""Per-frame cost of the dependability framework (monitors + risk network + behaviour tree) against M0's predict()
on the same frames, in the same run.

Frames: rendered along the noise-free circle (the camera of missions/campaign.toml), one M0 prediction each; the
framework ticks on those predictions as the mission pilot runs it. Timings alternate between the parts in blocks
(rounds), so load from other processes hits all alike. Target (issue: <= 1 ms p50 added per frame on 2 threads).
Run: .venv/bin/python bench/bench_dependability.py [--threads 2] [--frames 200]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from companion.dependability import Dependability, DependabilityConfig, load_framework  # noqa: E402
from companion.dependability.monitors import SystemState  # noqa: E402
from companion.gating import Decision  # noqa: E402
from models import navigation as nav  # noqa: E402
from sim_bridge.camera import Renderer  # noqa: E402
from sim_bridge.world import make_track  # noqa: E402

ROUNDS = 5


def frames(n: int) -> list[np.ndarray]:
    track = make_track("circle", 0)
    r = Renderer(track)
    out = []
    for i in range(n):
        a = 2 * np.pi * i / n
        pos = np.array([9.5 * np.cos(a), 9.5 * np.sin(a), -2.0])
        yaw = a + np.pi / 2
        out.append(r.render(pos, (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))))
    return out


def pct(xs: list[float]) -> tuple[float, float]:
    a = np.asarray(xs) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=200)
    args = ap.parse_args()
    nav.set_threads(args.threads)
    model = nav.load_model("M0", seed=0)
    cfg = DependabilityConfig(enabled=True)
    loaded = load_framework(cfg, "M0", 1.0 / 15.0, (0.5, 10.0))
    fw = Dependability(cfg, loaded.monitors, loaded.risk)
    images = frames(args.frames)
    preds = [model.predict(im) for im in images]
    decisions = [Decision(np.asarray(p.mean, dtype=float), "pass") for p in preds]
    t = {"predict": [], "monitors": [], "risk": [], "tree": [], "framework": []}
    sys_state = SystemState(1.0 / 15.0)
    clock = 0.0
    for _ in range(ROUNDS):
        for im in images:
            t0 = time.perf_counter()
            model.predict(im)
            t["predict"].append(time.perf_counter() - t0)
        readouts = []
        for p in preds:
            t0 = time.perf_counter()
            readouts.append(fw.monitors.read(p, sys_state))
            t["monitors"].append(time.perf_counter() - t0)
        risks = []
        for r in readouts:
            t0 = time.perf_counter()
            risks.append(fw.risk.assess(r))
            t["risk"].append(time.perf_counter() - t0)
        from companion.dependability.behaviours import FrameInputs
        for d, r, k in zip(decisions, readouts, risks):
            clock += 1.0 / 15.0
            inputs = FrameInputs(clock, d.setpoint, k.total, k.p["unresponsive"], r.p["no_gate"], 1.0, None)
            t0 = time.perf_counter()
            fw.arbiter.tick(inputs)
            t["tree"].append(time.perf_counter() - t0)
        for p, d, im in zip(preds, decisions, images):
            clock += 1.0 / 15.0
            t0 = time.perf_counter()
            fw.tick(clock, d, p, True, 2.0, im)                   # with the camera check, as the pilot calls it
            t["framework"].append(time.perf_counter() - t0)
    print(f"bench_dependability: M0, {args.frames} frames x {ROUNDS} rounds, {args.threads} torch threads")
    for k, v in t.items():
        p50, p99 = pct(v)
        print(f"  {k:10s} p50 {p50:6.3f} ms  p99 {p99:6.3f} ms")
    fw50, pr50 = pct(t["framework"])[0], pct(t["predict"])[0]
    print(f"  framework / predict p50: {fw50 / pr50:.2f}x; added per frame p50 {fw50:.3f} ms "
          f"(target <= 1 ms: {'met' if fw50 <= 1.0 else 'NOT met'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
