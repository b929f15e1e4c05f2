"""One Rerun .rrd per flight: what the vehicle saw, believed, decided and did, frame by frame.

Logging is a passenger: a log that cannot be written (bad path, disk full, viewer gone) is reported once
and then switched off; it never raises into the flight.
"""
from __future__ import annotations

import logging
import threading
import uuid
from pathlib import Path
from typing import Callable

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

log = logging.getLogger(__name__)

COMMANDS = ["vx", "vy", "vz", "yaw_rate"]
ENTITIES = {
    "image": "camera/image",
    "latent": "perception/latent",
    "gate": "perception/gate_pose",
    "mean": "commands/mean",
    "std": "commands/std",
    "aleatoric": "commands/aleatoric_std",
    "epistemic": "commands/epistemic_std",
    "setpoint": "commands/setpoint",
    "verdict": "gating/verdict",
    "position": "telemetry/position_ned",
    "attitude": "telemetry/attitude_deg",
    "status": "telemetry/status",
    "vehicle": "world/vehicle",
    "trajectory": "world/trajectory",
    "truth": "world/truth",
    "events": "events/referee",
}
_LEVEL = {"pass": rr.TextLogLevel.INFO, "slow": rr.TextLogLevel.WARN, "hold": rr.TextLogLevel.ERROR}


def default_blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial2DView(origin="camera", name="camera"),
                         # the trajectory is logged a segment per frame; the view shows all of them so far
                         rrb.Spatial3DView(origin="world", name="trajectory (NED)", time_ranges=rrb.VisibleTimeRange(
                             "frame", start=rrb.TimeRangeBoundary.infinite(),
                             end=rrb.TimeRangeBoundary.cursor_relative()))),
            rrb.Vertical(rrb.TimeSeriesView(origin="commands", name="commands and uncertainty"),
                         rrb.TimeSeriesView(origin="telemetry", name="telemetry"),
                         rrb.TensorView(origin="perception/latent", name="latent samples")),
            rrb.Vertical(rrb.TextLogView(origin="gating", name="gating"),
                         rrb.TextLogView(origin="telemetry/status", name="mode"),
                         rrb.TextLogView(origin="events", name="referee")),
            column_shares=[2, 3, 2],
        ),
        collapse_panels=True,
    )


