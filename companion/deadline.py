"""The pipeline deadline: a watcher on its own thread that notices when the frame loop stops deciding.

MAVSDK keeps resending the last offboard setpoint from its own thread when our code hangs (MAVSDK-Python #374),
so the autopilot's offboard-loss failsafe never fires for a stuck pipeline and the vehicle flies on the stale
command. While the daemon is in offboard, every decision beats the deadline; no beat for ``hover_after_s``
sends a hover (replacing what MAVSDK resends), and for ``hold_after_s`` stops offboard (Hold), before PX4's own
COM_OF_LOSS_T would (it never does here). The frame loop learns what fired at its next beat. In lockstep the
daemon runs none: the bridge's clock waits for the decision, so nothing flies on a stale command.
"""
from __future__ import annotations

import threading
import time
from typing import Callable

POLL_S = 0.02


class PipelineDeadline:
    def __init__(self, hover_after_s: float, hold_after_s: float, hover: Callable[[float], None],
                 hold: Callable[[float], None], clock: Callable[[], float] = time.monotonic):
        if not 0.0 < hover_after_s < hold_after_s:
            raise ValueError(f"need 0 < hover_after_s ({hover_after_s}) < hold_after_s ({hold_after_s})")
        self.hover_after_s, self.hold_after_s = hover_after_s, hold_after_s
        self._hover, self._hold, self._clock = hover, hold, clock
        self._lock = threading.Lock()
        self._last = clock()
        self._armed = False
        self._fired = ""                  # "", "hover" or "hold": what fired since the last beat
        self._errors: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="pipeline-deadline", daemon=True)

    def start(self) -> "PipelineDeadline":
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(1.0)

    def arm(self) -> None:
        """Offboard started: decisions are due from now on."""
        with self._lock:
            self._armed, self._last, self._fired = True, self._clock(), ""

    def disarm(self) -> None:
        """Offboard stopped by the frame loop (a failsafe, the mission's end): nothing is due."""
        with self._lock:
            self._armed = False

    def beat(self) -> str:
        """A decision was made and sent; returns what fired since the previous beat ("", "hover", "hold")."""
        with self._lock:
            fired, self._fired, self._last = self._fired, "", self._clock()
            if fired == "hold":
                self._armed = False        # offboard was stopped: the frame loop restarts it
        return fired

    def _run(self) -> None:
        while not self._stop.wait(POLL_S):
            # the callbacks run under the lock: the frame loop's beat (and so its next command) waits for them
            with self._lock:
                if not self._armed:
                    continue
                late = self._clock() - self._last
                act = ("hold" if late >= self.hold_after_s and self._fired != "hold" else
                       "hover" if late >= self.hover_after_s and not self._fired else "")
                if not act:
                    continue
                self._fired = act
                try:
                    (self._hold if act == "hold" else self._hover)(late)
                except Exception as e:             # noqa: BLE001  the watcher must outlive any failed command
                    self._errors.append(f"pipeline deadline: {act} failed: {type(e).__name__}: {e}")

    def errors(self) -> list[str]:
        """What failed in the watcher's commands since the last call (reported by the frame loop)."""
        with self._lock:
            out, self._errors = self._errors, []
        return out
