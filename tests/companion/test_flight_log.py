"""FlightLog writes a complete .rrd that Rerun reads back: the 3D world, one plot per command, the verdict,
phase and behaviour lanes, the dependability framework's risk and monitors, text with meaningful levels, the default
blueprint; a broken log never raises into the flight."""
import math
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from companion import wire
from companion.dependability import Tick
from companion.dependability.behaviours import BEHAVIOURS
from companion.dependability.monitors import MONITORS, Readout
from companion.dependability.risk import CRITICAL, HAZARDS, Risk
from companion.flight_log import COMMANDS, ENTITIES, FlightLog
from companion.flight_view import MONITOR_SERIES, NO_SETPOINT, RISK_SERIES, SCRIPTED
from companion.gating import Decision
from experiments.processes import free_port
from rrd_read import blueprint_views, frames_by_entity, read_rrd

FRAMES = 12
TAKEOFF = 4                          # frames 0-3: take-off (nothing sent), then offboard
GATES = 5


@dataclass
class FakePrediction:          # the fields of models' Prediction that the log reads
    latent: np.ndarray
    mean: np.ndarray
    variance: np.ndarray
    aleatoric: np.ndarray
    epistemic: np.ndarray
    gate_pose: np.ndarray | None


def prediction(rng) -> FakePrediction:
    alea, epi = rng.uniform(0.01, 0.1, 4), rng.uniform(0.01, 0.1, 4)
    return FakePrediction(rng.normal(size=(32, 10)), rng.normal(size=4), alea + epi, alea, epi,
                          rng.normal(size=4))


def circle_track() -> wire.TrackInfo:
    gates = [((8 * math.cos(2 * math.pi * i / GATES), 8 * math.sin(2 * math.pi * i / GATES), -2.0),
              2 * math.pi * i / GATES + math.pi / 2) for i in range(GATES)]
    return wire.decode_track(wire.encode_track("circle", gates, 1.5, 1.9, {"width": 64, "height": 64,
                                                                          "hfov_deg": 60.0}))


def battery(i: int) -> tuple[float, float]:
    """Volts and remaining %; NaN on frame 0, before the autopilot's first battery message."""
    return (math.nan, math.nan) if i == 0 else (16.2 - 0.05 * i, 100.0 - i)


def position(i: int) -> list[float]:
    return [0.5 * i, 0.25 * i, -min(2.0, 0.5 * i)]


VERDICTS = {4: "pass", 5: "pass", 6: "slow", 7: "pass", 8: "hold", 9: "hold", 10: "pass", 11: "pass"}
# the dependability framework's behaviour per commanded frame; frame 11 ends the flight
BEHAVIOUR = {4: "fly", 5: "fly", 6: "cautious", 7: "fly", 8: "hover", 9: "hover", 10: "fly", 11: "failsafe"}


def readout(i: int) -> Readout:
    return Readout({m: (j + 1) / 20 + i / 100 for j, m in enumerate(MONITORS)}, {})


def risk(i: int) -> Risk:
    p = {"collision": 0.01 * i, "miss": 0.03 * i, "unresponsive": 0.005 * i, "perception": 0.002 * i,
         CRITICAL: 0.035 * i}
    return Risk(p, {h: p[h] * severity for h, (severity, _) in HAZARDS.items()})


def tick(i: int, decision: Decision) -> Tick:
    b = BEHAVIOUR[i]
    return Tick(b, decision, readout(i), risk(i), "land" if i == 11 else None, b != "fly" and BEHAVIOUR[i - 1] == "fly")


