"""A campaign's results: ``results.md`` (the paper's table: ECE from a ``models evaluate`` CSV, gates passed per
level as mean and std over trials, mean speed, lap time; how trials ended), ``gates.png`` (bars per model and
level with one dot per track) from trials.csv rows, and ``topview_L<level>.png`` (flown paths over the gates)
from the trajectories the trials kept in ``trajectories/``; with the dependability framework on, the risk
estimator's section from the per-frame risk the in-process trials kept in ``risk/`` (``risk_summary``). Figures
are matplotlib Figures (``gates_figure``, ``topview_figure``), written atomically by ``models.plots.save_png``.
"""
from __future__ import annotations

import csv
import math
from collections import Counter
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np
from matplotlib.figure import Figure

from experiments.campaign.config import LEVELS, PILOTS, CampaignConfig
from experiments.campaign.trial import risk_path, trajectory_path, trial_track
from models.files import write_text
from models.plots import model_color, save_png
from sim_bridge.world import GATE_OUTER_M, PRESETS, Track


def find_ece(cfg: CampaignConfig, explicit: str = "") -> dict[str, float]:
    """{model: ECE on D_c validation} from a `models evaluate` ece.csv (explicit, config, or data/eval)."""
    path = explicit or cfg.ece
    p = Path(path) if path else Path("data") / "eval" / "ece.csv"
    if not p.is_file():
        if path:
            raise ValueError(f"ECE file {str(p)!r} not found (write it with `python -m models evaluate`)")
        return {}
    out: dict[str, float] = {}
    with open(p, newline="") as f:
        for row in csv.DictReader(f):
            if row.get("set") == "val" and row.get("model"):
                try:
                    out[row["model"]] = float(row["ece"])
                except (KeyError, TypeError, ValueError):
                    raise ValueError(f"{p}: row for {row.get('model')} has no numeric 'ece'") from None
    if not out:
        raise ValueError(f"ECE file {str(p)!r} has no validation rows (columns set = val, model, ece): write it with "
                         "`python -m models evaluate`")
    return out


def summarize(rows: list[dict]) -> dict:
    """{model: {"levels": {level: (mean, std, n)}, "speed": mean, "lap": (mean, n_laps_trials), "reasons": {}}}."""
    out: dict = {}
    for r in rows:
        m = out.setdefault(r["model"], {"gates": {}, "speed": [], "lap": [], "reasons": {}})
        m["gates"].setdefault(int(r["level"]), []).append(int(r["gates_passed"]))
        if float(r["time_s"]) > 0:
            m["speed"].append(float(r["mean_speed_mps"]))
        if r["lap_time_s"]:
            m["lap"].append(float(r["lap_time_s"]))
        m["reasons"][r["reason"]] = m["reasons"].get(r["reason"], 0) + 1
    res = {}
    for name, m in out.items():
        res[name] = {"levels": {lv: (float(np.mean(g)), float(np.std(g)), len(g)) for lv, g in sorted(m["gates"].items())},
                     "speed": float(np.mean(m["speed"])) if m["speed"] else math.nan,
                     "lap": (float(np.mean(m["lap"])) if m["lap"] else math.nan, len(m["lap"])),
                     "reasons": dict(sorted(m["reasons"].items()))}
    return res




def _number(v) -> float | None:
    try:
        return float(v) if v not in (None, "") else None
    except (TypeError, ValueError):
        return None


def framework_columns(rows: list[dict]) -> dict[str, tuple[int | None, float]] | None:
    """{model: (total interventions, max peak_risk)} over the rows that have them, or None when no row has
    them (the framework was off)."""
    if not any(_number(r.get("interventions")) is not None for r in rows):
        return None
    out: dict[str, tuple[int | None, float]] = {}
    for r in rows:
        n, peak = _number(r.get("interventions")), _number(r.get("peak_risk"))
        if n is None and peak is None:
            continue
        tot, mx = out.get(r["model"], (0, math.nan))
        out[r["model"]] = (tot + int(n or 0), mx if peak is None else (peak if math.isnan(mx) else max(mx, peak)))
    return out


