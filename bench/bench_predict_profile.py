"""Where predict()'s milliseconds go, and which backend runs the network fastest at batch 1.

1. before: the eager pipeline predict() ran before the backends (Encoder.encode with a torch generator, torch
   sampling, the networks' modules, .numpy()), timed step by step: image conversion, encoder trunk, dropout
   heads, sampling, policies, mixture summary, gate head, numpy conversion.
2. after: predict() on the default backend, timed step by step: frame check, noise draw, the graph (for ONNX
   Runtime its stages from ORT's own profiler), Prediction; and the same for the torch backend.
3. one dropout-free encoder pass, batch 1, per way a user would deploy it: eager torch, channels-last, batch
   norm folded, both, frozen TorchScript, torch.compile (with --compile: a minute of compiling), ONNX Runtime.
4. predict() of M0-M4 per backend against the "before" pipeline and the ONNX Runtime encoder pass.
Parts 3 and 4 run on 1 and 2 threads. Every table alternates its functions in blocks (rounds), so load from other
processes hits them alike; figures are p50 ms. Run: .venv/bin/python bench/bench_predict_profile.py
"""
from __future__ import annotations

import argparse
import collections
import copy
import json
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from models import backends  # noqa: E402
from models import navigation as nav  # noqa: E402
from models import networks as nw  # noqa: E402
from models import weights as wt  # noqa: E402

import bench_models  # noqa: E402  (its measure(): this folder is on sys.path when run as a script)

WARMUP = bench_models.WARMUP
ROUNDS = bench_models.ROUNDS
STEPS_BEFORE = ("image conversion", "encoder trunk", "dropout heads", "sampling", "policies", "mixture summary",
                "gate head", "numpy conversion")


def networks():
    try:
        n = wt.load_networks()
        return (n["cmvae"], n["ensemble"], n["probabilistic"], n["deterministic"]), "shipped weights"
    except wt.WeightsError:
        torch.manual_seed(0)
        return ((nw.CMVAE(decoder=None).eval(), nw.EnsemblePolicy(5), nw.ProbabilisticPolicy(),
                 nw.DeterministicPolicy()), "random weights (no shipped weights)")


def measure(fns: dict, frames: int, rounds: int = ROUNDS) -> dict[str, float]:
    """{name: p50 ms}: bench_models.measure's rounds, p50 only."""
    return {k: p50 for k, (p50, _) in bench_models.measure(fns, frames, rounds).items()}


