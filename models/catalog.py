"""The models M0-M4 of the paper's table: names, configs and the weights files each needs (no torch here, so
the companion can check a mission without loading networks)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

COMMANDS = ("vx", "vy", "vz", "yaw_rate")   # what every model predicts: body m/s and rad/s
LATENT_DIM = 10                              # the CMVAE's latent z (networks.py), which predictions carry
POLICIES = ("ensemble", "probabilistic", "deterministic")
AS_TRAINED = (1.0,) * len(COMMANDS)          # variance_scale of a model without recalibration


@dataclass(frozen=True)
class ModelConfig:
    name: str
    latent_samples: int
    mc_dropout: bool
    policy: str
    members: int = 1
    sample_latent: bool = True
    variance_scale: tuple[float, ...] = AS_TRAINED   # recalibration of the component variances

    def __post_init__(self):
        s = self.variance_scale
        if len(s) != len(COMMANDS) or not all(isinstance(v, float) and math.isfinite(v) and v > 0 for v in s):
            raise ValueError(f"{self.name}: variance_scale must be {len(COMMANDS)} positive finite floats, got {s!r}")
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
MODEL_NAMES = tuple(CONFIGS)
SAMPLER_VERSION = 2   # predict()'s random stream (2: numpy PCG64, int32 dropout masks then eps; 1: torch's)


def weights_files(name: str) -> tuple[str, ...]:
    """The files (in a weights directory) model `name` loads: the CMVAE and its policy, each with its card."""
    if name not in CONFIGS:
        raise ValueError(f"unknown model {name!r}; known: {', '.join(MODEL_NAMES)}")
    return tuple(f"{k}.{ext}" for k in ("cmvae", CONFIGS[name].policy) for ext in ("pt", "json"))


def missing_weights(name: str, weights_dir: str | Path) -> list[Path]:
    """The weights files model `name` needs that `weights_dir` lacks (empty: it can be loaded)."""
    return [p for p in (Path(weights_dir) / f for f in weights_files(name)) if not p.is_file()]