def write_flight(path, live_url: str | None = None) -> list[FakePrediction]:
    """A small flight: take-off, then pass / slow / hold; frame 9 holds without a prediction (model failed)."""
    rng = np.random.default_rng(3)
    preds = []
    with FlightLog(path, "gatepilot-test", live_url=live_url) as fl:
        for i in range(FRAMES):
            fl.set_time(i, 0.05 * i)
            if i == 1:
                fl.log_track(circle_track())
            fl.log_image(rng.integers(0, 256, (64, 64, 3), dtype=np.uint8))
            p = prediction(rng)
            preds.append(p)
            if i != 9:
                fl.log_prediction(p)
            if i < TAKEOFF:
                fl.log_decision(Decision(np.zeros(4), "hold", ("take-off phase: no setpoint sent",)), "takeoff")
            else:
                verdict = VERDICTS[i]
                reasons = () if verdict == "pass" else ((f"vx std {i} > 1",) if i != 9 else ("model failed",))
                decision = Decision(np.array([1.0, 0, 0, 0.1]), verdict, reasons)
                fl.log_decision(decision, "uncertain" if verdict == "hold" else "offboard")
                fl.log_dependability(tick(i, decision))
            fl.log_telemetry(position(i), [0.0, -5.0, 90.0], "OFFBOARD" if i >= TAKEOFF else "TAKEOFF", True,
                             battery(i))
            fl.log_truth(position(i))
            if i == 3:
                fl.log_event({"stamp_ns": 150_000_000, "kind": "gate_passed", "gate": 0}, position_ned=[1, 2, -2])
            if i == 10:
                fl.log_event({"stamp_ns": 500_000_000, "kind": "crash", "gate": 1, "detail": "hit gate 1"})
            if live_url:
                time.sleep(0.03)       # frames come at a camera's pace: the viewer connects during the flight
        assert fl.failed is None and fl.rejected == {}
    return preds


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> tuple[Path, list[FakePrediction]]:
    path = tmp_path_factory.mktemp("log") / "runs" / "flight.rrd"          # the directory is created
    return path, write_flight(path)


def test_every_frame_has_every_per_frame_entity(flight):
    seen = frames_by_entity(flight[0])
    per_frame = ["image", "position", "attitude", "battery_v", "battery_pct", "vehicle", "trajectory_tail", "truth",
                 *(f"cmd_{c}" for c in COMMANDS)]
    for key in per_frame:
        assert seen[ENTITIES[key]] == set(range(FRAMES)), f"{ENTITIES[key]} missing frames"
    for key in ("latent", "gate", "std"):
        assert seen[ENTITIES[key]] == set(range(FRAMES)) - {9}, f"{ENTITIES[key]}: every frame with a prediction"
    assert seen[ENTITIES["events"]] == {3, 10}
    assert seen[ENTITIES["status"]] == {0, TAKEOFF}, "mode/armed text only on change"
    _, rows = read_rrd(flight[0])
    assert [r["TextLog:text"][0] for r in rows[ENTITIES["status"]]] == [
        "telemetry: mode TAKEOFF, armed", "telemetry: mode OFFBOARD, armed"]


def test_image_and_one_plot_per_command(flight):
    path, preds = flight
    static, rows = read_rrd(path)
    image = rows[ENTITIES["image"]][0]
    media = [k for k in image if k.endswith("media_type")][0]
    assert image[media] == ["image/jpeg"], "camera frames are stored as JPEG"
    for j, c in enumerate(COMMANDS):
        names = static[ENTITIES[f"cmd_{c}"]]["SeriesLines:names"]
        assert [n.split(" (")[0] for n in names] == ["setpoint sent", "mean", "+2σ total", "-2σ total",
                                                    "+2σ epistemic", "-2σ epistemic"]
        series = rows[ENTITIES[f"cmd_{c}"]]
        assert [r["frame"] for r in series] == list(range(FRAMES)) and all(len(r["Scalars:scalars"]) == 6
                                                                             for r in series)
        p, v = preds[5], series[5]["Scalars:scalars"]
        sd, epi = math.sqrt(p.variance[j]), math.sqrt(p.epistemic[j])
        assert v == pytest.approx([[1.0, 0, 0, 0.1][j], p.mean[j], p.mean[j] + 2 * sd, p.mean[j] - 2 * sd,
                                   p.mean[j] + 2 * epi, p.mean[j] - 2 * epi])
        assert math.isnan(series[0]["Scalars:scalars"][0]), "nothing is sent during take-off"
        assert all(math.isnan(x) for x in series[9]["Scalars:scalars"][1:]), "no prediction: no mean, no band"
    assert len(set(r["sim_time"] for r in rows[ENTITIES["cmd_vx"]])) == FRAMES, "sim_time is set per frame"


