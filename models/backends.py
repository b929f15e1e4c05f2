"""The two fast backends of models/navigation.py: the layers after the trunk folded once (``_Folded``), the
"torch" runner (batch norm folded into the convolutions, channels-last) and the "onnx" runner (the whole
frame-to-mixture graph written as an ONNX model and run by ONNX Runtime). navigation.py's docstring states the
contract both keep: the same noise in, the reference's numbers out within float32 rounding."""
from __future__ import annotations

import copy
import math
import struct
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from models import networks as nw
from models.catalog import ModelConfig

DETERMINISTIC_VARIANCE = 1e-6  # (m/s)^2 and (rad/s)^2
FIELDS = ("latent", "means", "variances", "mean", "variance", "aleatoric", "epistemic", "gate_pose")


def images_to_tensor(batch: np.ndarray) -> torch.Tensor:
    """uint8 [B, H, W, 3] -> float [B, 3, H, W] in [-1, 1]."""
    # The float conversion is the one copy, made in numpy: camera frames are read-only views of their payload.
    x = np.asarray(batch, dtype=np.float32)
    return torch.from_numpy(x).permute(0, 3, 1, 2).div(127.5).sub_(1.0)


def keep_threshold(rate: float) -> int:
    """A uniform random int32 is >= this with probability 1 - rate (to 2**-32): the dropout mask's keep test."""
    return int(math.ceil(rate * 2.0 ** 32)) - 2 ** 31


_SITE_WIDTH = {"trunk": 512, "head": 32}       # the features each dropout site masks


# ---------------------------------------------------------------- the fast paths' layers


@dataclass
class _Folded:
    """The layers after the trunk as both fast paths run them (float64 numpy, [in, out] weights). Exact
    rewrites: fc3's log-variance half scaled by 0.5 (a power of two) gives log(sigma); ReLU moves before the
    trunk dropout. Within float32 rounding: dropout's 1 / (1 - rate) folded into the next layer; the command and
    gate denormalisations folded into the last layers; the gate head's four 1-64-32-1 MLPs as block-diagonal
    layers 10-256-128-4."""
    heads: list[tuple[np.ndarray, np.ndarray]]      # fc1, fc2, fc3 -> [mu, log sigma]
    policy: list[tuple[np.ndarray, np.ndarray]]     # ensemble: w [N, in, out], b [N, 1, out]; else w [in, out]
    gate: list[tuple[np.ndarray, np.ndarray]]
    scale2: np.ndarray                              # variance units per normalised unit, recalibrated


def _fold(cfg: ModelConfig, cmvae: nw.CMVAE, policy: torch.nn.Module, sites: tuple[str, ...]) -> _Folded:
    enc, lat, cmd = cmvae.encoder, nw.LATENT_DIM, nw.COMMAND_DIM

    def wb(lin):
        return _np(lin.weight).T.astype(np.float64), _np(lin.bias).astype(np.float64)

    keep = 1.0 - enc.config.dropout_rate
    (w1, b1), fc2, (w3, b3) = wb(enc.fc1), wb(enc.fc2), wb(enc.fc3)
    w3[:, lat:] *= 0.5
    b3[lat:] *= 0.5
    if "trunk" in sites:
        w1 /= keep
    if "head" in sites:
        w3 /= keep
    lo, hi = np.asarray(nw.COMMAND_LOW, np.float64), np.asarray(nw.COMMAND_HIGH, np.float64)
    a, c = (hi - lo) / 2, (hi + lo) / 2                              # denormalise_commands(u) = u * a + c
    if cfg.policy == "ensemble":
        layers = [(_np(getattr(policy, f"w{k}")).astype(np.float64), _np(getattr(policy, f"b{k}")).astype(np.float64))
                  for k in range(3)]
    else:
        layers = [wb(layer) for layer in policy.net if isinstance(layer, torch.nn.Linear)]
    w, b = layers[-1]
    w[..., :cmd] *= a
    b[..., :cmd] = b[..., :cmd] * a + c
    mlps = cmvae.gate.mlps
    g0, g1, g2 = np.zeros((lat, 4 * 64)), np.zeros((4 * 64, 4 * 32)), np.zeros((4 * 32, 4))
    for i, mlp in enumerate(mlps):
        g0[i, i * 64:(i + 1) * 64] = _np(mlp[0].weight)[:, 0]
        g1[i * 64:(i + 1) * 64, i * 32:(i + 1) * 32] = _np(mlp[2].weight).T
        g2[i * 32:(i + 1) * 32, i] = _np(mlp[4].weight)[0]
    gb0, gb1, gb2 = (np.concatenate([_np(mlp[k].bias) for mlp in mlps]).astype(np.float64) for k in (0, 2, 4))
    lo, hi = np.asarray(nw.GATE_LOW, np.float64), np.asarray(nw.GATE_HIGH, np.float64)
    ga, gc = (hi - lo) / 2, (hi + lo) / 2
    scale2 = _np(nw.command_scale() ** 2).astype(np.float64) * np.asarray(cfg.variance_scale, np.float64)
    return _Folded([(w1, b1), fc2, (w3, b3)], layers, [(g0, gb0), (g1, gb1), (g2 * ga, gb2 * ga + gc)], scale2)


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().float().numpy()


