"""The five navigation models of the paper (M0-M4): one image in, the predictive mixture of commands out.

| model | perception | latent samples M | control | components M*N |
|---|---|---|---|---|
| M0 | MC-dropout CMVAE | 32 | ensemble of 5 probabilistic | 160 |
| M1 | CMVAE (dropout off) | 32 | ensemble of 5 probabilistic | 160 |
| M2 | CMVAE (dropout off) | 1 | ensemble of 5 probabilistic | 5 |
| M3 | CMVAE (dropout off) | 32 | deterministic | 32 |
| M4 | CMVAE (dropout off) | 1 | single probabilistic | 1 |

All five share one dropout-trained CMVAE. Every latent sample is the CMVAE's own posterior draw
z = mu + sigma * eps (as in the paper, where the CMVAE samples z); for M0 mu and sigma come from a different
dropout mask per sample. `ModelConfig(sample_latent=False)` uses z = mu instead (deterministic for M1-M4).
Component k = m * N + n is latent sample m through policy member n. A deterministic policy's components have
variance DETERMINISTIC_VARIANCE (a floor that keeps the mixture CDF defined), so M3's spread is all epistemic.

Randomness (models.catalog.SAMPLER_VERSION 2, in campaign fingerprints): one numpy PCG64 stream per model
(`reseed(seed)` restarts it), the same on every platform and thread count. Per frame it gives, in this order,
B*M*width random int32 per active dropout site (trunk, then head; an element is kept iff its int32 >= `keep_threshold(rate)`, probability 1 - rate to 2**-32), then eps
[B, M, 10] standard normal float32 for z = mu + sigma * eps. `draw_noise` draws them; every backend uses them.
`draw_ahead()` draws the next single frame's ahead of time (the daemon: once its setpoint is out), from the same
stream, and turns the bits into the backend's keep masks then too.

Backends (`load_model(..., backend=)`, `build_model(..., backend=)`), chosen once when the model is built:

- "onnx": the whole frame-to-mixture graph (pixel scaling, conv trunk, dropout heads, sampling, policy, mixture
  moments, gate head) as one ONNX Runtime graph, thread spinning off: a single frame on one intra-op thread
  (faster at batch 1, and the same numbers on any thread count), a batch on `torch.get_num_threads()`. Needs
  only the `onnxruntime` package (the graph is written here).
- "torch": the same computation in eager torch, the trunk's batch norms folded into the convolutions they
  follow, channels-last memory. bench/bench_predict_profile.py times the variants: frozen TorchScript of this
  trunk is faster still, but torch 2.13 deprecates torch.jit and tracing takes seconds per model; torch.compile
  is slower here and takes tens of seconds; ONNX Runtime is several times faster than any of them.
- "auto" (the default): "onnx" when `onnxruntime` can be imported, else "torch". Nothing else decides it.

Both take the networks' weights when the model is built (build the model again after changing them).
`predict_tensors` is the reference: the same noise step by step through the networks' own modules. All three
agree within float32 rounding (tests/models/test_fast_predict.py: 1e-5 absolute + 1e-5 relative); the last bits
differ between backends and between thread counts.
"""
from __future__ import annotations

import importlib.util
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from models import networks as nw
from models.backends import (_SITE_WIDTH, DETERMINISTIC_VARIANCE, FIELDS, _OnnxRunner,  # noqa: F401 (API)
                             _torch_forward, _TorchRunner, images_to_tensor, keep_threshold)
from models.catalog import AS_TRAINED, CONFIGS, MODEL_NAMES, ModelConfig  # noqa: F401  (the navigation API)

BACKENDS = ("auto", "onnx", "torch")
_FRAME = (nw.IMAGE_SIZE, nw.IMAGE_SIZE, 3)


@dataclass
class Prediction:
    """One frame's predictive mixture, physical units (batched input: every array gets a leading batch axis)."""
    latent: np.ndarray      # [M, 10] latent samples
    means: np.ndarray       # [M*N, 4] every component's mean (body vx, vy, vz m/s, yaw_rate rad/s)
    variances: np.ndarray   # [M*N, 4]
    mean: np.ndarray        # [4] mixture mean
    variance: np.ndarray    # [4] mixture (total) variance = aleatoric + epistemic
    aleatoric: np.ndarray   # [4] mean of variances
    epistemic: np.ndarray   # [4] variance of means
    gate_pose: np.ndarray | None   # [4] r m, theta rad, psi rad, phi_rel rad from the mean latent


