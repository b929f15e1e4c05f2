"""D_p / D_c generation through sim_bridge's renderer, expert and vehicle: labels, determinism, resuming."""
import math

import numpy as np
import pytest

from experiments import datagen as data
from models import datasets

pytest.importorskip("sim_bridge.expert")
from sim_bridge.camera import Renderer, quat_to_matrix  # noqa: E402
from sim_bridge.world import Gate, Track  # noqa: E402

LOW, HIGH = np.array([-1, -3, -3, -1]), np.array([7, 3, 3, 1])


def test_perception_samples_match_their_labels():
    cfg = data.PerceptionData(randomization=False)
    d = data.perception_chunk(cfg, 3, 0, 24)
    assert d["images"].shape == (24, 64, 64, 3) and d["images"].dtype == np.uint8
    r, th, ps, phi = d["gate"].T
    a = math.radians(90 * 0.85) / 2
    assert (0.1 <= r).all() and (r <= 20).all() and (abs(th) <= a + 1e-6).all()
    assert (abs(ps - math.pi / 2) <= a + 1e-6).all() and (phi <= 0).all() and (phi >= -math.pi).all()
    assert ((-d["pose"][:, 2] >= 2) & (-d["pose"][:, 2] <= 3)).all()
    for i in range(24):                                 # the label puts a gate where the camera sees one
        pos, quat = d["pose"][i, :3], d["pose"][i, 3:]
        rel = r[i] * np.array([math.cos(th[i]) * math.sin(ps[i]), math.sin(th[i]) * math.sin(ps[i]), math.cos(ps[i])])
        yaw = math.atan2(2 * (quat[0] * quat[3] + quat[1] * quat[2]), 1 - 2 * (quat[2] ** 2 + quat[3] ** 2))
        gate = Gate(tuple(pos + quat_to_matrix(quat) @ rel), yaw + phi[i] + math.pi / 2)
        ren = Renderer(Track(gates=(gate,)))
        assert ren.visible_gates(pos, quat) == [0]
        assert ren.gate_mask(pos, quat).any() or r[i] < 1.0    # closer, the view may be all opening
    again = data.perception_chunk(cfg, 3, 0, 24)
    assert np.array_equal(again["images"], d["images"]) and np.array_equal(again["gate"], d["gate"])


def test_generation_resumes_and_refuses_another_config(tmp_path):
    cfg = data.PerceptionData(count=20, chunk=10)
    data.generate_perception(tmp_path / "a", cfg, seed=1, progress=False, workers=2)
    first = datasets.load_chunks(tmp_path / "a" / "perception")
    (tmp_path / "a" / "perception" / "chunk_00001.npz").unlink()
    data.generate_perception(tmp_path / "a", cfg, seed=1, progress=False, workers=1)
    again = datasets.load_chunks(tmp_path / "a" / "perception")
    assert np.array_equal(first["images"], again["images"]) and len(again["images"]) == 20
    with pytest.raises(ValueError, match="another config or seed"):
        data.generate_perception(tmp_path / "a", cfg, seed=2, progress=False)
    data.generate_perception(tmp_path / "b", cfg, seed=1, progress=False, workers=1)   # the pool changes nothing
    alone = datasets.load_chunks(tmp_path / "b" / "perception")
    assert all(np.array_equal(first[k], alone[k]) for k in first)
    assert len(np.unique(first["images"].reshape(20, -1), axis=0)) == 20


@pytest.mark.parametrize("vehicle", ["kinematic", "jsbsim"])
def test_control_flights_give_expert_labels_and_recoveries(vehicle):
    cfg = data.ControlData(vehicle=vehicle, recovery_every_s=1.5)
    d = data.control_chunk(cfg, 0, 2, 240)
    assert d["images"].shape == (240, 64, 64, 3) and d["commands"].shape == (240, 4)
    assert (d["commands"] >= LOW - 1e-6).all() and (d["commands"] <= HIGH + 1e-6).all()
    assert d["commands"][:, 0].mean() > 1.0                  # flying forward along the track
    assert d["recovery"].any() and not d["recovery"].all()
    assert (d["lap"] >= 20_000).all()                         # lap ids unique per chunk
    assert (-d["pose"][:, 2] > 0.3).all()
    assert (d["visible"] >= 1).mean() > 0.5


def test_subsets_have_the_gate_counts_they_claim(tmp_path):
    cfg = data.ControlData(vehicle="kinematic")
    data.generate_subsets(tmp_path, cfg, seed=0, size=6, progress=False)
    subs = datasets.load_subsets(tmp_path)
    assert set(subs) == {"one", "none", "several"}
    for name, want in (("one", lambda v: v == 1), ("none", lambda v: v == 0), ("several", lambda v: v >= 2)):
        z = np.load(tmp_path / "subsets" / f"{name}.npz")
        assert len(z["images"]) == 6 and all(want(v) for v in z["visible"])
    data.generate_subsets(tmp_path, data.ControlData(vehicle="kinematic", count=7), seed=0, size=6)  # D_c's size
    with pytest.raises(ValueError, match="another config or seed"):      # were returned as they were
        data.generate_subsets(tmp_path, cfg, seed=5, size=6, progress=False)


def test_a_dagger_round_is_resumed_only_with_the_weights_that_flew_it(tmp_path, monkeypatch):
    import json

    from models.weights import DEFAULT_DIR, folder_digest
    cfg = data.ControlData(vehicle="kinematic", driver="M4", round=1, count=20, chunk=10)
    folder = data.generate_control(tmp_path, cfg, seed=0, progress=False, workers=1)
    assert json.loads((folder / "meta.json").read_text())["driver_weights"] == folder_digest(DEFAULT_DIR)
    (folder / "chunk_00001.npz").unlink()                     # cut off
    monkeypatch.setattr(data, "folder_digest", lambda d: {"ensemble": "other weights"})
    with pytest.raises(ValueError, match="another config or seed.*driver_weights"):
        data.generate_control(tmp_path, cfg, seed=0, progress=False, workers=1)


def test_flight_frames_carry_the_next_gates_pose_as_dp_labels_it():
    rng = np.random.default_rng(1)                      # gate_label gives D_p's own poses their own labels
    d = data._perception_draws(data.PerceptionData(), rng, 40)
    for i in range(40):
        gate = Gate(tuple(d["center"][i]), d["yaw"][i] + d["phi"][i] + math.pi / 2)
        want = [d["r"][i], d["th"][i], d["ps"][i], d["phi"][i]]
        assert np.allclose(data.gate_label(gate, d["pos"][i], d["quat"][i]), want, atol=1e-5)
    cfg = data.ControlData(vehicle="kinematic")
    f = data.flight_perception_chunk(cfg, 0, 1, 120)
    assert set(f) == {"images", "gate", "pose"} and f["images"].shape == (120, 64, 64, 3)
    assert all(data.gate_in_range(g) for g in f["gate"])          # inside the gate head's ranges
    assert np.median(f["gate"][:, 0]) < 8.0                       # the gates a pilot meets: near, ahead
    assert np.array_equal(data.flight_perception_chunk(cfg, 0, 1, 120)["images"], f["images"])
    assert "gate" not in data.control_chunk(cfg, 0, 1, 20)         # D_c's chunks keep their format
    with pytest.raises(ValueError, match="expert alone"):
        data.generate_flight_perception("unused", data.ControlData(driver="M0", driver_p=0.5))
