"""Behaviour arbitration: a py_trees tree ticked once per frame picks what the vehicle does with the pipeline's
setpoint, the monitors and the risk.

    Selector (reactive: every tick tries the children in order, the first that is not FAILURE is active)
      failsafe   a stop (blind, hover or search, not ended by a second of flight) lasted failsafe_after_s, or
                 the vehicle is unresponsive -> the mission's
                 failsafe action (land / return / hold): the framework ends the flight in a safe state
      blind      the camera failed on this frame (black; the previous frame again, or a large part of it, while
                 the vehicle moves)
                 -> hover until it is back: what the pipeline makes of a failed frame is no view of the track
      search     no gate in view for search_after_s -> yaw in place toward the side the gate was last seen,
                 hold altitude
      hover      risk at or above hover_risk -> hover and re-acquire (the pipeline keeps deciding)
      cautious   risk at or above cautious_risk -> the pipeline's setpoint slowed by cautious_factor
      fly        the pipeline's setpoint

Each behaviour reads the blackboard keys it declares (``frame``: the frame's inputs; writes ``out``), returns
FAILURE when its situation does not hold and RUNNING while it is the one flying; search latches its side in
``initialise``, when py_trees makes it the active one.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from companion.gating import HOVER

if TYPE_CHECKING:
    import py_trees

BEHAVIOURS = ("failsafe", "blind", "search", "hover", "cautious", "fly")
_namespaces = itertools.count()


@dataclass(frozen=True)
class TreeParams:
    cautious_risk: float
    cautious_factor: float
    hover_risk: float
    search_p: float
    search_after_s: float
    search_yaw_rate: float
    failsafe_after_s: float
    unresponsive_p: float


@dataclass(frozen=True)
class FrameInputs:
    t: float                       # sim s
    setpoint: np.ndarray           # the pipeline's gated setpoint
    risk: float                    # the highest hazard risk
    p_unresponsive: float
    p_no_gate: float
    gate_side: float               # +1 right, -1 left: where the gate was last seen
    stopped_since: float | None    # since when the vehicle stops (hover, search, blind); None: flying
    camera: str | None = None      # how the camera failed on this frame ("black", "frozen", "stuck"), None: not
    camera_since: float | None = None   # since when it has failed


@dataclass(frozen=True)
class Output:
    setpoint: np.ndarray
    verdict: str                   # the gating's words: "pass" | "slow" | "hold"
    text: str
    end: bool = False              # the failsafe: end the mission with the failsafe action


def _py_trees():
    import py_trees                # imported on first use: a companion without the framework needs none
    return py_trees


def build_tree(params: TreeParams) -> tuple[py_trees.behaviour.Behaviour, py_trees.blackboard.Client]:
    """(root, blackboard client) of the tree in the module doc; one blackboard namespace per tree."""
    py_trees = _py_trees()
    Access, Status = py_trees.common.Access, py_trees.common.Status
    ns = f"/dependability_{next(_namespaces)}"

    class Situation(py_trees.behaviour.Behaviour):
        """A behaviour that flies while ``applies`` holds; ``command`` gives its output."""

        def __init__(self, name: str):
            super().__init__(name)
            self.bb = self.attach_blackboard_client(name=name, namespace=ns)
            self.bb.register_key("frame", access=Access.READ)
            self.bb.register_key("out", access=Access.WRITE)

        def update(self):
            f = self.bb.frame
            if not self.applies(f, params):
                return Status.FAILURE
            self.bb.out = self.command(f, params)
            return Status.RUNNING

    class Failsafe(Situation):
        def applies(self, f, p):
            return (f.p_unresponsive >= p.unresponsive_p
                    or (f.stopped_since is not None and f.t - f.stopped_since >= p.failsafe_after_s))

        def command(self, f, p):
            why = (f"vehicle unresponsive (P {f.p_unresponsive:.2f})" if f.p_unresponsive >= p.unresponsive_p
                   else f"stopped (hover, search or blind) for {f.t - f.stopped_since:.1f} s")
            return Output(HOVER.copy(), "hold", f"failsafe: {why}", end=True)

    class Blind(Situation):
        def applies(self, f, p):
            return f.camera is not None

        def command(self, f, p):
            return Output(HOVER.copy(), "hold", f"blind: camera {f.camera} for {f.t - f.camera_since:.2f} s, hovering")

    class Search(Situation):
        lost_since: float | None = None        # since when no gate is in view
        side = 1.0

        def initialise(self) -> None:
            """The side is chosen when the search starts and kept until it ends (no flip-flop mid-turn)."""
            self.side = self.bb.frame.gate_side

        def applies(self, f, p):
            if f.p_no_gate < p.search_p:
                self.lost_since = None
                return False
            self.lost_since = f.t if self.lost_since is None else self.lost_since
            return f.t - self.lost_since >= p.search_after_s

        def command(self, f, p):
            return Output(np.array([0.0, 0.0, 0.0, self.side * p.search_yaw_rate]), "hold",
                          f"search: no gate in view (P {f.p_no_gate:.2f}), yawing "
                          f"{'right' if self.side > 0 else 'left'}")

    class Hover(Situation):
        def applies(self, f, p):
            return f.risk >= p.hover_risk

        def command(self, f, p):
            return Output(HOVER.copy(), "hold", f"hover and re-acquire: risk {f.risk:.2f} >= {p.hover_risk:.2f}")

    class Cautious(Situation):
        def applies(self, f, p):
            return f.risk >= p.cautious_risk

        def command(self, f, p):
            return Output(np.asarray(f.setpoint, dtype=float) * p.cautious_factor, "slow",
                          f"cautious: risk {f.risk:.2f} >= {p.cautious_risk:.2f}")

    class Fly(Situation):
        def applies(self, f, p):
            return True

        def command(self, f, p):
            return Output(np.asarray(f.setpoint, dtype=float), "pass", "fly")

    root = py_trees.composites.Selector("arbitrate", memory=False, children=[
        Failsafe("failsafe"), Blind("blind"), Search("search"), Hover("hover"), Cautious("cautious"), Fly("fly")])
    client = py_trees.blackboard.Client(name="dependability", namespace=ns)
    client.register_key("frame", access=Access.WRITE)
    client.register_key("out", access=Access.READ)
    return root, client


class Arbiter:
    """The tree with its blackboard: ``tick(inputs) -> (behaviour name, Output)``."""

    def __init__(self, params: TreeParams):
        self.params = params
        self.root, self._bb = build_tree(params)

    def tick(self, inputs: FrameInputs) -> tuple[str, Output]:
        self._bb.frame = inputs
        self.root.tick_once()
        return self.root.current_child.name, self._bb.out