def check_images(image: np.ndarray) -> np.ndarray:
    """-> [B, 64, 64, 3] uint8. Other sizes are resized with cv2.INTER_AREA (the camera should send 64x64)."""
    if type(image) is np.ndarray and image.dtype == np.uint8 and image.shape == _FRAME:    # a camera frame
        return image[None]
    if not isinstance(image, np.ndarray):
        raise ValueError(f"image must be a numpy array, got {type(image).__name__}")
    if image.ndim not in (3, 4) or image.shape[-1] != 3 or 0 in image.shape:
        raise ValueError(f"image must be HxWx3 or BxHxWx3 RGB, got shape {image.shape}")
    if image.dtype.kind == "f" and not np.isfinite(image).all():
        raise ValueError("image contains NaN or infinite values")
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8 RGB, got dtype {image.dtype}")
    batch = image if image.ndim == 4 else image[None]
    if batch.shape[1:3] != (nw.IMAGE_SIZE, nw.IMAGE_SIZE):
        import cv2
        batch = np.stack([cv2.resize(im, (nw.IMAGE_SIZE, nw.IMAGE_SIZE), interpolation=cv2.INTER_AREA)
                          for im in batch])
    return batch



def onnxruntime_available() -> bool:
    try:
        return importlib.util.find_spec("onnxruntime") is not None
    except (ImportError, ValueError):
        return False


def resolve_backend(backend: str) -> str:
    """"auto" -> "onnx" if onnxruntime can be imported, else "torch"; "onnx" without onnxruntime is an error."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "auto":
        return "onnx" if onnxruntime_available() else "torch"
    if backend == "onnx" and not onnxruntime_available():
        raise ValueError("backend 'onnx' needs the onnxruntime package (pip install onnxruntime)")
    return backend


def _dropout_sites(cfg: ModelConfig, cmvae: nw.CMVAE) -> tuple[str, ...]:
    """The encoder's active dropout places for this model, in the order Encoder.encode draws their masks."""
    ec = cmvae.encoder.config
    if not cfg.mc_dropout or ec.dropout_rate <= 0:
        return ()
    return tuple(p for p in ("trunk", "head") if p in ec.dropout_at)






