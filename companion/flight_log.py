"""One Rerun .rrd per flight: what the vehicle saw, believed, decided and did, frame by frame.

Logging is a passenger: a log that cannot be written (bad path, disk full, viewer gone) is reported once
and then switched off; the file's disk is checked before it opens and every ``BATCH_FRAMES`` frames, and below
``MIN_FREE_BYTES`` free the file is flushed and closed, so the flight up to then reads back; input it cannot show is reported once per kind and counted; it never raises into the
flight. The daemon logs after the setpoint went out, and every call costs a bounded amount per frame (the
path so far is re-logged only every few frames; see ``_PathBuffer``). Rerun's Python side costs about 0.1 ms
per log call whatever its size, so the per-frame numbers, poses and images are kept as columns and sent every
``BATCH_FRAMES`` frames (one ``send_columns`` per entity, the entities' turns spread over the frames so that no
frame pays for all; a live viewer sees them that much later, a killed process loses at most that many frames of
them); text and lanes, which change seldom, are logged at once.
What the log looks like (entity paths, colours, the default blueprint) is companion/flight_view.py.

Ground truth (the bridge's pose and track) is logged for people and scoring only; nothing here feeds back
into the flight.
"""
from __future__ import annotations

import logging
import shutil
import threading
import uuid
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import rerun as rr

from companion import flight_view as view
from companion.dependability.monitors import MONITORS
from companion.dependability.risk import CRITICAL, HAZARDS
from companion.flight_view import COMMANDS, ENTITIES, NO_SETPOINT, SCRIPTED, default_blueprint
from companion.wire import TrackInfo, referee_text

__all__ = ["COMMANDS", "ENTITIES", "FlightLog", "default_blueprint"]

log = logging.getLogger(__name__)

FLYING_PHASES = ("offboard", "uncertain")     # the mission pilot's phases in which a setpoint is sent
DEFAULT_HFOV_DEG = 90.0                        # the bridge's default camera, until its track message says
PATH_EVERY_MIN = 5                             # frames between re-logs of the whole path, at least
PATH_EVERY_FRACTION = 32                       # ... and at least 1/32 of its length: O(32 n) points in all
BATCH_FRAMES = 20                              # per-frame entities: each sent once per this many frames
MIN_FREE_BYTES = 32 * 2**20                    # the file log stops, complete, before its disk has less free


def disk_free_bytes(folder: Path) -> int:
    return shutil.disk_usage(folder).free


_LEVELS = {"pass": rr.TextLogLevel.INFO, "slow": rr.TextLogLevel.WARN, "hold": rr.TextLogLevel.WARN,
           SCRIPTED: rr.TextLogLevel.INFO}


