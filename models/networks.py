"""Networks of the navigation pipeline: the CMVAE (Dronet encoder with MC dropout, decoder, gate head) and the
control policies (deterministic, probabilistic, batched ensemble).

Shapes follow the reference CMVAE (Bonatti et al. 2020): 64x64x3 images with pixels in [-1, 1], a 10-d latent,
and commands [vx, vy, vz, yaw_rate] normalised to [-1, 1] (see `normalise_commands`).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from models.catalog import LATENT_DIM
IMAGE_SIZE = 64
COMMAND_DIM = 4
DROPOUT_PLACES = ("trunk", "head")
MAX_MEMBERS = 64      # an ensemble's: a card asking for a million would build for minutes before its shapes failed
LOGVAR_INIT = -6.0
# The latent's fifth constrained dim: +1 when no gate is in view, -1 when one is (a linear readout of the
# encoder's last features, fitted on the control flights' frames: models.train.fit_no_gate_dim). Without it the
# policy cannot tell "no gate" from "a gate near the centre" and turns weakly where the expert turns hard.
NO_GATE_DIM = 4

# Physical ranges mapped to [-1, 1] (reference code): vx, vy, vz in m/s, yaw rate in rad/s.
COMMAND_LOW = (-1.0, -3.0, -3.0, -1.0)
COMMAND_HIGH = (7.0, 3.0, 3.0, 1.0)
# Gate pose ranges: r in m, theta and psi in rad (a = 0.85 * 90 deg / 2), phi_rel in rad.
_A = (torch.pi / 2 * 0.85) / 2
GATE_LOW = (0.1, -_A, torch.pi / 2 - _A, -torch.pi)
GATE_HIGH = (20.0, _A, torch.pi / 2 + _A, 0.0)

# Variance floor of the probabilistic heads, in normalised units: keeps the NLL finite on exact fits.
VARIANCE_FLOOR = 1e-4


def _to_unit(x: torch.Tensor, low, high) -> torch.Tensor:
    lo, hi = x.new_tensor(low), x.new_tensor(high)
    return 2.0 * (x - lo) / (hi - lo) - 1.0


def _from_unit(u: torch.Tensor, low, high) -> torch.Tensor:
    lo, hi = u.new_tensor(low), u.new_tensor(high)
    return lo + (u + 1.0) * 0.5 * (hi - lo)


def normalise_commands(y: torch.Tensor) -> torch.Tensor:
    return _to_unit(y, COMMAND_LOW, COMMAND_HIGH)


def denormalise_commands(u: torch.Tensor) -> torch.Tensor:
    return _from_unit(u, COMMAND_LOW, COMMAND_HIGH)


def command_scale() -> torch.Tensor:
    """Physical units per normalised unit, per command (variances scale by its square)."""
    return (torch.tensor(COMMAND_HIGH) - torch.tensor(COMMAND_LOW)) / 2.0


def normalise_gate(g: torch.Tensor) -> torch.Tensor:
    return _to_unit(g, GATE_LOW, GATE_HIGH)


def denormalise_gate(u: torch.Tensor) -> torch.Tensor:
    return _from_unit(u, GATE_LOW, GATE_HIGH)


def dropout(x: torch.Tensor, rate: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """Inverted dropout whose mask comes from `generator`, so MC-dropout samples are reproducible."""
    if rate <= 0.0:
        return x
    keep = torch.rand(x.shape, generator=generator, device=x.device) >= rate
    return x * keep / (1.0 - rate)


class _PreActBlock(nn.Module):
    """Dronet residual block: BN-ReLU-conv3x3/2-BN-ReLU-conv3x3, shortcut conv1x1/2."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.bn1, self.bn2 = nn.BatchNorm2d(cin), nn.BatchNorm2d(cout)
        self.conv1 = nn.Conv2d(cin, cout, 3, stride=2, padding=1)
        self.conv2 = nn.Conv2d(cout, cout, 3, stride=1, padding=1)
        self.short = nn.Conv2d(cin, cout, 1, stride=2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.relu(self.bn1(x)))
        h = self.conv2(F.relu(self.bn2(h)))
        return h + self.short(x)


