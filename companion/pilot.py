"""The mission pilot: each frame's decision and the mission's phases, as one small state machine without I/O.

The daemon drives it with camera frames from Zenoh and telemetry from MAVSDK (SITL and a real vehicle); the
in-process flight loop (experiments/inprocess.py) drives it with rendered frames and the autopilot's state. Both
then fly by the same rules, so a campaign measures what the vehicle would do. Time is the frame's sim stamp, never
wall time, so two lockstep runs of one mission switch phases at the same frames.

Phases:

- TAKEOFF: armed and climbing. Every frame is decided (the model's sampling streams stay in step with a
  flight that sends), nothing is sent, until ``offboard_after_s`` after the first frame and the take-off
  altitude is reached (within ``ALTITUDE_TOLERANCE_M``); then the first setpoint goes out and offboard starts.
- OFFBOARD: every frame's gated setpoint is sent.
- UNCERTAIN: offboard while the decision's verdict is "hold" (the gating's hover; with the framework also its
  hover or search turn in place); lasting ``uncertain_for_s`` ends the mission
  with ``uncertain_action`` (never when that is "hold"). With the dependability framework
  (companion/dependability/) the behaviour tree may replace the decision: UNCERTAIN while it hovers or searches,
  and its failsafe ends the mission (reason "safe_stop"); the gating's uncertain rule still applies.
- HELD: offboard was stopped (the camera was lost and its failsafe is Hold, or the vehicle left offboard during
  a link loss); the next frame with the link up and the vehicle armed restarts offboard without waiting for the
  take-off (nothing is sent while either is unknown); a vehicle disarmed (it landed, or its autopilot restarted)
  or landing or returning is not ours any more: the mission ends (reason "disarmed" or "left_offboard").
- ENDED: the mission is over; ``Step.end`` said why and what to do (hold, land, return, or "none" when the
  vehicle left OFFBOARD by itself while the link stayed up: a PX4 failsafe or an operator has it, and the
  companion does not take it back).
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from enum import Enum
from typing import TYPE_CHECKING, Callable

import numpy as np

from companion.gating import HOVER, VERDICTS, Decision, Limits, Thresholds, gate_prediction
from companion.missionfile import finite_number

if TYPE_CHECKING:
    from models.navigation import NavigationModel

OFFBOARD_AFTER_S = 6.0        # sim time from the first frame (take-off command) to the offboard switch
ALTITUDE_TOLERANCE_M = 0.3    # take-off is done within this of the take-off altitude
LANDING_MODES = ("LAND", "RETURN_TO_LAUNCH")   # MAVSDK flight modes of a vehicle landing or returning (a failsafe
#                                                or a mission end): never taken back into offboard
TAKEOFF_TIMEOUT_S = 20.0      # sim time to reach the take-off altitude
END_ACTIONS = ("hold", "land", "return")     # what ends a mission: stop offboard and hold, land, RTL


class Phase(Enum):
    TAKEOFF = "takeoff"
    OFFBOARD = "offboard"
    UNCERTAIN = "uncertain"
    HELD = "held"
    ENDED = "ended"


class Command(Enum):
    """What the vehicle is told for a frame (or for a missing one)."""
    NONE = "none"                       # nothing
    START_OFFBOARD = "start_offboard"   # send the setpoint, then switch to offboard
    SETPOINT = "setpoint"               # send the setpoint
    STOP_OFFBOARD = "stop_offboard"     # leave offboard (Hold)


class PilotError(RuntimeError):
    """The flight cannot go on (the take-off never reached its altitude)."""


@dataclass(frozen=True)
class PilotRules:
    """Everything the pilot decides by; the daemon fills it from the mission file, a campaign from its config."""
    thresholds: Thresholds = field(default_factory=Thresholds)
    limits: Limits = field(default_factory=Limits)
    setpoint: str = "mean"                  # fly on the mixture "mean" or its "mode"
    takeoff_altitude_m: float = 2.0
    offboard_after_s: float = OFFBOARD_AFTER_S
    uncertain_action: str = "land"          # "hold": an uncertain pilot never ends the mission
    uncertain_for_s: float = 3.0
    camera_stale_s: float = 0.5             # no valid frame this long: hover
    camera_lost_s: float = 2.0              # no valid frame this long: camera_lost_action
    camera_lost_action: str = "hold"
    mission_end_action: str = "land"        # after max_duration_s, max_gates or the referee's summary
    max_duration_s: float = 120.0           # sim time from the first frame
    max_gates: int = 32

    def __post_init__(self) -> None:
        for k in ("uncertain_action", "camera_lost_action", "mission_end_action"):
            if getattr(self, k) not in END_ACTIONS:
                raise ValueError(f"{k} must be one of {END_ACTIONS}, got {getattr(self, k)!r}")
        for k in ("takeoff_altitude_m", "offboard_after_s", "uncertain_for_s", "camera_stale_s", "camera_lost_s",
                  "max_duration_s"):
            v = getattr(self, k)
            if not (finite_number(v) and v > 0):
                raise ValueError(f"{k} must be a finite number > 0, got {v!r}")


@dataclass(frozen=True)
class End:
    reason: str       # "uncertain" | "safe_stop" | "max_duration" | "max_gates" | "referee" | "camera_lost" |
    #                   "left_offboard" | "disarmed"
    action: str       # one of END_ACTIONS, or "none": the vehicle is not ours to command any more
    text: str


@dataclass(frozen=True)
class Step:
    """One frame's (or one missing frame's) outcome."""
    phase: Phase
    decision: Decision
    command: Command
    setpoint: list[float] | None = None     # what is sent (float32-exact) and acknowledged; None: nothing sent
    prediction: object | None = None
    events: tuple[tuple[str, str], ...] = ()   # (text, level) for the log: INFO, WARN, ERROR
    end: End | None = None
    dependability: object | None = None        # the framework's Tick when it ran on this frame


Decide = Callable[[np.ndarray, "float | None"], tuple[Decision, object]]


def model_decider(model: NavigationModel, rules: PilotRules) -> Decide:
    """The Bayesian pipeline's decision: predict, then gate; a model that fails on a frame holds."""
    def decide(image: np.ndarray, altitude_m: float | None) -> tuple[Decision, object]:
        try:
            prediction = model.predict(image)
        except (ValueError, FloatingPointError, RuntimeError) as e:
            return Decision(HOVER.copy(), "hold", (f"model failed on this frame: {e}",)), None
        return gate_prediction(prediction, rules.thresholds, rules.limits, rules.setpoint, altitude_m), prediction
    return decide