class FlightLog:
    """Per-flight Rerun recording on the "frame" and "sim_time" timelines.

    Call set_time(frame, sim_time_s) first for every frame, then the log_* calls that apply.
    """

    def __init__(self, path: str | Path | None, app_id: str, live_url: str | None = None,
                 jpeg_quality: int = 80, on_error: Callable[[str], None] | None = None):
        self.path = None if path is None else Path(path)
        self.jpeg_quality = jpeg_quality
        self.failed: str | None = None         # the first error, once the log gave up
        self._on_error = on_error or (lambda msg: log.error("%s", msg))
        self._last_pos: np.ndarray | None = None
        self._status: str | None = None
        self._bad: set[str] = set()
        self._closed = False
        # Two streams, not one stream with two sinks: a viewer that is gone must not stall or cut the file.
        self._recs: dict[str, rr.RecordingStream] = {}
        recording_id = str(uuid.uuid4())      # one recording, whichever sinks see it
        if self.path is not None:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                rec = rr.RecordingStream(app_id, recording_id=recording_id)
                rec.save(str(self.path), default_blueprint=default_blueprint())
                self._recs["file"] = rec
            except Exception as e:             # noqa: BLE001 -- any failure of the log must stay in the log
                self._fail("file", e)
        self._static()
        if live_url:                            # connecting waits up to 5 s for a viewer: not on the flight's time
            threading.Thread(target=self._connect_live, args=(app_id, recording_id, live_url),
                             name="flight-log-live", daemon=True).start()

    def _connect_live(self, app_id: str, recording_id: str, url: str) -> None:
        try:
            rec = rr.RecordingStream(app_id, recording_id=recording_id)
            rec.connect_grpc(url, default_blueprint=default_blueprint())
            self._static_into(rec)
        except Exception as e:                 # noqa: BLE001
            self._on_error(f"flight log (live viewer {url}) disabled: {type(e).__name__}: {e}")
            return
        if self._closed:
            _let_go(rec)
        else:
            self._recs["live"] = rec            # from now on every log call goes here too

    # -- plumbing ---------------------------------------------------------------------------------------
    def _fail(self, sink: str, e: BaseException) -> None:
        self._recs.pop(sink, None)
        where = self.path if sink == "file" else "live viewer"
        msg = f"flight log ({where}) disabled: {type(e).__name__}: {e}"
        if sink == "file" and self.failed is None:
            self.failed = msg
        self._on_error(msg)

    def _log(self, entity: str, *archetypes, static: bool = False) -> None:
        for sink, rec in list(self._recs.items()):
            try:
                for a in archetypes:
                    rec.log(entity, a, static=static)
            except Exception as e:             # noqa: BLE001
                self._fail(sink, e)

    @property
    def enabled(self) -> bool:
        return bool(self._recs)

    def _static(self) -> None:
        for sink, rec in list(self._recs.items()):
            try:
                self._static_into(rec)
            except Exception as e:             # noqa: BLE001
                self._fail(sink, e)

    @staticmethod
    def _static_into(rec: rr.RecordingStream) -> None:
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_DOWN, static=True)     # NED: x north, y east, z down
        for key in ("mean", "std", "aleatoric", "epistemic", "setpoint"):
            rec.log(ENTITIES[key], rr.SeriesLines(names=COMMANDS), static=True)
        rec.log(ENTITIES["position"], rr.SeriesLines(names=["north", "east", "down"]), static=True)
        rec.log(ENTITIES["attitude"], rr.SeriesLines(names=["roll", "pitch", "yaw"]), static=True)

    # -- per frame --------------------------------------------------------------------------------------
    def set_time(self, frame: int, sim_time_s: float) -> None:
        for sink, rec in list(self._recs.items()):
            try:
                rec.set_time("frame", sequence=int(frame))
                rec.set_time("sim_time", duration=float(sim_time_s))
            except Exception as e:             # noqa: BLE001
                self._fail(sink, e)

    def log_image(self, image: np.ndarray) -> None:
        if not self._recs:
            return
        try:
            img = rr.Image(np.asarray(image), color_model="RGB").compress(jpeg_quality=self.jpeg_quality)
        except Exception as e:                 # noqa: BLE001 -- a bad frame is the caller's bug, not a crash
            self._bad_input("image", e)
            return
        self._log(ENTITIES["image"], img)

    def log_prediction(self, prediction) -> None:
        """Latent samples, mixture mean, total / aleatoric / epistemic std per command, gate pose if any."""
        if not self._recs:
            return
        try:
            self._log(ENTITIES["latent"], rr.Tensor(np.asarray(prediction.latent, np.float32),
                                                    dim_names=["sample", "latent"]))
            self._log(ENTITIES["mean"], rr.Scalars(_finite(prediction.mean)))
            self._log(ENTITIES["std"], rr.Scalars(_std(prediction.variance)))
            self._log(ENTITIES["aleatoric"], rr.Scalars(_std(prediction.aleatoric)))
            self._log(ENTITIES["epistemic"], rr.Scalars(_std(prediction.epistemic)))
            gate = getattr(prediction, "gate_pose", None)
            if gate is not None:
                self._log(ENTITIES["gate"], rr.Scalars(_finite(gate)))
        except Exception as e:                 # noqa: BLE001
            self._bad_input("prediction", e)

    def log_decision(self, decision) -> None:
        """Gating verdict and reasons as text, and the setpoint actually sent."""
        self._log(ENTITIES["verdict"], rr.TextLog(decision.text, level=_LEVEL.get(decision.verdict)))
        self._log(ENTITIES["setpoint"], rr.Scalars(_finite(decision.setpoint)))

    def log_telemetry(self, position_ned, attitude_deg, mode: str, armed: bool) -> None:
        """Position and attitude as series, mode/armed as text on change, the 3D trajectory so far."""
        if not self._recs:
            return
        try:
            p = _finite(position_ned)
            self._log(ENTITIES["position"], rr.Scalars(p))
            self._log(ENTITIES["attitude"], rr.Scalars(_finite(attitude_deg)))
            status = f"{mode} {'armed' if armed else 'disarmed'}"
            if status != self._status:
                self._status = status
                self._log(ENTITIES["status"], rr.TextLog(status))
            prev = self._last_pos if self._last_pos is not None else p
            self._last_pos = p
            self._log(ENTITIES["vehicle"], rr.Points3D([p], radii=0.15))
            # one segment per frame (constant cost); the blueprint's time range shows the whole path
            self._log(ENTITIES["trajectory"], rr.LineStrips3D([np.stack([prev, p])]))
        except Exception as e:                 # noqa: BLE001
            self._bad_input("telemetry", e)

    def log_truth(self, position_ned) -> None:
        """Ground-truth position from the bridge (scoring only; never used to fly)."""
        self._log(ENTITIES["truth"], rr.Points3D([_finite(position_ned)], radii=0.1, colors=[(0, 200, 0)]))

    def log_event(self, event: dict) -> None:
        """A referee event: kind plus the rest of the message as text."""
        kind = str(event.get("kind", "?"))
        rest = ", ".join(f"{k}={v}" for k, v in event.items() if k not in ("kind", "stamp_ns"))
        level = rr.TextLogLevel.ERROR if kind in ("crash", "miss") else rr.TextLogLevel.INFO
        self._log(ENTITIES["events"], rr.TextLog(f"{kind}: {rest}" if rest else kind, level=level))

    def log_text(self, text: str, level: str = "INFO") -> None:
        self._log("events/companion", rr.TextLog(text, level=level))

    def _bad_input(self, what: str, e: BaseException) -> None:
        """Input the log cannot show: reported once per kind, the log goes on."""
        if what not in self._bad:
            self._bad.add(what)
            self._on_error(f"flight log: cannot log {what}: {type(e).__name__}: {e}")

    def close(self) -> None:
        """Flush and finish the file: after this it is complete and readable. Idempotent.

        The live viewer is let go in the background: one that is gone takes seconds to time out.
        """
        self._closed = True
        live = self._recs.pop("live", None)
        rec = self._recs.pop("file", None)
        if rec is not None:
            try:
                rec.flush(timeout_sec=5.0)
                rec.disconnect()
            except Exception as e:             # noqa: BLE001
                self._fail("file", e)
        if live is not None:
            threading.Thread(target=_let_go, args=(live,), name="flight-log-live-close", daemon=True).start()

    def __enter__(self) -> "FlightLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _let_go(rec: rr.RecordingStream) -> None:
    try:
        rec.flush(timeout_sec=1.0)
        rec.disconnect()
    except Exception as e:                     # noqa: BLE001
        log.warning("live viewer: %s", e)


def _finite(v) -> np.ndarray:
    """Rerun shows NaN as gaps; keep them, but make sure it is a flat float array."""
    return np.asarray(v, dtype=np.float64).reshape(-1)


def _std(variance) -> np.ndarray:
    v = _finite(variance)
    return np.sqrt(np.where(v >= 0, v, np.nan))
