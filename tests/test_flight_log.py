"""FlightLog writes a complete .rrd that Rerun reads back; a broken log never raises into the flight."""
import socket
from collections import defaultdict
from dataclasses import dataclass

import numpy as np
import pytest
import rerun as rr

from companion.flight_log import ENTITIES, FlightLog
from companion.gating import Decision

FRAMES = 5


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


def write_flight(path) -> None:
    rng = np.random.default_rng(3)
    with FlightLog(path, "gatepilot-test") as fl:
        for i in range(FRAMES):
            fl.set_time(i, 0.05 * i)
            fl.log_image(rng.integers(0, 256, (64, 64, 3), dtype=np.uint8))
            fl.log_prediction(prediction(rng))
            verdict = "pass" if i % 2 else "slow"
            fl.log_decision(Decision(np.array([1.0, 0, 0, 0.1]), verdict, () if i % 2 else ("vx std 2 > 1",)))
            fl.log_telemetry([i, 0.5 * i, -2.0], [0.0, -5.0, 90.0], "OFFBOARD", True)
            if i == 3:
                fl.log_event({"stamp_ns": 150_000_000, "kind": "gate", "index": 0})
        assert fl.failed is None


def frames_by_entity(path) -> dict[str, set[int]]:
    out: dict[str, set[int]] = defaultdict(set)
    for chunk in rr.chunk.RrdReader(path).stream().to_chunks():
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        out[chunk.entity_path.lstrip("/")] |= set(batch.column("frame").to_pylist())
    return out


def test_every_frame_has_every_entity(tmp_path):
    path = tmp_path / "runs" / "flight.rrd"          # the directory is created
    write_flight(path)
    seen = frames_by_entity(str(path))
    per_frame = ["image", "latent", "gate", "mean", "std", "aleatoric", "epistemic", "setpoint", "verdict",
                 "position", "attitude", "vehicle", "trajectory"]
    for key in per_frame:
        assert seen[ENTITIES[key]] == set(range(FRAMES)), f"{ENTITIES[key]} missing frames"
    assert seen[ENTITIES["events"]] == {3}
    assert seen[ENTITIES["status"]] == {0}, "mode/armed text only on change"


def test_content_reads_back(tmp_path):
    path = tmp_path / "flight.rrd"
    write_flight(path)
    chunks = {c.entity_path.lstrip("/"): c for c in rr.chunk.RrdReader(str(path)).stream().to_chunks()
              if not c.is_static}
    image = chunks[ENTITIES["image"]].to_record_batch()
    media = [c for c in image.schema.names if c.endswith("media_type")][0]
    assert set(image.column(media).to_pylist()[0]) == {"image/jpeg"}, "camera frames are stored as JPEG"
    mean = chunks[ENTITIES["mean"]].to_record_batch()
    col = [c for c in mean.schema.names if c.endswith("scalars")][0]
    assert all(len(v) == 4 for v in mean.column(col).to_pylist()), "one entity, 4 scalars per frame"
    verdict = chunks[ENTITIES["verdict"]].to_record_batch()
    text = [c for c in verdict.schema.names if c.endswith(":text")][0]
    flat = [t for row in verdict.column(text).to_pylist() for t in row]
    assert "slow: vx std 2 > 1" in flat and "pass" in flat
    sim = set(mean.column("sim_time").to_pylist())
    assert len(sim) == FRAMES, "sim_time timeline is set per frame"


@pytest.mark.parametrize("bad", ["/dev/full", "/proc/gatepilot-no-such-dir/flight.rrd"])
def test_bad_path_is_reported_once_and_never_raises(bad):
    errors = []
    fl = FlightLog(bad, "gatepilot-test", on_error=errors.append)
    for i in range(3):
        fl.set_time(i, 0.05 * i)
        fl.log_image(np.zeros((8, 8, 3), np.uint8))
        fl.log_decision(Decision(np.zeros(4), "hold", ("camera stale",)))
        fl.log_telemetry([0, 0, 0], [0, 0, 0], "HOLD", False)
    fl.close()
    assert len(errors) == 1 and fl.failed and not fl.enabled
    assert bad.split("/")[1] in errors[0]


def test_bad_input_is_reported_once_and_the_log_goes_on(tmp_path):
    errors = []
    path = tmp_path / "f.rrd"
    fl = FlightLog(path, "gatepilot-test", on_error=errors.append)
    fl.set_time(0, 0.0)
    fl.log_image(np.zeros((4,), np.float32))          # not an image
    fl.set_time(1, 0.05)
    fl.log_image(np.zeros((4,), np.float32))
    fl.log_image(np.zeros((8, 8, 3), np.uint8))
    fl.close()
    assert len(errors) == 1 and "cannot log image" in errors[0]
    assert fl.failed is None
    assert frames_by_entity(str(path))[ENTITIES["image"]] == {1}


def test_absent_live_viewer_does_not_cut_the_file(tmp_path):
    errors = []
    path = tmp_path / "f.rrd"
    port = free_port()                                 # nothing listens there
    fl = FlightLog(path, "gatepilot-test", live_url=f"rerun+http://127.0.0.1:{port}/proxy", on_error=errors.append)
    for i in range(FRAMES):
        fl.set_time(i, 0.05 * i)
        fl.log_decision(Decision(np.zeros(4), "pass"))
    fl.close()
    assert fl.failed is None
    assert frames_by_entity(str(path))[ENTITIES["verdict"]] == set(range(FRAMES))
    assert all("live viewer" in e for e in errors)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_no_sink_is_a_quiet_no_op():
    fl = FlightLog(None, "gatepilot-test")
    fl.set_time(0, 0.0)
    fl.log_image(np.zeros((8, 8, 3), np.uint8))
    fl.close()
    assert fl.failed is None and not fl.enabled