_FLOAT32X4 = struct.Struct("<4f")


def quantise(setpoint) -> list[float]:
    """Four finite float32-exact values: what MAVLink carries, so the bridge's arrival check matches exactly.
    struct's float32 is the C cast numpy's astype makes (the same bits) at a fraction of four tiny numpy calls'
    cost, on the frame's path before the setpoint; beyond float32's range it refuses (1e39 is inf in float32)."""
    try:
        sp = _FLOAT32X4.unpack(_FLOAT32X4.pack(*np.asarray(setpoint, dtype=np.float64).reshape(-1).tolist()))
    except (struct.error, OverflowError):           # not four values, or one beyond float32
        return HOVER.tolist()
    return list(sp) if all(map(math.isfinite, sp)) else HOVER.tolist()


def as_received(setpoint: list[float]) -> list[float]:
    """A quantised setpoint as PX4 receives it from ``VehicleLink.send_setpoint``: MAVSDK takes the yaw rate in
    deg/s as a float32 and converts it back in float32 (deg * float32(pi / 180), as measured against MAVSDK 4.1:
    tests/integration/test_campaign_sitl.py), which changes its last bits. The in-process loop flies these
    numbers, so both modes give the vehicle exactly the same setpoints."""
    deg = np.float32(math.degrees(setpoint[3]))
    return [*setpoint[:3], float(deg * np.float32(math.pi / 180.0))]


