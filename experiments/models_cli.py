"""`python -m models generate|train|calibrate|evaluate|dependability` (models/__main__.py runs this): data sets,
training, calibration and evaluation of M0-M4, and the dependability framework's fit.

  python -m models generate perception|control|subsets [--data-dir data] [--count N] [--seed 0] [--workers N]
                            [--engine local|ray] [--address HOST:PORT]   # ray: Ray here, or a cluster's
  python -m models generate dagger --driver M4 --round N   # a shipped model flies, the expert labels
  python -m models train perception [--data-dir data] [--count 30000] [--flight-count 0] [--epochs 8] [--seed 0]
                                   [--out models/weights]   # --flight-count: D_p frames from the expert's flights
  python -m models train control    [--data-dir data] [--epochs 40] [--seed 0] [--out models/weights]
                                   # first fits the CMVAE's no-gate latent dim; cmvae.pt goes to --out
                                   # with the policies
  python -m models calibrate [--data-dir data] [--weights-dir models/weights] [--count 6000] [--seed 100]
                            # each model's variance scale, fitted on flights of another seed stream than D_c's
  python -m models evaluate [--data-dir data] [--weights-dir models/weights] [--out data/eval]
                            [--dump-predictions FILE.npz]   # D_c and the sub-sets as generate makes them (made
                            # or completed when missing, refused when made otherwise); the gate-pose errors on
                            # the CMVAE's own validation frames, when the D_p it was trained on is in --data-dir
  python -m models dependability fit|evaluate [--model M0] [--seeds 100 ...] [--levels 0 1 2] [--trials 2]
                            # the runtime framework's monitors and risk network (validation tracks only)
Training and evaluation generate missing data first; checkpoints go to DATA_DIR/checkpoints and resume after an
interruption (Ctrl-C or SIGTERM: exit 130; the same command resumes). A DAgger round records the weights that fly it.
The shipped weights (about 35 minutes on 2 CPU cores): train perception --count 30000 --flight-count 30000
--epochs 16 (D_p: single gates at random poses, plus frames of the expert's flights labelled with the next gate's
pose); generate dagger --round 1 --driver M4, --round 2 --driver M4, --round 3 .. 6 --driver M0 (the drivers:
the weights at commit 3eb4bfc); train control (the CMVAE's no-gate dim fitted on every control frame, then the
policies on D_c plus the frames of every DAgger round found that show a gate); calibrate. Chosen on validation
tracks only (README "Training recipe").
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from companion.config import folder_problem
from experiments import datagen, selection
from experiments.campaign.config import weights_digest
from experiments.pool import add_engine_arguments, check_engine, sigterm_as_interrupt
from models import datasets, evaluate, train
from models import weights as wt
from models.files import write_text


def _positive(text: str, least: int = 1) -> int:
    try:
        n = int(text)
    except ValueError:
        n = least - 1
    if n < least:
        raise argparse.ArgumentTypeError(f"must be an integer >= {least}, got {text!r}")
    return n


def _count(text: str) -> int:
    return _positive(text, 0)


def _fraction(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        x = math.nan
    if not 0.0 <= x <= 1.0:
        raise argparse.ArgumentTypeError(f"must be a number in [0, 1], got {text!r}")
    return x


def _data_cfgs(args):
    pd, cd = datagen.PerceptionData(), datagen.ControlData()
    if getattr(args, "count", None):
        pd, cd = replace(pd, count=args.count), replace(cd, count=args.count)
    if getattr(args, "vehicle", None):
        cd = replace(cd, vehicle=args.vehicle)
    return pd, cd


def cmd_generate(args) -> int:
    pd, cd = _data_cfgs(args)
    check_engine(args.engine, args.address, ("--engine", "--address"))
    pool = {"workers": args.workers, "engine": args.engine, "address": args.address}
    t0 = time.perf_counter()
    if args.what == "perception":
        path = datagen.generate_perception(args.data_dir, pd, args.seed, **pool)
        if args.flight_count:
            datagen.generate_flight_perception(args.data_dir, _flight_cfg(args), args.seed, **pool)
    elif args.what == "control":
        path = datagen.generate_control(args.data_dir, cd, args.seed, **pool)
    elif args.what == "dagger":
        path = datagen.generate_control(args.data_dir, replace(cd, driver=args.driver, driver_p=args.driver_p,
                                                            round=args.round), args.seed, **pool)
    else:
        path = datagen.generate_subsets(args.data_dir, cd, args.seed)
    print(f"{args.what} data in {path} ({time.perf_counter() - t0:.0f} s)")
    return 0


def _flight_cfg(args) -> datagen.ControlData:
    """D_p's flight part: D_c's flights (the expert alone), ``--flight-count`` frames."""
    return replace(_data_cfgs(args)[1], count=args.flight_count)


def _perception_data(args) -> tuple[dict, dict]:
    """D_p's images and gate poses (its flight part after it, when --flight-count asks), made when missing, and
    what they were made with, for the card."""
    pd, _ = _data_cfgs(args)
    datagen.generate_perception(args.data_dir, pd, args.seed, workers=args.workers)
    d = datasets.load_chunks(Path(args.data_dir) / "perception")
    info = _data_info(Path(args.data_dir) / "perception")
    if not args.flight_count:
        return d, info
    folder = datagen.generate_flight_perception(args.data_dir, _flight_cfg(args), args.seed, workers=args.workers)
    f = datasets.load_chunks(folder)
    d = {k: np.concatenate([d[k], f[k]]) for k in ("images", "gate")}
    return d, {**info, "flight": _data_info(folder)}


def _fit_no_gate_dim(args):
    """The CMVAE the policies learn on: its no-gate dim fitted on every control frame (DAgger frames without a
    gate included: the image, not the expert's label, is what is fitted), and its card; written to --out beside
    the policies once they are (a run cut off leaves the set there as it was)."""
    cmvae, card = wt.load_network(Path(args.weights_dir or args.out) / "cmvae.pt")
    d = datasets.load_control(args.data_dir, dagger_without_gate=True)
    fit = train.fit_no_gate_dim(cmvae, d["images"], d["visible"], args.seed)
    print(f"cmvae: no-gate dim {fit['dim']} fitted on {fit['frames']} frames ({fit['no_gate_frames']} without a "
          f"gate): recall {fit['recall']:.3f}, false alarms {fit['false_alarms']:.4f}")
    return cmvae, {**card, "no_gate_dim": fit}


def _data_info(folder: Path) -> dict:
    meta = folder / "meta.json"
    return json.loads(meta.read_text()) if meta.is_file() else {}


def cmd_train(args) -> int:
    import torch

    if problem := folder_problem(args.out):                # before the training's minutes of work
        raise ValueError(f"--out {args.out}: {problem}")
    train.THREADS = args.threads
    torch.set_num_threads(train.THREADS)
    _, cd = _data_cfgs(args)
    ckpt = Path(args.ckpt_dir or Path(args.data_dir) / "checkpoints")
    t0 = time.perf_counter()
    if args.what == "perception":
        d, info = _perception_data(args)
        cfg = train.PerceptionConfig() if args.epochs is None else replace(train.PerceptionConfig(), epochs=args.epochs)
        card = train.train_perception(d["images"], d["gate"], args.out, ckpt, cfg, args.seed, info)
        print(f"cmvae: {card['file']} in {args.out}, validation {card['validation']}")
    else:
        datagen.generate_control(args.data_dir, cd, args.seed, workers=args.workers)
        cmvae, cmvae_card = _fit_no_gate_dim(args)
        d = datasets.load_control(args.data_dir)
        cfg = train.ControlConfig() if args.epochs is None else replace(train.ControlConfig(), epochs=args.epochs)
        dagger = [_data_info(f) for f in sorted(Path(args.data_dir).glob(datasets.DAGGER + "*"))]
        cards = train.train_control(d["images"], d["commands"], d["lap"], cmvae, args.out, ckpt, cfg, args.seed,
                                    {**_data_info(Path(args.data_dir) / "control"), "dagger": dagger,
                                     "dagger_frames": "only those with a gate in view (models.datasets.load_control)"},
                                    scorer=selection.scorer())
        wt.save_weights(wt.cmvae_state(cmvae), Path(args.out) / "cmvae.pt", cmvae_card)
        print(f"policies in {args.out}: " + ", ".join(c["file"] for c in cards.values()) + ", with cmvae.pt")
    stale = Path(args.out) / wt.CALIBRATION
    if stale.is_file():
        stale.unlink()
        print(f"{stale}: removed (fitted on the previous weights); run `python -m models calibrate`")
    print(f"train {args.what}: {time.perf_counter() - t0:.0f} s")
    return 0


CALIBRATION_SEED = 100       # the calibration flights' seed stream: not D_c's, whose validation laps give the ECE
CALIBRATION_FRAMES = 6000


def cmd_calibrate(args) -> int:
    import torch

    from models import calibration as cal
    torch.set_num_threads(train.THREADS)
    weights_dir = Path(args.weights_dir) if args.weights_dir else wt.DEFAULT_DIR
    nets = wt.load_networks(weights_dir, calibrated=False)
    dc_seed = nets["cards"]["ensemble"].get("data", {}).get("seed")
    if args.seed == dc_seed:
        raise ValueError(f"--seed {args.seed} is D_c's seed stream, whose validation laps give the ECE table: "
                         f"calibrate on flights of another (default {CALIBRATION_SEED})")
    _, cd = _data_cfgs(args)
    cd = replace(cd, count=args.count or CALIBRATION_FRAMES)
    folder = datagen.generate_control(Path(args.data_dir) / "calibration", cd, args.seed, workers=args.workers)
    d = datasets.load_chunks(folder)
    y, scales, ece = d["commands"], {}, {}
    for name, model in evaluate.models_from(nets).items():
        if model.config.policy == "deterministic":          # its components carry no variance of their own
            continue
        p = evaluate.predict_dataset(model, d["images"])
        scales[name] = cal.fit_variance_scale(y, p["means"], p["variances"])
        ece[name] = {k: float(cal.ece(cal.pit(y, p["means"], p["variances"] * s)).mean())
                     for k, s in (("before", 1.0), ("after", scales[name]))}
        print(f"{name}: variance scale {np.round(scales[name], 3).tolist()}, ECE on these flights "
              f"{ece[name]['before']:.5f} -> {ece[name]['after']:.5f}")
    path = wt.write_calibration(weights_dir, scales, nets["cards"], {
        "method": "per-command factor on every component's variance, least ECE on the calibration flights",
        "data": {**_data_info(folder), "frames": int(len(y))}, "ece_on_calibration_flights": ece})
    print(f"wrote {path}")
    return 0


def _dump_path(name: str) -> Path:
    """--dump-predictions checked before the evaluation's minutes of work, not after them."""
    path = Path(name)
    if path.suffix != ".npz":
        raise ValueError(f"--dump-predictions: {name!r} must end in .npz")
    if not path.parent.is_dir() or not os.access(path.parent, os.W_OK):
        raise ValueError(f"--dump-predictions: folder {path.parent} does not exist or is not writable")
    return path


def cmd_evaluate(args) -> int:
    import numpy as np
    import torch

    dump_path = _dump_path(args.dump_predictions) if args.dump_predictions else None
    if problem := folder_problem(args.out):                # before the evaluation's minutes of work
        raise ValueError(f"--out {args.out}: {problem}")
    torch.set_num_threads(train.THREADS)
    nets = wt.load_networks(args.weights_dir)
    models = evaluate.models_from(nets, args.seed)
    _, cd = _data_cfgs(args)
    control = Path(args.data_dir) / "control"
    if not any(control.glob("chunk_*.npz")):     # a new user checking the shipped weights: make what is needed
        print(f"no D_c in {control}: generating it (the recipe's default data config, seed {args.seed})")
    # always: a D_c made with other settings is refused, one cut off is completed (never scored as it is)
    datagen.generate_control(args.data_dir, cd, args.seed, workers=args.workers)
    datagen.generate_subsets(args.data_dir, cd, args.seed)
    dc = datasets.load_chunks(control)
    _, va = train.split_laps(dc["lap"], nets["cards"]["ensemble"].get("split", {}).get("val_every_lap", 10))
    subsets = datasets.load_subsets(args.data_dir)
    dump: dict = {}                                   # every prediction: for the sub-set figures and --dump-predictions
    t0 = time.perf_counter()
    results = evaluate.evaluate_models(models, (dc["images"][va], dc["commands"][va]), subsets, dump)
    gate_mae = None
    dp, why = _cmvae_training_data(Path(args.data_dir), nets["cards"]["cmvae"])
    if dp is None:
        print(f"no gate-pose errors: {why}")
    else:
        split = nets["cards"]["cmvae"]["split"]
        _, pva = train.split_indices(len(dp["images"]), split["val_fraction"], split["split_seed"])
        gate_mae = train.gate_errors(nets["cmvae"], dp["images"][pva], dp["gate"][pva])
    examples = {}
    for name, (images, _) in subsets.items():
        p = vars(models["M0"].predict(images[0]))
        examples[name] = {**p, "image": images[0]}
    paths = evaluate.write_report(results, args.out, gate_mae, examples, dump)
    if dump_path is not None:
        tmp = dump_path.with_name(dump_path.stem + ".tmp.npz")         # never a half-written file
        np.savez_compressed(tmp, **dump)
        os.replace(tmp, dump_path)
        paths.append(dump_path)
    print(evaluate.markdown_table(results, gate_mae))
    print(f"evaluated in {time.perf_counter() - t0:.0f} s; wrote " + ", ".join(str(p) for p in paths))
    return 0


def _cmvae_training_data(data_dir: Path, card: dict) -> tuple[dict | None, str]:
    """(D_p as the CMVAE was trained on it: its perception folder and, where its card has one, the flight part after
    it, so that the card's split gives its validation frames), or (None, why not) when the data here is another."""
    info = card.get("data", {})
    parts = [(data_dir / "perception", {k: v for k, v in info.items() if k != "flight"})]
    if "flight" in info:
        parts.append((data_dir / datasets.FLIGHT_PERCEPTION, info["flight"]))
    for folder, made_with in parts:
        if not (folder / "meta.json").is_file():
            return None, f"no {folder} (the D_p the cmvae was trained on; `python -m models train perception` makes it)"
        if _data_info(folder) != made_with:
            return None, (f"{folder} is not the D_p the cmvae was trained on (its meta.json differs from the "
                          "card's data)")
    loaded = [datasets.load_chunks(folder) for folder, _ in parts]
    d = {k: np.concatenate([x[k] for x in loaded]) for k in ("images", "gate")}
    split = card.get("split", {})
    if len(d["images"]) != split.get("train", -1) + split.get("val", 0):
        return None, f"D_p in {data_dir} has {len(d['images'])} frames, the cmvae's split {split}: not all generated"
    return d, ""


def dependability_frames(data_dir: Path, cfg, weights: str = "") -> Path:
    """Where the framework's flown frames are kept: named by the flights, the weights' digest (calibration
    included) and a digest of everything else that decides the flights or what is kept of them (every seed, the
    fault mix, the default campaign's settings they fly by, the monitors' feature columns), so other weights,
    settings or features fly them again instead of fitting on frames that are not theirs."""
    from companion.dependability.monitors import FEATURES
    from experiments.dependability import COLLECT_FAULTS, campaign_settings

    def digest(x) -> str:
        return hashlib.sha256(json.dumps(x, sort_keys=True, default=str).encode()).hexdigest()[:12]

    settings = {k: v for k, v in campaign_settings().fingerprint().items() if k not in ("weights", "weights_sha256")}
    flights = ({k: v for k, v in asdict(cfg).items() if k != "workers"}
               | {"faults": COLLECT_FAULTS, "campaign": settings, "features": FEATURES})
    return data_dir / "dependability" / (f"frames_{cfg.model}_L{''.join(map(str, cfg.levels))}"
                                         f"_s{cfg.seeds[0]}-{cfg.seeds[-1]}_t{cfg.trials}"
                                         f"_w{digest(weights_digest(weights))}_c{digest(flights)}.npz")


def cmd_dependability(args) -> int:
    from companion.dependability import DependabilityConfig, load_framework
    from experiments import dependability as dep

    seeds = tuple(args.seeds) if args.seeds else (tuple(range(100, 112)) if args.what == "fit"
                                                  else tuple(range(200, 206)))
    cfg = dep.CollectConfig(args.model, tuple(args.levels), seeds, args.trials, workers=args.workers or 2)
    frames = dependability_frames(Path(args.data_dir), cfg)
    t0 = time.perf_counter()
    if frames.is_file():
        data = dep.load_frames(frames)
        print(f"frames from {frames}")
    else:
        data = dep.collect(cfg, out=frames)
        print(f"flew {len(data['trials'])} trials, {len(data['t'])} frames in {time.perf_counter() - t0:.0f} s "
              f"-> {frames}")
    if args.what == "fit":
        params, risk = dep.fit(data, cfg, args.out, str(frames.name))
        print(f"fitted monitors and risk network for {args.model} -> {args.out}")
        return 0
    camp = dep.campaign_settings()                # the flights' own camera rate and altitude band
    fw = load_framework(DependabilityConfig(params_dir=args.out), args.model, 1.0 / camp.flight.camera.rate_hz,
                        camp.limits.altitude)
    threshold = args.threshold if args.threshold is not None else DependabilityConfig().hover_risk
    res = dep.evaluate(fw.monitors, fw.risk, data, threshold)
    res["tracks"] = {"levels": list(cfg.levels), "seeds": list(seeds), "trials": cfg.trials}
    out = Path(args.eval_out)
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / f"dependability_{args.model}.json", json.dumps(res, indent=1) + "\n")
    print(json.dumps(res, indent=1))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m models", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="render a data set (resumable)")
    g.add_argument("what", choices=("perception", "control", "dagger", "subsets"),
                   help="dagger: D_c flights partly flown by --driver (shipped weights), labelled by the expert")
    g.add_argument("--driver", default="M4", help="dagger: the model that flies (default M4)")
    g.add_argument("--driver-p", type=_fraction, default=0.5, help="dagger: fraction of segments it flies (default 0.5)")
    g.add_argument("--round", type=_positive, default=1, help="dagger: the round, each adding data_dir/control_dagger<N> (default 1)")
    add_engine_arguments(g, note="; subsets are made in this process")
    t = sub.add_parser("train", help="train the CMVAE or the policies (resumable)")
    t.add_argument("what", choices=("perception", "control"))
    t.add_argument("--epochs", type=_positive, default=None,
                   help=f"default: perception {train.PerceptionConfig().epochs}, control {train.ControlConfig().epochs}")
    t.add_argument("--out", default=str(wt.DEFAULT_DIR), help=f"where weights and cards go (default {wt.DEFAULT_DIR})")
    t.add_argument("--weights-dir", default=None,
                   help="control: where cmvae.pt is read (default --out); the refitted one goes to --out")
    t.add_argument("--ckpt-dir", default=None, help="default DATA_DIR/checkpoints")
    t.add_argument("--threads", type=_positive, default=2, help="torch threads (default 2; 1 on a busy machine)")
    pd, cd = datagen.PerceptionData(), datagen.ControlData()
    for p in (g, t):
        p.add_argument("--count", type=_positive, default=None,
                       help=f"images to generate (default: perception {pd.count}, control and dagger {cd.count})")
        p.add_argument("--flight-count", type=_count, default=0,
                       help="perception: also this many D_p frames from the expert's flights (next gate's pose; "
                            "default 0)")
        p.add_argument("--vehicle", choices=("jsbsim", "kinematic"), default=None,
                       help=f"D_c flights (default {cd.vehicle})")
        p.add_argument("--workers", type=_positive, default=None, help="generation processes (default: one per core)")
    e = sub.add_parser("evaluate", help="ECE table of M0-M4 and figures")
    e.add_argument("--weights-dir", default=None, help=f"the weights evaluated (default {wt.DEFAULT_DIR})")
    e.add_argument("--out", default="data/eval", help="the table and figures (default data/eval)")
    e.add_argument("--dump-predictions", default=None, metavar="FILE.npz")
    e.add_argument("--workers", type=_positive, default=None, help="generation processes when data is missing")
    e.add_argument("--count", type=_positive, default=None,
                   help=f"D_c frames (default {cd.count}; a D_c made with other settings is refused)")
    e.add_argument("--vehicle", choices=("jsbsim", "kinematic"), default=None,
                   help=f"D_c flights (default {cd.vehicle})")
    c = sub.add_parser("calibrate", help="fit each model's variance scale on calibration flights")
    c.add_argument("--weights-dir", default=None, help="the weights to calibrate; calibration.json goes there")
    c.add_argument("--count", type=_positive, default=None, help=f"calibration frames (default {CALIBRATION_FRAMES})")
    c.add_argument("--workers", type=_positive, default=None, help="generation processes")
    c.add_argument("--seed", type=_count, default=CALIBRATION_SEED, help="the calibration flights' seed stream")
    d = sub.add_parser("dependability", help="fit / evaluate the runtime framework on validation flights")
    d.add_argument("what", choices=("fit", "evaluate"))
    d.add_argument("--model", default="M0")
    d.add_argument("--seeds", nargs="+", type=int, default=None,
                   help="validation track seeds (100-999; default 100-111 to fit, 200-205 to evaluate)")
    d.add_argument("--levels", nargs="+", type=int, choices=(0, 1, 2), default=[0, 1, 2])
    d.add_argument("--trials", type=_positive, default=2)
    d.add_argument("--workers", type=_positive, default=None)
    d.add_argument("--out", default=str(wt.DEFAULT_DIR / "dependability"), help="fitted files")
    d.add_argument("--eval-out", default="data/eval")
    d.add_argument("--threshold", type=_fraction, default=None,
                   help="evaluate: the alarm threshold on the total risk (default: [dependability] hover_risk)")
    for p in (g, t, e, c, d):
        p.add_argument("--data-dir", default="data", help="data sets and checkpoints (default data)")
    for p in (g, t, e, d):
        p.add_argument("--seed", type=_count, default=0, help="the seed of every random draw (default 0)")
    args = ap.parse_args(argv)
    try:
        with sigterm_as_interrupt():                        # `kill`, systemd, a scheduler: stopped as by Ctrl-C
            return {"generate": cmd_generate, "train": cmd_train, "evaluate": cmd_evaluate,
                    "calibrate": cmd_calibrate, "dependability": cmd_dependability}[args.cmd](args)
    except (ValueError, OSError, RuntimeError) as e:        # OSError: a path that is not a folder, unwritable...
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:                                 # every command resumes where it was cut off
        print(f"python -m models {args.cmd}: interrupted; run the same command again to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
