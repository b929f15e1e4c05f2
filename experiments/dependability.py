"""Fitting and evaluating the dependability framework (companion/dependability/) on in-process flights.

1. ``collect``: fly a model on validation tracks (seeds 100-999 only; the campaign's seeds 0-5 are never used)
   with the framework off, some trials with a seeded camera fault window (sim_bridge/faults.py), and keep every
   commanded frame's raw monitor features with its ground truth: gates in view, image fault active, and whether a
   crash or a miss followed within ``HORIZON_S``.
2. ``fit``: monitor parameters on the nominal frames, then the risk network's tables from the monitors' verdicts
   and the labels; both saved with cards to models/weights/dependability/.
3. ``evaluate``: monitor AUROCs (their own property) and the risk network's AUROC, precision and recall for
   "crash or miss within 1 s" on frames of other validation tracks.

``python -m models dependability fit|evaluate`` runs them (experiments/models_cli.py).
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from companion.dependability import DependabilityConfig, framework_files
from companion.dependability.monitors import CALIBRATED, FEATURES, MONITORS, Monitors, MonitorParams, \
    SystemState, fit_monitors, frame_features
from companion.dependability.risk import CRITICAL, HAZARDS, LEARNED, RiskModel, learn_network
from companion.pilot import Command
from experiments.pool import map_unordered
from sim_bridge.camera import Renderer
from sim_bridge.faults import ImageFault, ImageFaults

HORIZON_S = 1.0
FAILED = ("crash", "miss")        # the trial ends that make its last HORIZON_S of frames critical


def within_horizon(t: np.ndarray, end_s: float, reason: str) -> np.ndarray:
    """Per frame at sim time ``t``: its trial ended in ``reason`` (a crash or a miss) within HORIZON_S."""
    return (reason in FAILED) & (end_s - np.asarray(t, dtype=float) <= HORIZON_S)


CENTRE_QUANTILE = 0.9      # monitors read p = 0.5 at this quantile of nominal frames (chosen on seeds 200-205)
# The camera faults of the fitting flights, drawn by index: a kind added here changes every seeded trial's draw,
# so the shipped fitted files' flights, until they are fitted again. A new kind of sim_bridge.faults.IMAGE_FAULTS
# goes here (with a refit) or into NOT_COLLECTED, with the reason (tests/experiments/test_campaign_dependability.py).
COLLECT_FAULTS = ("blackout", "noise_burst", "brightness", "contrast", "occlusion")
NOT_COLLECTED = {"freeze": "a frozen frame is in distribution frame by frame: nothing for a per-frame monitor"}


@dataclass(frozen=True)
class CollectConfig:
    model: str = "M0"
    levels: tuple[int, ...] = (0, 1, 2)
    seeds: tuple[int, ...] = tuple(range(100, 112))
    trials: int = 2
    fault_fraction: float = 0.6           # trials with one camera fault window
    fault_start_s: tuple[float, float] = (7.0, 20.0)
    fault_duration_s: tuple[float, float] = (0.5, 3.0)
    workers: int = 2

    def __post_init__(self) -> None:
        if any(s < 100 or s > 999 for s in self.seeds):
            raise ValueError(f"fit and tune on validation tracks only (seeds 100-999), got {self.seeds}")


def trial_faults(seed: int, level: int, trial: int, cfg: CollectConfig) -> tuple[ImageFault, ...]:
    rng = np.random.default_rng([seed, level, trial, 13])
    if rng.uniform() >= cfg.fault_fraction:
        return ()
    kind = COLLECT_FAULTS[int(rng.integers(len(COLLECT_FAULTS)))]
    return (ImageFault(kind, float(rng.uniform(*cfg.fault_start_s)), float(rng.uniform(*cfg.fault_duration_s)),
                       int(rng.integers(2 ** 31))),)


def campaign_settings():
    """The default campaign's settings (perturbation, camera noise, flight), framework off."""
    from experiments.campaign.config import load_campaign
    return load_campaign()