class _PathBuffer:
    """The flown path in a growing float32 array: appending is O(1), a strip is a view."""

    def __init__(self, capacity: int = 1024):
        self._pts = np.empty((capacity, 3), np.float32)
        self.n = 0
        self.logged_n = 0             # length at the last whole-path log

    def append(self, p: np.ndarray) -> None:
        if self.n == len(self._pts):
            self._pts = np.concatenate([self._pts, np.empty_like(self._pts)])
        self._pts[self.n] = p
        self.n += 1

    def whole_due(self) -> bool:
        return self.n - self.logged_n >= max(PATH_EVERY_MIN, self.n // PATH_EVERY_FRACTION)

    def whole(self) -> np.ndarray:
        self.logged_n = self.n
        return self._pts[:self.n]

    def tail(self) -> np.ndarray:
        """From the last point of the last whole path to now (two points at least, when there are two)."""
        return self._pts[max(0, min(self.logged_n, self.n - 1) - 1):self.n]


class FlightLog:
    """Per-flight Rerun recording on the "frame" and "sim_time" timelines.

    Per frame call set_time(frame, sim_time_s) first, then those that apply in this order: log_image,
    log_prediction, log_decision (its plots use the prediction logged for this frame), log_dependability (when
    the mission runs the dependability framework), log_telemetry (or log_link_telemetry), log_truth. log_track,
    log_event and log_text whenever they come (after a set_time; log_news all three at once).
    """

    def __init__(self, path: str | Path | None, app_id: str, live_url: str | None = None,
                 jpeg_quality: int = 80, on_error: Callable[[str], None] | None = None,
                 free_bytes: Callable[[Path], int] = disk_free_bytes, dependability: bool = True, model: bool = True):
        self.path = None if path is None else Path(path)
        self._blueprint = default_blueprint(dependability, model)   # views only of what the flight runs
        self._free_bytes = free_bytes
        self.jpeg_quality = jpeg_quality
        self.failed: str | None = None         # the first error, once the log gave up
        self.rejected: dict[str, int] = {}     # input that could not be shown, by kind
        self._on_error = on_error or (lambda msg: log.error("%s", msg))
        self._closed = False
        self._statics: dict[str, list] = {}    # replayed into a live viewer that connects later
        self._slock = threading.Lock()
        # per-frame state
        self._pred: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None   # mean, std, epistemic std
        self._path = _PathBuffer()
        self._last_pos: np.ndarray | None = None
        self._truth: np.ndarray | None = None
        self._status: str | None = None
        self._gating: str | None = None
        self._behaviour: tuple[str, str | None] | None = None     # (behaviour, end) last logged as text
        self._lanes: dict[str, str] = {}
        self._now: tuple[int, float] = (0, 0.0)                     # the frame set_time named
        self._columns: dict[tuple[str, str], tuple[list, list, list]] = {}   # (entity, kind): frames, times, rows
        self._turns: dict[tuple[str, str], int] = {}                # (entity, kind): its turn among BATCH_FRAMES
        self._frames_set = 0
        self._markers: tuple[list, list, list] = ([], [], [])      # positions, colours, labels
        self._track_logged = False
        self._hfov_deg = DEFAULT_HFOV_DEG
        self._pinhole_key: tuple | None = None
        # Two streams, not one stream with two sinks: a viewer that is gone must not stall or cut the file.
        self._recs: dict[str, rr.RecordingStream] = {}
        recording_id = str(uuid.uuid4())      # one recording, whichever sinks see it
        if self.path is not None:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                low = self._disk_low()
                if low:
                    raise OSError(low)
                rec = rr.RecordingStream(app_id, recording_id=recording_id)
                rec.save(str(self.path), default_blueprint=self._blueprint)
                self._recs["file"] = rec
            except Exception as e:             # noqa: BLE001 -- any failure of the log must stay in the log
                self._fail("file", e)
        for entity, archetypes in view.static_styles():
            self._log_static(entity, *archetypes)
        if live_url:                            # connecting waits up to 5 s for a viewer: not on the flight's time
            threading.Thread(target=self._connect_live, args=(app_id, recording_id, live_url),
                             name="flight-log-live", daemon=True).start()

    def _connect_live(self, app_id: str, recording_id: str, url: str) -> None:
        try:
            rec = rr.RecordingStream(app_id, recording_id=recording_id)
            rec.connect_grpc(url, default_blueprint=self._blueprint)
            with self._slock:                  # what was static so far, then every log call from now on
                for entity, archetypes in self._statics.items():
                    for a in archetypes:
                        rec.log(entity, a, static=True)
                keep = not self._closed
                if keep:
                    self._recs["live"] = rec
        except Exception as e:                 # noqa: BLE001
            self._on_error(f"flight log (live viewer {url}) disabled: {type(e).__name__}: {e}")
            return
        if not keep:
            _let_go(rec)

    # -- plumbing ---------------------------------------------------------------------------------------
    def _disk_low(self) -> str:
        """'' while the file log's disk has room, else why it must stop."""
        try:
            free = self._free_bytes(self.path.parent)
        except OSError as e:
            return f"cannot read the free space of {self.path.parent}: {e}"
        if free < MIN_FREE_BYTES:
            return (f"only {free / 2**20:.1f} MiB free on the disk of {self.path.parent} (it stops below "
                    f"{MIN_FREE_BYTES // 2**20} MiB)")
        return ""

    def _check_disk(self) -> None:
        """Stop the file log, flushed and closed so that what it holds reads back, while the disk has room."""
        low = self._disk_low()
        rec = self._recs.get("file") if low else None
        if rec is None:
            return
        self._send_columns()                   # the buffered frames too
        try:
            rec.flush(timeout_sec=5.0)
            rec.disconnect()
        except Exception:                      # noqa: BLE001 -- it is being given up anyway
            pass
        self._fail("file", OSError(low))

    def _fail(self, sink: str, e: BaseException) -> None:
        self._recs.pop(sink, None)
        where = self.path if sink == "file" else "live viewer"
        msg = f"flight log ({where}) disabled: {type(e).__name__}: {e}"
        if sink == "file" and self.failed is None:
            self.failed = msg
        self._on_error(msg)

    def _log(self, entity: str, *archetypes) -> None:
        for sink, rec in list(self._recs.items()):
            try:
                for a in archetypes:
                    rec.log(entity, a)
            except Exception as e:             # noqa: BLE001
                self._fail(sink, e)

    def _log_static(self, entity: str, *archetypes) -> None:
        with self._slock:
            self._statics[entity] = list(archetypes)
            for sink, rec in list(self._recs.items()):
                try:
                    for a in archetypes:
                        rec.log(entity, a, static=True)
                except Exception as e:         # noqa: BLE001
                    self._fail(sink, e)

    @property
    def enabled(self) -> bool:
        return bool(self._recs)

    def _bad_input(self, what: str, e: BaseException) -> None:
        """Input the log cannot show: counted, reported once per kind, the log goes on."""
        self.rejected[what] = self.rejected.get(what, 0) + 1
        if self.rejected[what] == 1:
            self._on_error(f"flight log: cannot log {what}: {type(e).__name__}: {e}")

    def _lane(self, key: str, state: str) -> None:
        if self._lanes.get(key) != state:
            self._lanes[key] = state
            self._log(ENTITIES[key], rr.StateChange(state=state))

    # -- per frame --------------------------------------------------------------------------------------
    def _column(self, entity: str, kind: str, row, at: tuple[int, float] | None = None) -> None:
        """One frame's value of a per-frame entity, sent on the entity's turn (kind: a key of _COLUMNS), on the
        frame set last or on ``at`` (frame, sim time s)."""
        key = (entity, kind)
        if key not in self._turns:
            self._turns[key] = len(self._turns) % BATCH_FRAMES
        frames, times, rows = self._columns.setdefault(key, ([], [], []))
        frame, t = self._now if at is None else at
        frames.append(frame)
        times.append(t)
        rows.append(row)

    def _send_columns(self, turn: int | None = None) -> None:
        """The buffered rows of the entities whose turn it is (all with None)."""
        keys = [k for k in self._columns if turn is None or self._turns[k] == turn]
        for entity, kind in keys:
            frames, times, rows = self._columns.pop((entity, kind))
            if not self._recs:                 # the log is off or gave up: nothing to convert
                continue
            try:
                data = _COLUMNS[kind](rows)
            except Exception as e:             # noqa: BLE001
                self._bad_input(f"{kind} batch", e)
                continue
            index = [rr.TimeColumn("frame", sequence=np.asarray(frames, np.int64)),
                     rr.TimeColumn("sim_time", duration=np.asarray(times, np.float64))]
            for sink, rec in list(self._recs.items()):
                try:
                    rec.send_columns(entity, indexes=index, columns=data)
                except Exception as e:         # noqa: BLE001
                    self._fail(sink, e)

    def set_time(self, frame: int, sim_time_s: float) -> None:
        self._pred = None
        frame, sim_time_s = int(frame), float(sim_time_s)
        self._frames_set += 1
        if self._frames_set % BATCH_FRAMES == 0 and "file" in self._recs:
            self._check_disk()
        self._send_columns(self._frames_set % BATCH_FRAMES)
        self._now = (frame, sim_time_s)
        for sink, rec in list(self._recs.items()):
            try:
                rec.set_time("frame", sequence=frame)
                rec.set_time("sim_time", duration=sim_time_s)
            except Exception as e:             # noqa: BLE001
                self._fail(sink, e)

    def log_image(self, image: np.ndarray) -> None:
        """The camera frame, JPEG, under the camera's pinhole (so the 3D view shows it in the frustum)."""
        if not self._recs:
            return
        try:
            a = np.asarray(image)
            if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
                raise ValueError(f"expected an HxWx3 uint8 RGB frame, got {a.dtype} {a.shape}")
            # OpenCV's encoder: a tenth of rerun's own compress() here; it takes BGR
            ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(a, cv2.COLOR_RGB2BGR),
                                    [cv2.IMWRITE_JPEG_QUALITY, int(self.jpeg_quality)])
            if not ok:
                raise ValueError("JPEG encoding failed")
            self._pinhole(a.shape[1], a.shape[0])
        except Exception as e:                 # noqa: BLE001 -- a bad frame is the caller's bug, not a crash
            self._bad_input("image", e)
            return
        self._column(ENTITIES["image"], "jpeg", jpeg.tobytes())

    def _pinhole(self, width: int, height: int) -> None:
        key = (width, height, self._hfov_deg)
        if key != self._pinhole_key:
            self._pinhole_key = key
            self._log_static(ENTITIES["pinhole"], view.pinhole(width, height, self._hfov_deg))

    def log_prediction(self, prediction) -> None:
        """Latent samples (a float image: one row per sample, one column per latent dimension; a Tensor costs ten
        times more to log), the std per command (total, aleatoric, epistemic) and the gate pose if any; the
        mixture mean and bands go into this frame's command plots (log_decision)."""
        if not self._recs:
            return
        try:
            mean, total = _flat(prediction.mean), _std(prediction.variance)
            alea, epi = _std(prediction.aleatoric), _std(prediction.epistemic)
            if not (len(mean) == len(total) == len(alea) == len(epi) == len(COMMANDS)):
                raise ValueError(f"expected {len(COMMANDS)} commands, got mean {mean.shape}, std {total.shape}")
            latent = np.ascontiguousarray(prediction.latent, np.float32)
            if latent.ndim != 2:
                raise ValueError(f"latent samples must be [samples, dims], got shape {latent.shape}")
        except Exception as e:                 # noqa: BLE001
            self._bad_input("prediction", e)
            return
        self._pred = (mean, total, epi)
        self._column(ENTITIES["latent"], "matrix", latent)
        self._column(ENTITIES["std"], "scalars", np.concatenate([total, alea, epi]))
        gate = getattr(prediction, "gate_pose", None)
        if gate is not None:
            self._column(ENTITIES["gate"], "scalars", _flat(gate))

    def log_decision(self, decision, phase: str | None = None) -> None:
        """One plot row per command (setpoint sent, mean, bands), the verdict and phase lanes, and the verdict's
        text on change. ``phase``: the mission pilot's phase (None: flying); outside offboard nothing is sent,
        so the verdict lane says "no setpoint" and its text is DEBUG, not an alarm."""
        if not self._recs:
            return
        try:
            flying = phase is None or phase in FLYING_PHASES
            sp = _flat(decision.setpoint) if flying else np.full(len(COMMANDS), np.nan)
            if len(sp) != len(COMMANDS):
                raise ValueError(f"setpoint must have {len(COMMANDS)} values, got {len(sp)}")
            verdict, text = str(decision.verdict), str(decision.text)
        except Exception as e:                 # noqa: BLE001
            self._bad_input("decision", e)
            return
        if self._pred is not None:
            mean, std, epi = self._pred
            rows = np.stack([sp, mean, mean + 2 * std, mean - 2 * std, mean + 2 * epi, mean - 2 * epi], axis=1)
        else:
            rows = np.full((len(COMMANDS), len(view.SERIES)), np.nan)
            rows[:, 0] = sp
        for i, c in enumerate(COMMANDS):
            self._column(ENTITIES[f"cmd_{c}"], "scalars", rows[i])
        self._lane("verdict", verdict if flying else NO_SETPOINT)
        if phase is not None:
            self._lane("phase", str(phase))
        if text != self._gating:
            self._gating = text
            if not flying:
                level = rr.TextLogLevel.DEBUG
            elif verdict == "hold" and self._pred is None:       # the model gave nothing: a failure
                level = rr.TextLogLevel.ERROR
            else:
                level = _LEVELS.get(verdict, rr.TextLogLevel.WARN)
            self._log(ENTITIES["gating"], rr.TextLog(text, level=level))

    def log_dependability(self, tick) -> None:
        """One frame of the dependability framework (a ``companion.dependability.Tick``): the risk and the hazards'
        probabilities as one plot, each monitor's p as another, the active behaviour as a lane, and its text on
        change: WARN when it leaves fly (or goes on to another intervention), INFO back to fly, ERROR when the
        framework ends the flight."""
        if not self._recs:
            return
        try:
            behaviour, text = str(tick.behaviour), str(tick.decision.text)
            if behaviour not in view.BEHAVIOUR_COLORS:
                raise ValueError(f"unknown behaviour {behaviour!r}")
            end = None if tick.end is None else str(tick.end)
            total = float(tick.risk.total)
            risk = np.array([total, tick.risk.p[CRITICAL], *(tick.risk.p[h] for h in HAZARDS)], np.float64)
            monitors = np.array([tick.readout.p[m] for m in MONITORS], np.float64)
        except Exception as e:                 # noqa: BLE001
            self._bad_input("dependability", e)
            return
        self._column(ENTITIES["risk"], "scalars", risk)
        self._column(ENTITIES["monitors"], "scalars", monitors)
        self._lane("behaviour", behaviour)
        if (behaviour, end) != self._behaviour:
            self._behaviour = (behaviour, end)
            if end is not None:
                level, line = rr.TextLogLevel.ERROR, f"{behaviour}: ending the flight ({end}), risk {total:.2f}: {text}"
            else:
                level = rr.TextLogLevel.INFO if behaviour == "fly" else rr.TextLogLevel.WARN
                line = f"{behaviour}, risk {total:.2f}: {text}"
            self._log(ENTITIES["dependability"], rr.TextLog(line, level=level))

    def log_telemetry(self, position_ned, attitude_deg, mode: str, armed: bool | None,
                      battery: tuple[float, float] | None = None) -> None:
        """Position and attitude as series, mode/armed as text on change, the vehicle's pose, the path so far;
        ``battery`` (volts, remaining %; NaN until the autopilot sent it) as two series of the battery plot."""
        if not self._recs:
            return
        try:
            p, att = _flat(position_ned), _flat(attitude_deg)
            if len(p) != 3 or len(att) != 3:
                raise ValueError(f"position and attitude must have 3 values, got {len(p)} and {len(att)}")
            bat = None if battery is None else _flat(battery)
            if bat is not None and len(bat) != 2:
                raise ValueError(f"battery must be (volts, remaining %), got {len(bat)} values")
        except Exception as e:                 # noqa: BLE001
            self._bad_input("telemetry", e)
            return
        self._column(ENTITIES["position"], "scalars", p)
        self._column(ENTITIES["attitude"], "scalars", att)
        if bat is not None:
            self._column(ENTITIES["battery_v"], "scalars", bat[:1])
            self._column(ENTITIES["battery_pct"], "scalars", bat[1:])
        arming = "armed" if armed else "disarmed" if armed is not None else "arming state not known yet"
        status = f"telemetry: mode {mode}, {arming}"
        if status != self._status:
            self._status = status
            self._log(ENTITIES["status"], rr.TextLog(status, level=rr.TextLogLevel.INFO))
        if not np.all(np.isfinite(p)):          # no position yet: nothing to draw
            return
        self._last_pos = p
        q = view.quat_xyzw(*att) if np.all(np.isfinite(att)) else [0.0, 0.0, 0.0, 1.0]
        self._column(ENTITIES["vehicle"], "pose", (p, q))
        self._path.append(p)
        if self._path.whole_due():
            self._log_path()
        self._column(ENTITIES["trajectory_tail"], "strip", self._path.tail().copy())     # styles: static

    def log_link_telemetry(self, tel) -> None:
        """``log_telemetry`` of the link's snapshot (a companion.vehicle_link.TelemetrySnapshot)."""
        self.log_telemetry(tel.position_ned, tel.attitude_deg, tel.flight_mode, tel.armed,
                           (tel.battery_v, tel.battery_remaining_pct))

    def _log_path(self) -> None:
        self._log(ENTITIES["trajectory"], rr.LineStrips3D([self._path.whole()]))

    def log_truth(self, position_ned, at: tuple[int, float] | None = None) -> None:
        """Ground-truth position from the bridge (scoring only; never used to fly), on the frame set last or
        on ``at`` (frame, sim time s): the frame the bridge took it at."""
        try:
            p = _flat(position_ned)
            if len(p) != 3:
                raise ValueError(f"position must have 3 values, got {len(p)}")
        except Exception as e:                 # noqa: BLE001
            self._bad_input("truth", e)
            return
        self._truth = p
        self._column(ENTITIES["truth"], "point", p, at)

    def log_track(self, track: TrackInfo) -> None:
        """The bridge's track, static, once: each gate's frame bars and a labelled centre (ground truth)."""
        if self._track_logged:
            return
        self._track_logged = True
        try:
            bars = view.gate_bars(track.centers_ned, track.yaws_rad, track.inner_m, track.outer_m)
            labels = view.gate_labels(track.centers_ned)
        except Exception as e:                 # noqa: BLE001
            self._bad_input("track", e)
            return
        self._log_static(ENTITIES["gates"], bars)
        self._log_static(ENTITIES["gate_ids"], labels)
        if track.camera_hfov_deg is not None:
            self._hfov_deg = float(track.camera_hfov_deg)
            if self._pinhole_key is not None:
                self._pinhole(*self._pinhole_key[:2])
        self.log_text(f"track {track.name}: {len(track.centers_ned)} gates", "INFO")

    def log_event(self, event: dict, position_ned=None) -> None:
        """A referee event as text, and as a marker where it happened: ``position_ned`` (the true position
        then), else the last true or telemetry position."""
        kind = str(event.get("kind", "?"))
        level = (rr.TextLogLevel.ERROR if kind in ("crash", "miss") else
                 rr.TextLogLevel.WARN if kind == "fault" else rr.TextLogLevel.INFO)
        self._log(ENTITIES["events"], rr.TextLog(referee_text(event), level=level))
        try:
            where = _flat(position_ned) if position_ned is not None else (
                self._truth if self._truth is not None else self._last_pos)
            if where is None or len(where) != 3 or not np.all(np.isfinite(where)):
                return
            label = kind if kind == "summary" else f"{kind} {event.get('gate', '')}".strip()
        except Exception as e:                 # noqa: BLE001
            self._bad_input("event position", e)
            return
        pos, colors, labels = self._markers
        pos.append(where)
        colors.append(view.EVENT_COLORS.get(kind, (200, 200, 200)))
        labels.append(label)
        self._log(ENTITIES["markers"], rr.Points3D(np.stack(pos), radii=0.25, colors=colors, labels=labels,
                                                   show_labels=False))      # labels on hover: laps overlap

    def log_news(self, track: TrackInfo | None, texts: list[tuple[str, str]], events: list[dict], pose) -> None:
        """What came since the last frame, on the frame set last: the track (once), console lines (text, level),
        referee events (a marker at ``pose``'s true position, the bridge's pose message, when there is one)."""
        if track is not None:
            self.log_track(track)
        for text, level in texts:
            self.log_text(text, level)
        where = pose.get("pos_ned") if isinstance(pose, dict) else None
        for ev in events:
            self.log_event(ev, where)

    def log_text(self, text: str, level: str = "INFO") -> None:
        self._log(ENTITIES["companion"], rr.TextLog(text, level=level))

    def close(self) -> None:
        """The whole path once more, then flush and finish the file: after this it is complete. Idempotent.

        The live viewer is let go in the background: one that is gone takes seconds to time out.
        """
        if not self._closed and self._path.n > self._path.logged_n:
            self._log_path()
        self._send_columns()
        with self._slock:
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

    def report(self) -> str:
        """The console's line naming the file and whether it is whole ('' without a file)."""
        if self.path is None:
            return ""
        return f"flight log: {self.path}" + (f" (incomplete: {self.failed})" if self.failed else "")

    def __enter__(self) -> "FlightLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _let_go(rec: rr.RecordingStream) -> None:
    """Flush (the last columns go at close) and always disconnect: a viewer waits for its clients to leave."""
    for step in (lambda: rec.flush(timeout_sec=5.0), rec.disconnect):
        try:
            step()
        except Exception as e:                 # noqa: BLE001
            log.warning("live viewer: %s", e)