class MissionPilot:
    """The state machine of the module doc. ``resumed``: the vehicle was already flying when we started."""

    def __init__(self, rules: PilotRules, decide: Decide, resumed: bool = False, dependability=None):
        self.rules = rules
        self.decide = decide
        self.dependability = dependability         # companion.dependability.Dependability, or None
        self.phase = Phase.HELD if resumed else Phase.TAKEOFF
        self._why_offboard = "resumed in the air" if resumed else "take-off done"
        self.t_first: float | None = None
        self._t_last: float | None = None          # the last frame's time, on the pilot's own clock
        self._t_shift = 0.0                        # added to frame stamps once a stream restarted behind them
        self._uncertain_since: float | None = None
        self._hover_sent = False
        self._link_was_up = True
        self._seen_offboard = False                # telemetry has shown OFFBOARD since we last started it
        self.gates_passed = 0
        self.verdicts = dict.fromkeys(VERDICTS, 0)

    @property
    def offboard(self) -> bool:
        return self.phase in (Phase.OFFBOARD, Phase.UNCERTAIN)

    # -- a frame ------------------------------------------------------------------------------------
    def frame(self, image: np.ndarray, t: float, altitude_m: float | None, connected: bool = True,
              flight_mode: str | None = None, armed: bool | None = None) -> Step:
        """Decide on one frame stamped ``t`` (sim s); altitude above home from telemetry (None: unknown);
        ``connected`` / ``flight_mode``: the link to the vehicle, to notice that it left offboard meanwhile;
        ``armed`` (None: unknown): a held vehicle gets offboard back only when it is known to be armed."""
        if self._t_last is not None and t + self._t_shift < self._t_last:
            self._t_shift = self._t_last - t       # a restarted stream counts from 0 again: time goes on from here
        t = self._t_last = t + self._t_shift       # so every timer (uncertain, duration, framework) keeps running
        if self.t_first is None:
            self.t_first = t
        events = self._check_link(connected, flight_mode)
        alt = altitude_m if altitude_m is not None and math.isfinite(altitude_m) else None
        decision, prediction = self.decide(image, alt)
        self._hover_sent = False
        if self.phase is Phase.ENDED:
            return Step(Phase.ENDED, decision, Command.NONE, None, prediction, tuple(events))
        left = self._left_offboard(connected, flight_mode) or self._not_ours(armed, flight_mode)
        if left is not None:
            self.phase = Phase.ENDED
            return Step(Phase.ENDED, decision, Command.NONE, None, prediction, (*events, (left.text, "ERROR")),
                        left)
        if self.phase is Phase.HELD and not (connected and armed):
            # the link down, or the arming state not known yet (a resumed daemon, a link just back): nothing sent
            held = Decision(HOVER.copy(), "hold", ("held: waiting for the link and the vehicle's arming state",))
            return Step(self.phase, held, Command.NONE, None, prediction, tuple(events))
        if self.phase in (Phase.TAKEOFF, Phase.HELD):
            if not self._takeoff_done(t, alt):
                decision = Decision(HOVER.copy(), "hold", ("take-off phase: no setpoint sent",))
                return Step(self.phase, decision, Command.NONE, None, prediction, tuple(events))
            command = Command.START_OFFBOARD
            events.append((f"{self._why_offboard}: offboard", "INFO"))
            self.phase = Phase.OFFBOARD
            self._seen_offboard = False
        else:
            command = Command.SETPOINT
        end = self._uncertain(decision, t, events)       # the gating's own rule, framework or not
        tick = None
        if self.dependability is not None:
            try:
                tick = self.dependability.tick(t, decision, prediction, connected, alt, image)
            except (ValueError, ArithmeticError, KeyError, IndexError, TypeError) as e:   # never into the flight
                decision = Decision(HOVER.copy(), "hold", (f"dependability framework failed: {e}",))
                events.append((decision.text, "ERROR"))
            else:
                decision = tick.decision
                if tick.behaviour != "fly":         # its own setpoints (a search's turn) keep the mission's limits too
                    lim = self.rules.limits
                    decision = Decision(np.clip(decision.setpoint, lim.low, lim.high), decision.verdict,
                                        decision.reasons)
                if tick.started:
                    events.append((f"dependability: {tick.behaviour} ({decision.text})", "WARN"))
                end = self._safe_stop(tick, events) or end
        self.verdicts[decision.verdict] = self.verdicts.get(decision.verdict, 0) + 1     # frames flown
        end = end or self._limits(t)
        if end is not None:
            self.phase = Phase.ENDED
        return Step(self.phase, decision, command, quantise(decision.setpoint), prediction, tuple(events), end,
                    tick)

    def _takeoff_done(self, t: float, altitude_m: float | None) -> bool:
        """altitude_m: finite, or None when unknown."""
        if self.phase is Phase.HELD:
            return True
        r = self.rules
        if t < self.t_first + r.offboard_after_s:
            return False
        if altitude_m is not None and altitude_m >= r.takeoff_altitude_m - ALTITUDE_TOLERANCE_M:
            return True
        if t >= self.t_first + TAKEOFF_TIMEOUT_S:
            raise PilotError(f"take-off did not reach {r.takeoff_altitude_m:.1f} m within {TAKEOFF_TIMEOUT_S:.0f} s "
                             f"of sim time (at {altitude_m if altitude_m is not None else float('nan'):.2f} m)")
        return False

    def _uncertain(self, decision: Decision, t: float, events: list) -> End | None:
        if decision.verdict != "hold":
            self._uncertain_since = None
            self.phase = Phase.OFFBOARD
            return None
        self.phase = Phase.UNCERTAIN
        if self._uncertain_since is None:
            self._uncertain_since = t
        held = t - self._uncertain_since
        r = self.rules
        if r.uncertain_action == "hold" or held < r.uncertain_for_s:
            return None
        text = f"uncertain for {held:.1f} s ({decision.text}) -> {r.uncertain_action}"
        events.append((text, "ERROR"))
        return End("uncertain", r.uncertain_action, text)

    def _safe_stop(self, tick, events: list) -> End | None:
        """The framework's verdict: UNCERTAIN while it intervenes with a stop; its failsafe ends the mission."""
        if tick.decision.verdict == "hold":
            self.phase = Phase.UNCERTAIN
        if tick.end is None:
            return None
        text = f"dependability {tick.decision.text} -> {tick.end}"
        events.append((text, "ERROR"))
        return End("safe_stop", tick.end, text)

    def _limits(self, t: float) -> End | None:
        r = self.rules
        if t - self.t_first >= r.max_duration_s:
            return End("max_duration", r.mission_end_action, f"max_duration_s {r.max_duration_s:g} reached")
        if self.gates_passed >= r.max_gates:
            return End("max_gates", r.mission_end_action, f"max_gates {r.max_gates} reached")
        return None

    def _check_link(self, connected: bool, flight_mode: str | None) -> list[tuple[str, str]]:
        """After a link loss the vehicle may have left offboard (its failsafe): held, to be taken back once it is
        back (``_not_ours`` says when not)."""
        if not connected:
            self._link_was_up = False
            return []
        if self._link_was_up:
            return []
        self._link_was_up = True
        if self.offboard and flight_mode is not None and flight_mode != "OFFBOARD":
            self.phase, self._why_offboard = Phase.HELD, "link back"
            return [(f"link back with the vehicle in {flight_mode}", "WARN")]
        return []

    def _not_ours(self, armed: bool | None, flight_mode: str | None) -> End | None:
        """A held vehicle that is not ours to take back into offboard: disarmed (it landed, or its autopilot
        restarted while the link was down) or landing or returning (a failsafe, an operator), as a restarted daemon
        leaves one; the mission ends."""
        if self.phase is not Phase.HELD:
            return None
        if armed is False:
            return End("disarmed", "none", "the vehicle is disarmed (it landed, or its autopilot restarted): not "
                                           "restarting offboard; the mission ends")
        if flight_mode in LANDING_MODES:
            return End("left_offboard", "none", f"the vehicle is in {flight_mode} (a failsafe or an operator): not "
                                                "taking it back; the mission ends")
        return None

    def _left_offboard(self, connected: bool, flight_mode: str | None) -> End | None:
        """The vehicle left OFFBOARD by itself while the link stayed up (a PX4 failsafe, an operator taking
        over): not ours to take back, so the mission ends and the vehicle stays in what PX4 chose."""
        if not self.offboard or flight_mode is None or not connected:
            return None
        if flight_mode == "OFFBOARD":
            self._seen_offboard = True
            return None
        if not self._seen_offboard:               # not yet in offboard since we started it
            return None
        return End("left_offboard", "none", f"vehicle left offboard by itself (now {flight_mode}): mission ends, "
                                            "the vehicle stays in its mode")

    def pipeline_stalled(self) -> None:
        """The daemon's pipeline deadline stopped offboard (Hold) while no decision came: the next frame restarts
        offboard without waiting for the take-off."""
        if self.offboard:
            self.phase, self._why_offboard = Phase.HELD, "pipeline back"

    # -- no frame ----------------------------------------------------------------------------------
    def no_frame(self, age_s: float) -> Step | None:
        """The camera has given no valid frame for ``age_s`` (wall s in real time, sim s in lockstep): hover, then
        its failsafe. None: nothing."""
        if not self.offboard:
            return None
        r = self.rules
        if age_s >= r.camera_lost_s:
            text = f"camera lost: no valid frame for {age_s:.1f} s -> {r.camera_lost_action}"
            hover = Decision(HOVER.copy(), "hold", (text,))
            if r.camera_lost_action == "hold":
                self.phase, self._why_offboard = Phase.HELD, "camera back"
                return Step(self.phase, hover, Command.STOP_OFFBOARD, events=((text, "ERROR"),))
            self.phase = Phase.ENDED
            return Step(self.phase, hover, Command.NONE, events=((text, "ERROR"),),
                        end=End("camera_lost", r.camera_lost_action, text))
        if age_s >= r.camera_stale_s and not self._hover_sent:
            self._hover_sent = True
            text = f"camera stale: no valid frame for {age_s:.2f} s -> hover"
            return Step(self.phase, Decision(HOVER.copy(), "hold", (text,)), Command.SETPOINT, quantise(HOVER),
                        events=((text, "WARN"),))
        return None

    # -- the referee (SITL and in-process only) -------------------------------------------------------
    def referee_event(self, kind: str) -> End | None:
        """Count passed gates; the referee's summary ends the mission once the vehicle was commanded."""
        if kind == "gate_passed":
            self.gates_passed += 1
        if kind == "summary" and self.phase is not Phase.ENDED:
            self.phase = Phase.ENDED
            return End("referee", self.rules.mission_end_action, "referee summary")
        return None
