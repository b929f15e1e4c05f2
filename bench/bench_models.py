"""Per-frame latency of M0-M4 (batch 1) against a naive reference and the encoder's floor, in the same run.

Naive: M full encoder passes (dropout on for M0) and a Python loop over the ensemble members, one Gaussian at a
time, eager torch. Ours: `predict()` on the default backend ("auto": the whole model as one ONNX Runtime graph
when onnxruntime is installed, else the folded torch path; models/navigation.py), and on the torch backend.
Floor: one dropout-free pass of the CMVAE encoder in ONNX Runtime on one thread (float input, no sampling).
Targets: M0 p50 <= 2x the floor (predict() as the daemon calls it: the frame's noise drawn ahead with
draw_ahead() once the last setpoint is out; also printed drawing its own); every model faster than its naive
reference.
Timings alternate between the functions in blocks (rounds), so load from other processes hits all alike.
Run: .venv/bin/python bench/bench_models.py [--threads 1] [--frames 200]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from models import backends  # noqa: E402
from models import navigation as nav  # noqa: E402
from models import networks as nw  # noqa: E402
from models import weights as wt  # noqa: E402

WARMUP = 5
ROUNDS = 5


def networks():
    try:
        n = wt.load_networks()
        return n["cmvae"], n["ensemble"], n["probabilistic"], n["deterministic"], "shipped weights"
    except wt.WeightsError:
        torch.manual_seed(0)
        return (nw.CMVAE(decoder=None).eval(), nw.EnsemblePolicy(5), nw.ProbabilisticPolicy(),
                nw.DeterministicPolicy(), "random weights (no shipped weights)")


def naive_predict(model: nav.NavigationModel, members, image: np.ndarray, g: torch.Generator) -> np.ndarray:
    cfg, enc = model.config, model.cmvae.encoder
    with torch.inference_mode():
        x = nav.images_to_tensor(image[None])
        means = []
        for _ in range(cfg.latent_samples):
            h = x
            for i in range(3):
                if cfg.mc_dropout and ((i == 1 and "trunk" in enc.config.dropout_at)
                                       or (i == 2 and "head" in enc.config.dropout_at)):
                    h = nw.dropout(h, enc.config.dropout_rate, g)
                h = enc._stage(i, h)
            mu, lv = h[:, :10], h[:, 10:]
            z = nw.sample_latent(mu, lv, cfg.sample_latent, g)
            for m in members:
                out = m(z)
                means.append(out[0] if isinstance(out, tuple) else out)
        means = nw.denormalise_commands(torch.cat(means))
        return means.mean(0).numpy()


def measure(fns: dict, frames: int, rounds: int = ROUNDS, before: dict | None = None) -> dict[str, tuple[float, float]]:
    """{name: (p50 ms, p99 ms)}: each function runs frames / rounds times in a row, round after round;
    before[name], when given, runs untimed before each call."""
    ts = {k: [] for k in fns}
    per = max(1, frames // rounds)
    for _ in range(rounds):
        for k, fn in fns.items():
            pre = (before or {}).get(k, lambda: None)
            for _ in range(WARMUP):
                pre()
                fn()
            for _ in range(per):
                pre()
                t = time.perf_counter()
                fn()
                ts[k].append(time.perf_counter() - t)
    return {k: (float(np.percentile(v, 50) * 1e3), float(np.percentile(v, 99) * 1e3)) for k, v in ts.items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=200)
    args = ap.parse_args()
    nav.set_threads(args.threads)
    cm, ens, prob, det, what = networks()
    image = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    auto = nav.resolve_backend("auto")
    print(f"M0-M4 per-frame latency, batch 1, {torch.get_num_threads()} threads, {args.frames} frames, {what}, "
          f"default backend {auto!r}")
    floor = None
    if nav.onnxruntime_available():
        # The floor on one thread, as predict() runs a single frame whatever the count (a second thread, woken per
        # node, makes the pass slower at batch 1, which would flatter the ratio on 2 threads).
        enc = backends.ort_session(backends.onnx_encoder(cm), 1)
        x = nav.images_to_tensor(image[None]).contiguous().numpy()
        floor = measure({"floor": lambda: enc.run(None, {"x": x})}, args.frames)["floor"][0]
        print(f"floor: one ONNX Runtime encoder pass on 1 thread p50 {floor:.3f} ms")
    print(f"{'model':6} {'ours p50':>9} {'p99':>7} {'torch p50':>10} {'naive p50':>10} {'p99':>7} {'speed-up':>9}"
          f" {'/ floor':>8}   (speed-up: naive / ours)")
    ok = True
    for name in nav.MODEL_NAMES:
        m = nav.build_model(name, cm, ens, prob, det)
        mt = nav.build_model(name, cm, ens, prob, det, backend="torch")
        pol = {"ensemble": [ens.member(i) for i in range(ens.members)], "probabilistic": [prob],
               "deterministic": [det]}[m.config.policy]
        g = torch.Generator().manual_seed(0)
        fns = {"ours": lambda: m.predict(image), "torch": lambda: mt.predict(image),
               "naive": lambda: naive_predict(m, pol, image, g)}
        r = measure(fns, args.frames)
        ratio = r["naive"][0] / r["ours"][0]
        rel = r["ours"][0] / floor if floor else float("nan")
        print(f"{name:6} {r['ours'][0]:8.3f}ms {r['ours'][1]:6.2f}ms {r['torch'][0]:9.3f}ms {r['naive'][0]:9.3f}ms "
              f"{r['naive'][1]:6.2f}ms {ratio:8.1f}x {rel:7.2f}x")
        ok &= ratio > 1.0
        if name == "M0":
            m0 = m
    print(f"target every model faster than naive: {'met' if ok else 'NOT met'}")
    if floor is not None:                    # timed alone, alternating with the floor
        # as the daemon calls it: the frame's noise drawn ahead, after the last setpoint went out (untimed)
        r = measure({"M0": lambda: m0.predict(image), "M0 drawing": lambda: m0.predict(image),
                     "floor": lambda: enc.run(None, {"x": x})}, args.frames, before={"M0": m0.draw_ahead})
        rel = r["M0"][0] / r["floor"][0]
        print(f"M0 predict() drawing its own noise: {r['M0 drawing'][0]:.3f} ms = "
              f"{r['M0 drawing'][0] / r['floor'][0]:.2f}x the floor")
        print(f"target M0 p50 <= 2x one ONNX Runtime encoder pass (noise drawn ahead, as the daemon calls it): "
              f"{r['M0'][0]:.3f} / {r['floor'][0]:.3f} ms = {rel:.2f}x, {'met' if rel <= 2.0 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