class Before:
    """The pre-backend predict(): Encoder.encode's stages with a torch generator, step by step."""

    def __init__(self, model: nav.NavigationModel, seed: int = 0):
        self.m, self.g = model, torch.Generator().manual_seed(seed)
        self.scale2 = nw.command_scale() ** 2

    def predict(self, image: np.ndarray, marks: list | None = None) -> nav.Prediction:
        m, cfg, enc, g = self.m, self.m.config, self.m.cmvae.encoder, self.g
        mark = marks.append if marks is not None else (lambda _: None)
        with torch.inference_mode():
            mark(time.perf_counter())
            x = nav.images_to_tensor(nav.check_images(image))
            mark(time.perf_counter())
            b, s = x.shape[0], cfg.latent_samples
            h = enc._stage(0, x)
            mark(time.perf_counter())
            sites = nav._dropout_sites(cfg, m.cmvae)
            first = {"trunk": 1, "head": 2}[sites[0]] if sites else 3
            for i in range(1, first):
                h = enc._stage(i, h)
            if first == 3:
                out = h.unsqueeze(1).expand(-1, s, -1)
            else:
                h = h.repeat_interleave(s, dim=0)
                for i in range(first, 3):
                    if ("trunk", "head")[i - 1] in sites:
                        h = nw.dropout(h, enc.config.dropout_rate, g)
                    h = enc._stage(i, h)
                out = h.view(b, s, -1)
            mu, logvar = out[..., :nw.LATENT_DIM], out[..., nw.LATENT_DIM:]
            mark(time.perf_counter())
            z = nw.sample_latent(mu, logvar, cfg.sample_latent, g)
            flat = z.reshape(b * s, nw.LATENT_DIM)
            mark(time.perf_counter())
            if cfg.policy == "ensemble":
                mean, var = m.policy(flat)
                mean = mean.view(cfg.members, b, s, 4).permute(1, 2, 0, 3).reshape(b, s * cfg.members, 4)
                var = var.view(cfg.members, b, s, 4).permute(1, 2, 0, 3).reshape(b, s * cfg.members, 4)
            elif cfg.policy == "probabilistic":
                mean, var = m.policy(flat)
                mean, var = mean.view(b, s, 4), var.view(b, s, 4)
            else:
                mean, var = m.policy(flat).view(b, s, 4), None
            mark(time.perf_counter())
            means = nw.denormalise_commands(mean)
            variances = var * self.scale2 if var is not None else torch.full_like(means, nav.DETERMINISTIC_VARIANCE)
            aleatoric, epistemic = variances.mean(1), means.var(1, unbiased=False)
            out = {"latent": z, "means": means, "variances": variances, "mean": means.mean(1),
                   "variance": aleatoric + epistemic, "aleatoric": aleatoric, "epistemic": epistemic}
            mark(time.perf_counter())
            out["gate_pose"] = nw.denormalise_gate(m.cmvae.gate(mu.mean(1)))
            mark(time.perf_counter())
        arrays = {}
        for k, v in out.items():
            a = v.numpy()
            if not np.isfinite(a).all():
                raise FloatingPointError(k)
            arrays[k] = a if image.ndim == 4 else a[0]
        p = nav.Prediction(**arrays)
        mark(time.perf_counter())
        return p


def steps_table(run, names: tuple[str, ...], frames: int) -> tuple[dict[str, float], float]:
    """run(marks) appends len(names) + 1 time stamps per frame -> ({step: p50 ms}, p50 of the whole)."""
    per = {k: [] for k in names}
    whole = []
    for i in range(WARMUP + frames):
        marks: list[float] = []
        run(marks)
        if i >= WARMUP:
            for k, a, b in zip(names, marks, marks[1:]):
                per[k].append(b - a)
            whole.append(marks[-1] - marks[0])
    return {k: float(np.median(v) * 1e3) for k, v in per.items()}, float(np.median(whole) * 1e3)


def after_steps(model: nav.NavigationModel, image: np.ndarray, marks: list) -> None:
    """predict() of the fast paths, with time stamps between its steps."""
    marks.append(time.perf_counter())
    batch = nav.check_images(image)
    marks.append(time.perf_counter())
    noise = model._runner.prepare(model.draw_noise(batch.shape[0]))
    marks.append(time.perf_counter())
    arrays, finite = model._runner.run(batch, noise)
    marks.append(time.perf_counter())
    if not np.isfinite(finite):
        raise FloatingPointError("non-finite")
    nav.Prediction(*[a[0] for a in arrays])
    marks.append(time.perf_counter())


def ort_stage_profile(model: nav.NavigationModel, image: np.ndarray, runs: int) -> tuple[dict, dict, float]:
    """ONNX Runtime's own profile of the model's graph: {stage: sum of its nodes' median µs}, {stage: nodes}."""
    with tempfile.TemporaryDirectory() as d:
        sess = backends.ort_session(model._runner.graph, torch.get_num_threads(), profile=os.path.join(d, "ort"))
        feeds_names = model._runner.feeds
        for _ in range(runs):
            sess.run(None, dict(zip(feeds_names, (image[None], *model._runner.prepare(model.draw_noise(1))))))
        events = json.loads(Path(sess.end_profiling()).read_text())
    per = collections.defaultdict(list)
    runs_us = []
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            per[e["name"][:-len("_kernel_time")]].append(e["dur"])
        elif e.get("cat") == "Session" and e["name"] == "model_run":
            runs_us.append(e["dur"])
    stages, counts = collections.defaultdict(float), collections.Counter()
    for node, durs in per.items():
        stage = node.split("/")[0].replace("fused ", "") if "/" in node else "layout"   # ReorderInput/Output
        stages[stage] += float(np.median(durs[WARMUP:] or durs))
        counts[stage] += 1
    return dict(stages), dict(counts), float(np.median(runs_us[WARMUP:]))