def _fly_one(job) -> dict:
    from experiments.campaign.trial import trial_pilot, trial_track
    from experiments.inprocess import fly_trial, perturbation

    cfg, camp, level, seed, trial, framework = job
    track = trial_track(level, seed)
    pert = perturbation(seed, level, trial, camp.start_position_m, camp.start_yaw_deg, camp.image_noise_std)
    pilot = trial_pilot(replace(camp, dependability=framework), cfg.model, level, seed, trial)
    faults = ImageFaults(trial_faults(seed, level, trial, cfg))
    geometry = Renderer(track, camp.flight.camera)
    rows: list = []

    def on_frame(t, state, step):
        if step.command is Command.NONE or step.prediction is None:
            return
        tick = step.dependability
        rows.append((t, len(geometry.visible_gates(state.pos_ned, state.quat_wxyz)), faults.active(t) is not None,
                     frame_features(step.prediction),
                     np.nan if tick is None else tick.risk.p[CRITICAL], "" if tick is None else tick.behaviour))

    r = fly_trial(track, pilot, camp.flight, pert, frame_filter=faults, on_frame=on_frame)
    t = np.array([x[0] for x in rows])
    soon = within_horizon(t, r.sim_time_s, r.reason)
    return {"level": level, "seed": seed, "trial": trial, "t": t, "views": np.array([x[1] for x in rows], int),
            "shift": np.array([x[2] for x in rows], bool), "features": np.array([x[3] for x in rows]).reshape(
                -1, len(FEATURES)), "collision": soon & (r.reason == "crash"), "miss": soon & (r.reason == "miss"),
            "p_critical": np.array([x[4] for x in rows]), "behaviour": np.array([x[5] for x in rows]),
            "reason": r.reason, "gates": r.gates_passed, "sim_time_s": r.sim_time_s,
            "faults": [asdict(f) for f in faults.faults]}


def collect(cfg: CollectConfig, framework: DependabilityConfig | None = None, out: str | Path | None = None) -> dict:
    """Fly every (level, seed, trial) and stack the frames; ``out``: also saved as an .npz (atomically)."""
    camp = campaign_settings()
    fw = framework if framework is not None else DependabilityConfig()
    jobs = [(cfg, camp, lv, s, k, fw) for lv in cfg.levels for s in cfg.seeds for k in range(cfg.trials)]
    trials = sorted(map_unordered(_fly_one, jobs, cfg.workers, 1), key=lambda d: (d["level"], d["seed"], d["trial"]))
    data = {k: np.concatenate([d[k] for d in trials]) for k in
            ("t", "views", "shift", "features", "collision", "miss", "p_critical", "behaviour")}
    data["trial_id"] = np.concatenate([np.full(len(d["t"]), i) for i, d in enumerate(trials)])
    data["trials"] = [{k: d[k] for k in ("level", "seed", "trial", "reason", "gates", "sim_time_s", "faults")}
                      for d in trials]
    if out is not None:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(out.name + ".tmp.npz")
        np.savez_compressed(tmp, **{k: v for k, v in data.items() if k != "trials"},
                            trials=json.dumps(data["trials"]))
        tmp.replace(out)
    return data