# ---------------------------------------------------------------- the torch backend


def _fold_bn(conv: torch.nn.Conv2d, bn: torch.nn.BatchNorm2d) -> torch.nn.Conv2d:
    """bn(conv(x)) as one convolution (inference statistics)."""
    out = torch.nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding)
    with torch.no_grad():
        s = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        out.weight.copy_(conv.weight * s[:, None, None, None])
        out.bias.copy_((conv.bias - bn.running_mean) * s + bn.bias)
    return out.eval().requires_grad_(False)


class FoldedTrunk(torch.nn.Module):
    """Encoder stage 0 for inference: the pre-activation blocks' second batch norm folded into conv1."""

    def __init__(self, enc: nw.Encoder):
        super().__init__()
        self.conv0, self.pool = enc.conv0, enc.pool
        self.bn1 = torch.nn.ModuleList(b.bn1 for b in enc.blocks)
        self.conv1 = torch.nn.ModuleList(_fold_bn(b.conv1, b.bn2) for b in enc.blocks)
        self.conv2 = torch.nn.ModuleList(b.conv2 for b in enc.blocks)
        self.short = torch.nn.ModuleList(b.short for b in enc.blocks)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.pool(self.conv0(x))
        for bn1, c1, c2, sh in zip(self.bn1, self.conv1, self.conv2, self.short):
            h = c2(F.relu(c1(F.relu(bn1(x)))))
            x = h.add_(sh(x))
        return torch.flatten(x, 1)


def _torch_forward(cfg: ModelConfig, sites: tuple[str, ...], trunk, enc: nw.Encoder, gate: nw.GateHead,
                   policy: torch.nn.Module, x: torch.Tensor, noise: list[np.ndarray]) -> dict[str, torch.Tensor]:
    """The model in torch with the noise given: Encoder.encode with stage 0 by `trunk` and the drawn masks, then
    sampling, the policy and the mixture moments."""
    b, m, lat = x.shape[0], cfg.latent_samples, nw.LATENT_DIM
    rate, keep_at = enc.config.dropout_rate, keep_threshold(enc.config.dropout_rate)

    def drop(site: str, h: torch.Tensor) -> torch.Tensor:                # nw.dropout with the drawn mask
        keep = torch.from_numpy(noise[sites.index(site)]).view(h.shape) >= keep_at
        return h * keep / (1.0 - rate)

    mu, logvar = enc.encode(x, m, mc_dropout=bool(sites), stage0=trunk, drop=drop)
    z = mu + torch.exp(0.5 * logvar) * torch.from_numpy(noise[-1]) if cfg.sample_latent else mu   # [B, M, 10]
    flat = z.reshape(b * m, lat)
    if cfg.policy == "ensemble":
        mean, var = policy(flat)                                                        # [N, B*M, 4]
        mean = mean.view(cfg.members, b, m, 4).permute(1, 2, 0, 3).reshape(b, m * cfg.members, 4)
        var = var.view(cfg.members, b, m, 4).permute(1, 2, 0, 3).reshape(b, m * cfg.members, 4)
    elif cfg.policy == "probabilistic":
        mean, var = policy(flat)
        mean, var = mean.view(b, m, 4), var.view(b, m, 4)
    else:
        mean, var = policy(flat).view(b, m, 4), None
    means = nw.denormalise_commands(mean)
    scale2 = nw.command_scale() ** 2 * torch.tensor(cfg.variance_scale)
    variances = var * scale2 if var is not None else torch.full_like(means, DETERMINISTIC_VARIANCE)
    aleatoric = variances.mean(1)
    epistemic = means.var(1, unbiased=False)
    return {"latent": z, "means": means, "variances": variances, "mean": means.mean(1),
            "variance": aleatoric + epistemic, "aleatoric": aleatoric, "epistemic": epistemic,
            "gate_pose": nw.denormalise_gate(gate(mu.mean(1)))}