def risk_summary(rows: list[dict], out: str | Path) -> dict:
    """Per model, over the rows with a risk file in ``out`` (trial.keep_risk): frames, AUROC of P(critical) and
    of the total risk for "crash or miss within 1 s" (``experiments.dependability.within_horizon``: a frame is
    critical when its trial ended in a crash or miss within HORIZON_S of it), the false-alarm rate (the fraction of non-critical
    frames flown while intervening), interventions per minute of flight (the rows' time_s) on the trials that
    ended without a crash or miss, and how many trials ended in a safe stop, a crash, a miss. {} when no row
    has a risk file."""
    from experiments.dependability import FAILED, auroc, within_horizon

    per: dict = {}
    for r in rows:
        path = risk_path(out, r["model"], int(r["level"]), int(r["seed"]), int(r["trial"]))
        if not path.is_file():
            continue
        a = np.asarray(np.load(path), dtype=float).reshape(-1, 4)
        failed = r["reason"] in FAILED
        label = within_horizon(a[:, 0], float(r["sim_time_s"]), r["reason"])
        m = per.setdefault(r["model"], {"pc": [], "tot": [], "int": [], "y": [], "trials": 0, "reasons": {},
                                        "ok_interventions": 0, "ok_minutes": 0.0})
        m["pc"].append(a[:, 1])
        m["tot"].append(a[:, 2])
        m["int"].append(a[:, 3] > 0.5)
        m["y"].append(label)
        m["trials"] += 1
        m["reasons"][r["reason"]] = m["reasons"].get(r["reason"], 0) + 1
        if not failed:
            n = _number(r.get("interventions"))
            if n is None:                                   # count the starts of interventions in the file
                on = a[:, 3] > 0.5
                n = float(np.sum(on[1:] & ~on[:-1]) + (on[0] if len(on) else 0))
            m["ok_interventions"] += int(n)
            m["ok_minutes"] += float(r["time_s"]) / 60.0
    res = {}
    for name, m in per.items():
        y, pc, tot, inter = (np.concatenate(m[k]) for k in ("y", "pc", "tot", "int"))
        calm = ~y
        res[name] = {"trials": m["trials"], "frames": len(y), "critical_frames": int(y.sum()),
                     "auroc_p_critical": auroc(pc, y), "auroc_total": auroc(tot, y),
                     "false_alarm_rate": float(inter[calm].mean()) if calm.any() else math.nan,
                     "interventions_per_min": (m["ok_interventions"] / m["ok_minutes"] if m["ok_minutes"] > 0
                                               else math.nan),
                     "safe_stops": m["reasons"].get("safe_stop", 0), "crashes": m["reasons"].get("crash", 0),
                     "misses": m["reasons"].get("miss", 0)}
    return res