class Trunks:
    """One dropout-free encoder pass (x [1, 3, 64, 64] -> [1, 20]) per deployment variant."""

    def __init__(self, cmvae: nw.CMVAE, image: np.ndarray, with_compile: bool):
        enc = copy.deepcopy(cmvae.encoder).eval().requires_grad_(False)
        self.x = nav.images_to_tensor(image[None]).contiguous()
        self.xcl = self.x.contiguous(memory_format=torch.channels_last)
        self.xn = self.x.numpy()
        self.graph = backends.onnx_encoder(cmvae) if nav.onnxruntime_available() else None

        class Pass(torch.nn.Module):
            def __init__(self, trunk):
                super().__init__()
                self.trunk, self.enc = trunk, enc

            def forward(self, x):
                return self.enc.fc3(self.enc._stage(1, self.trunk(x)))

        class Stage0(torch.nn.Module):
            def forward(self, x):
                return enc._stage(0, x)

        eager = Pass(Stage0()).eval()
        folded = Pass(backends.FoldedTrunk(enc)).eval()
        self.variants = {"eager": (eager, self.x),
                         "channels-last": (copy.deepcopy(eager).to(memory_format=torch.channels_last), self.xcl),
                         "batch norm folded": (folded, self.x),
                         "folded + channels-last (torch backend)":
                             (copy.deepcopy(folded).to(memory_format=torch.channels_last), self.xcl)}
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")
            self.variants["frozen TorchScript"] = (torch.jit.freeze(torch.jit.trace(copy.deepcopy(eager), self.x)),
                                                   self.x)
            cl = copy.deepcopy(folded).to(memory_format=torch.channels_last)
            self.variants["frozen TorchScript, folded + channels-last"] = (
                torch.jit.freeze(torch.jit.trace(cl, self.xcl)), self.xcl)
        self.compile_s = None
        if with_compile:
            t = time.perf_counter()
            comp = torch.compile(copy.deepcopy(folded).to(memory_format=torch.channels_last))
            with torch.no_grad():
                comp(self.xcl)
            self.compile_s = time.perf_counter() - t
            self.variants["torch.compile (inductor), folded + channels-last"] = (comp, self.xcl)
        ref = eager(self.x).detach().numpy()
        self.err = {}
        with torch.no_grad():
            for k, (mod, x) in self.variants.items():
                self.err[k] = float(np.abs(mod(x).numpy() - ref).max())
        if self.graph is not None:
            self.err["ONNX Runtime"] = float(np.abs(backends.ort_session(self.graph, 1).run(None, {"x": self.xn})[0]
                                                    - ref).max())

    def fns(self, threads: int) -> dict:
        out = {}
        for k, (mod, x) in self.variants.items():
            def run(mod=mod, x=x):
                with torch.no_grad():
                    mod(x)
            out[k] = run
        if self.graph is not None:
            sess = backends.ort_session(self.graph, threads)
            out["ONNX Runtime"] = lambda: sess.run(None, {"x": self.xn})
        return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="thread counts of parts 3 and 4")
    ap.add_argument("--compile", action="store_true", help="also time torch.compile (about a minute to compile)")
    args = ap.parse_args()
    nets, what = networks()
    image = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    auto = nav.resolve_backend("auto")
    print(f"predict() profile, batch 1, {what}, default backend {auto!r}, {args.frames} frames per figure, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")

    nav.set_threads(1)
    print("\n1-2. M0 predict() step by step, 1 thread, p50 ms (steps are timed apart: their sum is not the whole)")
    m0 = nav.build_model("M0", *nets, backend=auto)
    before = Before(m0)
    steps, whole = steps_table(lambda marks: before.predict(image, marks), STEPS_BEFORE, args.frames)
    print(f"  before (eager pipeline): whole {whole:.3f}")
    for k, v in steps.items():
        print(f"    {k:18} {v:7.3f}")
    for backend in dict.fromkeys((auto, "torch")):
        mb = nav.build_model("M0", *nets, backend=backend)
        names = ("frame check", "noise and masks", f"{backend} graph", "Prediction")
        steps, whole = steps_table(lambda marks: after_steps(mb, image, marks), names, args.frames)
        print(f"  after, backend {backend!r}: whole {whole:.3f}")
        for k, v in steps.items():
            print(f"    {k:18} {v:7.3f}")
        if backend == "onnx":
            stages, counts, run_us = ort_stage_profile(mb, image, args.frames)
            total = sum(stages.values())
            print(f"    ONNX Runtime profile of the graph ({sum(counts.values())} nodes after its fusions; the "
                  f"profiler adds about a microsecond per node; profiled run p50 {run_us / 1e3:.3f} ms):")
            for k, v in sorted(stages.items(), key=lambda kv: -kv[1]):
                print(f"      {k:10} {v / 1e3:7.3f} ms  {100 * v / total:5.1f}%  {counts[k]:3d} nodes")

    trunks = Trunks(nets[0], image, args.compile)
    print("\n3. one dropout-free encoder pass, batch 1, p50 ms (max |difference| from eager)")
    if trunks.compile_s is not None:
        print(f"  torch.compile took {trunks.compile_s:.0f} s to compile")
    tables = {}
    for th in args.threads:
        nav.set_threads(th)
        tables[th] = measure(trunks.fns(th), args.frames)
    print(f"  {'variant':50}" + "".join(f" {f'{th} thr':>8}" for th in args.threads) + "   |diff|")
    for k in tables[args.threads[0]]:
        print(f"  {k:50}" + "".join(f" {tables[th][k]:8.3f}" for th in args.threads) + f"  {trunks.err[k]:.1e}")

    print("\n4. predict() p50 ms per backend; 'before' is the eager pipeline of part 1")
    kinds = ["onnx", "torch"] if nav.onnxruntime_available() else ["torch"]
    for th in args.threads:
        nav.set_threads(th)
        print(f"  {th} thread(s): {'model':6}" + "".join(f" {b:>8}" for b in kinds) + f" {'before':>8}"
              + "  before/fastest")
        for name in nav.MODEL_NAMES:
            models = {b: nav.build_model(name, *nets, backend=b) for b in kinds}
            old = Before(models[kinds[-1]])
            fns = {b: (lambda mb=mb: mb.predict(image)) for b, mb in models.items()}
            fns["before"] = lambda: old.predict(image)
            r = measure(fns, args.frames)
            best = min(r[b] for b in kinds)
            line = f"  {'':12} {name:6}" + "".join(f" {r[b]:8.3f}" for b in kinds) + f" {r['before']:8.3f}"
            print(line + f"  {r['before'] / best:6.1f}x")
        if trunks.graph is not None:         # the target, timed alone: M0 against the encoder pass, alternating
            sess = backends.ort_session(trunks.graph, th)
            m0 = nav.build_model("M0", *nets, backend="onnx")
            r = measure({"M0": lambda: m0.predict(image), "floor": lambda: sess.run(None, {"x": trunks.xn})},
                        args.frames)
            print(f"  {'':12} M0 onnx {r['M0']:.3f} ms / one ONNX Runtime encoder pass {r['floor']:.3f} ms = "
                  f"{r['M0'] / r['floor']:.2f}x (target <= 2x: {'met' if r['M0'] <= 2 * r['floor'] else 'NOT met'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
