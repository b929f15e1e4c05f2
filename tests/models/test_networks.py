"""M0-M4 prediction: sample counts, MC dropout vs deterministic CMVAE, batched ensemble, mixture moments, checks."""
import subprocess
import sys

import numpy as np
import pytest
import torch

from models import navigation as nav
from models import networks as nw

EXPECTED = {"M0": (32, 160), "M1": (32, 160), "M2": (1, 5), "M3": (32, 32), "M4": (1, 1)}


@pytest.fixture(scope="module")
def nets():
    torch.manual_seed(0)
    return (nw.CMVAE(nw.EncoderConfig(0.2, ("trunk",)), decoder=None), nw.EnsemblePolicy(5),
            nw.ProbabilisticPolicy(), nw.DeterministicPolicy())


@pytest.fixture(scope="module")
def image():
    return np.random.default_rng(1).integers(0, 256, (64, 64, 3), dtype=np.uint8)


def model(name, nets, seed=0, **kw):
    return nav.build_model(name, *nets, seed=seed, **kw)


@pytest.mark.parametrize("name", nav.MODEL_NAMES)
def test_sample_counts_follow_the_papers_table(name, nets, image):
    m = model(name, nets)
    lvs, cps = EXPECTED[name]
    assert (m.latent_samples, m.control_samples) == (lvs, cps)
    p = m.predict(image)
    assert p.latent.shape == (lvs, 10)
    assert p.means.shape == p.variances.shape == (cps, 4)
    for a in (p.mean, p.variance, p.aleatoric, p.epistemic, p.gate_pose):
        assert a.shape == (4,) and np.isfinite(a).all()
    assert (p.variances > 0).all()


def test_mc_dropout_varies_while_deterministic_cmvae_repeats(nets, image):
    mc = model("M0", nets, sample_latent=False).predict(image).latent
    det = model("M1", nets, sample_latent=False).predict(image).latent
    assert np.unique(mc.round(6), axis=0).shape[0] == 32          # every dropout mask gives its own latent
    assert np.allclose(det, det[0], atol=0, rtol=0)               # dropout off, z = mean: all the same
    sampled = model("M1", nets).predict(image).latent             # z = mu + sigma * eps: spread, same centre
    assert np.unique(sampled.round(6), axis=0).shape[0] == 32
    assert np.abs(sampled.mean(0) - det[0]).max() < 4 * sampled.std(0).max()


def test_a_seed_replays_the_same_samples(nets, image):
    a = model("M0", nets, seed=7).predict(image)
    b = model("M0", nets, seed=7).predict(image)
    c = model("M0", nets, seed=8).predict(image)
    np.testing.assert_array_equal(a.means, b.means)
    assert not np.allclose(a.means, c.means)


def test_batched_ensemble_equals_a_loop_over_members(nets):
    ens = nets[1]
    z = torch.randn(33, 10, generator=torch.Generator().manual_seed(3))
    mean, var = ens(z)
    for i in range(ens.members):
        mi, vi = ens.member(i)(z)
        assert torch.allclose(mean[i], mi, atol=1e-6) and torch.allclose(var[i], vi, atol=1e-6)
    rebuilt = nw.EnsemblePolicy.from_members([ens.member(i) for i in range(ens.members)])
    assert torch.allclose(rebuilt(z)[0], mean, atol=1e-6)


def test_mixture_moments_and_uncertainty_split(nets, image):
    p = model("M0", nets).predict(image)
    np.testing.assert_allclose(p.mean, p.means.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(p.aleatoric, p.variances.mean(0), rtol=1e-5)
    np.testing.assert_allclose(p.epistemic, p.means.var(0), rtol=1e-4, atol=1e-8)
    np.testing.assert_allclose(p.variance, p.aleatoric + p.epistemic, rtol=1e-5)
    m3 = model("M3", nets).predict(image)
    assert np.all(m3.variances == np.float32(nav.DETERMINISTIC_VARIANCE))
    m4 = model("M4", nets).predict(image)
    assert np.all(m4.epistemic == 0)


def test_batches_and_other_sizes(nets, image):
    m = model("M2", nets)
    p = m.predict(np.stack([image] * 3))
    assert p.latent.shape == (3, 1, 10) and p.means.shape == (3, 5, 4) and p.mean.shape == (3, 4)
    big = np.repeat(np.repeat(image, 2, 0), 2, 1)                  # 128x128: resized by area to the same image
    q = model("M1", nets, sample_latent=False).predict(big)
    r = model("M1", nets, sample_latent=False).predict(image)
    np.testing.assert_allclose(q.mean, r.mean, atol=1e-5)


@pytest.mark.parametrize("bad, words", [
    (np.zeros((64, 64), np.uint8), "shape"),
    (np.zeros((64, 64, 4), np.uint8), "shape"),
    (np.zeros((0, 64, 3), np.uint8), "shape"),
    (np.zeros((64, 64, 3), np.float32), "uint8"),
    (np.full((64, 64, 3), np.nan, np.float32), "NaN"),
    ([[0, 0, 0]], "numpy array"),
])
def test_bad_images_are_refused_with_the_reason(nets, bad, words):
    with pytest.raises(ValueError, match=words):
        model("M4", nets).predict(bad)


def test_nan_weights_raise_instead_of_returning_nan(image):
    torch.manual_seed(0)
    cm = nw.CMVAE(decoder=None)
    with torch.no_grad():
        cm.encoder.fc3.bias[0] = float("nan")
    m = nav.build_model("M4", cm, None, nw.ProbabilisticPolicy(), None)
    with pytest.raises(FloatingPointError, match="non-finite"):
        m.predict(image)


def test_configs_are_checked():
    with pytest.raises(ValueError, match="dropout_at"):
        nw.EncoderConfig(0.2, ("nowhere",))
    with pytest.raises(ValueError, match="dropout_rate"):
        nw.EncoderConfig(1.5)
    with pytest.raises(ValueError, match="unknown model"):
        nav.build_model("M9", None, None, None, None)
    with pytest.raises(ValueError, match="needs a EnsemblePolicy"):
        nav.build_model("M0", nw.CMVAE(decoder=None), None, nw.ProbabilisticPolicy(), None)


def test_dropout_placement_head_and_both(image):
    torch.manual_seed(0)
    for places in (("head",), ("trunk", "head")):
        cm = nw.CMVAE(nw.EncoderConfig(0.3, places), decoder=None)
        mu, _ = cm.eval().encoder.encode(nav.images_to_tensor(image[None]), 8, mc_dropout=True,
                                         generator=torch.Generator().manual_seed(0))
        assert mu.shape == (1, 8, 10) and torch.unique(mu[0], dim=0).shape[0] == 8
        off, _ = cm.encoder.encode(nav.images_to_tensor(image[None]), 8, mc_dropout=False)
        assert torch.equal(off[0], off[0, :1].expand(8, -1))


def test_flight_modules_do_not_import_the_simulator():
    code = ("import sys, models.navigation, models.weights, models.calibration, models.networks; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('sim_bridge', 'jsbsim', 'companion', 'experiments')]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
