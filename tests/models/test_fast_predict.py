"""The fast predict paths (ONNX Runtime graph, folded torch) give the reference's numbers and its samples.

The reference is NavigationModel.predict_tensors: the same noise step by step through the networks' own modules.
Tolerance: |fast - reference| <= 1e-5 + 1e-5 * |reference| on every field (float32 rounding: conv summation
order, batch norm folded, denormalisations folded into the last layers).
"""
import math

import numpy as np
import pytest
import torch

from models import navigation as nav
from models import networks as nw
from models import weights as wt

ATOL = RTOL = 1e-5
BACKENDS = ["torch"] + (["onnx"] if nav.onnxruntime_available() else [])
SHIPPED = (wt.DEFAULT_DIR / "cmvae.pt").is_file()


def random_nets(dropout_at=("trunk",), rate=0.2):
    torch.manual_seed(0)
    cm = nw.CMVAE(nw.EncoderConfig(rate, dropout_at), decoder=None)
    with torch.no_grad():                      # non-trivial batch-norm statistics, so folding them is tested
        for mod in cm.modules():
            if isinstance(mod, torch.nn.BatchNorm2d):
                mod.running_mean.uniform_(-0.5, 0.5)
                mod.running_var.uniform_(0.5, 2.0)
                mod.weight.uniform_(0.5, 1.5)
                mod.bias.uniform_(-0.2, 0.2)
    return cm.eval(), nw.EnsemblePolicy(5), nw.ProbabilisticPolicy(), nw.DeterministicPolicy()


@pytest.fixture(scope="module")
def nets():
    return random_nets()


@pytest.fixture(scope="module")
def shipped():
    if not SHIPPED:
        pytest.skip("no shipped weights")
    n = wt.load_networks()
    return n["cmvae"], n["ensemble"], n["probabilistic"], n["deterministic"]


@pytest.fixture(scope="module")
def frames():
    return np.random.default_rng(4).integers(0, 256, (3, 64, 64, 3), dtype=np.uint8)


def assert_close_to_reference(fast: nav.NavigationModel, ref: nav.NavigationModel, image: np.ndarray):
    p = fast.predict(image)
    want = ref.predict_tensors(nav.images_to_tensor(nav.check_images(image)))
    for k in nav.FIELDS:
        got, exp = getattr(p, k), want[k].numpy()
        exp = exp if image.ndim == 4 else exp[0]
        assert got.shape == exp.shape and got.dtype == np.float32, k
        np.testing.assert_allclose(got, exp, atol=ATOL, rtol=RTOL, err_msg=f"{fast.name} {fast.backend} {k}")


def pair(name, nets, backend, seed=11, **kw):
    """A fast model and a reference model on the same seed: they draw the same noise frame by frame."""
    return (nav.build_model(name, *nets, seed=seed, backend=backend, **kw),
            nav.build_model(name, *nets, seed=seed, backend="torch", **kw))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", nav.MODEL_NAMES)
def test_fast_path_matches_the_reference_on_several_frames(name, backend, nets, frames):
    fast, ref = pair(name, nets, backend)
    for image in (*frames, frames):                                  # three frames, then the three as a batch
        assert_close_to_reference(fast, ref, image)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", nav.MODEL_NAMES)
def test_fast_path_matches_the_reference_with_the_shipped_weights(name, backend, shipped, frames):
    fast, ref = pair(name, shipped, backend)
    for image in (*frames, frames):
        assert_close_to_reference(fast, ref, image)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("places", [("head",), ("trunk", "head")])
def test_other_dropout_places_and_z_equal_mu(backend, places, frames):
    nets = random_nets(places, 0.3)
    for name, kw in (("M0", {}), ("M0", {"sample_latent": False}), ("M1", {"sample_latent": False})):
        fast, ref = pair(name, nets, backend, **kw)
        for image in (frames[0], frames):
            assert_close_to_reference(fast, ref, image)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_variance_scale_multiplies_the_component_variances_alone(backend, nets, frames):
    """Recalibration (`python -m models calibrate`): each command's component variances times its factor on
    every path, the means and the ensemble's spread of them untouched, the same samples for the same seed."""
    scale = (0.5, 2.0, 1.0, 0.25)
    for name in ("M0", "M4"):
        plain = nav.build_model(name, *nets, seed=3, backend=backend).predict(frames)
        fast, ref = pair(name, nets, backend, seed=3, variance_scale=scale)
        assert_close_to_reference(fast, ref, frames)
        fast.reseed(3)
        p = fast.predict(frames)
        np.testing.assert_array_equal(p.means, plain.means)
        np.testing.assert_array_equal(p.epistemic, plain.epistemic)
        np.testing.assert_allclose(p.variances, plain.variances * np.float32(scale), rtol=1e-6)
        np.testing.assert_allclose(p.aleatoric, plain.aleatoric * np.float32(scale), rtol=1e-5)
    with pytest.raises(ValueError, match="variance_scale must be 4 positive finite floats"):
        nav.build_model("M0", *nets, variance_scale=(1.0, 0.0, 1.0, 1.0))