class _TorchRunner:
    """The folded layers in eager torch: the trunk's batch norms folded, channels-last memory, dense layers as
    addmm / baddbmm on float32 copies of the folded weights."""

    def __init__(self, cfg: ModelConfig, cmvae: nw.CMVAE, policy: torch.nn.Module, sites: tuple[str, ...]):
        self.cfg, self.sites = cfg, sites
        enc = copy.deepcopy(cmvae.encoder).eval().requires_grad_(False)
        self.trunk = FoldedTrunk(enc).eval().to(memory_format=torch.channels_last)
        f = _fold(cfg, cmvae, policy, sites)

        def t(a):
            return torch.from_numpy(np.asarray(a, np.float32))

        self.heads = [(t(w), t(b)) for w, b in f.heads]
        self.gate = [(t(w), t(b)) for w, b in f.gate]
        if cfg.policy == "ensemble":      # first layer shared by the members: one [10, N*256] product
            (w0, b0), *rest = f.policy
            self.policy = [(t(w0.transpose(1, 0, 2).reshape(w0.shape[1], -1)), t(b0.reshape(-1)))]
            self.policy += [(t(w), t(b)) for w, b in rest]
        else:
            self.policy = [(t(w), t(b)) for w, b in f.policy]
        self.scale2 = t(f.scale2)
        self.keep_at = keep_threshold(cmvae.encoder.config.dropout_rate)
        self.n = cfg.members

    def prepare(self, noise: list[np.ndarray]) -> list:
        """The noise as run() takes it: each dropout site's bits as a boolean keep mask, then eps."""
        n = len(self.sites)
        return [torch.from_numpy(bits >= self.keep_at) for bits in noise[:n]] + noise[n:]

    def run(self, batch: np.ndarray, noise: list) -> tuple[list[np.ndarray], float]:
        cfg, m, lat, cmd = self.cfg, self.cfg.latent_samples, nw.LATENT_DIM, nw.COMMAND_DIM
        b = batch.shape[0]
        masks = dict(zip(self.sites, noise))
        with torch.inference_mode():
            h = self.trunk(images_to_tensor(batch).contiguous(memory_format=torch.channels_last)).relu_()
            if "trunk" in masks:
                h = (h.view(b, 1, -1) * masks["trunk"]).view(b * m, -1)
            (w1, b1), (w2, b2), (w3, b3) = self.heads
            h = torch.addmm(b2, torch.addmm(b1, h, w1).relu_(), w2).relu_()
            if "head" in masks:
                h = (h.view(b, -1, h.shape[1]) * masks["head"]).view(b * m, -1)
            out = torch.addmm(b3, h, w3)
            if out.shape[0] == b:                                          # no dropout: one pass per frame
                mu_mean = out[:, :lat]
                out = out.unsqueeze(1).expand(-1, m, -1)
            else:
                out = out.view(b, m, -1)
                mu_mean = out[..., :lat].mean(1)
            mu = out[..., :lat]
            z = torch.addcmul(mu, out[..., lat:].exp(), torch.from_numpy(noise[-1])) if cfg.sample_latent else mu
            h = z.reshape(b * m, lat)
            if cfg.policy == "ensemble":
                (w0, b0), (w1, b1), (w2, b2) = self.policy
                h = torch.addmm(b0, h, w0).relu_().view(b * m, self.n, -1).transpose(0, 1)     # [N, B*M, 256]
                h = torch.baddbmm(b2, torch.baddbmm(b1, h, w1).relu_(), w2)                     # [N, B*M, 8]
                out = h.view(self.n, b, m, -1).permute(1, 2, 0, 3).reshape(b, m * self.n, -1)
            else:
                for k, (w, bias) in enumerate(self.policy):
                    h = torch.addmm(bias, h, w)
                    h = h.relu_() if k < len(self.policy) - 1 else h
                out = h.view(b, m, -1)
            means = out[..., :cmd]
            if cfg.policy == "deterministic":
                variances = torch.full_like(means, DETERMINISTIC_VARIANCE)
            else:
                variances = (F.softplus(out[..., cmd:]) + nw.VARIANCE_FLOOR) * self.scale2
            mixture = means.mean(1)
            aleatoric = variances.mean(1)
            epistemic = means.var(1, unbiased=False)
            total = aleatoric + epistemic
            (g0, c0), (g1, c1), (g2, c2) = self.gate
            gate = torch.addmm(c2, torch.addmm(c1, torch.addmm(c0, mu_mean, g0).relu_(), g1).relu_(), g2)
            outs = (z, means, variances, mixture, total, aleatoric, epistemic, gate)
            finite = float(z.sum() + mixture.sum() + total.sum() + gate.sum())
            return [o.contiguous().numpy() for o in outs], finite


