"""Frame-to-setpoint latency and dropped frames of the companion daemon in a real-time flight, M0 and M4.

The bridge runs in its own process (as `sim-bridge run`, real time) with two probes: the wall time each
camera frame is published, and the wall time each offboard setpoint arrives over MAVLink. The companion
(`companion run`, a real process) acks every frame it processed with the setpoint it sent (the real-time
bridge ignores acks; the probe reads them), so each setpoint is matched to its frame exactly (float32 values
within 1e-6, the bridge's lockstep test; first arrival after the frame). Frames whose setpoint equals the previous one are left out (the arrival
could be MAVSDK's 50 ms resend of it). Both processes use CLOCK_MONOTONIC, so their times compare.

The companion runs with stage marks (``--companion``: `companion run` with its frame path wrapped), so each
matched frame's time is split: Zenoh delivery, hand-off to the frame loop, the pilot (predict() as it runs
in flight, then gating, the mission pilot and the dependability framework when on), the MAVSDK call, MAVLink
to the bridge's read, and the logging after the ack (off the critical path while it ends before the next frame).

Baseline measured in the same run: the model's own predict() time on this machine, back to back and paced
(one call per frame period, idle between, as in flight), so latency - paced predict says what the pipeline
(Zenoh, gating, MAVSDK, UDP) adds; so does latency - predict() in flight (on Zenoh's thread, just after the
frame's decoding, it can run faster than the paced baseline): the verdict takes the larger of the two. Targets
with M0: p50 at most predict() + 1 ms, p99 at most 2x p50, no frame dropped. Uses the shipped weights when
present, random weights otherwise (the latency does not depend on the weights' values).

    python bench/bench_companion.py [--seconds 8] [--models M0 M4] [--threads 1] [--repeat 1]
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
RATE_HZ = 15.0


# -- the probed bridge (runs in its own process: `bench_companion.py --bridge MISSION OUT.json`) ------------

def run_probed_bridge(mission_path: str, out_path: str) -> int:
    from companion import wire
    from sim_bridge.bridge import Bridge
    from sim_bridge.mission import load_bridge_mission

    bridge = Bridge(load_bridge_mission(mission_path), log=lambda s: print(s, flush=True))
    frames, arrivals, acks, waits = [], [], [], []
    v = bridge.vehicles[0]
    publish, setpoint = v.publish_frame, v.autopilot.set_offboard_setpoint

    def probed_publish(seq):
        publish(seq)
        frames.append((seq, time.monotonic()))

    def probed_setpoint(*a, **kw):
        r = setpoint(*a, **kw)
        sp = v.autopilot.last_setpoint_body()
        if sp is not None:
            arrivals.append((time.monotonic(), [float(np.float32(x)) for x in sp]))
        return r

    def probed_wait(seq, should_stop):          # lockstep only: when the bridge has its ack and steps on
        wait_for_acks(seq, should_stop)
        waits.append((seq, time.monotonic()))

    wait_for_acks = bridge._wait_for_acks
    bridge._wait_for_acks = probed_wait
    v.publish_frame = probed_publish
    v.autopilot.set_offboard_setpoint = probed_setpoint
    sub = bridge.zenoh.declare_subscriber(
        wire.ack_key(bridge.mission.vehicle),
        lambda s: acks.append((time.monotonic(), *wire.decode_ack(s.payload.to_bytes()))))
    stop = {"flag": False}
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.update(flag=True))
    print("sim-bridge: mission (probed)", flush=True)
    try:
        bridge.run(lambda: stop["flag"])
    finally:
        sub.undeclare()
        bridge.close()
        Path(out_path).write_text(json.dumps({"frames": frames, "arrivals": arrivals, "acks": acks, "waits": waits}))
    return 0


# -- the probed companion (`bench_companion.py --companion MISSION OUT.json`): `companion run` with stage marks --

STAGES = ("arrived", "picked", "decided", "sent", "acked", "logged", "predict_s")


def run_probed_companion(mission_path: str, out_path: str) -> int:
    """Wall time (CLOCK_MONOTONIC) of each stage of every frame: arrived (Zenoh's callback entered), picked
    (the frame loop has it), decided (the pilot returned), sent (MAVSDK returned), acked, logged."""
    from companion import camera_feed, daemon
    from companion.cli import main as companion_main

    marks: dict[int, dict[str, float]] = {}
    current = {"seq": None}
    take, frame = camera_feed.CameraFeed._take, daemon.Daemon._frame

    def probed_take(self, sample):
        t = time.monotonic()
        accepted = take(self, sample)
        if self._last is not None and self._last.seq not in marks:
            marks[self._last.seq] = {"arrived": t}
        return accepted

    def mark(name: str, value: float | None = None) -> None:
        if current["seq"] is not None:
            marks.setdefault(current["seq"], {})[name] = time.monotonic() if value is None else value

    def wrap(obj, attr: str, name: str) -> None:
        fn = getattr(obj, attr)

        def probed(*a, **kw):
            r = fn(*a, **kw)
            mark(name)
            return r
        setattr(obj, attr, probed)

    def probed_frame(self, header, image, t):
        current["seq"] = header.seq
        mark("picked")
        if not getattr(self, "_probed", False):
            self._probed = True
            wrap(self.pilot, "frame", "decided")
            wrap(self.link, "send_setpoint", "sent")
            wrap(self.bus, "ack", "acked")
            predict = self.model.predict

            def probed_predict(*a, **kw):          # its own time, as the pilot calls it in flight
                t = time.monotonic()
                r = predict(*a, **kw)
                mark("predict_s", time.monotonic() - t)
                return r
            self.model.predict = probed_predict
        frame(self, header, image, t)
        mark("logged")
        current["seq"] = None

    camera_feed.CameraFeed._take = probed_take
    daemon.Daemon._frame = probed_frame
    try:
        return companion_main(["run", "--mission", mission_path])
    finally:
        Path(out_path).write_text(json.dumps({str(k): v for k, v in marks.items()}))


# -- one flight ----------------------------------------------------------------------------------------------

def mission(tmp: Path, model: str, weights: Path, seconds: float, threads: int) -> Path:
    sys.path.insert(0, str(ROOT / "tests"))
    from conftest import write_mission

    from companion.pilot import OFFBOARD_AFTER_S
    from experiments.processes import free_port

    mav, zen = free_port(socket.SOCK_DGRAM), f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    doc = {"name": f"bench-{model}", "clock": {"mode": "realtime"}, "camera": {"rate_hz": RATE_HZ},
           "mavlink": {"target": f"127.0.0.1:{mav}"}, "zenoh": {"listen": [zen]},
           "params": {"MIS_TAKEOFF_ALT": 2.0},
           "link": {"url": f"udpin://127.0.0.1:{mav}", "takeoff_altitude_m": 2.0},
           "camera_feed": {"connect": [zen]}, "model": {"name": model, "weights": str(weights), "threads": threads},
           "gating": {"std": [100.0, 100.0, 100.0, 100.0], "latent_dispersion": 1e6},
           "limits": {"max_duration_s": OFFBOARD_AFTER_S + seconds, "vx": [-0.5, 0.5], "vy": [-0.5, 0.5], "vz": [-0.2, 0.2],
                      "yaw_rate": [-0.2, 0.2]},
           "lockstep": {"enabled": True},          # acks only feed the probe: the real-time bridge ignores them
           "logging": {"rrd": str(tmp / "{mission}.rrd")}}
    return write_mission(tmp / f"{model}.toml", doc)


def fly(tmp: Path, model: str, weights: Path, seconds: float, threads: int) -> dict:
    return fly_probed(mission(tmp, model, weights, seconds, threads), tmp, model, seconds + 90)


def fly_probed(path: Path, tmp: Path, model: str, timeout_s: float,
               cpus: list[set[int]] | None = None) -> dict:
    """The probed bridge and companion on one mission until the companion exits: both probes' marks. ``cpus``:
    the bridge's and the companion's CPUs, as `sim-bridge fly` sets them (experiments.fly.lockstep_cpus)."""
    from experiments.processes import pin

    bridge_cpus, companion_cpus = cpus or (None, None)
    probe, cprobe = tmp / f"{model}-probe.json", tmp / f"{model}-companion-probe.json"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    blog, clog = open(tmp / f"{model}-bridge.log", "w"), open(tmp / f"{model}-companion.log", "w")
    bridge = subprocess.Popen([sys.executable, __file__, "--bridge", str(path), str(probe)], cwd=ROOT, env=env,
                              stdout=blog, stderr=subprocess.STDOUT)
    pin(bridge.pid, bridge_cpus)
    comp = None
    try:
        deadline = time.monotonic() + 30
        while "sim-bridge: mission" not in (tmp / f"{model}-bridge.log").read_text():
            if bridge.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("probed bridge did not start:\n" + (tmp / f"{model}-bridge.log").read_text())
            time.sleep(0.05)
        comp = subprocess.Popen([sys.executable, __file__, "--companion", str(path), str(cprobe)], cwd=ROOT,
                                env=env, stdout=clog, stderr=subprocess.STDOUT)
        pin(comp.pid, companion_cpus)
        comp.wait(timeout_s)
    finally:
        for p in (comp, bridge):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    if comp.returncode != 0:
        raise RuntimeError(f"companion exited {comp.returncode}:\n" + (tmp / f"{model}-companion.log").read_text()[-3000:])
    return {**json.loads(probe.read_text()), "companion": json.loads(cprobe.read_text())}


def _same(got: list[float], want: list[float]) -> bool:
    """The bridge's own arrival test (yaw rate goes through degrees in MAVSDK: 1 float32 ulp of slack)."""
    return all(abs(g - w) <= 1e-6 for g, w in zip(got, want))


def latencies(probe: dict) -> tuple[dict[int, float], float, int]:
    """(latency per matched frame seq in s, fraction of frames dropped, frames left out as ambiguous)."""
    published = {seq: t for seq, t in probe["frames"]}
    arrivals = probe["arrivals"]
    acks = sorted((a for a in probe["acks"] if a[2] is not None), key=lambda a: a[1])
    out, ambiguous, prev = {}, 0, None
    for _, seq, sp in acks:
        t_pub = published.get(seq)
        if t_pub is None:
            continue
        if sp == prev:
            ambiguous += 1
            continue
        prev = sp
        t_arr = next((t for t, got in arrivals if t >= t_pub and _same(got, sp)), None)
        if t_arr is not None:
            out[seq] = t_arr - t_pub
    seqs = [a[1] for a in probe["acks"]]           # every processed frame is acked, take-off included
    dropped = 1.0 - len(set(seqs)) / (max(seqs) - min(seqs) + 1) if seqs else float("nan")
    return out, dropped, ambiguous


def stage_profile(probe: dict, latency: dict[int, float]) -> list[tuple[str, np.ndarray]]:
    """Where each matched frame's milliseconds went, stage by stage, from the bridge's publish to its MAVLink
    read of the setpoint; "logging" runs after the ack (off the critical path unless it overruns a period)."""
    published = {seq: t for seq, t in probe["frames"]}
    rows = []
    for seq, lat in latency.items():
        m = probe["companion"].get(str(seq), {})
        if all(k in m for k in STAGES):
            t = [published[seq], *(m[k] for k in STAGES[:4])]
            zenoh, hand_off, pilot, mavsdk = (b - a for a, b in zip(t, t[1:]))
            rows.append([zenoh, hand_off, pilot, m["predict_s"], pilot - m["predict_s"], mavsdk,
                         published[seq] + lat - m["sent"], m["logged"] - m["acked"]])
    names = ("zenoh delivery", "hand-off to loop", "pilot (predict, gating, framework)", "  of which predict()",
             "  the rest (gating, mission pilot)", "MAVSDK send", "MAVLink to bridge", "logging (after ack)")
    a = np.array(rows).reshape(-1, len(names))
    return [(n, a[:, i]) for i, n in enumerate(names)]


def predict_baseline(model: str, weights: Path, threads: int, n: int = 30) -> tuple[float, float]:
    """predict() p50 in s, as the daemon calls it (the frame's noise drawn ahead, untimed): back to back (hot),
    and once per frame period with the process idle between (paced, as in flight: on this machine a call after
    an idle gap takes about twice as long)."""
    from models.navigation import load_model, set_threads

    set_threads(threads)
    m = load_model(model, weights, seed=0)
    img = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    m.predict(img)
    hot, paced = [], []
    for _ in range(n):
        m.draw_ahead()
        t = time.perf_counter()
        m.predict(img)
        hot.append(time.perf_counter() - t)
    for _ in range(n):
        m.draw_ahead()
        time.sleep(1.0 / RATE_HZ)
        t = time.perf_counter()
        m.predict(img)
        paced.append(time.perf_counter() - t)
    return float(np.median(hot)), float(np.median(paced))


def weights_for(model: str, tmp: Path) -> tuple[Path, str]:
    from companion.config import DEFAULT_WEIGHTS
    from models.catalog import missing_weights

    if not missing_weights(model, DEFAULT_WEIGHTS):
        return DEFAULT_WEIGHTS, "shipped"
    d = tmp / "random-weights"
    if not (d / "cmvae.pt").exists():
        sys.path.insert(0, str(ROOT / "tests"))
        from test_daemon import save_random_weights

        save_random_weights(d)
    return d, "random"


def flight_report(model: str, kind: str, weights: Path, tmp: Path, seconds: float, threads: int
                  ) -> tuple[float, float, float] | None:
    """One flight after its own predict() baseline, printed; (p50 - predict s, the larger of paced and in flight,
    p99 / p50, dropped)."""
    period = 1.0 / RATE_HZ
    hot, base = predict_baseline(model, weights, threads)
    probe = fly(tmp, model, weights, seconds, threads)
    by_seq, dropped, ambiguous = latencies(probe)
    lat = np.array(list(by_seq.values()))
    if len(lat) == 0:
        print(f"{model}: no setpoint matched a frame")
        return None
    p50, p99 = np.percentile(lat, 50), np.percentile(lat, 99)
    stages = stage_profile(probe, by_seq)
    in_flight = float(np.median(dict(stages)["  of which predict()"]))
    print(f"{model} ({kind} weights): frame->setpoint p50 {p50 * 1e3:.1f} ms, p99 {p99 * 1e3:.1f} ms "
          f"over {len(lat)} frames ({ambiguous} left out); dropped {dropped * 100:.1f}% of frames; "
          f"predict() alone {hot * 1e3:.2f} ms back to back, {base * 1e3:.2f} ms paced at {RATE_HZ:g} Hz, "
          f"{in_flight * 1e3:.2f} ms in flight (p50): p50 - paced predict {(p50 - base) * 1e3:.2f} ms, "
          f"p50 - predict in flight {(p50 - in_flight) * 1e3:.2f} ms (target <= 1 for both), "
          f"p99/p50 {p99 / p50:.2f} (target <= 2), p99/frame period {p99 / period:.2f}", flush=True)
    for name, ms in stages:
        print(f"  {name:<36} p50 {np.percentile(ms, 50) * 1e3:6.2f} ms   p99 {np.percentile(ms, 99) * 1e3:6.2f} ms")
    return max(p50 - base, p50 - in_flight), p99 / p50, dropped


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=8.0, help="offboard seconds per flight")
    p.add_argument("--models", nargs="+", default=["M0", "M4"])
    p.add_argument("--threads", type=int, default=1, help="torch threads of the companion ([model] threads)")
    p.add_argument("--repeat", type=int, default=1, help="flights per model, each after its own predict() "
                   "baseline; with more than one, the medians are the verdict (this VM's speed drifts)")
    args = p.parse_args(argv)
    print(f"frame period {1e3 / RATE_HZ:.1f} ms ({RATE_HZ:g} Hz); {os.cpu_count()} CPUs; torch threads {args.threads}")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for model in args.models:
            weights, kind = weights_for(model, tmp)
            rounds = [r for _ in range(args.repeat)
                      if (r := flight_report(model, kind, weights, tmp, args.seconds, args.threads)) is not None]
            if len(rounds) > 1:
                extra, ratio, dropped = np.array(rounds).T
                print(f"{model}, median of {len(rounds)} flights: p50 - predict (the larger of paced and in "
                      f"flight) {np.median(extra) * 1e3:.2f} ms "
                      f"(target <= 1; <= 1 in {int((extra <= 1e-3).sum())} of {len(rounds)}), p99/p50 "
                      f"{np.median(ratio):.2f} (target <= 2), dropped at most {dropped.max() * 100:.1f}%")
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--bridge":
        sys.exit(run_probed_bridge(sys.argv[2], sys.argv[3]))
    if len(sys.argv) == 4 and sys.argv[1] == "--companion":
        sys.exit(run_probed_companion(sys.argv[2], sys.argv[3]))
    sys.exit(main())