@pytest.mark.parametrize("backend", BACKENDS)
def test_same_seed_same_samples_and_reseed_restarts(backend, nets, frames):
    a = nav.build_model("M0", *nets, seed=5, backend=backend)
    b = nav.build_model("M0", *nets, seed=5, backend=backend)
    first = [a.predict(f) for f in frames]
    for f, p in zip(frames, first):
        q = b.predict(f)
        for k in nav.FIELDS:
            np.testing.assert_array_equal(getattr(p, k), getattr(q, k), err_msg=k)
    again = a.predict(frames[0])
    assert not np.allclose(again.latent, first[0].latent)            # the stream moved on: new masks, new eps
    a.reseed(5)
    np.testing.assert_array_equal(a.predict(frames[0]).means, first[0].means)
    c = nav.build_model("M0", *nets, seed=6, backend=backend)
    assert not np.allclose(c.predict(frames[0]).means, first[0].means)


def test_noise_drawn_ahead_is_the_stream_without_it(nets, frames):
    """The daemon draws the next frame's noise once its setpoint is out: predict() then draws nothing, and a
    flight's samples are those it gets without (single frames, a batch, a reseed in between)."""
    plain, ahead = (nav.build_model("M0", *nets, seed=3) for _ in range(2))
    for x in (frames[0], frames[1], frames[:2], frames[2], frames, frames[0]):
        ahead.draw_ahead()
        if x.ndim == 3:
            state = ahead._rng.bit_generator.state
            got = ahead.predict(x)
            assert ahead._rng.bit_generator.state == state                 # nothing drawn on the critical path
        else:
            got = ahead.predict(x)
        want = plain.predict(x)
        for k in nav.FIELDS:
            np.testing.assert_array_equal(getattr(got, k), getattr(want, k), err_msg=k)
    ahead.draw_ahead()                  # the reference takes the bits themselves: the stream goes back for it
    x = nav.images_to_tensor(frames[:1])
    np.testing.assert_array_equal(ahead.predict_tensors(x)["latent"].numpy(), plain.predict_tensors(x)["latent"].numpy())
    ahead.draw_ahead()
    ahead.reseed(3)
    plain.reseed(3)
    np.testing.assert_array_equal(ahead.predict(frames[0]).latent, plain.predict(frames[0]).latent)


def test_backends_give_the_same_samples_for_the_same_seed(nets, frames):
    models = [nav.build_model("M0", *nets, seed=9, backend=b) for b in BACKENDS]
    preds = [m.predict(frames[:2]) for m in models]
    for other in preds[1:]:
        for k in nav.FIELDS:
            np.testing.assert_allclose(getattr(other, k), getattr(preds[0], k), atol=ATOL, rtol=RTOL, err_msg=k)
    bits, eps = nav.build_model("M0", *nets, seed=9).draw_noise(2)
    assert bits.shape == (2, 32, 512) and bits.dtype == np.int32 and eps.shape == (2, 32, 10)
    kept = (bits >= nav.keep_threshold(0.2)).mean()
    assert abs(kept - 0.8) < 0.01                                     # 32768 draws: sd 0.0022


def test_keep_threshold_is_exact_to_32_bits():
    for rate in (0.0, 0.2, 0.5, 0.9):
        t = nav.keep_threshold(rate)
        p_keep = (2 ** 31 - t) / 2 ** 32
        assert abs(p_keep - (1 - rate)) <= 2 ** -32
    assert nav.keep_threshold(0.0) == -(2 ** 31)                      # rate 0 keeps everything


@pytest.mark.parametrize("backend", BACKENDS)
def test_inputs_the_camera_and_the_evaluation_send(backend, nets, frames):
    m = nav.build_model("M2", *nets, backend=backend)
    frame = frames[0].copy()
    frame.setflags(write=False)                                       # camera frames are read-only views
    wide = np.zeros((64, 128, 3), np.uint8)
    wide[:, ::2] = frames[1]
    for image in (frame, wide[:, ::2], np.asfortranarray(frames[2])):  # read-only, strided, Fortran order
        ref = nav.build_model("M2", *nets, backend="torch")
        m.reseed(0)
        assert_close_to_reference(m, ref, image)
    p = m.predict(frames)
    assert p.latent.shape == (3, 1, 10) and p.means.shape == (3, 5, 4) and p.gate_pose.shape == (3, 4)
    q = m.predict(np.repeat(np.repeat(frames[0], 2, 0), 2, 1))       # 128x128: resized by area
    assert q.mean.shape == (4,)