def test_3d_world_gates_path_vehicle_camera_markers(flight):
    static, rows = read_rrd(flight[0])
    track = circle_track()
    bars = np.array(static[ENTITIES["gates"]]["Boxes3D:centers"])
    assert bars.shape == (4 * GATES, 3), "four frame bars per gate, static"
    assert np.allclose(bars.reshape(GATES, 4, 3).mean(axis=1), track.centers_ned, atol=1e-5)
    ids = static[ENTITIES["gate_ids"]]
    assert np.allclose(ids["Points3D:positions"], track.centers_ned, atol=1e-5)
    assert ids["Points3D:labels"] == [f"gate {i}" for i in range(GATES)]
    assert ENTITIES["gates"] not in rows, "the track is static"

    strips = [r["LineStrips3D:strips"][0] for r in rows[ENTITIES["trajectory"]]]
    lengths = [len(s) for s in strips]
    assert lengths == sorted(lengths) and len(strips) >= 2, f"the path grows: {lengths}"
    assert lengths[-1] == FRAMES, "the last strip is the whole path"
    assert np.allclose(strips[-1], [position(i) for i in range(FRAMES)])
    tails = rows[ENTITIES["trajectory_tail"]]
    assert np.allclose(tails[-1]["LineStrips3D:strips"][0][-1], position(FRAMES - 1)), "the tail reaches now"

    vehicle = rows[ENTITIES["vehicle"]]
    assert np.allclose(vehicle[-1]["Transform3D:translation"], position(FRAMES - 1))
    x, y, z, w = vehicle[-1]["Transform3D:quaternion"][0]
    nose = [1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)]     # body x in NED
    assert nose[1] > 0.99, f"yaw 90 deg points the nose east: {nose}"
    assert "Boxes3D:half_sizes" in static[ENTITIES["body"]] and "Arrows3D:vectors" in static[ENTITIES["heading"]]

    pinhole = static[ENTITIES["pinhole"]]
    assert pinhole["Pinhole:resolution"] == [[64.0, 64.0]]
    f = 32.0 / math.tan(math.radians(30.0))
    assert pinhole["Pinhole:image_from_camera"][0][0] == pytest.approx(f, rel=1e-5), "hfov from the track message"

    markers = rows[ENTITIES["markers"]]
    assert [r["frame"] for r in markers] == [3, 10]
    assert markers[-1]["Points3D:labels"] == ["gate_passed 0", "crash 1"]
    assert np.allclose(markers[-1]["Points3D:positions"], [[1, 2, -2], position(10)]), \
        "the given position, else the last true one"


def test_text_levels_mean_something(flight):
    _, rows = read_rrd(flight[0])
    gating = [(r["frame"], r["TextLog:level"][0], r["TextLog:text"][0]) for r in rows[ENTITIES["gating"]]]
    levels = {f: lvl for f, lvl, _ in gating}
    assert levels[0] == "DEBUG", f"the take-off hover is normal, not an error: {gating}"
    assert [f for f, *_ in gating] == [0, 4, 6, 7, 8, 9, 10], "the verdict text only on change"
    assert (levels[4], levels[6], levels[8], levels[9]) == ("INFO", "WARN", "WARN", "ERROR"), gating
    assert "ERROR" not in [lvl for f, lvl, _ in gating if f < TAKEOFF]
    events = {r["frame"]: (r["TextLog:level"][0], r["TextLog:text"][0]) for r in rows[ENTITIES["events"]]}
    assert events == {3: ("INFO", "gate_passed: gate=0"), 10: ("ERROR", "crash: hit gate 1")}, events


def test_verdict_and_phase_lanes(flight):
    static, rows = read_rrd(flight[0])
    lane = {k: [(r["frame"], r["StateChange:state"][0]) for r in rows[ENTITIES[k]]] for k in ("verdict", "phase")}
    assert lane["verdict"] == [(0, NO_SETPOINT), (4, "pass"), (6, "slow"), (7, "pass"), (8, "hold"), (10, "pass")]
    assert lane["phase"] == [(0, "takeoff"), (4, "offboard"), (8, "uncertain"), (10, "offboard")]
    assert set(static[ENTITIES["verdict"]]["StateConfiguration:values"]) == {"pass", "slow", "hold", NO_SETPOINT,
                                                                             SCRIPTED}
    assert len(static[ENTITIES["phase"]]["StateConfiguration:colors"]) == 5