# ---------------------------------------------------------------- the ONNX Runtime backend
# A minimal ONNX (protobuf) writer, so the backend needs only the onnxruntime package: field numbers from onnx.proto.

_FLOAT, _UINT8, _INT64 = 1, 2, 7


def _varint(n: int) -> bytes:
    n &= (1 << 64) - 1
    out = bytearray()
    while True:
        byte, n = n & 0x7F, n >> 7
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _pb_int(field: int, v: int) -> bytes:
    return _varint(field << 3) + _varint(v)


def _pb_bytes(field: int, payload: bytes | str) -> bytes:
    payload = payload.encode() if isinstance(payload, str) else payload
    return _varint(field << 3 | 2) + _varint(len(payload)) + payload


def _pb_tensor(name: str, a: np.ndarray) -> bytes:
    dtype = {np.dtype(np.float32): _FLOAT, np.dtype(np.int64): _INT64}[a.dtype]
    dims = b"".join(_pb_int(1, d) for d in a.shape)
    return dims + _pb_int(2, dtype) + _pb_bytes(8, name) + _pb_bytes(9, np.ascontiguousarray(a).tobytes())


def _pb_attribute(name: str, v) -> bytes:
    head = _pb_bytes(1, name)
    if isinstance(v, float):
        return head + _varint(2 << 3 | 5) + struct.pack("<f", v) + _pb_int(20, 1)
    if isinstance(v, int):
        return head + _pb_int(3, v) + _pb_int(20, 2)
    if isinstance(v, np.ndarray):
        return head + _pb_bytes(5, _pb_tensor(name, v)) + _pb_int(20, 4)
    return head + b"".join(_pb_int(8, int(i)) for i in v) + _pb_int(20, 7)     # ints


def _pb_value_info(name: str, elem: int, shape: tuple) -> bytes:
    dims = b"".join(_pb_bytes(1, _pb_bytes(2, d) if isinstance(d, str) else _pb_int(1, d)) for d in shape)
    return _pb_bytes(1, name) + _pb_bytes(2, _pb_bytes(1, _pb_int(1, elem) + _pb_bytes(2, dims)))


