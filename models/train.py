"""Training of the CMVAE (on D_p) and of the control policies (on D_c, encoder frozen), seeded and resumable.

Checkpoints are written after every epoch under `ckpt_dir` and picked up again by a run with the same config and
seed; the final weights and their cards go to `out_dir` (models/weights/ when shipping), and then the checkpoint
is removed, so the next run (another DAgger round, other data) starts afresh.

Perception loss: MSE(image) + gate_weight * MSE(gate) + kl_weight * KL, pixels and gate pose in [-1, 1], KL
summed over the 10 latent dims and averaged over the batch; kl_weight = beta * 10 / (64*64*3) with beta = 8
(the reference's beta, normalised by input over latent size as in beta-VAE). gate_weight = 10: with equal weights
the reconstruction term owns the shared encoder and the gate head learns nothing in a few epochs (measured here;
a PyTorch reproduction of the CMVAE also needed larger MSE weights). The encoder's log-variance starts at -6.
Control: the five ensemble members and the single probabilistic policy are one stacked EnsemblePolicy(6), each
member with its own shuffling, trained with the heteroscedastic NLL on latents re-sampled z = mu + sigma * eps every
epoch (the same draw the models make in flight); the deterministic policy is trained with MSE on the same draws.
"""
from __future__ import annotations

import pickle
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from models import networks as nw
from models import weights as wt
from models.navigation import images_to_tensor

Scorer = Callable[[nw.CMVAE, list, int], list[float]]

THREADS = 2


@dataclass(frozen=True)
class PerceptionConfig:
    epochs: int = 8
    batch: int = 64
    lr: float = 1e-3
    image_weight: float = 1.0
    gate_weight: float = 10.0
    kl_weight: float = 8.0 * nw.LATENT_DIM / (3 * nw.IMAGE_SIZE ** 2)
    dropout_rate: float = 0.2
    dropout_at: tuple[str, ...] = ("trunk",)
    decoder: str = "small"
    val_fraction: float = 0.2


@dataclass(frozen=True)
class ControlConfig:
    epochs: int = 40
    batch: int = 64
    lr: float = 1e-3
    members: int = 5
    val_every_lap: int = 10      # every 10th lap is validation (90/10 split, whole laps so frames do not leak)
    # The same policies serve M1-M4 (dropout off) and M0 (MC dropout on): each training latent comes from the
    # dropout-off pass with probability 1 - dropout_mix, else from one of dropout_passes MC-dropout passes.
    dropout_passes: int = 4
    dropout_mix: float = 0.5
    # Train a pool of probabilistic members and keep the ones that fly (experiments/selection.py); 0: no selection,
    # the first `members` form the ensemble and the next one the single policy.
    pool: int = 16