class NavigationModel:
    """CMVAE + policy with the sampling of one of M0-M4; seeded so one seed replays the same samples."""

    def __init__(self, config: ModelConfig, cmvae: nw.CMVAE, policy: torch.nn.Module, seed: int = 0,
                 backend: str = "auto"):
        kinds = {"ensemble": nw.EnsemblePolicy, "probabilistic": nw.ProbabilisticPolicy,
                 "deterministic": nw.DeterministicPolicy}
        if not isinstance(policy, kinds[config.policy]):
            raise ValueError(f"{config.name}: policy '{config.policy}' needs a {kinds[config.policy].__name__}, "
                             f"got {type(policy).__name__}")
        if config.policy == "ensemble" and policy.members != config.members:
            raise ValueError(f"{config.name}: config says {config.members} members, the ensemble has {policy.members}")
        self.config = config
        self.name = config.name
        self.latent_samples = config.latent_samples
        self.control_samples = config.control_samples
        self.cmvae = cmvae.eval()
        self.policy = policy.eval()
        self.backend = resolve_backend(backend)
        self._sites = _dropout_sites(config, cmvae)
        runner = _OnnxRunner if self.backend == "onnx" else _TorchRunner
        self._runner = runner(config, cmvae, policy, self._sites)
        self.reseed(seed)

    def describe(self) -> str:
        """For people: the model, its backend, and whether its variances are recalibrated."""
        s = self.config.variance_scale
        how = ("variances as trained" if s == AS_TRAINED else
               "variances recalibrated x " + " / ".join(f"{v:.3g}" for v in s))
        return f"{self.name} on {self.backend}, {how}"

    def reseed(self, seed: int) -> None:
        """Restart the random stream: the next predictions repeat those made after the same seed."""
        self._rng = np.random.Generator(np.random.PCG64(int(seed) % 2 ** 64))
        self._raw = self._rng.bit_generator.random_raw
        self._ahead: tuple[dict, list] | None = None       # (the stream's state before, the runner's noise)

    def draw_ahead(self) -> None:
        """Draw the next single frame's noise now, as the backend takes it, so that the next predict() of one
        frame does not wait for it (M0: 64 KiB of random bits and their keep masks, about a fifth of its
        predict()); the daemon calls this once its setpoint is out. The stream stays the same: a batch, the
        reference or a reseed next puts the generator back first."""
        if self._ahead is None:
            self._ahead = (self._rng.bit_generator.state, self._runner.prepare(self.draw_noise(1)))

    def _noise(self, batch: int, for_runner: bool = False) -> list:
        """The noise of the next `batch` frames, drawn now (the runner's form when for_runner), or for the
        runner's single frame the one drawn ahead."""
        ahead, self._ahead = self._ahead, None
        if ahead is not None:
            if batch == 1 and for_runner:
                return ahead[1]
            self._rng.bit_generator.state = ahead[0]          # as if it had not been drawn
        noise = self.draw_noise(batch)
        return self._runner.prepare(noise) if for_runner else noise

    def draw_noise(self, batch: int) -> list[np.ndarray]:
        """The next frame's random numbers (see the module's docstring): int32 [B, M, width] per active dropout
        site, then (when the model samples z) eps [B, M, 10] float32."""
        m, out = self.latent_samples, []
        for site in self._sites:
            n = batch * m * _SITE_WIDTH[site]
            out.append(self._raw((n + 1) // 2).view(np.int32)[:n].reshape(batch, m, -1))
        if self.config.sample_latent:
            out.append(self._rng.standard_normal((batch, m, nw.LATENT_DIM), dtype=np.float32))
        return out

    @torch.inference_mode()
    def predict_tensors(self, x: torch.Tensor, noise: list[np.ndarray] | None = None) -> dict[str, torch.Tensor]:
        """The reference: x [B, 3, 64, 64] in [-1, 1] -> batched tensors (physical units) named like Prediction's
        fields, step by step through the networks' own modules, with `noise` (drawn now when None)."""
        if noise is None:
            noise = self._noise(x.shape[0])
        return _torch_forward(self.config, self._sites, lambda h: self.cmvae.encoder._stage(0, h),
                              self.cmvae.encoder, self.cmvae.gate, self.policy, x, noise)

    def predict(self, image: np.ndarray) -> Prediction:
        """One HxWx3 uint8 RGB frame (64x64; other sizes resized) -> Prediction; BxHxWx3 -> batched Prediction."""
        batch = check_images(image)
        arrays, finite = self._runner.run(batch, self._noise(batch.shape[0], for_runner=True))
        if not math.isfinite(finite):
            for k, a in zip(FIELDS, arrays):
                if not np.isfinite(a).all():
                    raise FloatingPointError(f"{self.name}: the network produced non-finite {k}; "
                                             "the weights are probably corrupt")
        if image.ndim == 3:
            arrays = [a[0] for a in arrays]
        return Prediction(*arrays)


def build_model(name: str, cmvae: nw.CMVAE, ensemble: nw.EnsemblePolicy, probabilistic: nw.ProbabilisticPolicy,
                deterministic: nw.DeterministicPolicy, seed: int = 0, backend: str = "auto",
                **overrides) -> NavigationModel:
    """One of M0-M4 from already built networks; overrides change the config (e.g. sample_latent=False)."""
    if name not in CONFIGS:
        raise ValueError(f"unknown model {name!r}; known: {', '.join(MODEL_NAMES)}")
    cfg = replace(CONFIGS[name], **overrides)
    policy = {"ensemble": ensemble, "probabilistic": probabilistic, "deterministic": deterministic}[cfg.policy]
    return NavigationModel(cfg, cmvae, policy, seed, backend)


def model_from_networks(name: str, nets: dict, seed: int = 0, backend: str = "auto", **overrides) -> NavigationModel:
    """One of M0-M4 from `weights.load_networks`' dict, with its recalibrated variances when it has them."""
    if name in nets.get("calibration", {}):
        overrides.setdefault("variance_scale", nets["calibration"][name])
    return build_model(name, nets["cmvae"], nets.get("ensemble"), nets.get("probabilistic"),
                       nets.get("deterministic"), seed, backend, **overrides)


def set_threads(n: int) -> None:
    """Torch threads for inference in this process (the ONNX Runtime sessions follow), and OpenCV's pool: on
    64x64 frames its workers cost more CPU than they save, spinning on cores that another process needs. The
    kernels, and so the last bits of the torch backend's predictions and of batched ones, depend on it (the
    onnx backend runs single frames on one thread whatever the count)."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"threads must be a positive integer, got {n!r}")
    import cv2

    torch.set_num_threads(n)
    cv2.setNumThreads(n)


def load_model(name: str, weights_dir: str | Path | None = None, seed: int = 0,
               backend: str = "auto") -> NavigationModel:
    """M0-M4 from weights files (the shipped models/weights/ by default), checked against their cards;
    backend "auto" (ONNX Runtime if installed, else torch), "onnx" or "torch" (see the module's docstring)."""
    from models import weights
    if name not in CONFIGS:
        raise ValueError(f"unknown model {name!r}; known: {', '.join(MODEL_NAMES)}")
    resolve_backend(backend)
    nets = weights.load_networks(weights_dir, policies=(CONFIGS[name].policy,))
    return model_from_networks(name, nets, seed, backend)
