"""Weights + model cards: round trip, sha256 and shape checks, shipped weights."""
import json

import numpy as np
import pytest
import torch

from models import navigation as nav
from models import networks as nw
from models import weights as wt


def save_all(d, members=5):
    torch.manual_seed(0)
    nets = {"cmvae": nw.CMVAE(decoder="small"), "ensemble": nw.EnsemblePolicy(members),
            "probabilistic": nw.ProbabilisticPolicy(), "deterministic": nw.DeterministicPolicy()}
    configs = {"cmvae": {"dropout_rate": 0.2, "dropout_at": ["trunk"]}, "ensemble": {"members": members},
               "probabilistic": {}, "deterministic": {}}
    for kind, net in nets.items():
        state = wt.cmvae_state(net) if kind == "cmvae" else net.state_dict()
        wt.save_weights(state, d / f"{kind}.pt", {"kind": kind, "config": configs[kind], "seed": 3, "epochs": 1,
                                                   "validation": {"ece": 0.01}, "training_time_s": 1.0})
    return nets


def test_round_trip_with_card(tmp_path):
    nets = save_all(tmp_path)
    card = json.loads((tmp_path / "ensemble.json").read_text())
    for key in ("sha256", "tensors", "hardware", "seed", "epochs", "validation", "training_time_s", "written"):
        assert key in card
    assert card["sha256"] == wt.sha256(tmp_path / "ensemble.pt")
    loaded = wt.load_networks(tmp_path)
    assert not any(k.startswith("decoder.") for k in loaded["cmvae"].state_dict())   # decoder not shipped
    for k, v in nets["ensemble"].state_dict().items():
        assert torch.equal(loaded["ensemble"].state_dict()[k], v)
    img = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    a = nav.load_model("M0", tmp_path, seed=5).predict(img)
    b = nav.build_model("M0", nets["cmvae"].eval(), nets["ensemble"], None, None, seed=5).predict(img)
    np.testing.assert_allclose(a.means, b.means, atol=1e-6)