def _gen(seed: int, epoch: int, stream: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(int(seed) * 1_000_003 + epoch * 101 + stream)


def split_indices(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded random (train, val) split of range(n)."""
    perm = np.random.default_rng(seed).permutation(n)
    k = int(round(n * val_fraction))
    return np.sort(perm[k:]), np.sort(perm[:k])


def split_laps(laps: np.ndarray, every: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, val) indices: the frames of every `every`-th lap are validation."""
    val = (np.asarray(laps) % every) == every - 1
    if not val.any() or val.all():
        n = len(laps)
        val = np.arange(n) >= n - max(1, n // every)
    return np.flatnonzero(~val), np.flatnonzero(val)


class _Checkpoint:
    """One file, rewritten atomically after each epoch; refuses to resume a run of another config."""

    def __init__(self, path: Path, meta: dict):
        self.path, self.meta = path, meta

    def load(self) -> dict | None:
        if not self.path.is_file():
            return None
        try:
            ck = torch.load(self.path, map_location="cpu", weights_only=False)
        except (RuntimeError, OSError, EOFError, pickle.UnpicklingError) as e:      # cut short, not a checkpoint
            raise ValueError(f"{self.path}: unreadable checkpoint ({e}); delete it to train from the start") from None
        if not isinstance(ck, dict) or ck.get("meta") != self.meta:
            raise ValueError(f"{self.path}: checkpoint of a different run (config, seed or data); "
                             "delete it or pick another --ckpt-dir")
        return ck

    def save(self, **state) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        torch.save({"meta": self.meta, **state}, tmp)
        tmp.replace(self.path)

    def finish(self) -> None:
        """The weights are written: the next run (say, after a DAgger round) starts afresh."""
        self.path.unlink(missing_ok=True)


def _log(msg: str) -> None:
    tqdm.write(msg)


# ---------------------------------------------------------------- perception


def perception_losses(model: nw.CMVAE, x: torch.Tensor, g: torch.Tensor, cfg: PerceptionConfig,
                      generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    mean, logvar, _, recon, gate = model(x, generator)
    out = {"gate": F.mse_loss(gate, g),
           "kl": (-0.5 * (1 + logvar - mean ** 2 - logvar.exp()).sum(1)).mean()}
    out["image"] = F.mse_loss(recon, x) if recon is not None else torch.zeros(())
    out["loss"] = cfg.image_weight * out["image"] + cfg.gate_weight * out["gate"] + cfg.kl_weight * out["kl"]
    return out


@torch.no_grad()
def gate_errors(cmvae: nw.CMVAE, images: np.ndarray, gates: np.ndarray, batch: int = 256) -> dict:
    """Mean absolute error of r (m), theta, psi, phi_rel (deg) from the latent mean, dropout off."""
    cmvae.eval()
    preds = []
    for i in range(0, len(images), batch):
        mu, _ = cmvae.encoder.encode(images_to_tensor(images[i:i + batch]), 1, mc_dropout=False)
        preds.append(nw.denormalise_gate(cmvae.gate(mu[:, 0])))
    err = np.abs(torch.cat(preds).numpy() - gates).mean(0) if preds else np.full(4, np.nan)
    return {"r_m": float(err[0]), "theta_deg": float(np.degrees(err[1])), "psi_deg": float(np.degrees(err[2])),
            "phi_rel_deg": float(np.degrees(err[3]))}


def _evaluate_perception(model, images, gates, cfg) -> dict:
    model.eval()
    sums, n = {}, 0
    with torch.no_grad():
        for i in range(0, len(images), 256):
            x = images_to_tensor(images[i:i + 256])
            g = nw.normalise_gate(torch.from_numpy(gates[i:i + 256]).float())
            losses = perception_losses(model, x, g, cfg, _gen(0, 0, 7))
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v) * len(x)
            n += len(x)
    out = {k: v / max(n, 1) for k, v in sums.items()}
    out["gate_mae"] = gate_errors(model, images, gates)
    return out


def train_perception(images: np.ndarray, gates: np.ndarray, out_dir: str | Path, ckpt_dir: str | Path,
                     cfg: PerceptionConfig = PerceptionConfig(), seed: int = 0, data_info: dict | None = None,
                     progress: bool = True) -> dict:
    """Train the CMVAE on D_p (images uint8 [n,64,64,3], gate pose [n,4] physical); returns the card written."""
    torch.set_num_threads(THREADS)
    if len(images) != len(gates) or len(images) < 2:
        raise ValueError(f"need matching images and gate poses (>= 2), got {len(images)} and {len(gates)}")
    tr, va = split_indices(len(images), cfg.val_fraction, seed)
    torch.manual_seed(seed)
    model = nw.CMVAE(nw.EncoderConfig(cfg.dropout_rate, tuple(cfg.dropout_at)), decoder=cfg.decoder)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    meta = {"kind": "cmvae", "config": {**asdict(cfg), "epochs": None}, "seed": seed, "n": len(images)}
    ck = _Checkpoint(Path(ckpt_dir) / "cmvae.ckpt", meta)
    state = ck.load()
    start, history, elapsed = 0, [], 0.0
    if state:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optim"])
        start, history, elapsed = state["epoch"], state["history"], state["elapsed_s"]
        _log(f"perception: resuming after epoch {start}")
    else:
        history.append({"epoch": 0, "val": _evaluate_perception(model, images[va], gates[va], cfg)})
    gates_n = nw.normalise_gate(torch.from_numpy(np.asarray(gates, dtype=np.float32)))
    for epoch in range(start, cfg.epochs):
        t0 = time.perf_counter()
        model.train()
        g = _gen(seed, epoch)
        perm = tr[torch.randperm(len(tr), generator=g).numpy()]
        bar = tqdm(range(0, len(perm), cfg.batch), desc=f"perception {epoch + 1}/{cfg.epochs}",
                   disable=not progress, leave=False)
        total = 0.0
        for i in bar:
            idx = np.sort(perm[i:i + cfg.batch])
            losses = perception_losses(model, images_to_tensor(images[idx]), gates_n[idx], cfg, g)
            opt.zero_grad(set_to_none=True)
            losses["loss"].backward()
            opt.step()
            total += losses["loss"].item() * len(idx)
            bar.set_postfix(loss=f"{losses['loss'].item():.4f}")
        val = _evaluate_perception(model, images[va], gates[va], cfg)
        elapsed += time.perf_counter() - t0
        history.append({"epoch": epoch + 1, "train_loss": total / len(perm), "val": val})
        _log(f"perception epoch {epoch + 1}: train {total / len(perm):.4f} val {val['loss']:.4f} "
             f"gate MAE {val['gate_mae']} ({elapsed:.0f} s)")
        ck.save(epoch=epoch + 1, model=model.state_dict(), optim=opt.state_dict(), history=history,
                elapsed_s=elapsed)
    card = {"kind": "cmvae", "config": {"dropout_rate": cfg.dropout_rate, "dropout_at": list(cfg.dropout_at)},
            "training": asdict(cfg), "seed": seed, "epochs": cfg.epochs, "data": data_info or {},
            "split": {"train": len(tr), "val": len(va), "val_fraction": cfg.val_fraction, "split_seed": seed},
            "validation": history[-1]["val"] if history else {}, "history": history,
            "training_time_s": round(elapsed, 1), "hardware": wt.hardware()}
    saved = wt.save_weights(wt.cmvae_state(model), Path(out_dir) / "cmvae.pt", card)
    ck.finish()
    return saved


# ---------------------------------------------------------------- control


@torch.no_grad()
def fit_no_gate_dim(cmvae: nw.CMVAE, images: np.ndarray, visible: np.ndarray, seed: int = 0,
                    batch: int = 2000, ridge: float = 1e-3) -> dict:
    """Turn latent dim NO_GATE_DIM into "no gate in view" (+1) / "a gate in view" (-1), in place; returns the fit.

    D_p has no frame without a gate, so perception training leaves this dim unconstrained, and like the other
    unconstrained dims it carries nothing (its mean moves by about 0.1 against sigma 0.8 in the CMVAE of recipe H).
    Its mean row of the encoder's last dense layer becomes a ridge readout of that layer's input, the two classes
    weighted alike, fitted on one dropout-off and one MC-dropout pass per frame (M0 flies with dropout on); its
    log-variance row becomes the constant LOGVAR_INIT (sigma 0.05). The features, the other dims and the gate head
    do not change, so refitting on the same frames gives the same rows."""
    visible = np.asarray(visible)
    if len(images) != len(visible):
        raise ValueError(f"need one visible count per image, got {len(images)} images and {len(visible)} counts")
    none = visible == 0
    if none.all() or not none.any():
        raise ValueError(f"fitting the no-gate dim needs frames with and without a gate in view, got "
                         f"{int(none.sum())} of {len(none)} without")
    torch.set_num_threads(THREADS)
    cmvae.eval()
    enc, g, seen = cmvae.encoder, _gen(seed, 0), []
    off, drop = [], []
    hook = enc.fc3.register_forward_pre_hook(lambda _m, inp: seen.append(inp[0].double()))
    try:
        for i in range(0, len(images), batch):
            x = images_to_tensor(images[i:i + batch])
            enc.encode(x, 1, mc_dropout=False)
            off.append(seen.pop())
            enc.encode(x, 1, mc_dropout=True, generator=g)
            drop.append(seen.pop())
    finally:
        hook.remove()
    a = np.c_[torch.cat(off + drop).numpy(), np.ones(2 * len(images))]
    y = np.tile(np.where(none, 1.0, -1.0), 2)
    w = np.where(y > 0, 0.5 / none.mean(), 0.5 / (1 - none.mean()))
    coef = np.linalg.solve(a.T @ (a * w[:, None]) + ridge * np.eye(a.shape[1]), a.T @ (w * y))
    d = nw.NO_GATE_DIM
    enc.fc3.weight[d] = torch.from_numpy(coef[:-1]).float()
    enc.fc3.bias[d] = float(coef[-1])
    enc.fc3.weight[nw.LATENT_DIM + d] = 0.0
    enc.fc3.bias[nw.LATENT_DIM + d] = nw.LOGVAR_INIT
    score = a[:len(images)] @ coef            # dropout off
    return {"dim": d, "frames": len(images), "no_gate_frames": int(none.sum()), "seed": seed, "ridge": ridge,
            "recall": float((score[none] > 0).mean()), "false_alarms": float((score[~none] > 0).mean()),
            "mean_no_gate": float(score[none].mean()), "mean_gate": float(score[~none].mean())}


@torch.no_grad()
def encode_all(cmvae: nw.CMVAE, images: np.ndarray, batch: int = 256, dropout_passes: int = 0,
               seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Latent mean and log-variance of every image, [n, 1 + P, 10]: the dropout-off pass first, then
    P = dropout_passes MC-dropout passes (seeded)."""
    cmvae.eval()
    g = _gen(seed, 0, 7)
    mus, lvs = [], []
    for i in range(0, len(images), batch):
        x = images_to_tensor(images[i:i + batch])
        mu, lv = cmvae.encoder.encode(x, 1, mc_dropout=False)
        if dropout_passes:
            mu_d, lv_d = cmvae.encoder.encode(x, dropout_passes, mc_dropout=True, generator=g)
            mu, lv = torch.cat([mu, mu_d], 1), torch.cat([lv, lv_d], 1)
        mus.append(mu)
        lvs.append(lv)
    return torch.cat(mus), torch.cat(lvs)


def _control_val(stack, det, mu, lv, y, seed) -> dict:
    g = _gen(seed, 0, 9)
    z = nw.sample_latent(mu, lv, True, g)
    with torch.no_grad():
        m, v = stack(z)
        nll = [float(nw.gaussian_nll(y, m[k], v[k])) for k in range(stack.members)]
        mse = float(F.mse_loss(det(z), y))
    return {"nll_members": nll, "det_mse": mse}


def train_control(images: np.ndarray, commands: np.ndarray, laps: np.ndarray, cmvae: nw.CMVAE,
                  out_dir: str | Path, ckpt_dir: str | Path, cfg: ControlConfig = ControlConfig(), seed: int = 0,
                  data_info: dict | None = None, progress: bool = True, scorer: Scorer | None = None) -> dict:
    """Train ensemble, single probabilistic and deterministic policies on D_c; returns their cards.

    With cfg.pool, ``scorer(cmvae, members, seed) -> gates per member`` ranks the pool by flying it (closed
    loop, experiments.selection); it is passed in because flying needs the simulator, which models never
    imports. Its ``config`` attribute, if any, goes into the cards."""
    torch.set_num_threads(THREADS)
    if not (len(images) == len(commands) == len(laps)) or len(images) < 2:
        raise ValueError(f"need matching images, commands and laps (>= 2), got {len(images)}, {len(commands)}, "
                         f"{len(laps)}")
    tr, va = split_laps(laps, cfg.val_every_lap)
    mu_all, lv_all = encode_all(cmvae, images, dropout_passes=cfg.dropout_passes, seed=seed)
    mu, lv = mu_all[:, 0], lv_all[:, 0]                  # dropout off: validation, and the checkpoint's identity
    y = nw.normalise_commands(torch.from_numpy(np.asarray(commands, dtype=np.float32)))
    torch.manual_seed(seed)
    stack = nw.EnsemblePolicy(max(cfg.pool, cfg.members + 1))   # the pool the ensemble and M4's policy come from
    det = nw.DeterministicPolicy()
    opt = torch.optim.Adam(list(stack.parameters()) + list(det.parameters()), lr=cfg.lr)
    meta = {"kind": "control", "config": {**asdict(cfg), "epochs": None}, "seed": seed, "n": len(images),
            "cmvae": float(mu.abs().sum())}
    ck = _Checkpoint(Path(ckpt_dir) / "control.ckpt", meta)
    state = ck.load()
    start, history, elapsed = 0, [], 0.0
    if state:
        stack.load_state_dict(state["stack"])
        det.load_state_dict(state["det"])
        opt.load_state_dict(state["optim"])
        start, history, elapsed = state["epoch"], state["history"], state["elapsed_s"]
        _log(f"control: resuming after epoch {start}")
    else:
        history.append({"epoch": 0, "val": _control_val(stack, det, mu[va], lv[va], y[va], seed)})
    trt = torch.from_numpy(tr)
    n_mem = stack.members
    for epoch in tqdm(range(start, cfg.epochs), desc="control", disable=not progress):
        t0 = time.perf_counter()
        g = _gen(seed, epoch)
        passes = torch.randint(1, mu_all.shape[1], (len(tr),), generator=g) if mu_all.shape[1] > 1 else \
            torch.zeros(len(tr), dtype=torch.long)
        passes[torch.rand(len(tr), generator=g) >= cfg.dropout_mix] = 0
        z = nw.sample_latent(mu_all[trt, passes], lv_all[trt, passes], True, g)   # fresh latent draws
        yt = y[trt]
        perms = torch.stack([torch.randperm(len(tr), generator=g) for _ in range(n_mem)])   # [N+1, n]
        total = 0.0
        for i in range(0, len(tr), cfg.batch):
            idx = perms[:, i:i + cfg.batch]
            m, v = stack(z[idx])
            loss = nw.gaussian_nll(yt[idx], m, v) * n_mem + F.mse_loss(det(z[idx[0]]), yt[idx[0]])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += loss.item() * idx.shape[1]
        val = _control_val(stack, det, mu[va], lv[va], y[va], seed)
        elapsed += time.perf_counter() - t0
        history.append({"epoch": epoch + 1, "train_loss": total / len(tr), "val": val})
        ck.save(epoch=epoch + 1, stack=stack.state_dict(), det=det.state_dict(), optim=opt.state_dict(),
                history=history, elapsed_s=elapsed)
    if history:
        _log(f"control: {cfg.epochs} epochs, last val {history[-1]['val']} ({elapsed:.0f} s)")
    pool = [stack.member(k) for k in range(stack.members)]
    if cfg.pool:
        if scorer is None:
            raise ValueError("control training with a pool needs a closed-loop scorer (experiments.selection)")
        t_sel = time.perf_counter()
        scores = scorer(cmvae, pool, seed)
        order = best(scores, cfg.members + 1)
        chosen = {"ensemble": order[1:], "single": order[0]}    # the best flies alone as M4
        picked = {"gates_by_member": scores, **chosen, "config": getattr(scorer, "config", {}),
                  "time_s": round(time.perf_counter() - t_sel, 1)}
        _log(f"control: closed-loop selection {scores} -> ensemble {order[1:]}, single {order[0]}")
    else:
        chosen, picked = {"ensemble": list(range(cfg.members)), "single": cfg.members}, None
    ens = nw.EnsemblePolicy.from_members([pool[k] for k in chosen["ensemble"]])
    single = pool[chosen["single"]]
    common = {"training": asdict(cfg), "seed": seed, "epochs": cfg.epochs, "data": data_info or {},
              "selection": picked,
              "split": {"train": len(tr), "val": len(va), "val_every_lap": cfg.val_every_lap},
              "training_time_s": round(elapsed, 1), "hardware": wt.hardware(),
              "validation": history[-1]["val"] if history else {}}
    out = Path(out_dir)
    saved = {
        "ensemble": wt.save_weights(ens.state_dict(), out / "ensemble.pt",
                                    {"kind": "ensemble", "config": {"members": cfg.members}, **common}),
        "probabilistic": wt.save_weights(single.state_dict(), out / "probabilistic.pt",
                                         {"kind": "probabilistic", "config": {}, **common}),
        "deterministic": wt.save_weights(det.state_dict(), out / "deterministic.pt",
                                         {"kind": "deterministic", "config": {}, **common}),
    }
    ck.finish()
    return saved


def best(scores: list[float], k: int) -> list[int]:
    """Indices of the k best scores, ties to the lower index (deterministic)."""
    return sorted(range(len(scores)), key=lambda i: (-scores[i], i))[:k]
