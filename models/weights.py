"""Weights files with a model card (JSON beside each .pt) that says how they were made and lets loading check them.

A card holds: kind, architecture config, data config, seeds, epochs, validation metrics, training time, hardware,
the file's sha256 and every tensor's shape. Loading refuses a file whose sha256 or shapes do not match its card.
"""
from __future__ import annotations

import hashlib
import json
import os
import platform
import time
from dataclasses import replace
from pathlib import Path

import torch

from models import files
from models import networks as nw
from models.catalog import AS_TRAINED, CONFIGS

DEFAULT_DIR = Path(__file__).resolve().parent / "weights"
KINDS = ("cmvae", "ensemble", "probabilistic", "deterministic")


class WeightsError(ValueError):
    """Weights or card that cannot be used; the message names the file."""


def sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def hardware() -> dict:
    """Where a card's figures were made: the CPU by name, as results here depend on its kernels."""
    return {"machine": platform.machine(), "processor": platform.processor() or platform.machine(),
            "cpu_model": cpu_model(), "cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__, "python": platform.python_version()}


def cpu_model() -> str:
    """The CPU's name from /proc/cpuinfo ('' where there is none)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.partition(":")[2].strip()
    except OSError:
        pass
    return ""


def folder_digest(folder: str | Path) -> dict[str, str]:
    """{weights file: sha256 from its card, or of the file for one without (calibration.json)}: what a folder of
    results or data made with these weights is keyed by."""
    out = {}
    for card in sorted(Path(folder).glob("*.json")):
        try:
            text = card.read_bytes()
            out[card.stem] = json.loads(text).get("sha256") or hashlib.sha256(text).hexdigest()
        except (OSError, ValueError):
            out[card.stem] = "unreadable"
    return out


def card_path(path: str | Path) -> Path:
    return Path(path).with_suffix(".json")


def save_weights(state: dict[str, torch.Tensor], path: str | Path, card: dict) -> dict:
    """Write state (tensors only) to path and its card beside it; returns the card as written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in state.items()}
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)
    card = dict(card)
    card.update(file=path.name, sha256=sha256(path), bytes=path.stat().st_size,
                tensors={k: list(v.shape) for k, v in state.items()},
                written=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    card.setdefault("hardware", hardware())
    files.write_text(card_path(path), json.dumps(card, indent=2, sort_keys=True) + "\n")
    return card


def read_card(path: str | Path) -> dict:
    cp = card_path(path)
    try:
        card = json.loads(cp.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise WeightsError(f"{cp}: model card missing (every weights file needs its card)") from None
    except IsADirectoryError:
        raise WeightsError(f"{cp}: model card is a directory, not a JSON file") from None
    except UnicodeDecodeError as e:
        raise WeightsError(f"{cp}: model card is not UTF-8 text (byte {e.start})") from None
    except json.JSONDecodeError as e:
        raise WeightsError(f"{cp}: model card is not valid JSON: {e}") from None
    except OSError as e:
        raise WeightsError(f"{cp}: cannot read the model card: {e.strerror or e}") from None
    if not isinstance(card, dict):
        raise WeightsError(f"{cp}: model card must be a JSON object, got {type(card).__name__}")
    for key in ("kind", "sha256", "tensors"):
        if key not in card:
            raise WeightsError(f"{cp}: model card lacks '{key}'")
    if not isinstance(card["kind"], str):
        raise WeightsError(f"{cp}: model card 'kind' must be a string, got {card['kind']!r}")
    if not isinstance(card["sha256"], str) or len(card["sha256"]) != 64:
        raise WeightsError(f"{cp}: model card 'sha256' must be a string of 64 hex digits, got {card['sha256']!r}")
    tensors = card["tensors"]
    if not isinstance(tensors, dict) or not all(
            isinstance(v, list) and all(isinstance(n, int) and not isinstance(n, bool) for n in v)
            for v in tensors.values()):
        raise WeightsError(f"{cp}: model card 'tensors' must map each tensor name to its shape (a list of integers)")
    if "config" in card and not isinstance(card["config"], dict):
        raise WeightsError(f"{cp}: model card 'config' must be a JSON object, got {card['config']!r}")
    return card


def load_weights(path: str | Path, expected: torch.nn.Module | None = None) -> tuple[dict[str, torch.Tensor], dict]:
    """-> (state, card) after checking sha256 and the shapes against the card (and against `expected`)."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"{path}: weights file missing")
    card = read_card(path)
    digest = sha256(path)
    if digest != card["sha256"]:
        raise WeightsError(f"{path}: sha256 {digest[:12]}... does not match its card ({card['sha256'][:12]}...): "
                           "the file is corrupt or was replaced")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure means the same thing to the user
        raise WeightsError(f"{path}: cannot read weights: {e}") from None
    shapes = {k: list(v.shape) for k, v in state.items()}
    if shapes != card["tensors"]:
        raise WeightsError(f"{path}: tensor names or shapes differ from its card")
    if expected is not None:
        want = {k: list(v.shape) for k, v in expected.state_dict().items()}
        missing = sorted(set(want) - set(shapes))
        extra = sorted(set(shapes) - set(want))
        wrong = sorted(k for k in set(want) & set(shapes) if want[k] != shapes[k])
        if missing or extra or wrong:
            raise WeightsError(f"{path}: does not fit a {type(expected).__name__}: missing {missing[:3]}, "
                               f"unexpected {extra[:3]}, wrong shape {wrong[:3]}")
        if not all(torch.isfinite(v).all() for v in state.values() if v.is_floating_point()):
            raise WeightsError(f"{path}: contains non-finite values")
    return state, card


def cmvae_state(cmvae: nw.CMVAE) -> dict[str, torch.Tensor]:
    """The flight part of a CMVAE (encoder + gate head); the decoder is not shipped."""
    return {k: v for k, v in cmvae.state_dict().items() if not k.startswith("decoder.")}


def build_network(kind: str, config: dict, where: str = "config") -> torch.nn.Module:
    """The network a card's kind and config describe; WeightsError naming ``where`` when the config cannot be one
    (the networks' own checks name the field, before anything is built)."""
    try:
        if kind == "cmvae":
            rate, at = config.get("dropout_rate", 0.2), config.get("dropout_at", ["trunk"])
            if isinstance(rate, bool) or not isinstance(rate, (int, float)):
                raise ValueError(f"dropout_rate must be a number, got {rate!r}")
            if not isinstance(at, list):
                raise ValueError(f"dropout_at must be a list of {', '.join(nw.DROPOUT_PLACES)}, got {at!r}")
            return nw.CMVAE(nw.EncoderConfig(float(rate), tuple(at)), decoder=None)
        if kind == "ensemble":
            return nw.EnsemblePolicy(config.get("members", 5))
    except ValueError as e:
        raise WeightsError(f"{where}: {e}") from None
    if kind == "probabilistic":
        return nw.ProbabilisticPolicy()
    if kind == "deterministic":
        return nw.DeterministicPolicy()
    raise WeightsError(f"unknown network kind {kind!r}; known: {', '.join(KINDS)}")


def load_network(path: str | Path) -> tuple[torch.nn.Module, dict]:
    """A network rebuilt from its card's config and filled with checked weights."""
    if not Path(path).is_file():
        raise WeightsError(f"{path}: weights file missing")
    card = read_card(path)
    net = build_network(card["kind"], card.get("config", {}), f"{card_path(path)}: model card config")
    state, card = load_weights(path, net)
    net.load_state_dict(state)
    return net.eval(), card


def load_networks(weights_dir: str | Path | None = None,
                  policies: tuple[str, ...] = ("ensemble", "probabilistic", "deterministic"),
                  calibrated: bool = True) -> dict:
    """{'cmvae': CMVAE, policy kind: module, 'cards': {kind: card}, 'calibration': {model: variance scale}}
    from `weights_dir/<kind>.pt` and its calibration.json (no file: no recalibration)."""
    d = Path(weights_dir) if weights_dir is not None else DEFAULT_DIR
    out: dict = {"cards": {}}
    for kind in ("cmvae", *policies):
        net, card = load_network(d / f"{kind}.pt")
        if card["kind"] != kind:
            raise WeightsError(f"{d / f'{kind}.pt'}: card says kind {card['kind']!r}, expected {kind!r}")
        out[kind], out["cards"][kind] = net, card
    out["calibration"] = load_calibration(d, out["cards"]) if calibrated else {}
    return out


CALIBRATION = "calibration.json"


def _fitted_on(name: str, cards: dict) -> dict[str, str]:
    return {k: cards[k]["sha256"] for k in ("cmvae", CONFIGS[name].policy)}


def write_calibration(weights_dir: str | Path, scales: dict[str, list[float]], cards: dict, info: dict) -> Path:
    """calibration.json: each model's variance scale with the sha256 of the weights it was fitted on."""
    path = Path(weights_dir) / CALIBRATION
    doc = {"kind": "calibration", **info,
           "models": {n: {"variance_scale": [float(v) for v in s], "fitted_on": _fitted_on(n, cards)}
                      for n, s in scales.items()},
           "written": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "hardware": hardware()}
    return files.write_text(path, json.dumps(doc, indent=2, sort_keys=True) + "\n")


def load_calibration(weights_dir: str | Path, cards: dict) -> dict[str, tuple[float, ...]]:
    """{model: variance scale} for the models whose weights are in `cards`; a scale fitted on other weights
    is refused (it would miscalibrate them)."""
    path = Path(weights_dir) / CALIBRATION
    if not path.is_file():
        return {}
    try:
        models = json.loads(path.read_text(encoding="utf-8"))["models"]
        scales = {n: (tuple(float(v) for v in m["variance_scale"]), m["fitted_on"]) for n, m in models.items()}
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise WeightsError(f"{path}: not a calibration file ({type(e).__name__}: {e})") from None
    out = {}
    for name, (scale, fitted_on) in scales.items():
        if name not in CONFIGS:
            raise WeightsError(f"{path}: unknown model {name!r}")
        try:
            replace(CONFIGS[name], variance_scale=scale)           # ModelConfig's check of a scale
        except ValueError as e:
            raise WeightsError(f"{path}: {name}'s variance_scale must be {len(AS_TRAINED)} positive numbers "
                               f"({e})") from None
        if CONFIGS[name].policy not in cards:
            continue
        if fitted_on != _fitted_on(name, cards):
            raise WeightsError(f"{path}: {name}'s variance scale was fitted on other weights than those in "
                               f"{Path(weights_dir)}; run `python -m models calibrate` again or delete the file")
        out[name] = scale
    return out