def load_frames(path: str | Path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    data["trials"] = json.loads(str(data["trials"]))
    return data


def nominal_mask(data: dict) -> np.ndarray:
    return ~data["shift"] & ~data["collision"] & ~data["miss"]


def labelled_rows(monitors: Monitors, data: dict) -> dict[str, np.ndarray]:
    """The risk network's training columns (LEARNED): ground truth and the monitors' verdicts."""
    p = monitors.probabilities(data["features"])
    rows = {"image_shift": data["shift"].astype(int), "gate_view": np.minimum(data["views"], 2),
            "collision": data["collision"].astype(int), "miss": data["miss"].astype(int)}
    rows.update({f"m_{k}": (p[k] >= 0.5).astype(int) for k in MONITORS if k != "system"})
    assert set(rows) == set(LEARNED)
    return rows


def fit(data: dict, cfg: CollectConfig, out_dir: str | Path, source: str) -> tuple[MonitorParams, RiskModel]:
    """Fit monitors and network on collected frames and save both with cards."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    card = {"data": {"source": source, "collect": asdict(cfg), "frames": int(len(data["t"])),
                     "trials": len(data["trials"]), "horizon_s": HORIZON_S,
                     "note": "validation tracks only (seeds 100-999); the campaign's seeds 0-5 selected nothing"},
            "written": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    params = fit_monitors(data["features"], nominal_mask(data), data["views"], cfg.model, card, CENTRE_QUANTILE)
    monitors = Monitors(params)
    bn = learn_network(labelled_rows(monitors, data))
    risk = RiskModel(bn, card)
    mpath, rpath = framework_files(DependabilityConfig(params_dir=str(out_dir)), cfg.model)
    params.save(mpath)
    risk.save(rpath)
    return params, risk


def auroc(score: np.ndarray, label: np.ndarray) -> float:
    """Area under the ROC curve (ties count half); NaN when a class is empty."""
    s = np.asarray(score, dtype=float)
    y = np.asarray(label, dtype=bool)
    n1, n0 = int(y.sum()), int((~y).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    order = np.argsort(s, kind="mergesort")
    ranks = np.empty(len(s))
    sorted_s = s[order]
    # average ranks of ties
    _, first, counts = np.unique(sorted_s, return_index=True, return_counts=True)
    avg = first + (counts - 1) / 2.0 + 1.0
    ranks[order] = np.repeat(avg, counts)
    return float((ranks[y].sum() - n1 * (n1 + 1) / 2.0) / (n1 * n0))


def assess_frames(monitors: Monitors, risk: RiskModel, data: dict) -> dict[str, np.ndarray]:
    """Per frame: every hazard's P and the critical P, as the framework computes them in flight."""
    p = monitors.probabilities(data["features"])
    sys_p, _ = monitors.system_p(SystemState(frame_interval_s=monitors.camera_period_s))   # frames on time
    out = {h: np.empty(len(data["t"])) for h in (*HAZARDS, CRITICAL, "total")}
    from companion.dependability.monitors import Readout
    for i in range(len(data["t"])):
        r = risk.assess(Readout({k: float(p[k][i]) for k in MONITORS if k != "system"} | {"system": sys_p}, {}))
        for h in (*HAZARDS, CRITICAL):
            out[h][i] = r.p[h]
        out["total"][i] = r.total
    return out


def fault_kinds(data: dict) -> np.ndarray:
    """Per frame, the camera fault active ("" when none)."""
    kinds = np.full(len(data["t"]), "", dtype=object)
    for i, tr in enumerate(data["trials"]):
        for f in tr["faults"]:
            m = (data["trial_id"] == i) & (data["t"] >= f["start_s"]) & (data["t"] < f["start_s"] + f["duration_s"])
            kinds[m] = f["kind"]
    return kinds


def evaluate(monitors: Monitors, risk: RiskModel, data: dict, threshold: float) -> dict:
    """Monitor AUROCs on their own property and the risk estimator's quality on ``data`` (other validation
    tracks than the fitted ones)."""
    p = monitors.probabilities(data["features"])
    s = monitors.scores(data["features"])
    views = data["views"]
    clean = ~data["shift"]
    res = {"frames": int(len(views)),
           "monitor_auroc": {
               "ood (image fault)": auroc(s["ood"], data["shift"]),
               "latent (image fault)": auroc(s["latent"], data["shift"]),
               "no_gate (no gate in view)": auroc(p["no_gate"][clean], views[clean] == 0),
               "several_gates (2+ gates in view)": auroc(p["several_gates"][clean], views[clean] >= 2),
               "multimodal (2+ gates in view)": auroc(s["multimodal"][clean], views[clean] >= 2)}}
    kinds = fault_kinds(data)
    for kind in sorted(set(kinds[data["shift"]])):
        m = (kinds == kind) | ~data["shift"]
        res["monitor_auroc"][f"ood ({kind})"] = auroc(s["ood"][m], kinds[m] == kind)
        res["monitor_auroc"][f"latent ({kind})"] = auroc(s["latent"][m], kinds[m] == kind)
    critical = data["collision"] | data["miss"]
    for k in CALIBRATED:
        res["monitor_auroc"][f"{k} (crash or miss within 1 s)"] = auroc(s[k], critical)
    a = assess_frames(monitors, risk, data)
    alarm = a["total"] >= threshold
    tp = int((alarm & critical).sum())
    res["risk"] = {"auroc_p_critical": auroc(a[CRITICAL], critical), "auroc_total_risk": auroc(a["total"], critical),
                   "threshold": threshold, "precision": tp / max(int(alarm.sum()), 1),
                   "recall": tp / max(int(critical.sum()), 1),
                   "false_alarm_rate": int((alarm & ~critical).sum()) / max(int((~critical).sum()), 1),
                   "positives": int(critical.sum())}
    # lead time: for each trial that ended in a crash or miss, how long before the end the alarm first rose and
    # stayed (within the last 3 s)
    leads = []
    for i, tr in enumerate(data["trials"]):
        if tr["reason"] not in ("crash", "miss"):
            continue
        m = data["trial_id"] == i
        t, al = data["t"][m], alarm[m]
        last = t >= tr["sim_time_s"] - 3.0
        if not al[last].any():
            leads.append(0.0)
            continue
        idx = np.flatnonzero(last)
        run = idx[-1]
        while run - 1 >= idx[0] and al[run - 1]:
            run -= 1
        leads.append(float(tr["sim_time_s"] - t[run]) if al[idx[-1]] else 0.0)
    res["risk"]["lead_time_s"] = {"trials": len(leads), "median": float(np.median(leads)) if leads else float("nan"),
                                  "detected": int(sum(x > 0 for x in leads))}
    return res