class _Graph:
    """Nodes, initializers, inputs and outputs of one ONNX graph (opset 17), serialised by `model_bytes`."""

    OPSET, IR_VERSION = 17, 8

    def __init__(self):
        self.nodes: list[tuple[str, str, list[str], list[str], dict]] = []    # name, op, inputs, outputs, attrs
        self.inits: list[bytes] = []
        self.inputs: list[bytes] = []
        self.outputs: list[bytes] = []
        self.count = 0
        self.stage = "graph"        # node names start with it: ONNX Runtime's profile is summed per stage

    def _name(self, kind: str) -> str:
        self.count += 1
        return f"{self.stage}/{kind}{self.count}"

    def input(self, name: str, elem: int, shape: tuple) -> str:
        self.inputs.append(_pb_value_info(name, elem, shape))
        return name

    def output(self, value: str, name: str, shape: tuple) -> None:
        """Graph output `name`: the value, renamed (it must be a node's output that is no other output)."""
        for _, _, ins, outs, _ in self.nodes:
            ins[:] = [name if i == value else i for i in ins]
            outs[:] = [name if o == value else o for o in outs]
        self.outputs.append(_pb_value_info(name, _FLOAT, shape))

    def const(self, a, dtype=np.float32) -> str:
        name = self._name("c")
        self.inits.append(_pb_tensor(name, np.asarray(a, dtype=dtype)))
        return name

    def ints(self, values) -> str:
        return self.const(list(values), np.int64)

    def op(self, op_type: str, *inputs: str, n_out: int = 1, **attrs):
        """A node; its output's name (a list of n_out names when n_out > 1)."""
        name = self._name(op_type.lower())
        outs = [name] if n_out == 1 else [f"{name}:{i}" for i in range(n_out)]
        self.nodes.append((name, op_type, list(inputs), outs, attrs))
        return outs[0] if n_out == 1 else list(outs)

    def model_bytes(self) -> bytes:
        graph = b"".join(_pb_bytes(1, b"".join(_pb_bytes(1, i) for i in ins) + b"".join(_pb_bytes(2, o) for o in outs)
                                   + _pb_bytes(3, name) + _pb_bytes(4, op)
                                   + b"".join(_pb_bytes(5, _pb_attribute(k, v)) for k, v in attrs.items()))
                         for name, op, ins, outs, attrs in self.nodes)
        graph += _pb_bytes(2, "navigation") + b"".join(_pb_bytes(5, t) for t in self.inits)
        graph += b"".join(_pb_bytes(11, v) for v in self.inputs) + b"".join(_pb_bytes(12, v) for v in self.outputs)
        opset = _pb_bytes(1, "") + _pb_int(2, self.OPSET)
        return _pb_int(1, self.IR_VERSION) + _pb_bytes(2, "gatepilot") + _pb_bytes(7, graph) + _pb_bytes(8, opset)


class _Layers:
    """The networks' layers as ONNX nodes of graph g."""

    def __init__(self, g: _Graph):
        self.g = g

    def linear(self, x: str, lin: torch.nn.Linear) -> str:
        return self.g.op("Gemm", x, self.g.const(_np(lin.weight)), self.g.const(_np(lin.bias)), transB=1)

    def conv(self, x: str, c: torch.nn.Conv2d) -> str:
        k, s, p = c.kernel_size[0], c.stride[0], c.padding[0]
        return self.g.op("Conv", x, self.g.const(_np(c.weight)), self.g.const(_np(c.bias)), kernel_shape=[k, k],
                         strides=[s, s], pads=[p] * 4)

    def bn(self, x: str, b: torch.nn.BatchNorm2d) -> str:      # ONNX Runtime folds it into a preceding conv
        stats = (b.weight, b.bias, b.running_mean, b.running_var)
        return self.g.op("BatchNormalization", x, *(self.g.const(_np(t)) for t in stats), epsilon=float(b.eps))

    def trunk(self, x: str, enc: nw.Encoder) -> str:
        """Encoder stage 0: x [B, 3, 64, 64] -> [B, 512]."""
        g = self.g
        x = g.op("MaxPool", self.conv(x, enc.conv0), kernel_shape=[2, 2], strides=[2, 2])
        for blk in enc.blocks:
            h = self.conv(g.op("Relu", self.bn(self.conv(g.op("Relu", self.bn(x, blk.bn1)), blk.conv1), blk.bn2)),
                          blk.conv2)
            x = g.op("Add", h, self.conv(x, blk.short))
        return g.op("Flatten", x, axis=1)

    def stage1(self, x: str, enc: nw.Encoder) -> str:
        g = self.g
        return g.op("Relu", self.linear(g.op("Relu", self.linear(g.op("Relu", x), enc.fc1)), enc.fc2))

    def cols(self, x: str, start: int, stop: int) -> str:
        return self.g.op("Slice", x, self.g.ints([start]), self.g.ints([stop]), self.g.ints([-1]))


