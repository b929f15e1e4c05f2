"""Sim seconds per wall second: lockstep `sim-bridge fly` against the in-process loop, on one mission.

The mission is a campaign trial's (experiments.campaign.sitl.trial_mission: the same track, start pose, noise,
model seed and limits as ``fly_trial_inprocess``; tests/integration/test_campaign_sitl.py checks that both fly
the same trajectory). Baseline, measured in the same run: the in-process loop (world, autopilot, camera,
referee and the companion's pilot in one process, no Zenoh and no MAVLink), timed around the flight, once just
before and once just after each lockstep flight (together: this VM's speed drifts within seconds).
SITL: `sim-bridge fly --mission` (the bridge and `companion run` as processes, each on CPUs of its own as fly
starts them; --no-pin: anywhere), timed by a Zenoh peer of ours on the bridge's pose topic: the flight runs from
the second frame's pose (the first waits while the companion starts, arms and takes off) to the last pose before
the referee's summary; start-up (processes, model load, MAVSDK discovery, health, take-off) is reported apart.

Target: lockstep at least 0.7x the in-process loop's sim seconds per wall second. Also printed: the wall ms a
camera frame takes in each, and their difference, lockstep's own cost a frame (the MAVLink telemetry, the
frame's encoding and put, the setpoint's MAVLink and the Zenoh hops, less the referee, which overlaps the
companion): it does not shrink with the machine's speed as the rest does, so the ratio falls on a faster one.

--stages: instead, where each lockstep frame's wall time goes, from per-frame monotonic marks in both processes
(bench_companion.py's probed bridge and companion, on this mission): the bridge's publish, the companion's
callback, its frame path (on Zenoh's thread, in lockstep), the pilot, the MAVSDK call, the ack's put, the
bridge stepping on (in offboard, mostly on the setpoint before the ack), its next publish.

    python bench/bench_lockstep.py [--model M0] [--level 0 --seed 0 --trial 0] [--repeat 1] [--no-log] [--no-pin]
                                   [--stages]
"""
from __future__ import annotations

import argparse
import os
import socket
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from companion import wire  # noqa: E402
from companion.missionfile import write_toml  # noqa: E402
from experiments.campaign.config import CampaignConfig, load_campaign  # noqa: E402
from experiments.campaign.sitl import SITL_VEHICLE, trial_mission  # noqa: E402
from experiments.campaign.trial import fly_trial_inprocess, navigation_model  # noqa: E402
from experiments.fly import fly, lockstep_cpus  # noqa: E402
from experiments.processes import free_port  # noqa: E402


def inprocess(cfg: CampaignConfig, model: str, level: int, seed: int, trial: int) -> tuple[float, float]:
    """(sim s, wall s) of the in-process flight, the model built beforehand."""
    from models.navigation import set_threads

    set_threads(cfg.threads)
    navigation_model(model, cfg.weights)
    t0 = time.perf_counter()
    result, _ = fly_trial_inprocess(cfg, model, level, seed, trial)
    return result.sim_time_s, time.perf_counter() - t0


class PoseClock:
    """Wall arrival time of every pose the bridge publishes (a Zenoh peer the bridge connects to)."""

    def __init__(self, listen: str):
        self.poses: list[tuple[float, float]] = []          # (wall s, sim s)
        self.summary_wall: float | None = None
        self._lock = threading.Lock()
        self.session = wire.open_session((), (listen,))
        self._subs = [self.session.declare_subscriber(wire.pose_key(SITL_VEHICLE), self._on_pose),
                      self.session.declare_subscriber(wire.referee_key(SITL_VEHICLE), self._on_referee)]

    def _on_pose(self, sample) -> None:
        t = time.monotonic()
        with self._lock:
            if self.summary_wall is None:
                self.poses.append((t, wire.decode_pose(sample.payload.to_bytes())["stamp_ns"] / 1e9))

    def _on_referee(self, sample) -> None:
        if wire.decode_referee(sample.payload.to_bytes()).get("kind") == "summary":
            with self._lock:
                self.summary_wall = time.monotonic()

    def flight(self) -> tuple[float, float]:
        """(sim s, wall s) from the second frame's pose (the first waits for the companion to start, arm and
        take off) to the last pose before the summary."""
        with self._lock:
            first = min(s for _, s in self.poses)
            moving = [(w, s) for w, s in self.poses if s > first]
        (w0, s0), (w1, s1) = moving[0], moving[-1]
        return s1 - s0, w1 - w0

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


def sitl(cfg: CampaignConfig, model: str, level: int, seed: int, trial: int, tmp: Path,
         log: bool, pin: bool = True) -> tuple[float, float, float]:
    """(sim s, wall s) of the lockstep flight, and the wall s of the whole `sim-bridge fly`."""
    mav, bridge_ep, clock_ep = (free_port(socket.SOCK_DGRAM), f"tcp/127.0.0.1:{free_port()}",
                                f"tcp/127.0.0.1:{free_port()}")
    doc = trial_mission(cfg, model, level, seed, trial, f"127.0.0.1:{mav}", bridge_ep)
    doc["zenoh"]["connect"] = [clock_ep]
    doc["link"]["url"] = f"udpin://127.0.0.1:{mav}"
    doc["logging"] = {"rrd": str(tmp / "{mission}.rrd") if log else ""}
    path = write_toml(tmp / "mission.toml", doc)
    clock = PoseClock(clock_ep)
    try:
        t0 = time.perf_counter()
        rc = fly(str(path), pin=pin)
        total = time.perf_counter() - t0
        if rc != 0:
            raise RuntimeError(f"sim-bridge fly exited {rc}")
        sim_s, wall_s = clock.flight()
    finally:
        clock.close()
    return sim_s, wall_s, total