@dataclass(frozen=True)
class EncoderConfig:
    dropout_rate: float = 0.2
    dropout_at: tuple[str, ...] = ("trunk",)  # "trunk": on the flattened conv features; "head": before the last dense

    def __post_init__(self):
        if not 0.0 <= self.dropout_rate < 1.0:
            raise ValueError(f"dropout_rate must be in [0, 1), got {self.dropout_rate!r}")
        bad = [p for p in self.dropout_at if p not in DROPOUT_PLACES]
        if bad:
            raise ValueError(f"dropout_at: unknown place {bad[0]!r}; allowed: {', '.join(DROPOUT_PLACES)}")


class Encoder(nn.Module):
    """Dronet encoder, image -> (latent mean, log-variance), split into three stages around the dropout sites.

    stage 0: conv trunk + flatten (512); [dropout 'trunk']; stage 1: ReLU-dense 64-ReLU-dense 32-ReLU;
    [dropout 'head']; stage 2: dense 2*10. `encode` runs the stages before the first active dropout once per
    frame and only the rest M times, batched.
    """

    def __init__(self, config: EncoderConfig = EncoderConfig()):
        super().__init__()
        self.config = config
        self.conv0 = nn.Conv2d(3, 32, 5, stride=2, padding=2)
        self.pool = nn.MaxPool2d(2, 2)
        self.blocks = nn.Sequential(_PreActBlock(32, 32), _PreActBlock(32, 64), _PreActBlock(64, 128))
        self.fc1, self.fc2 = nn.Linear(512, 64), nn.Linear(64, 32)
        self.fc3 = nn.Linear(32, 2 * LATENT_DIM)
        with torch.no_grad():   # start with sigma ~ 0.05: unit noise on an untrained latent drowns the gate signal
            self.fc3.bias[LATENT_DIM:] = LOGVAR_INIT

    def _stage(self, i: int, h: torch.Tensor) -> torch.Tensor:
        if i == 0:
            return torch.flatten(self.blocks(self.pool(self.conv0(h))), 1)
        if i == 1:
            return F.relu(self.fc2(F.relu(self.fc1(F.relu(h)))))
        return self.fc3(h)

    def encode(
        self, x: torch.Tensor, samples: int = 1, mc_dropout: bool | None = None,
        generator: torch.Generator | None = None, stage0=None, drop=None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """x [B, 3, 64, 64] -> mean, logvar [B, samples, 10].

        mc_dropout None follows self.training; with dropout off all samples are the same pass, expanded.
        Inference backends pass ``stage0`` (a faster conv trunk, h -> features) and ``drop(place, h)`` (their own
        masks for "trunk" / "head"); by default the trunk is this module's and masks come from ``generator``.
        """
        if mc_dropout is None:
            mc_dropout = self.training
        places = {1: "trunk", 2: "head"}
        active = [i for i, p in places.items() if mc_dropout and p in self.config.dropout_at
                  and self.config.dropout_rate > 0]
        first = active[0] if active else 3
        if drop is None:
            def drop(place: str, h: torch.Tensor) -> torch.Tensor:
                return dropout(h, self.config.dropout_rate, generator)
        h = stage0(x) if stage0 is not None else self._stage(0, x)
        for i in range(1, first):
            h = self._stage(i, h)
        if first == 3:
            out = h.unsqueeze(1).expand(-1, samples, -1)
        else:
            h = h.repeat_interleave(samples, dim=0)
            for i in range(first, 3):
                if i in active:
                    h = drop(places[i], h)
                h = self._stage(i, h)
            out = h.view(x.shape[0], samples, -1)
        return out[..., :LATENT_DIM], out[..., LATENT_DIM:]

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, logvar = self.encode(x, 1)
        return mean[:, 0], logvar[:, 0]


class SmallDecoder(nn.Module):
    """Latent -> 64x64x3 image: dense to 4x4x128, four stride-2 transposed convs (~14 MFLOP, ~18x less than the
    reference decoder). It only shapes the latent during training and is not shipped."""

    def __init__(self):
        super().__init__()
        self.fc = nn.Linear(LATENT_DIM, 4 * 4 * 128)
        chans = (128, 64, 32, 16)
        self.ups = nn.ModuleList(nn.ConvTranspose2d(a, b, 4, stride=2, padding=1) for a, b in zip(chans, chans[1:]))
        self.out = nn.ConvTranspose2d(16, 3, 4, stride=2, padding=1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.fc(z)).view(-1, 128, 4, 4)
        for up in self.ups:
            h = F.relu(up(h))
        return torch.tanh(self.out(h))


class ReferenceDecoder(nn.Module):
    """The reference CMVAE decoder (~0.25 GFLOP per image)."""

    def __init__(self):
        super().__init__()
        self.fc = nn.Linear(LATENT_DIM, 1024)
        self.convs = nn.ModuleList([
            nn.ConvTranspose2d(1024, 128, 4),                # 4x4
            nn.ConvTranspose2d(128, 64, 5, dilation=3),      # 16x16
            nn.ConvTranspose2d(64, 64, 6, dilation=2),       # 26x26
            nn.ConvTranspose2d(64, 32, 5, stride=2),         # 55x55
            nn.ConvTranspose2d(32, 16, 5),                   # 59x59
        ])
        self.out = nn.ConvTranspose2d(16, 3, 6)              # 64x64

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        h = self.fc(z).view(-1, 1024, 1, 1)
        for c in self.convs:
            h = F.relu(c(h))
        return torch.tanh(self.out(h))


class GateHead(nn.Module):
    """Constrained latent: z[0], z[1], z[2], z[3] each feed their own MLP 64-32-1 -> normalised r, theta, psi, phi
    (z[NO_GATE_DIM] is constrained too, without a head: see NO_GATE_DIM)."""

    def __init__(self):
        super().__init__()
        self.mlps = nn.ModuleList(
            nn.Sequential(nn.Linear(1, 64), nn.ReLU(), nn.Linear(64, 32), nn.ReLU(), nn.Linear(32, 1))
            for _ in range(4))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return torch.cat([m(z[..., i:i + 1]) for i, m in enumerate(self.mlps)], dim=-1)


class CMVAE(nn.Module):
    """Encoder + gate head (+ decoder for training; `decoder=None` when loaded for flight)."""

    def __init__(self, config: EncoderConfig = EncoderConfig(), decoder: str | None = "small"):
        super().__init__()
        self.encoder = Encoder(config)
        self.gate = GateHead()
        if decoder not in (None, "small", "reference"):
            raise ValueError(f"decoder must be 'small', 'reference' or None, got {decoder!r}")
        self.decoder = {None: None, "small": SmallDecoder, "reference": ReferenceDecoder}[decoder]
        self.decoder = self.decoder() if self.decoder else None

    def forward(self, x: torch.Tensor, generator: torch.Generator | None = None):
        """Training pass: returns mean, logvar, sampled z, reconstruction (or None), normalised gate pose."""
        mean, logvar = self.encoder.encode(x, 1, generator=generator)
        mean, logvar = mean[:, 0], logvar[:, 0]
        z = mean + torch.exp(0.5 * logvar) * torch.randn(mean.shape, generator=generator)
        recon = self.decoder(z) if self.decoder is not None else None
        return mean, logvar, z, recon, self.gate(z)


def sample_latent(mean: torch.Tensor, logvar: torch.Tensor, sample: bool,
                  generator: torch.Generator | None = None) -> torch.Tensor:
    """z = mean, or mean + sigma * eps (the CMVAE's own posterior sample)."""
    if not sample:
        return mean
    return mean + torch.exp(0.5 * logvar) * torch.randn(mean.shape, generator=generator)


# ---------------------------------------------------------------- policies


class DeterministicPolicy(nn.Module):
    """MLP 10-256-16-4 (reference): z -> normalised command."""

    def __init__(self):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(LATENT_DIM, 256), nn.ReLU(), nn.Linear(256, 16), nn.ReLU(),
                                 nn.Linear(16, COMMAND_DIM))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.net(z)