def onnx_encoder(cmvae: nw.CMVAE) -> bytes:
    """One dropout-free encoder pass as ONNX (x [B, 3, 64, 64] in [-1, 1] -> [B, 20]): the benchmarks' floor."""
    g = _Graph()
    layers, enc = _Layers(g), cmvae.encoder
    with torch.no_grad():
        x = g.input("x", _FLOAT, ("B", 3, nw.IMAGE_SIZE, nw.IMAGE_SIZE))
        g.stage = "trunk"
        h = layers.trunk(x, enc)
        g.stage = "heads"
        g.output(layers.linear(layers.stage1(h, enc), enc.fc3), "out", ("B", 2 * nw.LATENT_DIM))
    return g.model_bytes()


def onnx_graph(cfg: ModelConfig, cmvae: nw.CMVAE, policy: torch.nn.Module, sites: tuple[str, ...]) -> bytes:
    """The model as one ONNX graph: inputs image [B, 64, 64, 3] uint8 and the noise as _OnnxRunner.prepare
    gives it (keep_trunk [B, M, 512], keep_head [B, M, 32] float32 0 / 1 dropout masks, eps [B, M, 10]); outputs
    FIELDS, then "finite" [B] (finite iff every field is). Node names start with their stage: input, trunk,
    heads, sampling, policy, mixture, gate, outputs.

    The layers after the trunk are _fold's; besides, the ensemble runs as 1x1 convolutions (grouped by member)
    and softplus as relu(x) + log(1 + exp(-|x|)) for many components (ONNX Runtime's Softplus is slow)."""
    g = _Graph()
    layers, enc, m = _Layers(g), cmvae.encoder, cfg.latent_samples
    size, lat, cmd = nw.IMAGE_SIZE, nw.LATENT_DIM, nw.COMMAND_DIM

    def dense(x, w, b, relu):                        # x @ w + b, w [in, out]
        return g.op("Gemm", x, g.const(w), g.const(b)) if not relu else g.op("Relu", dense(x, w, b, False))

    def dropout(x, width, keep):         # nw.dropout without its 1 / (1 - rate), folded into the next layer
        x = g.op("Reshape", x, g.ints([-1, 1 if x_rows[0] == "B" else m, width]))       # [B, 1 or M, width]
        x = g.op("Mul", x, keep)                                                          # [B, M, width]
        x_rows[0] = "BM"
        return g.op("Reshape", x, g.ints([-1, width]))                                    # [B*M, width]

    x_rows = ["B"]                       # rows of h: B (once per frame) until the first dropout, then B*M

    g.stage = "input"
    image = g.input("image", _UINT8, ("B", size, size, 3))
    noise = {s: g.input(f"keep_{s}", _FLOAT, ("B", m, _SITE_WIDTH[s])) for s in sites}
    x = g.op("Sub", g.op("Div", g.op("Cast", g.op("Transpose", image, perm=[0, 3, 1, 2]), to=_FLOAT),
                         g.const(127.5)), g.const(1.0))
    g.stage = "trunk"
    h = layers.trunk(x, enc)                                                               # [B, 512]
    g.stage = "heads"
    f = _fold(cfg, cmvae, policy, sites)
    (w1, b1), (w2, b2), (w3, b3) = f.heads
    if not sites:
        out = dense(dense(dense(g.op("Relu", h), w1, b1, True), w2, b2, True), w3, b3, False)  # [B, 20]
        mu_mean = layers.cols(out, 0, lat)
        out = g.op("Expand", g.op("Unsqueeze", out, g.ints([1])), g.ints([1, m, 1]))       # [B, M, 20]
    else:
        if sites[0] == "trunk":       # stage 1 starts with a ReLU: relu(dropout(h)) = dropout(relu(h))
            h = dropout(g.op("Relu", h), 512, noise["trunk"])
        else:
            h = g.op("Relu", h)
        h = dense(dense(h, w1, b1, True), w2, b2, True)
        if "head" in sites:
            h = dropout(h, 32, noise["head"])
        out = g.op("Reshape", dense(h, w3, b3, False), g.ints([-1, m, 2 * lat]))           # [B, M, 20]
        mu_mean = None
    mu, log_sigma = g.op("Split", out, g.ints([lat, lat]), axis=-1, n_out=2)
    if mu_mean is None:
        mu_mean = g.op("ReduceMean", mu, axes=[1], keepdims=0)
    g.stage = "sampling"
    if cfg.sample_latent:
        eps = g.input("eps", _FLOAT, ("B", m, lat))
        z = g.op("Add", mu, g.op("Mul", g.op("Exp", log_sigma), eps))
    else:
        z = mu
    flat = g.op("Reshape", z, g.ints([-1, lat]))                                           # [B*M, 10]

    g.stage = "policy"
    if cfg.policy == "ensemble":         # members as 1x1 convolutions over the B*M samples: [1, channels, B*M]
        n = cfg.members
        h = g.op("Reshape", g.op("Transpose", flat, perm=[1, 0]), g.ints([1, lat, -1]))   # [1, 10, B*M]
        for k, (w, b) in enumerate(f.policy):
            width = w.shape[2]
            w = w.transpose(0, 2, 1).reshape(n * width, w.shape[1], 1)      # member i: output channels i*width...
            h = g.op("Conv", h, g.const(w), g.const(b.reshape(-1)), kernel_shape=[1], group=1 if k == 0 else n)
            h = g.op("Relu", h) if k < 2 else h
        h = g.op("Transpose", g.op("Reshape", h, g.ints([n, 2 * cmd, -1, m])), perm=[2, 3, 0, 1])  # [B, M, N, 8]
        out = g.op("Reshape", h, g.ints([-1, m * n, 2 * cmd]))                             # [B, M*N, 8]
    else:
        h = flat
        for k, (w, b) in enumerate(f.policy):
            h = dense(h, w, b, k < len(f.policy) - 1)
        out = g.op("Reshape", h, g.ints([-1, m, f.policy[-1][0].shape[1]]))
    g.stage = "mixture"
    if cfg.policy == "deterministic":
        means = out
        variances = g.op("Expand", g.const(np.full((1, 1, 1), DETERMINISTIC_VARIANCE)), g.op("Shape", means))
    else:
        means, raw = g.op("Split", out, g.ints([cmd, cmd]), axis=-1, n_out=2)
        if cfg.control_samples >= 32:    # Softplus is a slow scalar loop: relu(x) + log(1 + exp(-|x|)), 7 nodes
            soft = g.op("Add", g.op("Relu", raw),
                        g.op("Log", g.op("Add", g.op("Exp", g.op("Neg", g.op("Abs", raw))), g.const(1.0))))
        else:
            soft = g.op("Softplus", raw)
        var = g.op("Add", soft, g.const(nw.VARIANCE_FLOOR))       # scale tiled: ORT's [4] broadcast is slow
        variances = g.op("Mul", var, g.const(np.tile(f.scale2, (1, cfg.control_samples, 1))))
    centre = g.op("ReduceMean", means, axes=[1], keepdims=1)                               # [B, 1, 4]
    dev = g.op("Sub", means, centre)
    epistemic = g.op("ReduceMean", g.op("Mul", dev, dev), axes=[1], keepdims=0)
    aleatoric = g.op("ReduceMean", variances, axes=[1], keepdims=0)
    mixture = g.op("Squeeze", centre, g.ints([1]))
    total = g.op("Add", aleatoric, epistemic)

    g.stage = "gate"
    (g0, c0), (g1, c1), (g2, c2) = f.gate
    gate = dense(dense(dense(mu_mean, g0, c0, True), g1, c1, True), g2, c2, False)

    g.stage = "outputs"
    # "finite" [B] is finite iff every field is: a non-finite component mean or variance reaches the mixture
    # mean or the total variance (a ReLU may hide a NaN of the latent, so that is summed itself)
    finite = g.op("Add", g.op("ReduceSum", g.op("Sum", mixture, total, gate), g.ints([1]), keepdims=0),
                  g.op("ReduceSum", z, g.ints([1, 2]), keepdims=0))
    values = {"latent": z, "means": means, "variances": variances, "mean": mixture, "variance": total,
              "aleatoric": aleatoric, "epistemic": epistemic, "gate_pose": gate}
    for name, shape in _layout(cfg):
        g.output(values[name], name, ("B", *shape))
    g.output(finite, "finite", ("B",))
    return g.model_bytes()


