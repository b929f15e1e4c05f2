"""Risk estimation: a Bayesian network (pyAgrum) over the hazards of docs/hazard_analysis.md, fed by the monitors
as soft (likelihood) evidence; per frame it gives P(hazard within the next second) and risk = P x severity.

Structure (from the hazard analysis; arcs run from causes to what they make the monitors see):

    image_shift -> m_ood, m_latent, collision, miss
    gate_view   -> m_no_gate, m_several_gates, m_multimodal, collision, miss
    collision   -> m_aleatoric, m_epistemic, m_mutual_info, critical
    miss        -> m_aleatoric, m_epistemic, m_mutual_info, critical
    unresponsive -> m_system

``critical`` ("crash or miss within the next second") is the logical OR of collision and miss; the hazard
"perception" is the posterior of ``image_shift``. Every table but
the unresponsive vehicle's is learned by ``learn_network`` from labelled frames of in-process flights on validation
tracks (experiments/dependability.py); the flights have no link faults, so the two tables of that hazard are set
from the hazard analysis (``UNRESPONSIVE_PRIOR``, ``SYSTEM_GIVEN_UNRESPONSIVE``).
"""
from __future__ import annotations

import csv
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from companion.dependability.monitors import MONITORS, VIEWS, Readout

if TYPE_CHECKING:
    import pyagrum

# name: (severity, what it is); severity in [0, 1], 1 = loss of the vehicle
HAZARDS = {
    "collision": (1.0, "collision with a gate frame within the next second"),
    "miss": (0.5, "the next gate missed (passed outside it) within the next second"),
    "unresponsive": (0.8, "the vehicle is not getting fresh decisions (frames late, link down)"),
    "perception": (0.6, "the camera frame is out of distribution: the pipeline's command is not grounded"),
}
HAZARD_NODE = {"collision": "collision", "miss": "miss", "unresponsive": "unresponsive", "perception": "image_shift"}
CRITICAL = "critical"                      # collision or miss within the next second
CONTEXT = ("image_shift", "gate_view")
LEARNED = CONTEXT + ("collision", "miss") + tuple(f"m_{m}" for m in MONITORS if m != "system")
UNRESPONSIVE_PRIOR = 0.01                  # per frame, before any evidence
SYSTEM_GIVEN_UNRESPONSIVE = (0.002, 0.95)  # P(system monitor violated | responsive, unresponsive): a sure system
#                                            monitor (link down) gives P(unresponsive) 0.83, which fails safe
_ARCS = ([("image_shift", x) for x in ("m_ood", "m_latent", "collision", "miss")]
         + [("gate_view", x) for x in ("m_no_gate", "m_several_gates", "m_multimodal", "collision", "miss")]
         + [(h, x) for h in ("collision", "miss") for x in ("m_aleatoric", "m_epistemic", "m_mutual_info", CRITICAL)]
         + [("unresponsive", "m_system")])


class RiskError(ValueError):
    """A risk network that cannot be used; the message names the file."""


def _gum():
    import pyagrum as gum                  # imported on first use: the companion without the framework needs none
    return gum


def structure() -> pyagrum.BayesNet:
    """The network of the module doc with uniform tables."""
    gum = _gum()
    bn = gum.BayesNet("gate_navigation_risk")
    for name in CONTEXT[:1] + ("collision", "miss", "unresponsive", CRITICAL) + tuple(f"m_{m}" for m in MONITORS):
        bn.add(gum.LabelizedVariable(name, name, ["no", "yes"]))
    bn.add(gum.LabelizedVariable("gate_view", "gates in view", list(VIEWS)))
    for a, b in _ARCS:
        bn.addArc(a, b)
    orphans = [f"m_{m}" for m in MONITORS if not bn.parents(f"m_{m}")]
    if orphans:          # a root's table is the same in every state: its evidence would cancel out of assess()
        raise RiskError(f"monitor nodes {orphans} have no parent in _ARCS: their verdicts would change nothing")
    return bn


