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
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from models import networks as nw

MODEL_NAMES = ("M0", "M1", "M2", "M3", "M4")
POLICIES = ("ensemble", "probabilistic", "deterministic")
DETERMINISTIC_VARIANCE = 1e-6  # (m/s)^2 and (rad/s)^2


@dataclass(frozen=True)
class ModelConfig:
    name: str
    latent_samples: int
    mc_dropout: bool
    policy: str
    members: int = 1
    sample_latent: bool = True

    def __post_init__(self):
        if self.latent_samples < 1:
            raise ValueError(f"{self.name}: latent_samples must be >= 1, got {self.latent_samples}")
        if self.policy not in POLICIES:
            raise ValueError(f"{self.name}: policy must be one of {', '.join(POLICIES)}, got {self.policy!r}")
        if self.members < 1 or (self.policy != "ensemble" and self.members != 1):
            raise ValueError(f"{self.name}: members must be >= 1 (1 unless policy is 'ensemble'), got {self.members}")

    @property
    def control_samples(self) -> int:
        return self.latent_samples * self.members


CONFIGS: dict[str, ModelConfig] = {
    "M0": ModelConfig("M0", 32, True, "ensemble", 5),
    "M1": ModelConfig("M1", 32, False, "ensemble", 5),
    "M2": ModelConfig("M2", 1, False, "ensemble", 5),
    "M3": ModelConfig("M3", 32, False, "deterministic", 1),
    "M4": ModelConfig("M4", 1, False, "probabilistic", 1),
}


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


def images_to_tensor(batch: np.ndarray) -> torch.Tensor:
    """uint8 [B, H, W, 3] -> float [B, 3, H, W] in [-1, 1]."""
    # The float conversion is the one copy, made in numpy: camera frames are read-only views of their payload.
    x = np.asarray(batch, dtype=np.float32)
    return torch.from_numpy(x).permute(0, 3, 1, 2).div(127.5).sub_(1.0)


class NavigationModel:
    """CMVAE + policy with the sampling of one of M0-M4; seeded so one seed replays the same samples."""

    def __init__(self, config: ModelConfig, cmvae: nw.CMVAE, policy: torch.nn.Module, seed: int = 0):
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
        self._scale2 = nw.command_scale() ** 2
        self.reseed(seed)

    def reseed(self, seed: int) -> None:
        self.generator = torch.Generator().manual_seed(int(seed))

    @torch.inference_mode()
    def predict_tensors(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """x [B, 3, 64, 64] in [-1, 1] -> batched tensors (physical units) named like Prediction's fields."""
        cfg, b, m = self.config, x.shape[0], self.config.latent_samples
        mu, logvar = self.cmvae.encoder.encode(x, m, mc_dropout=cfg.mc_dropout, generator=self.generator)
        z = nw.sample_latent(mu, logvar, cfg.sample_latent, self.generator)            # [B, M, 10]
        flat = z.reshape(b * m, nw.LATENT_DIM)
        if cfg.policy == "ensemble":
            mean, var = self.policy(flat)                                               # [N, B*M, 4]
            mean = mean.view(cfg.members, b, m, 4).permute(1, 2, 0, 3).reshape(b, m * cfg.members, 4)
            var = var.view(cfg.members, b, m, 4).permute(1, 2, 0, 3).reshape(b, m * cfg.members, 4)
        elif cfg.policy == "probabilistic":
            mean, var = self.policy(flat)
            mean, var = mean.view(b, m, 4), var.view(b, m, 4)
        else:
            mean = self.policy(flat).view(b, m, 4)
            var = None
        means = nw.denormalise_commands(mean)
        variances = (var * self._scale2 if var is not None
                     else torch.full_like(means, DETERMINISTIC_VARIANCE))
        aleatoric = variances.mean(1)
        epistemic = means.var(1, unbiased=False)
        gate = nw.denormalise_gate(self.cmvae.gate(mu.mean(1)))
        return {"latent": z, "means": means, "variances": variances, "mean": means.mean(1),
                "variance": aleatoric + epistemic, "aleatoric": aleatoric, "epistemic": epistemic,
                "gate_pose": gate}

    def predict(self, image: np.ndarray) -> Prediction:
        """One HxWx3 uint8 RGB frame (64x64; other sizes resized) -> Prediction; BxHxWx3 -> batched Prediction."""
        batch = check_images(image)
        out = self.predict_tensors(images_to_tensor(batch))
        arrays = {}
        for k, v in out.items():
            a = v.numpy()
            if not np.isfinite(a).all():
                raise FloatingPointError(f"{self.name}: the network produced non-finite {k}; "
                                         "the weights are probably corrupt")
            arrays[k] = a if image.ndim == 4 else a[0]
        return Prediction(**arrays)


def build_model(name: str, cmvae: nw.CMVAE, ensemble: nw.EnsemblePolicy, probabilistic: nw.ProbabilisticPolicy,
                deterministic: nw.DeterministicPolicy, seed: int = 0, **overrides) -> NavigationModel:
    """One of M0-M4 from already built networks; overrides change the config (e.g. sample_latent=False)."""
    if name not in CONFIGS:
        raise ValueError(f"unknown model {name!r}; known: {', '.join(MODEL_NAMES)}")
    cfg = replace(CONFIGS[name], **overrides)
    policy = {"ensemble": ensemble, "probabilistic": probabilistic, "deterministic": deterministic}[cfg.policy]
    return NavigationModel(cfg, cmvae, policy, seed)


def load_model(name: str, weights_dir: str | Path | None = None, seed: int = 0) -> NavigationModel:
    """M0-M4 from weights files (the shipped models/weights/ by default), checked against their cards."""
    from models import weights
    if name not in CONFIGS:
        raise ValueError(f"unknown model {name!r}; known: {', '.join(MODEL_NAMES)}")
    nets = weights.load_networks(weights_dir, policies=(CONFIGS[name].policy,))
    return build_model(name, nets["cmvae"], nets.get("ensemble"), nets.get("probabilistic"),
                       nets.get("deterministic"), seed)
