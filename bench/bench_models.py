"""Per-frame latency of M0-M4 (batch 1, 2 threads) against a naive reference measured in the same run.

Naive: M full encoder passes (dropout on for M0) and a Python loop over the ensemble members, one Gaussian at a
time. Ours: the layers before the first dropout run once, the rest M times batched, the ensemble in one baddbmm.
Target: M0 p50 <= 5 ms and >= 5x faster than naive.  Run: .venv/bin/python bench/bench_models.py
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from models import navigation as nav  # noqa: E402
from models import networks as nw  # noqa: E402
from models import weights as wt  # noqa: E402

WARMUP = 20


def networks():
    try:
        n = wt.load_networks()
        return n["cmvae"], n["ensemble"], n["probabilistic"], n["deterministic"], "shipped weights"
    except wt.WeightsError:
        torch.manual_seed(0)
        return (nw.CMVAE(decoder=None), nw.EnsemblePolicy(5), nw.ProbabilisticPolicy(), nw.DeterministicPolicy(),
                "random weights (no shipped weights)")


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


def latency(fn, frames: int) -> tuple[float, float]:
    for _ in range(WARMUP):
        fn()
    ts = []
    for _ in range(frames):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.percentile(ts, 50) * 1e3), float(np.percentile(ts, 99) * 1e3)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=200)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cm, ens, prob, det, what = networks()
    image = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    print(f"M0-M4 per-frame latency, batch 1, {torch.get_num_threads()} threads, {args.frames} frames, {what}")
    print(f"{'model':6} {'ours p50':>9} {'p99':>7} {'naive p50':>10} {'p99':>7} {'speed-up':>9}")
    ok = True
    for name in nav.MODEL_NAMES:
        m = nav.build_model(name, cm, ens, prob, det)
        pol = {"ensemble": [ens.member(i) for i in range(ens.members)], "probabilistic": [prob],
               "deterministic": [det]}[m.config.policy]
        g = torch.Generator().manual_seed(0)
        ours = latency(lambda: m.predict(image), args.frames)
        naive = latency(lambda: naive_predict(m, pol, image, g), args.frames)
        ratio = naive[0] / ours[0]
        print(f"{name:6} {ours[0]:8.2f}ms {ours[1]:6.2f}ms {naive[0]:9.2f}ms {naive[1]:6.2f}ms {ratio:8.1f}x")
        if name == "M0":
            ok = ours[0] <= 5.0 and ratio >= 5.0
    print(f"target M0 p50 <= 5 ms and >= 5x naive: {'met' if ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
