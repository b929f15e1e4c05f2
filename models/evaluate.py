"""Evaluation of M0-M4: ECE / NLL / RMSE on D_c validation and the three sub-sets, gate-pose errors on D_p
validation, reliability diagrams and M0's density figures (RQ3), written as Markdown, CSV, JSON and PNG."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from models import calibration as cal
from models import files
from models.catalog import AS_TRAINED, COMMANDS, MODEL_NAMES
from models.navigation import NavigationModel, model_from_networks

SUBSETS = ("one", "none", "several")


def predict_dataset(model: NavigationModel, images: np.ndarray, batch: int = 64) -> dict[str, np.ndarray]:
    """Batched predictions of a whole data set: arrays with a leading frame axis."""
    parts: dict[str, list] = {}
    for i in range(0, len(images), batch):
        p = model.predict(images[i:i + batch])
        for k, v in vars(p).items():
            parts.setdefault(k, []).append(v)
    return {k: np.concatenate(v) for k, v in parts.items()}


def models_from(nets: dict, seed: int = 0) -> dict[str, NavigationModel]:
    return {n: model_from_networks(n, nets, seed) for n in MODEL_NAMES}


def evaluate_models(models: dict[str, NavigationModel], val: tuple[np.ndarray, np.ndarray],
                    subsets: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
                    dump: dict | None = None) -> dict:
    """{model: {"val": metrics, subset: metrics + mean predicted std}}; fills `dump` with raw predictions."""
    results: dict = {}
    for name, model in models.items():
        sets = {"val": val, **(subsets or {})}
        res = {}
        for sname, (images, y) in sets.items():
            if not len(images):
                continue
            pred = predict_dataset(model, images)
            m = cal.evaluate(y, pred["means"], pred["variances"])
            m["std_mean"] = np.sqrt(pred["variance"]).mean(0).tolist()
            m["aleatoric_std_mean"] = np.sqrt(pred["aleatoric"]).mean(0).tolist()
            m["epistemic_std_mean"] = np.sqrt(pred["epistemic"]).mean(0).tolist()
            m["variance_scale"] = list(model.config.variance_scale)      # 1s: as trained (no calibration.json)
            m["reliability"] = cal.calibration_curve(cal.pit(y, pred["means"], pred["variances"]),
                                                     np.linspace(0, 1, 21))[1].tolist()
            res[sname] = m
            if dump is not None:
                for k in ("means", "variances", "mean", "variance", "latent", "gate_pose"):
                    dump[f"{name}/{sname}/{k}"] = pred[k]
                dump[f"{sname}/labels"] = y
        results[name] = res
    return results


def markdown_table(results: dict, gate_mae: dict | None = None) -> str:
    lines = ["| model | ECE (val) | MACE | NLL | RMSE vx | RMSE vy | RMSE vz | RMSE yaw | "
             + " | ".join(f"ECE {s}" for s in SUBSETS) + " |",
             "|---|" + "---|" * (7 + len(SUBSETS))]
    for name, res in results.items():
        v = res["val"]
        sub = [f"{res[s]['ece']:.5f}" if s in res else "-" for s in SUBSETS]
        lines.append(f"| {name} | {v['ece']:.5f} | {v['mace']:.4f} | {v['nll']:.3f} | "
                     + " | ".join(f"{r:.3f}" for r in v["rmse_per_command"]) + " | " + " | ".join(sub) + " |")
    scaled = [n for n, res in results.items() if tuple(res["val"].get("variance_scale", AS_TRAINED)) != AS_TRAINED]
    lines += ["", "Variances recalibrated by calibration.json (`python -m models calibrate`): "
              + (", ".join(scaled) if scaled else "none")]
    if gate_mae:
        lines += ["", "Gate pose from the latent mean on D_p validation (mean absolute error): "
                  + ", ".join(f"{k} {v:.3f}" for k, v in gate_mae.items())]
    return "\n".join(lines) + "\n"


def write_csv(results: dict, path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["model", "set", "ece", "mace", "nll", *(f"ece_{c}" for c in COMMANDS),
                    *(f"rmse_{c}" for c in COMMANDS), *(f"std_{c}" for c in COMMANDS), "frames"])
        for name, res in results.items():
            for sname, m in res.items():
                w.writerow([name, sname, f"{m['ece']:.6f}", f"{m['mace']:.6f}", f"{m['nll']:.4f}",
                            *(f"{x:.6f}" for x in m["ece_per_command"]), *(f"{x:.4f}" for x in m["rmse_per_command"]),
                            *(f"{x:.4f}" for x in m["std_mean"]), m["frames"]])


DENSITY_MODELS = ("M0", "M4")      # the RQ3 comparison: full propagation against a single probabilistic policy


def subset_figure_data(predictions: dict, models: tuple[str, ...] = DENSITY_MODELS, frame: int = 0) -> tuple:
    """From ``evaluate_models``'s dump ({model}/{subset}/{key}, {subset}/labels): (frames, labels, sigmas) for
    ``plots.predictive_density_figure`` (one example frame per sub-set) and ``plots.sigma_density_figure``."""
    frames: dict = {}
    labels: dict = {}
    sigmas: dict = {}
    for s in SUBSETS:
        have = [m for m in models if f"{m}/{s}/means" in predictions and len(predictions[f"{m}/{s}/means"]) > frame]
        if not have:
            continue
        frames[s] = {m: {k: np.asarray(predictions[f"{m}/{s}/{k}"][frame]) for k in ("means", "variances")}
                     for m in have}
        sigmas[s] = {m: np.sqrt(np.asarray(predictions[f"{m}/{s}/variance"])) for m in have}
        if f"{s}/labels" in predictions:
            labels[s] = np.asarray(predictions[f"{s}/labels"][frame])
    return frames, labels, sigmas


def write_figures(results: dict, out: Path, m0_examples: dict | None = None,
                  predictions: dict | None = None) -> list[Path]:
    """reliability.png; m0_density_<subset>.png from one M0 frame per sub-set; with ``predictions`` (the dump
    of ``evaluate_models``), predictive_density.png and sigma_density.png (M0 against M4 on the sub-sets)."""
    from models import plots

    paths = [plots.save_png(plots.reliability_figure(results), out / "reliability.png")]
    for sname, pred in (m0_examples or {}).items():
        title = f"M0 on one frame with {plots.SUBSET_TITLES.get(sname, sname)}"
        paths.append(plots.save_png(plots.frame_density_figure(pred, title), out / f"m0_density_{sname}.png"))
    frames, labels, sigmas = subset_figure_data(predictions or {})
    if frames:
        images = {s: p["image"] for s, p in (m0_examples or {}).items() if "image" in p}   # the same frame 0
        paths.append(plots.save_png(plots.predictive_density_figure(frames, labels, images=images),
                                    out / "predictive_density.png"))
        paths.append(plots.save_png(plots.sigma_density_figure(sigmas), out / "sigma_density.png"))
    return paths


def write_report(results: dict, out_dir: str | Path, gate_mae: dict | None = None,
                 m0_examples: dict | None = None, predictions: dict | None = None) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "ece.md", out / "ece.csv", out / "metrics.json"]
    files.write_text(paths[0], markdown_table(results, gate_mae))
    write_csv(results, paths[1])
    files.write_text(paths[2], json.dumps({"models": results, "gate_mae": gate_mae}, indent=1) + "\n")
    return paths + write_figures(results, out, m0_examples, predictions)