@pytest.mark.skipif("onnx" not in BACKENDS, reason="onnxruntime not installed")
def test_one_frame_runs_on_one_thread_and_a_batch_on_the_thread_count(nets, frames):
    before = torch.get_num_threads()
    try:
        nav.set_threads(1)
        m = nav.build_model("M0", *nets, seed=3, backend="onnx")
        one = m.predict(frames[0])
        nav.set_threads(2)
        m.reseed(3)
        two = m.predict(frames[0])
        assert set(m._runner.sessions) == {1}
        np.testing.assert_array_equal(two.means, one.means)          # a flight does not depend on the count
        assert m.predict(frames).means.shape == (len(frames), 160, 4)
        assert set(m._runner.sessions) == {1, 2}
    finally:
        torch.set_num_threads(before)


def test_backend_choice_is_documented_and_checked(nets, monkeypatch):
    assert nav.resolve_backend("torch") == "torch"
    assert nav.resolve_backend("auto") == ("onnx" if nav.onnxruntime_available() else "torch")
    assert nav.build_model("M4", *nets).backend == nav.resolve_backend("auto")
    with pytest.raises(ValueError, match="backend must be one of"):
        nav.build_model("M4", *nets, backend="tensorrt")
    monkeypatch.setattr(nav, "onnxruntime_available", lambda: False)
    assert nav.resolve_backend("auto") == "torch"                     # the fallback: eager torch
    with pytest.raises(ValueError, match="pip install onnxruntime"):
        nav.resolve_backend("onnx")


@pytest.mark.parametrize("backend", BACKENDS)
def test_non_finite_outputs_raise_naming_the_field(backend, frames):
    torch.manual_seed(0)
    cm = nw.CMVAE(decoder=None)
    with torch.no_grad():
        cm.encoder.fc3.bias[0] = float("nan")
    m = nav.build_model("M4", cm, None, nw.ProbabilisticPolicy(), None, backend=backend)
    with pytest.raises(FloatingPointError, match="non-finite latent"):
        m.predict(frames[0])


@pytest.mark.parametrize("backend", BACKENDS)
def test_weights_are_taken_when_the_model_is_built(backend, frames):
    nets = random_nets()
    m = nav.build_model("M4", *nets, seed=1, backend=backend)
    before = m.predict(frames[0]).mean
    with torch.no_grad():
        nets[2].net[0].bias.add_(1.0)                                 # a later change to the policy...
    m.reseed(1)
    np.testing.assert_array_equal(m.predict(frames[0]).mean, before)  # ...is not seen; a new model sees it
    fresh = nav.build_model("M4", *nets, seed=1, backend=backend)
    assert not np.allclose(fresh.predict(frames[0]).mean, before)
    assert math.isfinite(float(before.sum()))


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_model_survives_pickling(backend, nets, frames):
    import pickle
    m = nav.build_model("M0", *nets, seed=2, backend=backend)
    m.predict(frames[0])
    copy = pickle.loads(pickle.dumps(m))                              # e.g. sent to a worker process
    for k in nav.FIELDS:
        np.testing.assert_array_equal(getattr(copy.predict(frames[1]), k), getattr(m.predict(frames[1]), k))


def test_without_onnxruntime_auto_falls_back_to_torch():
    import subprocess
    import sys
    code = ("import sys, importlib.abc\n"
            "class Block(importlib.abc.MetaPathFinder):\n"
            "    def find_spec(self, name, path, target=None):\n"
            "        if name.split('.')[0] == 'onnxruntime':\n"
            "            raise ModuleNotFoundError(name)\n"
            "sys.meta_path.insert(0, Block())\n"
            "import numpy as np, torch\n"
            "from models import navigation as nav, networks as nw\n"
            "torch.manual_seed(0)\n"
            "m = nav.build_model('M0', nw.CMVAE(decoder=None), nw.EnsemblePolicy(5), None, None)\n"
            "assert m.backend == 'torch' and not nav.onnxruntime_available()\n"
            "assert m.predict(np.zeros((64, 64, 3), np.uint8)).means.shape == (160, 4)\n"
            "assert 'onnxruntime' not in sys.modules\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_set_threads_sets_opencvs_pool_too():
    """OpenCV's workers spin on 64x64 frames: the companion and campaign workers keep them to their thread count."""
    import cv2

    before = torch.get_num_threads(), cv2.getNumThreads()
    try:
        nav.set_threads(1)
        assert torch.get_num_threads() == 1 and cv2.getNumThreads() == 1
        with pytest.raises(ValueError, match="positive integer"):
            nav.set_threads(0)
    finally:
        torch.set_num_threads(before[0])
        cv2.setNumThreads(before[1])