def test_default_blueprint_shows_world_camera_plots_lanes_telemetry_events(flight):
    views = blueprint_views(flight[0])
    kinds = {(cls, origin) for cls, origin, _ in views}
    assert ("3D", "world") in kinds and ("2D", ENTITIES["pinhole"]) in kinds
    assert {("TimeSeries", ENTITIES[f"cmd_{c}"]) for c in COMMANDS} <= kinds, "one plot per command"
    assert ("StateTimeline", "timeline") in kinds and ("TextLog", "log") in kinds
    assert ("TimeSeries", ENTITIES["position"]) in kinds and ("TimeSeries", ENTITIES["attitude"]) in kinds
    assert ("TimeSeries", ENTITIES["risk"]) in kinds and ("TimeSeries", ENTITIES["monitors"]) in kinds
    assert ("TimeSeries", ENTITIES["battery_v"]) in kinds and ("TimeSeries", ENTITIES["battery_pct"]) in kinds
    assert ENTITIES["behaviour"].startswith("timeline/") and ENTITIES["dependability"].startswith("log/"), \
        "the behaviour lane and its text are under the lanes' and the events' views"


def test_battery_plot_volts_and_percent(flight):
    static, rows = read_rrd(flight[0])
    assert static[ENTITIES["battery_v"]]["SeriesLines:names"] == ["voltage (V)"]
    assert static[ENTITIES["battery_pct"]]["SeriesLines:names"] == ["remaining (%)"]
    for key, want in (("battery_v", lambda i: 16.2 - 0.05 * i), ("battery_pct", lambda i: 100.0 - i)):
        got = [r["Scalars:scalars"] for r in rows[ENTITIES[key]]]
        assert len(got) == FRAMES and math.isnan(got[0][0]), key
        assert [g[0] for g in got[1:]] == pytest.approx([want(i) for i in range(1, FRAMES)]), key


def test_every_plotted_entity_is_in_a_default_view(flight):
    """A series logged but under no view of the default blueprint is invisible until someone adds a view by hand."""
    static, _ = read_rrd(flight[0])
    origins = [o for cls, o, _ in blueprint_views(flight[0]) if cls == "TimeSeries"]
    for entity, comps in static.items():
        if "SeriesLines:names" in comps and entity != ENTITIES["std"]:      # std: for analysis, no view
            assert any(entity == o or entity.startswith(o + "/") for o in origins), f"{entity}: in no plot"


def test_without_the_framework_the_blueprint_has_no_empty_risk_and_monitor_views(tmp_path):
    path = tmp_path / "plain.rrd"
    with FlightLog(path, "gatepilot-test", dependability=False) as fl:
        fl.set_time(0, 0.0)
        fl.log_image(np.zeros((64, 64, 3), np.uint8))
    kinds = {(cls, origin) for cls, origin, _ in blueprint_views(path)}
    assert ("TimeSeries", ENTITIES["position"]) in kinds and ("TimeSeries", ENTITIES["cmd_vx"]) in kinds
    assert not {("TimeSeries", ENTITIES["risk"]), ("TimeSeries", ENTITIES["monitors"])} & kinds


