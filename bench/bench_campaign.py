"""Campaign speed: wall time per in-process trial and the projected time of the default campaign.

Baseline (measured in this run): the expert flying all 32 gates of a level-1 track (physics, autopilot,
referee, renderer; no network). Then, per model M0-M4, the same full-length trial with the model's whole
pipeline run on every frame (predict + gating, one torch thread) while the expert's command is flown, so every
trial lasts the full 32 gates whatever the weights are: the campaign's longest ordinary trial. Trained models
end earlier (first miss or crash), so the projection is an upper bound unless a model flies slower than the
expert; the time-limit bound scales the trial to the whole time limit.
Parallel efficiency: two such trials at once on a pool of two processes against one alone.

Weights: the shipped ones when present, else untrained networks of the same architecture (same cost).
Run: .venv/bin/python bench/bench_campaign.py [--quick]
"""
from __future__ import annotations

import os
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from experiments import campaign as cp  # noqa: E402
from experiments.inprocess import fly_trial, perturbation  # noqa: E402
from experiments.pool import map_unordered  # noqa: E402

BUDGET_MIN = 60.0


class PipelineExpert:
    """A decider that runs the model's pipeline on every frame (its cost) and decides as the expert (a
    full-length trial): the campaign's pilots, from ``trial_pilot``, with the expert's decider wrapped."""

    def __init__(self, model_decide, expert_decide):
        self.model, self.expert = model_decide, expert_decide

    def bind(self, state_fn):
        self.expert.bind(state_fn)

    def __call__(self, image, altitude_m):
        self.model(image, altitude_m)
        return self.expert(image, altitude_m)


def weights_choice() -> str:
    from models import weights as wt

    try:
        wt.load_networks(None)
        return ""
    except (ValueError, OSError):
        return cp.UNTRAINED


def one_trial(args: tuple) -> tuple[float, float, int, int]:
    """(wall s, sim s, frames, gates) of one full-length trial of `model` ("expert": no network)."""
    model, weights = args
    import torch

    torch.set_num_threads(1)
    cfg = cp.load_campaign()
    cfg = replace(cfg, weights=weights, failsafe=replace(cfg.failsafe, uncertain="hold"))   # the pipeline never ends it
    track = cp.trial_track(1, 0)
    pert = perturbation(0, 1, 0, cfg.start_position_m, cfg.start_yaw_deg, cfg.image_noise_std)
    pilot = cp.trial_pilot(cfg, "expert", 1, 0, 0)
    if model != "expert":
        cp.navigation_model(model, weights, pert.seed).predict(np.zeros((64, 64, 3), np.uint8))  # warm-up
        pilot.decide = PipelineExpert(cp.trial_pilot(cfg, model, 1, 0, 0).decide, pilot.decide)
    t0 = time.perf_counter()
    r = fly_trial(track, pilot, cfg.flight, pert)
    return time.perf_counter() - t0, r.sim_time_s, r.frames, r.gates_passed


def main() -> None:
    quick = "--quick" in sys.argv
    weights = weights_choice()
    cfg = cp.load_campaign()
    keys = cp.trial_keys(cfg)
    per_model = len(keys) // len(cfg.models)
    workers = cp.workers_for(cfg, len(keys))
    print(f"default campaign: {len(keys)} trials ({per_model} per model), {workers} workers on "
          f"{os.cpu_count()} cores; weights: {weights or 'shipped'}")

    wall_e, sim_e, frames_e, gates_e = one_trial(("expert", weights))
    print(f"baseline expert trial: {gates_e} gates, {sim_e:.1f} s sim, {frames_e} frames, {wall_e:.2f} s wall "
          f"({sim_e / wall_e:.0f}x real time)")
    walls = {}
    for m in cfg.models:
        wall, sim, frames, gates = one_trial((m, weights))
        walls[m] = wall
        print(f"{m}: full-length trial {wall:.2f} s wall ({wall / wall_e:.2f}x baseline), "
              f"{(wall - wall_e) / frames * 1e3:.2f} ms pipeline per frame")

    eff = 1.0
    if workers > 1 and not quick:
        t0 = time.perf_counter()
        par = list(map_unordered(one_trial, [(cfg.models[0], weights)] * workers, workers))
        wall_par = time.perf_counter() - t0
        eff = walls[cfg.models[0]] * workers / wall_par
        print(f"parallel: {workers} x {cfg.models[0]} trials in {wall_par:.2f} s (incl. process start) against "
              f"{walls[cfg.models[0]]:.2f} s for one: {eff:.2f}x throughput of one process "
              f"(per trial in the pool {sum(p[0] for p in par) / len(par):.2f} s)")
    else:
        eff = float(workers)
        print(f"parallel: not measured (--quick or one worker); assuming {eff:.0f}x")

    full = sum(walls[m] * per_model for m in cfg.models) / eff
    bound = full * cfg.flight.time_limit_s / sim_e
    print(f"projected default campaign, every trial the full 32 gates: {full / 60:.1f} min "
          f"({full / 60 / BUDGET_MIN:.2f} of the {BUDGET_MIN:.0f} min budget)")
    print(f"bound, every trial lasting the whole {cfg.flight.time_limit_s:.0f} s time limit: {bound / 60:.1f} min "
          f"({bound / 60 / BUDGET_MIN:.2f} of the budget)")


if __name__ == "__main__":
    main()