def _set_fixed_tables(bn) -> None:
    bn.cpt("unresponsive").fillWith([1.0 - UNRESPONSIVE_PRIOR, UNRESPONSIVE_PRIOR])
    lo, hi = SYSTEM_GIVEN_UNRESPONSIVE
    bn.cpt("m_system")[{"unresponsive": "no"}] = [1.0 - lo, lo]
    bn.cpt("m_system")[{"unresponsive": "yes"}] = [1.0 - hi, hi]
    for c in ("no", "yes"):
        for m in ("no", "yes"):
            bn.cpt(CRITICAL)[{"collision": c, "miss": m}] = [0.0, 1.0] if "yes" in (c, m) else [1.0, 0.0]


def learn_network(rows: dict[str, np.ndarray], smoothing: float = 1.0) -> pyagrum.BayesNet:
    """Learn the tables from labelled frames: ``rows`` maps every name of ``LEARNED`` to an int array (0 no /
    1 yes; gate_view 0, 1, 2 for none, one, several), monitors as their verdicts. Laplace smoothing keeps every
    entry away from 0 and 1."""
    gum = _gum()
    missing = [k for k in LEARNED if k not in rows]
    if missing:
        raise ValueError(f"labelled frames lack {missing}")
    n = {len(np.asarray(rows[k])) for k in LEARNED}
    if len(n) != 1 or n == {0}:
        raise ValueError(f"labelled columns must be non-empty and equally long, got lengths {sorted(n)}")
    template = structure()
    labels = {k: list(template.variable(k).labels()) for k in LEARNED}
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "frames.csv")
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(LEARNED)
            cols = [np.asarray(rows[k], dtype=int) for k in LEARNED]
            for r in zip(*cols):
                w.writerow([labels[k][v] for k, v in zip(LEARNED, r)])
        # learn the sub-network of the learned variables (the fixed part is not in the data)
        sub = gum.BayesNet("learned")
        for k in LEARNED:
            sub.add(template.variable(k))
        for a, b in _ARCS:
            if a in LEARNED and b in LEARNED:
                sub.addArc(a, b)
        learner = gum.BNLearner(path, sub)
        learner.useSmoothingPrior(smoothing)
        learned = learner.learnParameters(sub.dag())
    bn = structure()
    for k in LEARNED:
        bn.cpt(k).fillWith(learned.cpt(k))
    _set_fixed_tables(bn)
    return bn


@dataclass(frozen=True)
class Risk:
    """One frame's assessment."""
    p: dict[str, float]          # P(hazard) per HAZARDS name, and P(critical)
    risk: dict[str, float]       # P(hazard) x severity per HAZARDS name

    @property
    def total(self) -> float:
        """The highest hazard risk: what the behaviours compare with their thresholds."""
        return max(self.risk.values())


