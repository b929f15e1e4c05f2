"""Closed-loop member selection: members are ranked by the gates they pass when flown, not by their loss."""
from __future__ import annotations

import torch

from experiments.selection import SelectionConfig, member_scores
from models import networks as nw
from models.train import best


def constant_policy(command: list[float]) -> nw.ProbabilisticPolicy:
    """A member that ignores the latent and always asks for one body command (small variance)."""
    p = nw.ProbabilisticPolicy()
    last = p.net[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias[:nw.COMMAND_DIM] = nw.normalise_commands(torch.tensor(command))
        last.bias[nw.COMMAND_DIM:] = -5.0
    return p


def test_a_member_that_flies_through_gate_0_beats_one_that_hovers():
    torch.manual_seed(0)
    cmvae = nw.CMVAE(decoder=None)
    forward, hover = constant_policy([2.0, 0.0, 0.0, 0.0]), constant_policy([0.0, 0.0, 0.0, 0.0])
    cfg = SelectionConfig(tracks=(("circle", 100),), time_limit_s=12.0)
    scores = member_scores(cmvae, [hover, forward], cfg)
    assert scores[0] == 0.0 and scores[1] >= 1.0, scores
    assert best(scores, 1) == [1]


def test_best_is_deterministic_on_ties():
    assert best([1.0, 3.0, 3.0, 0.0], 3) == [1, 2, 0]