def test_corrupted_file_is_refused_naming_it(tmp_path):
    save_all(tmp_path)
    p = tmp_path / "probabilistic.pt"
    raw = bytearray(p.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    p.write_bytes(bytes(raw))
    with pytest.raises(wt.WeightsError, match=r"probabilistic\.pt.*sha256"):
        nav.load_model("M4", tmp_path)


def test_missing_files_name_the_file(tmp_path):
    save_all(tmp_path)
    (tmp_path / "deterministic.json").unlink()
    with pytest.raises(wt.WeightsError, match=r"deterministic\.json: model card missing"):
        nav.load_model("M3", tmp_path)
    (tmp_path / "ensemble.pt").unlink()
    with pytest.raises(wt.WeightsError, match=r"ensemble\.pt: weights file missing"):
        nav.load_model("M1", tmp_path)
    (tmp_path / "cmvae.json").write_text("{not json")
    with pytest.raises(wt.WeightsError, match=r"cmvae\.json: model card is not valid JSON"):
        nav.load_model("M4", tmp_path)


def test_shapes_that_do_not_fit_are_refused(tmp_path):
    save_all(tmp_path, members=3)
    card = json.loads((tmp_path / "ensemble.json").read_text())
    card["config"]["members"] = 5                    # card and file disagree with the network it builds
    (tmp_path / "ensemble.json").write_text(json.dumps(card))
    with pytest.raises(wt.WeightsError, match="does not fit a EnsemblePolicy"):
        nav.load_model("M2", tmp_path)


@pytest.mark.parametrize("kind, config, message", [
    ("cmvae", {"dropout_at": 5}, "dropout_at must be a list of trunk, head, got 5"),
    ("cmvae", {"dropout_at": ["neck"]}, "dropout_at: unknown place 'neck'; allowed: trunk, head"),
    ("cmvae", {"dropout_rate": "0.2"}, "dropout_rate must be a number, got '0.2'"),
    ("cmvae", {"dropout_rate": 1.5}, "dropout_rate must be in [0, 1), got 1.5"),
    ("ensemble", {"members": "five"}, "members must be an integer in [1, 64], got 'five'"),
    ("ensemble", {"members": 1000000}, "members must be an integer in [1, 64]"),
])
def test_a_card_config_that_builds_no_network_is_refused_naming_the_card_and_field(tmp_path, kind, config, message):
    """Before: a TypeError traceback (every command), a message naming neither file nor field, or minutes of
    building a million-member ensemble before its shapes failed."""
    save_all(tmp_path)
    card = json.loads((tmp_path / f"{kind}.json").read_text())
    card["config"] = config
    (tmp_path / f"{kind}.json").write_text(json.dumps(card))
    with pytest.raises(wt.WeightsError) as e:
        nav.load_model("M2", tmp_path)
    assert f"{kind}.json: model card config: {message}" in str(e.value)


def test_shipped_weights_load_and_are_small():
    if not (wt.DEFAULT_DIR / "cmvae.pt").is_file():
        pytest.skip("no shipped weights yet (python -m models train perception / control)")
    total = sum(p.stat().st_size for p in wt.DEFAULT_DIR.iterdir())
    assert total < 30e6
    img = np.zeros((64, 64, 3), np.uint8)
    calibrated = json.loads((wt.DEFAULT_DIR / wt.CALIBRATION).read_text())["models"]
    for name in nav.MODEL_NAMES:
        model = nav.load_model(name)
        assert np.isfinite(model.predict(img).mean).all()
        # recalibrated (README "Calibration") on the weights shipped beside it; M3 keeps its variances
        want = tuple(calibrated[name]["variance_scale"]) if name != "M3" else (1.0,) * 4
        assert model.config.variance_scale == want, name


def test_load_model_backends_agree_on_the_round_trip(tmp_path):
    save_all(tmp_path)
    img = np.random.default_rng(1).integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    backends = ["torch"] + (["onnx"] if nav.onnxruntime_available() else [])
    preds = {b: nav.load_model("M0", tmp_path, seed=2, backend=b) for b in backends}
    assert nav.load_model("M4", tmp_path).backend == nav.resolve_backend("auto")
    ref = nav.load_model("M0", tmp_path, seed=2, backend="torch")
    want = ref.predict_tensors(nav.images_to_tensor(img))
    for b, m in preds.items():
        p = m.predict(img)
        for k in nav.FIELDS:
            np.testing.assert_allclose(getattr(p, k), want[k].numpy(), atol=1e-5, rtol=1e-5, err_msg=f"{b} {k}")
    with pytest.raises(ValueError, match="backend must be one of"):
        nav.load_model("M0", tmp_path, backend="gpu")


def test_a_calibration_file_scales_its_models_variances_and_is_refused_for_other_weights(tmp_path):
    nets = save_all(tmp_path)
    cards = wt.load_networks(tmp_path, calibrated=False)["cards"]
    wt.write_calibration(tmp_path, {"M4": [0.5, 0.5, 2.0, 1.0]}, cards, {"data": {"seed": 100}})
    img = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    m4 = nav.load_model("M4", tmp_path, seed=2)
    assert m4.config.variance_scale == (0.5, 0.5, 2.0, 1.0)
    plain = nav.build_model("M4", nets["cmvae"].eval(), None, nets["probabilistic"], None, seed=2).predict(img)
    np.testing.assert_allclose(m4.predict(img).variances, plain.variances * np.float32([0.5, 0.5, 2.0, 1.0]),
                               rtol=1e-5)
    assert nav.load_model("M0", tmp_path).config.variance_scale == (1.0,) * 4       # not calibrated: as trained
    # retrained probabilistic weights: M4's scale no longer applies, and loading says what to do
    wt.save_weights(nw.ProbabilisticPolicy().state_dict(), tmp_path / "probabilistic.pt",
                    {"kind": "probabilistic", "config": {}})
    with pytest.raises(wt.WeightsError, match=r"calibration\.json: M4's variance scale was fitted on other "
                                              r"weights.*python -m models calibrate"):
        nav.load_model("M4", tmp_path)
    nav.load_model("M0", tmp_path)                     # M0's weights are those the file does not speak of
    (tmp_path / "calibration.json").write_text('{"models": {"M4": {"variance_scale": [1, -1, 1, 1]}}}')
    with pytest.raises(wt.WeightsError, match=r"calibration\.json: not a calibration file"):
        nav.load_model("M4", tmp_path)
    (tmp_path / "calibration.json").write_text('{"models": {"M4": {"variance_scale": [1, -1, 1, 1], '
                                               '"fitted_on": {}}}}')
    with pytest.raises(wt.WeightsError, match="M4's variance_scale must be 4 positive numbers"):
        nav.load_model("M4", tmp_path)


def test_the_shipped_latent_says_whether_a_gate_is_in_view():
    """The shipped CMVAE's no-gate dim (models.networks.NO_GATE_DIM), on frames rendered from random poses over a
    validation track: positive where no gate is in view, negative where one is, for most frames."""
    from experiments.campaign.trial import trial_track
    from sim_bridge.camera import Renderer
    card = wt.read_card(wt.DEFAULT_DIR / "cmvae.pt")
    assert card["no_gate_dim"]["dim"] == nw.NO_GATE_DIM and card["no_gate_dim"]["recall"] > 0.98
    cmvae, _ = wt.load_network(wt.DEFAULT_DIR / "cmvae.pt")
    track = trial_track(1, 100)
    renderer = Renderer(track, seed=0)
    rng = np.random.default_rng(0)
    centres = np.array([g.center_ned for g in track.gates])
    frames = {True: [], False: []}
    while min(len(v) for v in frames.values()) < 40:
        pos = centres[rng.integers(len(centres))] + [*rng.uniform(-6, 6, 2), rng.uniform(-0.5, 0.5)]
        yaw = rng.uniform(-np.pi, np.pi)
        quat = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
        seen = bool(renderer.visible_gates(pos, quat))
        if len(frames[seen]) < 40:
            frames[seen].append(renderer.render(pos, quat))
    with torch.no_grad():
        z = {seen: cmvae.encoder.encode(nav.images_to_tensor(np.stack(f)), 1, mc_dropout=False)[0][:, 0,
                                                                                                   nw.NO_GATE_DIM]
             for seen, f in frames.items()}
    # measured: all 40 without a gate positive, 37 of 40 with one negative (a gate's edge at the image border
    # counts as in view); with the CMVAE before the no-gate dim (recipe H) none of the 40 without a gate was
    # positive
    assert (z[False] > 0).float().mean() >= 0.9 and (z[True] < 0).float().mean() >= 0.8