def _layout(cfg: ModelConfig) -> list[tuple[str, tuple[int, ...]]]:
    """Each field's shape per frame, in the order of FIELDS."""
    m, k, lat, cmd = cfg.latent_samples, cfg.control_samples, nw.LATENT_DIM, nw.COMMAND_DIM
    return list(zip(FIELDS, ((m, lat), (k, cmd), (k, cmd), (cmd,), (cmd,), (cmd,), (cmd,), (4,))))


def ort_session(graph: bytes, threads: int, profile: str | None = None):
    """An ONNX Runtime CPU session as the "onnx" backend makes it: `threads` intra-op threads without spinning
    (processes that share the cores must not spin), sequential, all graph optimisations (NCHWc layouts)."""
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.log_severity_level = 3
    if profile:
        so.enable_profiling, so.profile_file_prefix = True, profile
    return ort.InferenceSession(graph, so, providers=["CPUExecutionProvider"])


class _OnnxRunner:
    """ONNX Runtime sessions of one model, no spinning: a single frame runs on one intra-op thread, a batch on
    torch's thread count (each session made when first needed). At batch 1 a second thread that must be woken
    for every node costs more than it saves (bench/bench_models.py times both), and one thread leaves the other
    core to the bridge; a flight's predictions so do not depend on the thread count."""

    def __init__(self, cfg: ModelConfig, cmvae: nw.CMVAE, policy: torch.nn.Module, sites: tuple[str, ...]):
        with torch.no_grad():
            self.graph = onnx_graph(cfg, cmvae, policy, sites)
        self.feeds = ["image", *(f"keep_{s}" for s in sites)] + (["eps"] if cfg.sample_latent else [])
        self.keep_at, self.n_sites = keep_threshold(cmvae.encoder.config.dropout_rate), len(sites)
        self.outputs = [*FIELDS, "finite"]
        self.sessions: dict[int, Callable] = {}      # threads -> the session's run
        self.run_for(1)

    def __getstate__(self):                # picklable: the sessions are made again where they are used
        return {**self.__dict__, "sessions": {}}

    def run_for(self, batch: int) -> Callable:
        """The session's run(output names, feeds, options). InferenceSession.run checks the feeds' names against
        the graph's on every call (about 10 us at batch 1, 3 % of M0's predict); the names here are the graph's
        own, so the check is skipped where the wrapped session is there to call."""
        threads = 1 if batch == 1 else torch.get_num_threads()
        if threads not in self.sessions:
            session = ort_session(self.graph, threads)
            self.sessions[threads] = getattr(session, "_sess", session).run
        return self.sessions[threads]

    def prepare(self, noise: list[np.ndarray]) -> list[np.ndarray]:
        """The noise as the graph takes it: each dropout site's bits as a float32 keep mask (0 or 1), then eps.
        The test is done here rather than in the graph so that noise drawn ahead of a frame carries it (two
        nodes over 17 k elements, about 4 % of M0's graph)."""
        n = self.n_sites
        return [(bits >= self.keep_at).astype(np.float32) for bits in noise[:n]] + noise[n:]

    def run(self, batch: np.ndarray, noise: list[np.ndarray]) -> tuple[list[np.ndarray], float]:
        feeds = dict(zip(self.feeds, (np.ascontiguousarray(batch), *noise)))
        *arrays, finite = self.run_for(batch.shape[0])(self.outputs, feeds, None)
        return arrays, sum(finite.tolist())