def test_dependability_risk_monitors_behaviour_lane_and_text(flight):
    static, rows = read_rrd(flight[0])
    commanded = list(range(TAKEOFF, FRAMES))
    assert static[ENTITIES["risk"]]["SeriesLines:names"] == ["total risk", "P(critical)", "P(collision)", "P(miss)",
                                                             "P(unresponsive)", "P(perception)"] == list(RISK_SERIES)
    assert static[ENTITIES["monitors"]]["SeriesLines:names"] == list(MONITOR_SERIES)
    assert len(MONITOR_SERIES) == len(MONITORS) and all(m in n for m, n in zip(MONITORS, MONITOR_SERIES))
    risks, monitors = rows[ENTITIES["risk"]], rows[ENTITIES["monitors"]]
    assert [r["frame"] for r in risks] == [r["frame"] for r in monitors] == commanded, "one row per tick"
    for i, rr_, mr in zip(commanded, risks, monitors):
        r = risk(i)
        assert rr_["Scalars:scalars"] == pytest.approx([r.total, r.p[CRITICAL], r.p["collision"], r.p["miss"],
                                                        r.p["unresponsive"], r.p["perception"]])
        assert mr["Scalars:scalars"] == pytest.approx([readout(i).p[m] for m in MONITORS])
    assert risks[1]["Scalars:scalars"][0] == pytest.approx(0.03 * 5 * 0.5), "total: the highest hazard risk"

    lane = [(r["frame"], r["StateChange:state"][0]) for r in rows[ENTITIES["behaviour"]]]
    assert lane == [(4, "fly"), (6, "cautious"), (7, "fly"), (8, "hover"), (10, "fly"), (11, "failsafe")]
    assert set(static[ENTITIES["behaviour"]]["StateConfiguration:values"]) == set(BEHAVIOURS)
    assert len(static[ENTITIES["behaviour"]]["StateConfiguration:colors"]) == len(BEHAVIOURS)

    text = [(r["frame"], r["TextLog:level"][0], r["TextLog:text"][0]) for r in rows[ENTITIES["dependability"]]]
    assert [(f, lvl) for f, lvl, _ in text] == [(4, "INFO"), (6, "WARN"), (7, "INFO"), (8, "WARN"), (10, "INFO"),
                                                (11, "ERROR")], f"on change of behaviour only: {text}"
    lines = {f: t for f, _, t in text}
    assert lines[6].startswith("cautious") and "slow: vx std 6 > 1" in lines[6], "the decision's text"
    assert lines[8].startswith("hover") and "hold: vx std 8 > 1" in lines[8]
    assert lines[11].startswith("failsafe") and "land" in lines[11]


def test_malformed_dependability_ticks_never_raise(tmp_path):
    errors = []
    path = tmp_path / "f.rrd"
    good = Tick("hover", Decision(np.zeros(4), "hold", ("risk 0.7",)), readout(1), risk(1), None, True)
    partial = Readout({m: 0.1 for m in MONITORS if m != "system"}, {})
    with FlightLog(path, "gatepilot-test", on_error=errors.append) as fl:
        fl.set_time(0, 0.0)
        fl.log_dependability(object())                                            # no fields at all
        fl.log_dependability(None)
        fl.log_dependability(Tick("fly", good.decision, partial, risk(1)))        # a monitor missing
        fl.log_dependability(Tick("dance", good.decision, readout(1), risk(1)))   # no such behaviour
        fl.log_dependability(Tick("fly", good.decision, readout(1), Risk({}, {})))   # no hazards
        fl.set_time(1, 0.05)
        fl.log_dependability(good)
    assert fl.rejected == {"dependability": 5} and len(errors) == 1 and "cannot log dependability" in errors[0]
    assert fl.failed is None
    seen = frames_by_entity(path)
    for key in ("risk", "monitors", "behaviour", "dependability"):
        assert seen[ENTITIES[key]] == {1}, f"{key}: only the good tick"


def test_path_storage_stays_linear_in_the_flight(tmp_path):
    """Re-logging the whole path costs O(n) points in all, not O(n^2): a 2-minute flight stays small."""
    path, n = tmp_path / "long.rrd", 600
    with FlightLog(path, "gatepilot-test") as fl:
        t0 = time.perf_counter()
        for i in range(n):
            fl.set_time(i, i / 15)
            fl.log_telemetry([math.cos(i / 50), math.sin(i / 50), -2.0], [0, 0, 0], "OFFBOARD", True)
        per_frame_s = (time.perf_counter() - t0) / n
    _, rows = read_rrd(path)
    lengths = [len(r["LineStrips3D:strips"][0]) for r in rows[ENTITIES["trajectory"]]]
    assert lengths[-1] == n
    assert sum(lengths) <= 40 * n, f"{sum(lengths)} path points logged for {n} frames"
    assert per_frame_s < 0.01, f"telemetry logging takes {per_frame_s * 1e3:.2f} ms per frame"