class RiskModel:
    """Exact inference with the monitors' p as likelihood evidence [1 - p, p] on their nodes.

    Every monitor node is a leaf whose parents are hidden nodes, so the network compiles (once, from its pyAgrum
    tables) into the prior joint of the hidden nodes (96 states) and one table per monitor: a frame's posterior
    is that joint times each monitor's likelihood message, normalised. The same posteriors as pyAgrum's junction
    tree (tests/companion/test_dependability.py compares both and a full enumeration), 0.11 ms per frame here
    against 1.70 ms for pyAgrum's Shafer-Shenoy inference (README)."""

    def __init__(self, bn, card: dict | None = None):
        self.bn = bn
        self.card = dict(card or {})
        self._monitor_nodes = tuple(f"m_{m}" for m in MONITORS)
        hidden = tuple(sorted(n for n in bn.names() if n not in self._monitor_nodes))
        letter = {n: chr(ord("a") + i) for i, n in enumerate(sorted(bn.names()))}
        out = "".join(letter[n] for n in hidden)
        ops: list = []
        for n in hidden:                   # a table's array axes are its variables in reverse order (pyAgrum)
            cpt = bn.cpt(n)
            ops += [cpt.toarray(), "".join(letter[v] for v in reversed(cpt.names))]
        prior = np.einsum(",".join(ops[1::2]) + "->" + out, *ops[0::2])
        shape = prior.shape
        self._prior = prior.reshape(-1)
        messages = []                      # per monitor: its table over the whole hidden joint, [states, 2]
        for n in self._monitor_nodes:
            cpt = bn.cpt(n)
            names = tuple(reversed(cpt.names))          # array axes
            if names[-1] != n:
                raise RiskError(f"monitor node {n} must be a leaf of hidden parents")
            parents = list(names[:-1])
            a = np.transpose(cpt.toarray(), [parents.index(h) for h in hidden if h in parents] + [len(parents)])
            a = a.reshape([shape[i] if h in parents else 1 for i, h in enumerate(hidden)] + [2])
            messages.append(np.broadcast_to(a, shape + (2,)).reshape(-1, 2))
        self._messages = np.stack(messages)             # [monitors, states, 2]
        targets = (*HAZARDS, CRITICAL)
        yes = np.zeros(shape + (len(targets),))
        for j, h in enumerate(targets):
            idx = [slice(None)] * len(hidden) + [j]
            idx[hidden.index(HAZARD_NODE.get(h, h))] = 1
            yes[tuple(idx)] = 1.0
        self._yes = yes.reshape(-1, len(targets))       # [states, targets]: 1 where the target is "yes"
        self._targets = targets

    def assess(self, readout: Readout) -> Risk:
        p = np.array([readout.p[m] for m in MONITORS], dtype=float)
        p = np.where(np.isfinite(p), np.clip(p, 1e-6, 1.0 - 1e-6), 0.5)
        likelihood = self._messages[:, :, 0] * (1.0 - p)[:, None] + self._messages[:, :, 1] * p[:, None]
        joint = self._prior * np.prod(likelihood, axis=0)
        post = (joint @ self._yes) / joint.sum()
        out = dict(zip(self._targets, post.tolist()))
        return Risk(out, {h: out[h] * HAZARDS[h][0] for h in HAZARDS})

    def save(self, path: str | Path) -> None:
        """The network as BIFXML and its card (JSON beside it, with the file's sha256)."""
        from hashlib import sha256
        path = Path(path)
        tmp = path.with_name(".tmp." + path.name)
        _gum().saveBN(self.bn, str(tmp))
        os.replace(tmp, path)
        card = dict(self.card, file=path.name, sha256=sha256(path.read_bytes()).hexdigest())
        card_path = path.with_suffix(".json")
        card_path.with_name(card_path.name + ".tmp").write_text(json.dumps(card, indent=1, sort_keys=True) + "\n")
        os.replace(card_path.with_name(card_path.name + ".tmp"), card_path)

    @classmethod
    def load(cls, path: str | Path) -> "RiskModel":
        from hashlib import sha256
        path = Path(path)
        card_path = path.with_suffix(".json")
        try:
            card = json.loads(card_path.read_text(encoding="utf-8"))
            digest = sha256(path.read_bytes()).hexdigest()
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise RiskError(f"{path}: cannot read the risk network or its card {card_path.name}: {e}") from None
        if not isinstance(card, dict) or card.get("sha256") != digest:
            raise RiskError(f"{path}: sha256 {digest} does not match its card {card_path.name}")
        try:
            bn = _gum().loadBN(str(path))
        except Exception as e:                      # pyAgrum raises its own exception types for a bad file
            raise RiskError(f"{path}: not a readable Bayesian network: {e}") from None
        names = set(bn.names())
        need = set(structure().names())
        if names != need:
            raise RiskError(f"{path}: network nodes {sorted(names)} are not the hazard analysis's {sorted(need)}")
        return cls(bn, card)