STAGES = (("Zenoh: frame to the companion's callback", "published", "arrived"),
          ("decoded, on to the frame path", "arrived", "picked"),
          ("pilot (predict, gating, mission pilot)", "picked", "decided"),
          ("MAVSDK call", "decided", "sent"),
          ("ack encoded and put", "sent", "acked"),
          ("ack to the bridge stepping on", "acked", "stepped"),
          ("bridge: 17 physics ticks, render, publish", "stepped", "next"))


def stages(cfg: CampaignConfig, model: str, level: int, seed: int, trial: int, tmp: Path,
           log: bool, pin: bool = True) -> list[tuple[str, np.ndarray]]:
    """Per stage, its wall ms for every frame of a probed lockstep flight (the first 20 frames left out)."""
    import bench_companion

    mav, bridge_ep = free_port(socket.SOCK_DGRAM), f"tcp/127.0.0.1:{free_port()}"
    doc = trial_mission(cfg, model, level, seed, trial, f"127.0.0.1:{mav}", bridge_ep)
    doc["zenoh"]["listen"], doc["zenoh"]["connect"] = [bridge_ep], []
    doc["link"]["url"] = f"udpin://127.0.0.1:{mav}"
    doc["logging"] = {"rrd": str(tmp / "{mission}.rrd") if log else ""}
    probe = bench_companion.fly_probed(write_toml(tmp / "mission.toml", doc), tmp, model, 600,
                                       lockstep_cpus([cfg.threads]) if pin else None)
    published, stepped = dict(probe["frames"]), dict(probe["waits"])
    rows = []
    for seq, t in sorted(published.items()):
        marks = {**probe["companion"].get(str(seq), {}), "published": t, "stepped": stepped.get(seq),
                 "next": published.get(seq + 1)}
        if seq >= 20 and all(marks.get(k) is not None for _, a, b in STAGES for k in (a, b)):
            rows.append([marks[b] - marks[a] for _, a, b in STAGES])
    a = np.array(rows).reshape(-1, len(STAGES)) * 1e3
    return [(name, a[:, i]) for i, (name, _, _) in enumerate(STAGES)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default="M0")
    p.add_argument("--level", type=int, default=0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--trial", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch threads, both modes")
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--no-log", action="store_true", help="SITL without the companion's .rrd")
    p.add_argument("--no-pin", action="store_true", help="as sim-bridge fly --no-pin: processes on any CPU")
    p.add_argument("--stages", action="store_true", help="where a lockstep frame's wall time goes, stage by stage")
    args = p.parse_args(argv)
    cfg = replace(load_campaign(), threads=args.threads)     # missions/campaign.toml: the default campaign
    key = (args.model, args.level, args.seed, args.trial)
    print(f"{os.cpu_count()} CPUs, torch threads {args.threads}; trial {args.model} L{args.level} "
          f"s{args.seed} t{args.trial}; companion log {'off' if args.no_log else 'on'}; processes "
          f"{'on CPUs of their own' if lockstep_cpus([args.threads]) and not args.no_pin else 'on any CPU'}")
    if args.stages:
        with tempfile.TemporaryDirectory() as d:
            table = stages(cfg, *key, Path(d), not args.no_log, not args.no_pin)
        total = sum(ms for _, ms in table)
        print(f"{len(total)} lockstep frames: wall per frame p50 {np.median(total):.2f} ms, mean {total.mean():.2f}")
        for name, ms in table:
            print(f"  {name:44s} p50 {np.median(ms):5.2f} ms   p90 {np.percentile(ms, 90):5.2f} ms   "
                  f"mean {ms.mean():5.2f} ms")
        return 0
    best_ip = best_ls = 0.0
    ratios, extra = [], []          # extra: wall ms a frame that lockstep costs beyond the in-process loop
    frame_s = 1.0 / cfg.flight.camera.rate_hz
    for _ in range(args.repeat):
        # the in-process loop just before and just after each lockstep flight: this VM's speed drifts by 2x
        # within seconds, so the baseline is the two together
        ip_sim, wall_a = inprocess(cfg, *key)
        with tempfile.TemporaryDirectory() as d:
            sim_s, wall_s, total = sitl(cfg, *key, Path(d), not args.no_log, not args.no_pin)
        _, wall_b = inprocess(cfg, *key)
        ip, ls = 2 * ip_sim / (wall_a + wall_b), sim_s / wall_s
        best_ip, best_ls = max(best_ip, ip), max(best_ls, ls)
        ratios.append(ls / ip)
        extra.append((1 / ls - 1 / ip) * frame_s * 1e3)
        print(f"in-process before and after: {ip_sim:.2f} sim s in {wall_a:.2f} and {wall_b:.2f} s = {ip:.2f} "
              f"sim s/s; lockstep sim-bridge fly: {sim_s:.2f} sim s in {wall_s:.2f} s = {ls:.2f} sim s/s "
              f"({total:.1f} s with start-up); ratio {ls / ip:.2f}x (target >= 0.7x); per frame "
              f"{frame_s / ip * 1e3:.2f} ms in-process, {frame_s / ls * 1e3:.2f} ms lockstep ({extra[-1]:+.2f})",
              flush=True)
    if args.repeat > 1:
        print(f"best of {args.repeat}: in-process {best_ip:.2f} sim s/s, lockstep {best_ls:.2f} sim s/s, "
              f"ratio {best_ls / best_ip:.2f}x; median of the {args.repeat} ratios {np.median(ratios):.2f}x "
              f"(target >= 0.7x); lockstep's own cost a frame, median {np.median(extra):+.2f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