_COLUMNS = {      # rows of one entity -> its columns for send_columns
    "scalars": lambda rows: rr.Scalars.columns(scalars=np.concatenate(rows)).partition([len(r) for r in rows]),
    "jpeg": lambda rows: rr.EncodedImage.columns(blob=rows, media_type=["image/jpeg"] * len(rows)),
    "pose": lambda rows: rr.Transform3D.columns(translation=np.array([p for p, _ in rows]),
                                                quaternion=np.array([q for _, q in rows])),
    "strip": lambda rows: rr.LineStrips3D.columns(strips=rows).partition([1] * len(rows)),
    "point": lambda rows: rr.Points3D.columns(positions=np.array(rows)).partition([1] * len(rows)),
    "matrix": lambda rows: rr.Image.columns(
        buffer=[r.tobytes() for r in rows],
        format=[rr.components.ImageFormat(width=r.shape[1], height=r.shape[0], color_model="L", channel_datatype="F32")
                for r in rows]),
}


def _flat(v) -> np.ndarray:
    """Rerun shows NaN as gaps; keep them, but make sure it is a flat float array."""
    return np.asarray(v, dtype=np.float64).reshape(-1)


def _std(variance) -> np.ndarray:
    v = _flat(variance)
    return np.sqrt(np.where(v >= 0, v, np.nan))
