"""Running a campaign into its results folder: the trials not yet in ``trials.csv`` on the config's engine (a
process pool here, or Ray: experiments/pool.py), each row appended here as it finishes, so an interrupted
campaign resumes by skipping the rows already there, whichever engine flew them.

``campaign.json`` records the settings that change results (``CampaignConfig.fingerprint``); resuming into a
folder written with other settings is refused, and one campaign at a time writes a folder (``FolderLock``).
Every trial runs with ``[campaign] threads`` torch threads, in a worker or in this process.
"""
from __future__ import annotations

import csv
import os
import sys
import time
from pathlib import Path

from companion.config import folder_problem
from experiments.campaign.config import CampaignConfig
from experiments.campaign.report import fault_markdown, find_ece, write_results
from experiments.campaign.trial import CSV_FIELDS, KEY_FIELDS, fly_campaign_trial, keep_files, navigation_model
from experiments.pool import check_settings, map_unordered, sigterm_as_interrupt
from models.files import write_text
from models.navigation import set_threads


def trial_keys(cfg: CampaignConfig) -> list[tuple[str, int, int, int]]:
    """Every (model, level, seed, trial) of the campaign, in flying order."""
    return [(m, lv, s, t) for lv in cfg.levels for s in cfg.seeds for t in range(cfg.trials) for m in cfg.models]


def _row_key(row: dict) -> tuple[str, int, int, int]:
    return row["model"], int(row["level"]), int(row["seed"]), int(row["trial"])


# trials.csv's numeric columns: each a number (int ones whole), or empty where a trial may have none
_INT_COLUMNS = ("gates_passed", "laps", "frames", "threads")
_NUMBER_COLUMNS = ("time_s", "mean_speed_mps", "sim_time_s", "wall_s")
_OPTIONAL_NUMBER_COLUMNS = ("lap_time_s", "holds", "slows", "interventions", "peak_risk", "detect_s")


def _row_problem(row: dict) -> str:
    """'' for a well-formed row, else which column is wrong."""
    try:
        _row_key(row)
    except ValueError:
        return f"a key column ({', '.join(KEY_FIELDS)}) is not a number"
    for cols, parse, optional in ((_INT_COLUMNS, int, False), (_NUMBER_COLUMNS, float, False),
                                  (_OPTIONAL_NUMBER_COLUMNS, float, True)):
        for c in cols:
            if not (optional and row[c] == ""):
                try:
                    parse(row[c])
                except ValueError:
                    return f"{c} {row[c]!r} is not {'a whole number' if parse is int else 'a number'}"
    return ""


def read_trials(path: Path) -> list[dict]:
    """The rows of a trials.csv. The last row cut short by an interruption is dropped (it is flown again); any
    other bad row, or a trial twice, is an error naming the line (the file was edited or damaged)."""
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames is None:
            return []
        if tuple(reader.fieldnames) != CSV_FIELDS:
            raise ValueError(f"{path}: columns {reader.fieldnames} are not a campaign's ({', '.join(CSV_FIELDS)})")
        rows, lines, cut = [], {}, None
        for row in reader:
            if cut is not None:
                raise ValueError(f"{path}, line {cut}: a row cut short before the last one; delete it or the folder")
            if None in row.values() or None in row:
                cut = reader.line_num
                continue
            problem = _row_problem(row)
            if problem:
                raise ValueError(f"{path}, line {reader.line_num}: {problem}; mend the row or delete it (that "
                                 "trial is flown again)")
            key = _row_key(row)
            if key in lines:
                raise ValueError(f"{path}, lines {lines[key]} and {reader.line_num}: trial {key} twice; delete one")
            lines[key] = reader.line_num
            rows.append(row)
    return rows


def _write_rows(path: Path, rows: list[dict]) -> None:
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, CSV_FIELDS)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def _check_fingerprint(out: Path, cfg: CampaignConfig) -> None:
    differ = check_settings(out / "campaign.json", cfg.fingerprint())
    if differ:
        raise ValueError(f"{out}: written by a campaign with other settings ({', '.join(differ)}); "
                         "resume with the same config or choose another --out")


def _run_key(args: tuple) -> tuple[dict, dict]:
    cfg, key = args
    return fly_campaign_trial(cfg, *key)


def workers_for(cfg: CampaignConfig, todo: int) -> int:
    n = cfg.workers or (os.cpu_count() or 1)
    return max(1, min(n, todo))