def risk_markdown(summary: dict) -> list[str]:
    """The "Risk estimator" section of results.md from ``risk_summary`` (no lines when it is empty)."""
    if not summary:
        return []

    def f(v: float, fmt: str) -> str:
        return "-" if math.isnan(v) else format(v, fmt)

    from experiments.dependability import HORIZON_S

    lines = ["", "## Risk estimator (dependability framework on)", "",
             f"Per commanded frame of the in-process trials: a frame is critical when its trial ended in a crash or "
             f"a miss within {HORIZON_S:g} s of sim time. AUROC of P(critical) and of the total risk for it "
             "(ties count half; - when a class is empty); false alarms: the fraction of non-critical frames flown "
             "while the framework intervened; interventions per minute of flight (trial time) over the trials "
             "that ended without a crash or miss.", ""]
    head = ["model", "trials", "frames", "critical frames", "AUROC P(critical)", "AUROC total risk",
            "false alarms", "interventions / min", "safe stops", "crashes", "misses"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in _order(summary):
        m = summary[name]
        cells = [name, str(m["trials"]), str(m["frames"]), str(m["critical_frames"]),
                 f(m["auroc_p_critical"], ".3f"), f(m["auroc_total"], ".3f"), f(m["false_alarm_rate"], ".3f"),
                 f(m["interventions_per_min"], ".2f"), str(m["safe_stops"]), str(m["crashes"]), str(m["misses"])]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _order(names: Iterable[str]) -> list[str]:
    rank = {n: i for i, n in enumerate(PILOTS)}
    return sorted(names, key=lambda n: (rank.get(n, len(rank)), n))


def results_markdown(rows: list[dict], ece: dict[str, float], cfg: CampaignConfig | None = None,
                     figures: Iterable[str] = (), out: str | Path | None = None) -> str:
    """The results table and how trials ended, as Markdown, then the risk estimator's section when ``out`` (the
    results folder) has the trials' risk files, then the folder's ``figures`` (file names). With the framework
    on (rows with ``interventions``), the table has the total interventions and the peak risk per model."""
    s = summarize(rows)
    fw = framework_columns(rows)
    levels = sorted({lv for m in s.values() for lv in m["levels"]})
    lines = ["# Campaign results", ""]
    if cfg is not None:
        f = cfg.flight
        lines += [f"Mode {cfg.mode}; weights {cfg.weights or 'shipped'}; at most {f.max_gates} gates, a trial ends at "
                  f"the first miss or crash (or {f.time_limit_s:g} s of sim time); perturbation: start within "
                  f"{cfg.start_position_m:g} m and {cfg.start_yaw_deg:g} deg, image noise std "
                  f"{cfg.image_noise_std:g}; setpoint {cfg.setpoint}; torch threads {cfg.threads}.", ""]
    seeds = {int(r["seed"]) for r in rows}
    lines += [f"All {len(rows)} trials of this folder's trials.csv ({', '.join(_order(s))}; levels "
              f"{', '.join(str(lv) for lv in levels)}; track seeds: {len(seeds)}): a command asking for other "
              "seeds, models or levels adds its trials to them.", ""]
    lines += ["Gates passed: mean ± std (population) over the trials of a level, n trials in brackets. "
              "Mean speed: path length / trial time, over trials that flew. Lap time: mean over completed laps, "
              "over the trials with at least one (their count in brackets). ECE: regression ECE on D_c "
              "validation from `models evaluate` (- when not found).", ""]
    head = ["model", "ECE"] + [f"gates L{lv}" for lv in levels] + ["mean speed m/s", "lap time s", "trials"]
    if fw is not None:
        lines += ["Interventions: the dependability framework's, summed over the trials; peak risk: the highest "
                  "total risk of any frame (- for pilots flown without it).", ""]
        head += ["interventions", "peak risk"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in _order(s):
        m = s[name]
        cells = [name, f"{ece[name]:.5f}" if name in ece else "-"]
        for lv in levels:
            if lv in m["levels"]:
                mean, std, n = m["levels"][lv]
                cells.append(f"{mean:.2f} ± {std:.2f} ({n})")
            else:
                cells.append("-")
        lap, nl = m["lap"]
        cells += ["-" if math.isnan(m["speed"]) else f"{m['speed']:.2f}",
                  "-" if math.isnan(lap) else f"{lap:.1f} ({nl})",
                  str(sum(n for _, _, n in m["levels"].values()))]
        if fw is not None:
            n, peak = fw.get(name, (None, math.nan))
            cells += ["-" if n is None else str(n), "-" if math.isnan(peak) else f"{peak:.3f}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "How trials ended:", "", "| model | " + " | ".join(["reasons"]) + " |", "|---|---|"]
    for name in _order(s):
        lines.append(f"| {name} | " + ", ".join(f"{k} {v}" for k, v in s[name]["reasons"].items()) + " |")
    if out is not None:
        lines += risk_markdown(risk_summary(rows, out))
    figures = list(figures)
    if figures:
        lines += ["", "Figures: gates passed per model and level (one dot per track); flown paths seen from above, "
                      "for the first trial of each level.", ""]
        lines += "\n\n".join(f"![{Path(f).stem}]({f})" for f in figures).split("\n")
    return "\n".join(lines) + "\n"


LEVEL_COLORS = {0: "0.6", 1: "#4C72B0", 2: "#DD8452"}


def _level_label(lv: int) -> str:
    preset = PRESETS.get(LEVELS.get(lv, ""))
    return f"level {lv}: {preset.description}" if preset and preset.description else f"level {lv}"


def gates_figure(rows: list[dict], max_gates: int = 32) -> Figure:
    """Gates passed: per model, one bar per level at the mean over its trials with a ±std bar (clipped at 0),
    and one dot per track (the mean over that seed's trials)."""
    s = summarize(rows)
    names = _order(s)
    levels = sorted({lv for m in s.values() for lv in m["levels"]})
    per_track: dict = {}
    for r in rows:
        per_track.setdefault((r["model"], int(r["level"]), int(r["seed"])), []).append(int(r["gates_passed"]))
    fig = Figure(figsize=(max(6.5, 0.9 * len(names) * max(1, len(levels)) + 2.5), 5.2), layout="constrained")
    ax = fig.subplots()
    width = 0.8 / max(1, len(levels))
    n_trials = max((n for m in s.values() for _, _, n in m["levels"].values()), default=0)
    dots_labelled = False
    for j, lv in enumerate(levels):
        flown = [(i, name) for i, name in enumerate(names) if lv in s[name]["levels"]]
        xs = [i + (j - (len(levels) - 1) / 2) * width for i, _ in flown]
        stats = [s[name]["levels"][lv] for _, name in flown]
        means = [mean for mean, _, _ in stats]
        err = [[min(std, mean) for mean, std, _ in stats], [std for _, std, _ in stats]]
        ax.bar(xs, means, width * 0.9, color=LEVEL_COLORS.get(lv, f"C{lv % 10}"), alpha=0.85,
               label=_level_label(lv), yerr=err, capsize=4, error_kw={"elinewidth": 1.2, "ecolor": "k"})
        for x, (_, name) in zip(xs, flown):
            vals = [float(np.mean(per_track[k])) for k in sorted(per_track) if k[:2] == (name, lv)]
            off = np.linspace(-0.3, 0.3, len(vals)) * width if len(vals) > 1 else np.zeros(len(vals))
            ax.scatter(x + off, vals, s=16, facecolors="white", edgecolors="k", linewidths=0.8, zorder=3,
                       label=None if dots_labelled else "one track (mean over its trials)")
            dots_labelled = True
    ax.axhline(max_gates, color="0.4", ls=":", lw=1, label=f"trial limit ({max_gates} gates)")
    ax.set_xticks(range(len(names)), names)
    ax.set_xlim(-0.6, len(names) - 0.4)
    ax.set_ylim(0, max_gates * 1.12)
    ax.set_xlabel("model")
    ax.set_ylabel("gates passed")
    ax.grid(True, axis="y", alpha=0.3)
    fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", ncol=2, fontsize=8, frameon=False)
    ax.set_title(f"Gates passed before the first miss or crash: bar mean ± std over the trials "
                 f"(up to {n_trials} per bar)", fontsize=10)
    return fig


def gates_png(rows: list[dict], path: str | Path, max_gates: int = 32) -> Path:
    """``gates_figure`` written as a PNG (atomically)."""
    return save_png(gates_figure(rows, max_gates), path)


def _gate_segments(track: Track) -> tuple[np.ndarray, np.ndarray]:
    """(east, north) of each gate's outer edge seen from above, NaN-separated for one line."""
    pts = []
    for g in track.gates:
        c, r = np.asarray(g.center_ned), g.right * (GATE_OUTER_M / 2)
        pts += [c - r, c + r, (np.nan,) * 3]
    a = np.asarray(pts, dtype=float).reshape(-1, 3)
    return a[:, 1], a[:, 0]


def topview_figure(track: Track, trajectories: Mapping[str, np.ndarray], notes: Mapping[str, str] | None = None,
                   title: str = "") -> Figure:
    """Top view (east right, north up) of flown paths over a track's gates: one panel per entry of
    ``trajectories`` ({label: [K, >=3] rows as inprocess.TRAJECTORY_COLUMNS}), ``notes`` under each title."""
    labels = list(trajectories)
    n = max(1, len(labels))
    cols = min(n, 3)
    rows = -(-n // cols)
    fig = Figure(figsize=(3.7 * cols + 0.4, 3.9 * rows + 0.5), layout="constrained")
    grid = np.atleast_1d(fig.subplots(rows, cols, sharex=True, sharey=True, squeeze=False)).ravel()
    axes, spare = grid[:n], grid[n:]
    ge, gn = _gate_segments(track)
    centers = np.array([g.center_ned for g in track.gates], dtype=float).reshape(-1, 3)
    for ax, label in zip(axes, labels or [""]):
        ax.plot(ge, gn, color="#E07B00", lw=3.5, solid_capstyle="butt", label="gates", zorder=2)
        middle = centers[:, :2].mean(0)
        for i, g in enumerate(track.gates):
            c = np.asarray(g.center_ned)
            tip = c + 0.9 * g.normal                    # the direction of travel through the gate
            ax.annotate("", (tip[1], tip[0]), (c[1], c[0]), zorder=2,
                        arrowprops={"arrowstyle": "->", "color": "#E07B00", "lw": 1})
            away = c[:2] - middle
            at = c[:2] + 1.4 * away / max(1e-9, float(np.linalg.norm(away)))   # the gate's number, outside
            ax.text(at[1], at[0], str(i), fontsize=7, ha="center", va="center", color="#9A5400")
        ax.plot(track.start_ned[1], track.start_ned[0], marker="s", ms=5, color="k", ls="none", label="start")
        if label:
            tr = np.asarray(trajectories[label], dtype=float)
            if len(tr):
                color = model_color(label)
                ax.plot(tr[:, 2], tr[:, 1], color=color, lw=1.3, label="flown path", zorder=3)
                ax.plot(tr[-1, 2], tr[-1, 1], marker="X", ms=7, color=color, mec="k", ls="none", label="end",
                        zorder=4)
            ax.set_title(label + (f"\n{notes[label]}" if notes and label in notes else ""), fontsize=10)
        ax.set_aspect("equal", adjustable="box")
        ax.grid(True, alpha=0.3)
    pts = [centers[:, :2], np.asarray(track.start_ned, dtype=float)[None, :2]]
    pts += [np.asarray(t, dtype=float)[:, 1:3] for t in trajectories.values() if len(t)]
    ne = np.concatenate(pts)
    ne = ne[np.isfinite(ne).all(1)]
    lo, hi = ne.min(0) - 2.0, ne.max(0) + 2.0
    axes[0].set_xlim(lo[1], hi[1])                  # shared: the same square metres in every panel
    axes[0].set_ylim(lo[0], hi[0])
    for ax in axes:
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.tick_params(labelbottom=True, labelleft=True)
    if len(spare):                                  # the legend in the first empty panel
        spare[0].legend(*axes[-1].get_legend_handles_labels(), loc="center", fontsize=9, frameon=False)
    else:
        axes[-1].legend(fontsize=7, loc="lower right", framealpha=0.9)
    for ax in spare:
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=11)
    return fig


def topview_paths(rows: list[dict], out: Path) -> list[Path]:
    """topview_L<level>.png: per level, the first (seed, trial) flown with a kept trajectory, every model's path
    in its own panel over that track (the trials of one (seed, trial) meet the same perturbation)."""
    paths = []
    for lv in sorted({int(r["level"]) for r in rows}):
        at = [r for r in rows if int(r["level"]) == lv]
        for seed, trial in sorted({(int(r["seed"]), int(r["trial"])) for r in at}):
            sel = {r["model"]: r for r in at if (int(r["seed"]), int(r["trial"])) == (seed, trial)
                   and trajectory_path(out, r["model"], lv, seed, trial).is_file()}
            if not sel:
                continue
            names = _order(sel)
            trajs = {m: np.load(trajectory_path(out, m, lv, seed, trial)) for m in names}
            notes = {m: f"{sel[m]['gates_passed']} gates; end: {sel[m]['reason']}" for m in names}
            title = f"Flown paths seen from above: {_level_label(lv)}, track seed {seed}, trial {trial}"
            fig = topview_figure(trial_track(lv, seed), trajs, notes, title)
            paths.append(save_png(fig, out / f"topview_L{lv}.png"))
            break
    return paths


def write_results(rows: list[dict], out: Path, cfg: CampaignConfig, ece_path: str = "") -> list[Path]:
    """results.md, gates.png and topview_L<level>.png in ``out``; returns the folder's result files."""
    out = Path(out)
    ece = find_ece(cfg, ece_path)
    figures = [gates_png(rows, out / "gates.png", cfg.flight.max_gates), *topview_paths(rows, out)]
    md = out / "results.md"
    write_text(md, results_markdown(rows, ece, cfg, [p.name for p in figures], out))
    return [out / "trials.csv", md, *figures]


def _share(n: int, of: int) -> str:
    return f"{n}/{of}" if of else "-"


def fault_markdown(cases: list[tuple[str, list[dict]]], cfg: CampaignConfig) -> str:
    """The fault campaign's table: per fault case, of its trials, how many survived (no crash: the vehicle ends
    hovering, holding or landed), were detected (by what first, how long after the fault began), the gates
    passed, and, in SITL, how many flight logs read back complete."""
    lines = [f"# Fault campaign: {', '.join(cfg.models)}, levels {', '.join(map(str, cfg.levels))}, "
             f"seeds {', '.join(map(str, cfg.seeds))}, {cfg.trials} trial(s) each, {cfg.mode}", "",
             "Each case flies every trial with its [faults.NAME] (sim time from arming); its own results.md is in "
             "the folder of its name. Survived: no crash. Detected: a WARN/ERROR of the companion, its gating "
             "holding, or an autopilot failsafe at or after the fault's start; for `none` (no fault) the same "
             "reactions after the cases' first fault start, i.e. how often the pipeline reacts anyway. Log: the "
             "companion's .rrd read back (SITL only).", "",
             "| fault | trials | survived | detected | first noticed by | delay s (median) | gates passed (mean) "
             "| log complete |", "|---|---|---|---|---|---|---|---|"]
    for name, rows in cases:
        n = len(rows)
        survived = sum(r["reason"] != "crash" for r in rows)
        hit = [r for r in rows if r.get("detected_by")]
        by = Counter(r["detected_by"] for r in hit).most_common(3)
        first = ", ".join(f"{k} ({v})" for k, v in by) or "-"
        delay = f"{np.median([float(r['detect_s']) for r in hit]):.2f}" if hit else "-"
        gates = f"{np.mean([int(r['gates_passed']) for r in rows]):.2f}" if rows else "-"
        logs = [r for r in rows if r.get("log")]
        log = _share(sum(r["log"] == "ok" for r in logs), len(logs)) if logs else "n/a (in-process)"
        lines.append(f"| {name} | {n} | {_share(survived, n)} | {_share(len(hit), n)} | {first} | {delay} "
                     f"| {gates} | {log} |")
    return "\n".join(lines) + "\n"
