"""Evaluation of M0-M4: ECE / NLL / RMSE on D_c validation and the three sub-sets, gate-pose errors on D_p
validation, reliability diagrams and M0's density figures (RQ3), written as Markdown, CSV, JSON and PNG."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from models import calibration as cal
from models.navigation import MODEL_NAMES, NavigationModel, build_model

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
    return {n: build_model(n, nets["cmvae"], nets.get("ensemble"), nets.get("probabilistic"),
                           nets.get("deterministic"), seed) for n in MODEL_NAMES}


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
    if gate_mae:
        lines += ["", "Gate pose from the latent mean on D_p validation (mean absolute error): "
                  + ", ".join(f"{k} {v:.3f}" for k, v in gate_mae.items())]
    return "\n".join(lines) + "\n"


def write_csv(results: dict, path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["model", "set", "ece", "mace", "nll", *(f"ece_{c}" for c in cal.COMMANDS),
                    *(f"rmse_{c}" for c in cal.COMMANDS), *(f"std_{c}" for c in cal.COMMANDS), "frames"])
        for name, res in results.items():
            for sname, m in res.items():
                w.writerow([name, sname, f"{m['ece']:.6f}", f"{m['mace']:.6f}", f"{m['nll']:.4f}",
                            *(f"{x:.6f}" for x in m["ece_per_command"]), *(f"{x:.4f}" for x in m["rmse_per_command"]),
                            *(f"{x:.4f}" for x in m["std_mean"]), m["frames"]])


def write_report(results: dict, out_dir: str | Path, gate_mae: dict | None = None,
                 m0_examples: dict | None = None) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "ece.md", out / "ece.csv", out / "metrics.json"]
    paths[0].write_text(markdown_table(results, gate_mae))
    write_csv(results, paths[1])
    paths[2].write_text(json.dumps({"models": results, "gate_mae": gate_mae}, indent=1) + "\n")
    from models import plots
    paths.append(plots.reliability_png(results, out / "reliability.png"))
    for sname, pred in (m0_examples or {}).items():
        paths.append(plots.density_png(pred, out / f"m0_density_{sname}.png", f"M0, {sname} gate(s) visible"))
    return paths
