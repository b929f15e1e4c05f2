"""Closed-loop selection of policy members: a validation loss does not tell which imitation policies fly.

Members of one training run reach the same validation NLL, yet flown in closed loop some pass every gate and
some touch the first one (the usual covariate shift of imitation learning). Each member of a larger trained
pool flies short in-process trials on validation tracks (seeds disjoint from the campaign's 0-5) behind the
shipped perception, and the best are kept: the ensemble of M0-M2 and the single policy of M4.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from companion.gating import Limits, Thresholds
from experiments.inprocess import FlightConfig, flight_rules, fly_trial, model_pilot, perturbation
from models import networks as nw
from models.navigation import build_model
from sim_bridge.world import make_track


@dataclass(frozen=True)
class SelectionConfig:
    tracks: tuple[tuple[str, int], ...] = (("circle", 100), ("level1", 100), ("level1", 101), ("level2", 100))
    trials: int = 1
    time_limit_s: float = 30.0          # sim seconds from arming: 6 s take-off, then about 9 gates of flight


def member_scores(cmvae: nw.CMVAE, members: list[nw.ProbabilisticPolicy],
                  cfg: SelectionConfig = SelectionConfig(), seed: int = 0) -> list[float]:
    """Mean gates passed by each member flying alone (as M4 does: one latent sample, its mean command)."""

    flight = FlightConfig(time_limit_s=cfg.time_limit_s)
    scores = []
    for member in members:
        gates = []
        for preset, track_seed in cfg.tracks:
            for trial in range(cfg.trials):
                pert = perturbation(track_seed, 0, trial, 0.3, 5.0, 4.0)
                model = build_model("M4", cmvae, None, member, None, seed=seed + pert.seed)
                track = make_track(preset, track_seed)
                pilot = model_pilot(model, flight_rules(track, flight, Thresholds(action="log"), Limits()))
                gates.append(fly_trial(track, pilot, flight, pert).gates_passed)
        scores.append(float(np.mean(gates)))
    return scores


def scorer(cfg: SelectionConfig = SelectionConfig()):
    """member_scores as models.train.train_control's closed-loop scorer, carrying its config for the cards."""
    def score(cmvae: nw.CMVAE, members: list, seed: int) -> list[float]:
        return member_scores(cmvae, members, cfg, seed)
    score.config = asdict(cfg)
    return score