class FolderLock:
    """One campaign per results folder: out/.lock holds the owner's pid; a dead owner's lock is taken over."""

    def __init__(self, out: Path):
        self.path = Path(out) / ".lock"

    def __enter__(self) -> "FolderLock":
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                try:
                    pid = int(self.path.read_text().strip() or 0)
                    os.kill(pid, 0)
                except (ValueError, ProcessLookupError):
                    self.path.unlink(missing_ok=True)         # stale: its campaign was killed
                    continue
                except PermissionError:
                    pass
                raise ValueError(f"{self.path.parent}: another campaign (pid {pid}) is writing here; "
                                 "wait for it or choose another --out") from None
            with os.fdopen(fd, "w") as f:
                f.write(str(os.getpid()))
            return self
        raise ValueError(f"{self.path}: cannot take the folder lock")

    def __exit__(self, *exc) -> None:
        self.path.unlink(missing_ok=True)


def preflight(cfg: CampaignConfig, out: str | Path | None = None) -> None:
    """What is refused before any trial flies or any folder is made (one clear line each, not after hours of
    flying): what SITL cannot fly as the in-process loop does, weights that do not load, an ECE file that gives no
    table, a results folder (``out``, default the config's) that cannot be made."""
    if cfg.mode == "sitl":
        from experiments.campaign.sitl import check_sitl

        check_sitl(cfg)
    for m in sorted(set(cfg.models) - {"expert"}):
        navigation_model(m, cfg.weights)
    find_ece(cfg)
    out = cfg.out if out is None else out
    if problem := folder_problem(out):
        raise OSError(f"results folder {out}: {problem}")


def run_campaign(cfg: CampaignConfig, out: str | Path, progress: bool = True) -> dict:
    """Fly the trials not yet in out/trials.csv, then write results.md and the figures. Returns counts and paths.

    SIGTERM is taken like Ctrl-C: workers are stopped and the rows written so far stay for a resume."""
    preflight(cfg, out)
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OSError(f"results folder {out}: cannot create it ({e.strerror or e})") from None
    with sigterm_as_interrupt(), FolderLock(out):
        if not cfg.faults:
            return _run_campaign(cfg, out, progress)
        return _run_fault_campaign(cfg, out, progress)


def _run_fault_campaign(cfg: CampaignConfig, out: Path, progress: bool) -> dict:
    """Every [faults.NAME] case as its own campaign in out/NAME (resumable each), then out/results.md: the
    per-fault table."""
    total: dict = {"flown": 0, "skipped": 0, "rows": 0, "workers": 0, "wall_s": 0.0, "paths": []}
    cases = []
    for name, plan in cfg.faults:
        sub = cfg.for_fault(name, plan, str(out / name))
        (out / name).mkdir(exist_ok=True)
        res = _run_campaign(sub, out / name, progress)
        for k in ("flown", "skipped", "rows", "wall_s"):
            total[k] += res[k]
        total["workers"] = max(total["workers"], res["workers"])
        cases.append((name, read_trials(out / name / "trials.csv")))
    md = write_text(out / "results.md", fault_markdown(cases, cfg))
    total["paths"] = [md] + [out / name / "results.md" for name, _ in cfg.faults]
    return total


def _run_campaign(cfg: CampaignConfig, out: Path, progress: bool) -> dict:
    from tqdm import tqdm

    _check_fingerprint(out, cfg)
    csv_path = out / "trials.csv"
    rows = read_trials(csv_path)
    _write_rows(csv_path, rows)                     # drops a cut-off last row, writes the header when new
    done = {_row_key(r) for r in rows}
    keys = trial_keys(cfg)
    todo = [k for k in keys if k not in done]
    n_workers = workers_for(cfg, len(todo))
    if n_workers == 1:
        set_threads(cfg.threads)                    # the trials run here, as a worker would run them
    bar = tqdm(total=len(todo), desc=cfg.fault[0] if cfg.fault else "campaign", unit="trial",
               disable=not progress or not todo,
               file=sys.stderr, dynamic_ncols=True)
    t0 = time.perf_counter()
    with open(csv_path, "a", newline="") as f:
        writer = csv.DictWriter(f, CSV_FIELDS)
        for row, files in map_unordered(_run_key, [(cfg, k) for k in todo], n_workers, cfg.threads,
                                        engine=cfg.engine, address=cfg.address or None):
            keep_files(files)                       # here, whichever process or host flew it; then its row
            writer.writerow(row)
            f.flush()
            bar.set_postfix_str(f"{row['model']} L{row['level']} s{row['seed']} t{row['trial']}: "
                                f"{row['gates_passed']} gates ({row['reason']})")
            bar.update(1)
    bar.close()
    wall = time.perf_counter() - t0
    rows = read_trials(csv_path)
    paths = write_results(rows, out, cfg)
    return {"flown": len(todo), "skipped": len(keys) - len(todo), "rows": len(rows), "workers": n_workers,
            "wall_s": wall, "paths": paths}