@pytest.mark.parametrize("bad", ["/dev/full", "/proc/gatepilot-no-such-dir/flight.rrd"])
def test_bad_path_is_reported_once_and_never_raises(bad):
    errors = []
    fl = FlightLog(bad, "gatepilot-test", on_error=errors.append)
    for i in range(3):
        fl.set_time(i, 0.05 * i)
        fl.log_image(np.zeros((8, 8, 3), np.uint8))
        fl.log_decision(Decision(np.zeros(4), "hold", ("camera stale",)), "offboard")
        fl.log_dependability(Tick("hover", Decision(np.zeros(4), "hold"), readout(i), risk(i)))
        fl.log_telemetry([0, 0, 0], [0, 0, 0], "HOLD", False)
        fl.log_track(circle_track())
        fl.log_event({"kind": "crash"})
    fl.close()
    assert len(errors) == 1 and fl.failed and not fl.enabled
    assert bad.split("/")[1] in errors[0]


def test_bad_input_is_counted_reported_once_and_the_log_goes_on(tmp_path):
    errors = []
    path = tmp_path / "f.rrd"
    fl = FlightLog(path, "gatepilot-test", on_error=errors.append)
    fl.set_time(0, 0.0)
    fl.log_image(np.zeros((4,), np.float32))          # not an image
    fl.set_time(1, 0.05)
    fl.log_image(np.zeros((4,), np.float32))
    fl.log_image(np.zeros((8, 8, 3), np.uint8))
    fl.log_decision(Decision(np.zeros(3), "pass"), "offboard")          # 3 commands
    fl.log_telemetry([0, 0], [0, 0, 0], "OFFBOARD", True)               # 2 coordinates
    fl.log_telemetry([np.nan] * 3, [np.nan] * 3, "OFFBOARD", True)      # no position yet: not drawn
    fl.log_prediction(object())
    fl.log_track(object())
    fl.log_event({"kind": "miss"}, position_ned="here")
    fl.log_truth([1.0])
    fl.close()
    assert fl.rejected == {"image": 2, "decision": 1, "telemetry": 1, "prediction": 1, "track": 1,
                           "event position": 1, "truth": 1}
    assert len(errors) == 7 and "cannot log image" in errors[0]
    assert fl.failed is None
    seen = frames_by_entity(path)
    assert seen[ENTITIES["image"]] == {1} and seen[ENTITIES["events"]] == {1}
    assert ENTITIES["vehicle"] not in seen and ENTITIES["trajectory"] not in seen


def test_absent_live_viewer_does_not_cut_the_file(tmp_path):
    errors = []
    path = tmp_path / "f.rrd"
    port = free_port()                                 # nothing listens there
    fl = FlightLog(path, "gatepilot-test", live_url=f"rerun+http://127.0.0.1:{port}/proxy", on_error=errors.append)
    for i in range(FRAMES):
        fl.set_time(i, 0.05 * i)
        fl.log_decision(Decision(np.zeros(4), "pass"), "offboard")
    fl.close()
    assert fl.failed is None
    assert frames_by_entity(path)[ENTITIES["cmd_vx"]] == set(range(FRAMES))
    assert all("live viewer" in e for e in errors)


