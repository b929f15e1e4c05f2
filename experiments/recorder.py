"""A Zenoh peer that follows one SITL flight: what the bridge and the companion report, and the trajectory.

`sim-bridge fly` and the campaign's SITL trials decide from it, never from the processes' console output:

- the bridge's status (``wire.bridge_status_key``): "ready" once its links are open, then the vehicle's events
  ("armed", "mode OFFBOARD", ...) stamped in sim time;
- the referee's events (``wire.referee_key``), the last of a trial being its "summary";
- the companion's status (``wire.companion_status_key``): its phases and its "mission_end" (reason, action);
- with ``trajectory=True``, every pose and lockstep ack, matched by frame slot (seq).

Zenoh peers do not forward for each other, so the recorder listens on its own endpoint and the others connect
to it: the bridge (``sim-bridge run --zenoh-connect`` or its mission's [zenoh] connect), whose session then
knows the recorder's subscriptions before it says "ready", and the companion (its [camera_feed] connect).
Start the recorder first.
"""
from __future__ import annotations

import math
import threading
import time
from typing import Callable

import numpy as np

from companion import wire
from sim_bridge.expert import yaw_of


class FlightRecorder:
    """Subscribes on ``vehicle``'s topics at ``listen`` (an endpoint such as 'tcp/127.0.0.1:7450')."""

    def __init__(self, vehicle: str, listen: str, trajectory: bool = False):
        self.vehicle, self.listen = vehicle, listen
        self._lock = threading.Lock()
        self._ready = False
        self._vehicle: list[tuple[float, str]] = []
        self._referee: list[dict] = []
        self._companion: list[dict] = []
        self._poses: dict[int, dict] = {}
        self._setpoints: dict[int, list[float]] = {}
        self.session = wire.open_session((), (listen,))
        self.rejects = wire.Rejects("recorder: message", lambda line: print(line, flush=True))
        topics = [(wire.bridge_status_key(vehicle), wire.decode_status, self._on_bridge),
                  (wire.referee_key(vehicle), wire.decode_referee, self._on_referee),
                  (wire.companion_status_key(vehicle), wire.decode_status, self._on_companion)]
        if trajectory:
            topics += [(wire.pose_key(vehicle), wire.decode_pose, self._on_pose),
                       (wire.ack_key(vehicle), _ack_dict, self._on_ack)]
        self._subs = [self.session.declare_subscriber(key, _decoded(decode, fn, self.rejects))
                      for key, decode, fn in topics]

    # -- what arrives (Zenoh's threads) ---------------------------------------------------------------
    def _on_bridge(self, d: dict) -> None:
        with self._lock:
            if d.get("kind") == "ready":
                self._ready = True
            elif d.get("kind") == "vehicle":
                self._vehicle.append((int(d["stamp_ns"]) / 1e9, str(d.get("text", ""))))

    def _on_referee(self, d: dict) -> None:
        with self._lock:
            self._referee.append(d)

    def _on_companion(self, d: dict) -> None:
        with self._lock:
            self._companion.append(d)

    def _on_pose(self, d: dict) -> None:
        stamp = int(d["stamp_ns"])
        yaw = yaw_of(d["quat_wxyz"])
        with self._lock:
            self._poses[stamp] = {"pos_ned": [float(x) for x in d["pos_ned"]], "yaw": yaw, "seq": d["seq"]}

    def _on_ack(self, d: dict) -> None:
        if d.get("setpoint") is not None:
            setpoint = [float(x) for x in d["setpoint"]]
            with self._lock:
                self._setpoints[int(d["seq"])] = setpoint

    # -- what the flight said ---------------------------------------------------------------------------
    @property
    def ready(self) -> bool:
        """The bridge said "ready": its MAVLink and Zenoh links are open."""
        with self._lock:
            return self._ready

    def vehicle_events(self) -> list[tuple[float, str]]:
        """The autopilot's events as (sim s, text), e.g. (0.004, "armed"), (6.068, "mode OFFBOARD")."""
        with self._lock:
            return list(self._vehicle)

    def referee_events(self) -> list[dict]:
        with self._lock:
            return list(self._referee)

    def summary(self) -> dict | None:
        """The referee's summary of the trial (None until it ended)."""
        return next((e for e in reversed(self.referee_events()) if e.get("kind") == "summary"), None)

    def companion_status(self) -> list[dict]:
        with self._lock:
            return list(self._companion)

    def mission_end(self) -> dict | None:
        """The companion's "mission_end" status ({"reason", "action", ...}; None until it ended its mission)."""
        return next((s for s in self.companion_status() if s.get("kind") == "mission_end"), None)

    def wait(self, condition: Callable[[], bool], timeout_s: float, alive: Callable[[], bool] = lambda: True,
             period_s: float = 0.05) -> bool:
        """Whether ``condition()`` came true within ``timeout_s``, giving up early once ``alive()`` is false."""
        deadline = time.monotonic() + timeout_s
        while not condition():
            if time.monotonic() > deadline or not alive():
                return condition()
            time.sleep(period_s)
        return True

    def trajectory(self) -> np.ndarray:
        """[K, 9] rows as ``inprocess.TRAJECTORY_COLUMNS``: the pose of every frame slot and the setpoint acked
        for that slot (NaN when none was), matched by seq: a delayed frame's ack carries its older stamp."""
        with self._lock:
            poses, setpoints = dict(self._poses), dict(self._setpoints)
        nan = (math.nan,) * 4
        rows = [(ns / 1e9, *p["pos_ned"], p["yaw"], *setpoints.get(p["seq"], nan))
                for ns, p in sorted(poses.items())]
        return np.array(rows, dtype=float).reshape(-1, 9)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


def _ack_dict(payload: bytes) -> dict:
    a = wire.decode_ack_message(payload)
    return {"seq": a.seq, "stamp_ns": a.stamp_ns, "setpoint": a.setpoint}


def _decoded(decode: Callable[[bytes], dict], fn: Callable[[dict], None], rejects: wire.Rejects):
    """A subscriber callback that hands ``fn`` the decoded message; a malformed one is not part of the flight:
    counted by reason in ``rejects`` (rate-limited log), never raised in Zenoh's thread."""
    def callback(sample) -> None:
        try:
            d = decode(sample.payload.to_bytes())
        except wire.WireError as e:
            rejects.error(e)
            return
        try:
            fn(d)
        except (KeyError, TypeError, ValueError, OverflowError) as e:
            rejects("content", f"{type(e).__name__}: {e}")
    return callback