def _variance(raw: torch.Tensor) -> torch.Tensor:
    return F.softplus(raw) + VARIANCE_FLOOR


class ProbabilisticPolicy(nn.Module):
    """MLP 10-256-16-8: z -> mean and variance (softplus + floor) of the normalised command."""

    def __init__(self):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(LATENT_DIM, 256), nn.ReLU(), nn.Linear(256, 16), nn.ReLU(),
                                 nn.Linear(16, 2 * COMMAND_DIM))

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.net(z)
        return out[..., :COMMAND_DIM], _variance(out[..., COMMAND_DIM:])


_WIDTHS = (LATENT_DIM, 256, 16, 2 * COMMAND_DIM)


class EnsemblePolicy(nn.Module):
    """N probabilistic policies with stacked weights [N, in, out], evaluated together with torch.baddbmm."""

    def __init__(self, members: int = 5):
        super().__init__()
        if isinstance(members, bool) or not isinstance(members, int) or not 1 <= members <= MAX_MEMBERS:
            raise ValueError(f"members must be an integer in [1, {MAX_MEMBERS}], got {members!r}")
        self.members = members
        protos = [ProbabilisticPolicy() for _ in range(members)]  # same init law as a single policy
        self._load_members(protos)

    def _load_members(self, protos: list[ProbabilisticPolicy]) -> None:
        linears = [[m for m in p.net if isinstance(m, nn.Linear)] for p in protos]
        for k in range(len(_WIDTHS) - 1):
            w = torch.stack([ls[k].weight.detach().t() for ls in linears])         # [N, in, out]
            b = torch.stack([ls[k].bias.detach().unsqueeze(0) for ls in linears])  # [N, 1, out]
            setattr(self, f"w{k}", nn.Parameter(w.clone()))
            setattr(self, f"b{k}", nn.Parameter(b.clone()))

    @classmethod
    def from_members(cls, protos: list[ProbabilisticPolicy]) -> "EnsemblePolicy":
        ens = cls(len(protos))
        ens._load_members(protos)
        return ens

    def member(self, i: int) -> ProbabilisticPolicy:
        """A stand-alone copy of member i (for checks and loops)."""
        p = ProbabilisticPolicy()
        linears = [m for m in p.net if isinstance(m, nn.Linear)]
        with torch.no_grad():
            for k, lin in enumerate(linears):
                lin.weight.copy_(getattr(self, f"w{k}")[i].t())
                lin.bias.copy_(getattr(self, f"b{k}")[i, 0])
        return p

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """z [B, 10] (shared by all members) or [N, B, 10] (one batch each) -> mean, variance [N, B, 4]."""
        h = z.unsqueeze(0).expand(self.members, -1, -1) if z.dim() == 2 else z
        n = len(_WIDTHS) - 1
        for k in range(n):
            h = torch.baddbmm(getattr(self, f"b{k}"), h, getattr(self, f"w{k}"))
            if k < n - 1:
                h = F.relu(h)
        return h[..., :COMMAND_DIM], _variance(h[..., COMMAND_DIM:])


def gaussian_nll(y: torch.Tensor, mean: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
    """Heteroscedastic Gaussian NLL (Kendall & Gal 2017), mean over elements, constant dropped."""
    return 0.5 * (torch.log(var) + (y - mean) ** 2 / var).mean()