@pytest.mark.timeout(60)
@pytest.mark.filterwarnings("ignore:RRD file has no footer")         # what `rerun --save` writes
def test_a_live_viewer_and_the_file_both_get_the_flight(tmp_path):
    """`[logging] live_url` beside the file: a viewer (here `rerun --save`, a headless one) sees the same frames
    and the static world, which it gets even when it connects after the track was logged."""
    port, live = free_port(), tmp_path / "live.rrd"
    viewer = subprocess.Popen([_rerun(), "--port", str(port), "--save", str(live)], preexec_fn=_sigint_stops,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        _wait_listening(port)
        path = tmp_path / "file.rrd"
        write_flight(path, live_url=f"rerun+http://127.0.0.1:{port}/proxy")
        for t in threading.enumerate():                  # the live stream is let go in the background
            if t.name == "flight-log-live-close":
                t.join(10)
    finally:
        viewer.send_signal(signal.SIGINT)
        viewer.wait(20)
    assert [r["frame"] for r in read_rrd(path)[1][ENTITIES["cmd_vx"]]] == list(range(FRAMES))
    for rrd in (path, live):
        static, rows = read_rrd(rrd)
        frames = [r["frame"] for r in rows[ENTITIES["cmd_vx"]]]
        assert frames and frames == list(range(frames[0], FRAMES)), f"{rrd}: from when it connected to the end"
        assert len(static[ENTITIES["gates"]]["Boxes3D:centers"]) == 4 * GATES, rrd
        assert static[ENTITIES["pinhole"]]["Pinhole:resolution"] == [[64.0, 64.0]], rrd
        assert len(rows[ENTITIES["trajectory"]][-1]["LineStrips3D:strips"][0]) == FRAMES, rrd


def _sigint_stops() -> None:
    """The viewer stops on SIGINT even when the suite runs as a background job (`make test &`), whose children
    inherit SIGINT ignored (it then never exited)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _rerun() -> str:
    exe = Path(sys.executable).parent / "rerun"
    return str(exe) if exe.exists() else "rerun"


def _wait_listening(port: int, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise RuntimeError(f"no viewer on port {port}")


def test_no_sink_is_a_quiet_no_op():
    fl = FlightLog(None, "gatepilot-test")
    fl.set_time(0, 0.0)
    fl.log_image(np.zeros((8, 8, 3), np.uint8))
    fl.log_track(circle_track())
    fl.log_event({"kind": "crash"})
    fl.log_dependability(object())
    fl.close()
    assert fl.failed is None and not fl.enabled and fl.rejected == {}



def _fly_frames(fl: FlightLog, frames: range, on_frame=lambda i: None) -> None:
    for i in frames:
        on_frame(i)
        fl.set_time(i, 0.05 * i)
        fl.log_image(np.full((8, 8, 3), i % 255, np.uint8))
        fl.log_decision(Decision(np.zeros(4), "pass"), "offboard")
        fl.log_telemetry([0.1 * i, 0, -2], [0, 0, 0], "OFFBOARD", True)
        fl.log_truth([0.1 * i, 0, -2])


def test_a_disk_filling_mid_flight_stops_the_file_complete_and_says_so_at_once(tmp_path):
    """Free space (from a stand-in for the disk's statvfs, since this test cannot fill a real disk safely)
    drops below MIN_FREE_BYTES at frame 50: reported at that check, never raised; frames up to it read back."""
    from companion.flight_log import BATCH_FRAMES, MIN_FREE_BYTES

    errors, at = [], {"frame": 0}
    fl = FlightLog(tmp_path / "f.rrd", "gatepilot-test", on_error=errors.append,
                   free_bytes=lambda _: 10 * MIN_FREE_BYTES if at["frame"] < 50 else MIN_FREE_BYTES - 1)
    _fly_frames(fl, range(100), lambda i: at.update(frame=i))
    assert len(errors) == 1 and "MiB free" in errors[0] and not fl.enabled, errors
    reported_at = 60                           # the first check (every BATCH_FRAMES frames) after frame 50
    assert reported_at % BATCH_FRAMES == 0
    fl.close()
    seen = frames_by_entity(tmp_path / "f.rrd")
    images = seen[ENTITIES["image"]]
    assert set(range(reported_at - 1)) <= images and max(images) < reported_at, sorted(images)[-5:]


def test_a_log_disk_with_too_little_room_is_refused_before_the_flight(tmp_path):
    from companion.flight_log import MIN_FREE_BYTES

    errors = []
    fl = FlightLog(tmp_path / "f.rrd", "gatepilot-test", on_error=errors.append, free_bytes=lambda _: MIN_FREE_BYTES // 2)
    _fly_frames(fl, range(5))
    fl.close()
    assert len(errors) == 1 and "16.0 MiB free" in errors[0] and not (tmp_path / "f.rrd").exists()


def test_a_real_tmpfs_filled_by_another_writer_mid_flight(tmp_path):
    """The same on a real, small file system (tmpfs, needs mount rights; skipped where there are none)."""
    import subprocess

    from companion.flight_log import MIN_FREE_BYTES

    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={MIN_FREE_BYTES + 8 * 2**20}", "tmpfs", str(disk)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        errors = []
        fl = FlightLog(disk / "f.rrd", "gatepilot-test", on_error=errors.append)

        def filler(i: int) -> None:
            if i == 30:                        # another process takes most of the room
                (disk / "filler").write_bytes(b"\0" * (12 * 2**20))
        _fly_frames(fl, range(80), filler)
        fl.close()
        assert len(errors) == 1 and "MiB free" in errors[0], errors
        images = frames_by_entity(disk / "f.rrd")[ENTITIES["image"]]
        assert set(range(30)) <= images and max(images) < 40
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)
