"""Zenoh camera-frame latency on loopback: publish-to-receive p50 / p99 for 64x64 and 640x480 rgb8 frames,
against a plain TCP socket carrying the same bytes in the same run (the floor any transport has here).

Run: .venv/bin/python bench/bench_zenoh.py [--n 500]
Target: p99 under 2 ms at 64x64.
"""
from __future__ import annotations

import argparse
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from companion import wire  # noqa: E402
from experiments.processes import free_port  # noqa: E402


def zenoh_latencies(image: np.ndarray, n: int) -> np.ndarray:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    got = threading.Event()
    arrival = [0.0]

    def on_frame(sample):
        wire.decode_frame(sample.payload.to_bytes(), sample.attachment.to_bytes())
        arrival[0] = time.perf_counter()
        got.set()

    with wire.open_session((), [endpoint]) as pub_s, wire.open_session([endpoint]) as sub_s:
        sub_s.declare_subscriber("bench/camera", on_frame)
        pub = pub_s.declare_publisher("bench/camera")
        time.sleep(0.5)
        out = []
        for seq in range(n + 20):
            got.clear()
            t0 = time.perf_counter()
            payload, attachment = wire.encode_frame(seq, seq, image)
            pub.put(payload, attachment=attachment)
            if not got.wait(1.0):
                continue
            if seq >= 20:
                out.append(arrival[0] - t0)
    return np.array(out)


def tcp_latencies(image: np.ndarray, n: int) -> np.ndarray:
    data = image.tobytes()
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    cli = socket.create_connection(srv.getsockname())
    conn, _ = srv.accept()
    for s in (cli, conn):
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    buf = bytearray(len(data))
    out = []
    for i in range(n + 20):
        t0 = time.perf_counter()
        cli.sendall(data)
        view, got = memoryview(buf), 0
        while got < len(data):
            got += conn.recv_into(view[got:])
        if i >= 20:
            out.append(time.perf_counter() - t0)
    for s in (cli, conn, srv):
        s.close()
    return np.array(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=500)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    print(f"{'frame':>9} {'transport':>9} {'p50 ms':>8} {'p99 ms':>8} {'p99 / tcp':>9}")
    for w, h in ((64, 64), (640, 480)):
        image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        base = tcp_latencies(image, args.n)
        z = zenoh_latencies(image, args.n)
        for name, lat in (("tcp", base), ("zenoh", z)):
            p50, p99 = np.percentile(lat, [50, 99]) * 1e3
            print(f"{w:>4}x{h:<4} {name:>9} {p50:8.3f} {p99:8.3f} {p99 / (np.percentile(base, 99) * 1e3):9.2f}")
        if (w, h) == (64, 64):
            p99 = np.percentile(z, 99) * 1e3
            print(f"  target p99 < 2 ms at 64x64: {'met' if p99 < 2 else 'NOT met'} ({p99:.3f} ms, {len(z)} frames)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
