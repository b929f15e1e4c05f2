"""Training on small synthetic data: the loss goes down, checkpoints resume, cards are written, evaluate runs."""
import csv
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from experiments.models_cli import main
from models import calibration as cal
from models import networks as nw
from models import train
from models.navigation import images_to_tensor, load_model
from models.weights import load_network

A = nw.GATE_HIGH[1]


def synthetic(n, seed):
    """Images whose bright square encodes the gate pose; commands that follow the pose, with noise."""
    rng = np.random.default_rng(seed)
    gates = np.stack([rng.uniform(1, 20, n), rng.uniform(-A, A, n), rng.uniform(math.pi / 2 - A, math.pi / 2 + A, n),
                      rng.uniform(-math.pi, 0, n)], 1).astype(np.float32)
    images = np.full((n, 64, 64, 3), 90, np.uint8)
    for i, (r, th, ps, _) in enumerate(gates):
        s = int(np.clip(24 / r, 1, 20))
        cx, cy = int(32 + th / A * 22), int(32 + (ps - math.pi / 2) / A * 22)
        images[i, max(cy - s, 0):cy + s, max(cx - s, 0):cx + s] = (240, 120, 20)
    commands = np.stack([gates[:, 0] / 4, gates[:, 1] * 3, np.zeros(n), gates[:, 1]], 1)
    commands += rng.normal(0, 0.1, commands.shape)
    return images, gates, commands.astype(np.float32)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("train")
    images, gates, commands = synthetic(320, 0)
    cfg = train.PerceptionConfig(epochs=1, batch=16)
    laps = np.arange(len(images)) // 16
    with pytest.MonkeyPatch.context() as mp:         # keep the checkpoints, as if cut off after the last epoch
        mp.setattr(train._Checkpoint, "finish", lambda self: None)
        pcard = train.train_perception(images, gates, root / "w", root / "ck", cfg, seed=1, progress=False)
        cmvae, _ = load_network(root / "w" / "cmvae.pt")
        ccfg = train.ControlConfig(epochs=2, batch=16, pool=0)
        ccards = train.train_control(images, commands, laps, cmvae, root / "w", root / "ck", ccfg, seed=1,
                                     progress=False)
    return root, (images, gates, commands, laps), pcard, ccards


def test_one_epoch_lowers_the_losses(trained):
    _, _, pcard, ccards = trained
    h = pcard["history"]
    assert h[0]["epoch"] == 0 and h[-1]["epoch"] == 1
    assert h[-1]["val"]["loss"] < h[0]["val"]["loss"]
    assert ccards["ensemble"]["split"]["val"] == 32     # laps 9 and 19 of 20 are validation (2 x 16 frames)


def test_control_nll_goes_down_and_cards_are_complete(trained):
    root, _, pcard, ccards = trained
    import json
    card = json.loads((root / "w" / "ensemble.json").read_text())
    assert card["kind"] == "ensemble" and card["config"]["members"] == 5 and card["seed"] == 1
    for key in ("sha256", "hardware", "training_time_s", "epochs", "validation", "data", "split"):
        assert key in card and key in pcard
    if Path("/proc/cpuinfo").is_file():             # the CPU by name, not only "x86_64"
        assert card["hardware"]["cpu_model"] and card["hardware"]["cpu_model"] != card["hardware"]["machine"]
    ck = train._Checkpoint(root / "ck" / "control.ckpt", None)
    import torch
    hist = torch.load(ck.path, weights_only=False)["history"]
    assert np.mean(hist[-1]["val"]["nll_members"]) < np.mean(hist[0]["val"]["nll_members"])
    assert hist[-1]["val"]["det_mse"] < hist[0]["val"]["det_mse"]


def test_checkpoint_resumes_and_refuses_another_run(trained, tmp_path):
    root, (images, gates, _, _), pcard, _ = trained
    import shutil
    shutil.copytree(root / "ck", tmp_path / "ck")
    with pytest.raises(ValueError, match="checkpoint of a different run"):
        train.train_perception(images, gates, tmp_path / "w", tmp_path / "ck",
                               train.PerceptionConfig(epochs=3, batch=32), seed=1, progress=False)
    import torch
    path = tmp_path / "ck" / "cmvae.ckpt"         # a mark on epoch 1 shows where the resumed run's epoch 1 came from
    ck = torch.load(path, weights_only=False)
    ck["history"][1]["marker"] = "from the checkpoint"
    torch.save(ck, path)
    card2 = train.train_perception(images, gates, tmp_path / "w", tmp_path / "ck",
                                   train.PerceptionConfig(epochs=2, batch=16), seed=1, progress=False)
    assert [h["epoch"] for h in card2["history"]] == [0, 1, 2]
    assert card2["history"][1] == {**pcard["history"][1], "marker": "from the checkpoint"}
    assert not (tmp_path / "ck" / "cmvae.ckpt").exists()


def test_a_finished_run_leaves_no_checkpoint_so_the_next_round_trains(trained, tmp_path):
    root, (images, _, commands, laps), _, _ = trained
    cmvae, _ = load_network(root / "w" / "cmvae.pt")
    ccfg = train.ControlConfig(epochs=1, batch=16, pool=0)
    train.train_control(images, commands, laps, cmvae, tmp_path / "w", tmp_path / "ck", ccfg, seed=1, progress=False)
    assert not (tmp_path / "ck" / "control.ckpt").exists()
    more = np.concatenate([commands, commands + 0.1])            # a DAgger round: more data, the same ckpt dir
    cards = train.train_control(np.concatenate([images, images]), more, np.concatenate([laps, laps + 20]), cmvae,
                                tmp_path / "w", tmp_path / "ck", ccfg, seed=1, progress=False)
    assert cards["ensemble"]["split"]["train"] == 2 * 288


def test_evaluate_cli_writes_the_ece_table(trained, tmp_path):
    root, (images, gates, commands, laps), _, _ = trained
    data = tmp_path / "data"
    (data / "control").mkdir(parents=True)
    np.savez(data / "control" / "chunk_00000.npz", images=images, commands=commands, lap=laps)
    (data / "perception").mkdir()
    np.savez(data / "perception" / "chunk_00000.npz", images=images, gate=gates)
    (data / "subsets").mkdir()
    for name in ("one", "none", "several"):
        np.savez(data / "subsets" / f"{name}.npz", images=images[:8], commands=commands[:8])
    out = tmp_path / "eval"
    rc = main(["evaluate", "--data-dir", str(data), "--weights-dir", str(root / "w"), "--out", str(out),
               "--dump-predictions", str(tmp_path / "pred.npz"), "--count", str(len(images))])
    assert rc == 0
    rows = list(csv.DictReader(open(out / "ece.csv")))
    assert {r["model"] for r in rows} == {"M0", "M1", "M2", "M3", "M4"}
    assert "| M0 |" in (out / "ece.md").read_text()
    for png in ("reliability.png", "m0_density_one.png", "m0_density_none.png"):
        assert (out / png).stat().st_size > 1000
    dump = np.load(tmp_path / "pred.npz")
    assert dump["M0/val/means"].shape == (32, 160, 4)
    for r in rows:          # each row's ECE is the models' predictions', as dumped, against the labels
        name, s = r["model"], r["set"]
        u = cal.pit(dump[f"{s}/labels"], dump[f"{name}/{s}/means"], dump[f"{name}/{s}/variances"])
        assert float(r["ece"]) == pytest.approx(cal.ece(u).mean(), abs=1e-6)


def test_evaluate_scores_the_gate_pose_on_the_cmvaes_own_validation_frames_and_refuses_other_data(
        trained, tmp_path, capsys):
    """The gate-pose errors come from the D_p the CMVAE was trained on, split as its card says (they were taken
    on a re-split of another D_p, mostly training frames), and an existing D_c made with other settings is refused,
    not scored."""
    import json
    root, (images, gates, commands, laps), _, _ = trained
    w, data, out = tmp_path / "w", tmp_path / "data", tmp_path / "eval"
    shutil.copytree(root / "w", w)
    made_with = {"kind": "perception", "count": len(images), "seed": 0}
    card = json.loads((w / "cmvae.json").read_text())
    (w / "cmvae.json").write_text(json.dumps({**card, "data": made_with}))       # as `train perception` writes it
    (data / "control").mkdir(parents=True)
    np.savez(data / "control" / "chunk_00000.npz", images=images, commands=commands, lap=laps)
    (data / "subsets").mkdir()
    for name in ("one", "none", "several"):
        np.savez(data / "subsets" / f"{name}.npz", images=images[:8], commands=commands[:8])
    (data / "perception").mkdir()
    np.savez(data / "perception" / "chunk_00000.npz", images=images, gate=gates)
    evaluate_cmd = ["evaluate", "--data-dir", str(data), "--weights-dir", str(w), "--out", str(out),
                    "--count", str(len(images))]
    for meta, said in (({**made_with, "count": 999}, "is not the D_p the cmvae was trained on"), (made_with, None)):
        (data / "perception" / "meta.json").write_text(json.dumps(meta))
        assert main(evaluate_cmd) == 0, capsys.readouterr().err
        shown = (out / "ece.md").read_text()
        if said:
            assert said in capsys.readouterr().out and "Gate pose" not in shown
    cmvae, _ = load_network(w / "cmvae.pt")
    _, val = train.split_indices(len(images), card["split"]["val_fraction"], card["split"]["split_seed"])
    want = train.gate_errors(cmvae, images[val], gates[val])
    assert json.loads((out / "metrics.json").read_text())["gate_mae"] == pytest.approx(want)
    control_meta = json.loads((data / "control" / "meta.json").read_text())
    (data / "control" / "meta.json").write_text(json.dumps({**control_meta, "seed": 7}))
    assert main(evaluate_cmd) == 2
    assert "data made with another config or seed (it differs in seed)" in capsys.readouterr().err


def test_evaluate_refuses_a_dump_path_it_could_not_write_before_evaluating(tmp_path, capsys):
    # no weights and no data here: the path is checked first, so the error is the path's
    for bad, why in ((tmp_path / "pred.txt", "must end in .npz"),
                     (tmp_path / "nowhere" / "pred.npz", "does not exist or is not writable")):
        assert main(["evaluate", "--data-dir", str(tmp_path / "data"), "--weights-dir", str(tmp_path / "w"),
                     "--dump-predictions", str(bad)]) == 2
        assert "--dump-predictions: " in (err := capsys.readouterr().err) and why in err
    assert not (tmp_path / "data").exists()


@pytest.mark.timeout(300)
def test_evaluate_generates_the_data_it_needs_when_data_is_missing(trained, tmp_path, capsys):
    """A new user checks weights with one command: no data/ yet, so D_c and the sub-sets are generated first."""
    root = trained[0]
    data, out = tmp_path / "fresh", tmp_path / "eval"
    rc = main(["evaluate", "--data-dir", str(data), "--weights-dir", str(root / "w"), "--out", str(out),
               "--count", "600", "--workers", "1"])
    assert rc == 0, capsys.readouterr().err
    assert "generating it" in capsys.readouterr().out
    assert list((data / "control").glob("chunk_*.npz")) and all(
        (data / "subsets" / f"{n}.npz").is_file() for n in ("one", "none", "several"))
    assert {r["model"] for r in csv.DictReader(open(out / "ece.csv"))} == {"M0", "M1", "M2", "M3", "M4"}


@pytest.mark.timeout(300)
def test_calibrate_fits_each_models_variance_scale_on_flights_that_are_not_dc(trained, tmp_path, capsys):
    """Calibration flights of their own seed stream (D_c's is refused: its validation laps give the ECE table);
    calibration.json names them, each model with a variance of its own gets a scale, and loading applies it."""
    w, data = tmp_path / "w", tmp_path / "data"
    shutil.copytree(trained[0] / "w", w)
    card = json.loads((w / "ensemble.json").read_text())
    (w / "ensemble.json").write_text(json.dumps({**card, "data": {"seed": 7}}))
    args = ["calibrate", "--data-dir", str(data), "--weights-dir", str(w), "--count", "300", "--workers", "1"]
    assert main([*args, "--seed", "7"]) == 2 and "D_c's seed stream" in capsys.readouterr().err
    assert main(args) == 0, capsys.readouterr().err
    doc = json.loads((w / "calibration.json").read_text())
    assert sorted(doc["models"]) == ["M0", "M1", "M2", "M4"]          # M3's components have no variance
    assert doc["data"]["seed"] == 100 and doc["data"]["frames"] == 300
    eces = doc["ece_on_calibration_flights"]
    assert all(e["after"] <= e["before"] for e in eces.values())    # the grid holds 1.0: never worse
    assert any(e["after"] < e["before"] for e in eces.values()), "a fit that changed nothing: no scale applied"
    assert any(s != 1.0 for m in doc["models"].values() for s in m["variance_scale"])
    m4 = load_model("M4", w)
    assert m4.config.variance_scale == tuple(doc["models"]["M4"]["variance_scale"])


def test_the_ece_table_says_which_models_fly_recalibrated(trained):
    from models import evaluate
    from models.navigation import model_from_networks
    from models.weights import load_networks

    root, (images, _, commands, _), _, _ = trained
    nets = load_networks(root / "w")
    models = {"M0": model_from_networks("M0", nets), "M4": model_from_networks("M4", nets, variance_scale=(0.5,) * 4)}
    results = evaluate.evaluate_models(models, (images[:16], commands[:16]))
    assert results["M4"]["val"]["variance_scale"] == [0.5] * 4
    assert "Variances recalibrated by calibration.json (`python -m models calibrate`): M4\n" in \
        evaluate.markdown_table(results)


def test_dependability_frames_are_flown_again_for_other_weights_calibration_seeds_faults_or_features(tmp_path, monkeypatch):
    from experiments.dependability import CollectConfig
    from experiments.models_cli import dependability_frames

    w = tmp_path / "w"
    w.mkdir()
    (w / "ensemble.json").write_text('{"sha256": "' + "a" * 64 + '"}')
    paths = [dependability_frames(tmp_path, CollectConfig(), str(w))]
    (w / "calibration.json").write_text('{"models": {}}')
    paths.append(dependability_frames(tmp_path, CollectConfig(), str(w)))
    (w / "ensemble.json").write_text('{"sha256": "' + "b" * 64 + '"}')
    paths.append(dependability_frames(tmp_path, CollectConfig(), str(w)))
    assert len(set(paths)) == 3 and all(p.name.startswith("frames_M0_L012_s100-111_t2_w") for p in paths)
    assert dependability_frames(tmp_path, CollectConfig(), str(w)) == paths[-1]
    assert dependability_frames(tmp_path, CollectConfig(workers=7), str(w)) == paths[-1]   # not a setting of them
    other = [CollectConfig(seeds=(100, 105, 111)), CollectConfig(fault_fraction=0.3)]
    assert len({paths[-1], *(dependability_frames(tmp_path, c, str(w)) for c in other)}) == 3
    monkeypatch.setattr("experiments.dependability.COLLECT_FAULTS", ("blackout",))
    assert dependability_frames(tmp_path, CollectConfig(), str(w)) != paths[-1]
    monkeypatch.undo()
    from companion.dependability import monitors
    monkeypatch.setattr(monitors, "FEATURES", monitors.FEATURES + ("a_new_feature",))    # frames stored by column
    assert dependability_frames(tmp_path, CollectConfig(), str(w)) != paths[-1]


def test_training_refuses_bad_data(tmp_path):
    with pytest.raises(ValueError, match="matching images"):
        train.train_perception(np.zeros((4, 64, 64, 3), np.uint8), np.zeros((3, 4), np.float32), tmp_path,
                               tmp_path, progress=False)


def test_cli_trains_perception_on_dp_and_its_flight_part(tmp_path, capsys):
    """--flight-count: D_p's single-gate images and then the expert's flight frames, both recorded on the card;
    the old weights' calibration is removed with them."""
    data, out = tmp_path / "data", tmp_path / "w"
    out.mkdir()
    (out / "calibration.json").write_text("{}")
    rc = main(["train", "perception", "--data-dir", str(data), "--out", str(out), "--count", "24",
               "--flight-count", "16", "--epochs", "1", "--workers", "1", "--threads", "1"])
    assert rc == 0
    assert not (out / "calibration.json").exists() and "python -m models calibrate" in capsys.readouterr().out
    card = json.loads((out / "cmvae.json").read_text())
    assert card["data"]["count"] == 24 and card["data"]["flight"]["count"] == 16
    assert card["split"]["train"] + card["split"]["val"] == 40
    assert len(list((data / "perception_flight").glob("chunk_*.npz"))) == 1


def _with_and_without_gate(n, seed):
    """Half synthetic gate images, half the bare background (noisy): visible counts 1 and 0."""
    images, _, _ = synthetic(n, seed)
    rng = np.random.default_rng(seed + 100)
    bare = np.clip(90 + rng.normal(0, 8, images.shape), 0, 255).astype(np.uint8)
    return np.concatenate([images, bare]), np.r_[np.ones(n, int), np.zeros(n, int)]


def test_the_no_gate_dim_tells_frames_without_a_gate_and_changes_nothing_else(trained):
    """After the fit, latent dim NO_GATE_DIM is positive on frames without a gate and negative on frames with one
    (frames the fit never saw, balanced accuracy), with sigma 0.05; every other latent dim, and so the gate pose,
    is untouched."""
    root, _, _, _ = trained
    import torch
    cmvae, _ = load_network(root / "w" / "cmvae.pt")
    images, visible = _with_and_without_gate(160, 3)
    test_images, test_visible = _with_and_without_gate(60, 4)
    x = images_to_tensor(test_images)
    with torch.no_grad():
        mean0, logvar0 = cmvae.encoder.encode(x, 1, mc_dropout=False)
    fit = train.fit_no_gate_dim(cmvae, images, visible, seed=2)
    with torch.no_grad():
        mean1, logvar1 = cmvae.encoder.encode(x, 1, mc_dropout=False)
    d = nw.NO_GATE_DIM
    others = [i for i in range(nw.LATENT_DIM) if i != d]
    assert torch.equal(mean1[..., others], mean0[..., others])
    assert torch.equal(logvar1[..., others], logvar0[..., others])
    assert torch.all(logvar1[..., d] == nw.LOGVAR_INIT)
    z = mean1[:, 0, d].numpy()
    assert z[test_visible == 0].mean() > 0 > z[test_visible == 1].mean()
    assert ((z[test_visible == 0] > 0).mean() + (z[test_visible == 1] < 0).mean()) / 2 > 0.9   # a 1-epoch CMVAE
    assert fit["no_gate_frames"] == 160 and fit["recall"] > 0.9 and fit["false_alarms"] < 0.1
    rows = cmvae.encoder.fc3.weight.detach().clone()
    assert train.fit_no_gate_dim(cmvae, images, visible, seed=2) == fit               # a refit is the same fit
    assert torch.equal(cmvae.encoder.fc3.weight, rows)
    with pytest.raises(ValueError, match="frames with and without a gate"):
        train.fit_no_gate_dim(cmvae, images[:160], visible[:160])


def test_train_control_refits_the_cmvae_and_leaves_out_as_it_was_until_the_policies_are_done(trained, tmp_path):
    """The CLI's first step of `train control`: the CMVAE from --weights-dir, its no-gate dim fitted on every
    control frame (a DAgger round's frames without a gate included), the fit on its card; it goes to --out only
    beside the policies (written there first, a run cut off left a new cmvae.pt beside the old policies)."""
    import argparse
    from experiments.models_cli import _fit_no_gate_dim
    root, _, _, _ = trained
    images, visible = _with_and_without_gate(40, 5)
    data = tmp_path / "data"
    for folder, part in (("control", slice(0, 60)), ("control_dagger1", slice(60, 80))):
        (data / folder).mkdir(parents=True)
        n = part.stop - part.start
        np.savez(data / folder / "chunk_00000.npz", images=images[part], commands=np.zeros((n, 4), np.float32),
                 lap=np.arange(n) // 10, recovery=np.zeros(n, bool), visible=visible[part],
                 pose=np.zeros((n, 7), np.float32))
    args = argparse.Namespace(weights_dir=str(root / "w"), out=str(tmp_path / "w"), data_dir=str(data), seed=0)
    cmvae, card = _fit_no_gate_dim(args)
    assert card["no_gate_dim"]["frames"] == 80 and card["no_gate_dim"]["no_gate_frames"] == 40
    assert card["kind"] == "cmvae" and "history" in card
    assert not (tmp_path / "w").exists(), "nothing written before the policies"
    original, _ = load_network(root / "w" / "cmvae.pt")
    import torch
    assert not torch.equal(original.encoder.fc3.weight, cmvae.encoder.fc3.weight), "the no-gate dim refitted"


@pytest.mark.parametrize("argv, message", [
    (["train", "perception", "--epochs", "0"], "--epochs: must be an integer >= 1, got '0'"),
    (["train", "control", "--threads", "0"], "--threads: must be an integer >= 1, got '0'"),
    (["generate", "dagger", "--driver-p", "nan"], "--driver-p: must be a number in [0, 1], got 'nan'"),
    (["generate", "dagger", "--driver-p", "1.5"], "--driver-p: must be a number in [0, 1], got '1.5'"),
    (["generate", "perception", "--seed", "-1"], "--seed: must be an integer >= 0, got '-1'"),
    (["dependability", "fit", "--levels", "5"], "--levels: invalid choice: 5"),
    (["dependability", "evaluate", "--threshold", "nan"], "--threshold: must be a number in [0, 1]"),
])
def test_bad_options_are_refused_by_name_before_any_work(tmp_path, capsys, argv, message):
    """Before, --epochs 0 wrote an untrained network over the weights and --seed -1 left a data folder that
    then refused the corrected command."""
    with pytest.raises(SystemExit) as e:
        main([*argv, "--data-dir", str(tmp_path / "data")])
    assert e.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "data").exists()


def test_train_checks_out_before_training_and_an_interrupt_or_sigterm_says_how_to_resume(tmp_path, capsys, monkeypatch):
    from experiments import models_cli
    (tmp_path / "afile").write_text("")
    assert main(["train", "perception", "--out", str(tmp_path / "afile"), "--data-dir", str(tmp_path / "data")]) == 2
    assert f"--out {tmp_path / 'afile'}: " in capsys.readouterr().err, "named, before any work"
    assert not (tmp_path / "data").exists()

    def cut_off(args):
        raise KeyboardInterrupt
    monkeypatch.setattr(models_cli, "cmd_generate", cut_off)
    assert main(["generate", "control", "--data-dir", str(tmp_path / "data")]) == 130
    assert "interrupted; run the same command again to resume" in capsys.readouterr().err

    def terminated(args):                       # `kill`, systemd, a job scheduler: stopped as by Ctrl-C
        import os
        import signal
        os.kill(os.getpid(), signal.SIGTERM)
    monkeypatch.setattr(models_cli, "cmd_generate", terminated)
    assert main(["generate", "control", "--data-dir", str(tmp_path / "data")]) == 130
    assert "interrupted; run the same command again to resume" in capsys.readouterr().err


def test_an_unknown_dagger_driver_leaves_nothing_that_refuses_the_corrected_command(tmp_path, capsys):
    """The folder's meta.json (driver M9) was written before the driver was looked up: the corrected command
    was then refused as 'data made with another config'."""
    data = tmp_path / "data"
    assert main(["generate", "dagger", "--driver", "M9", "--data-dir", str(data)]) == 2
    assert "M9" in capsys.readouterr().err
    assert not (data / "control_dagger1" / "meta.json").exists()


def test_evaluate_refuses_an_out_folder_it_could_not_write_before_evaluating(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    assert main(["evaluate", "--out", str(tmp_path / "file" / "eval"), "--data-dir", str(tmp_path / "data")]) == 2
    assert "is not a writable folder" in capsys.readouterr().err and not (tmp_path / "data").exists()


def test_a_data_folder_that_is_a_file_is_a_clear_error(tmp_path, capsys):
    (tmp_path / "data").write_text("")
    assert main(["generate", "perception", "--count", "4", "--data-dir", str(tmp_path / "data")]) == 2
    assert "Not a directory" in capsys.readouterr().err


def test_generate_and_train_help_name_the_defaults_they_use(capsys):
    """Without options, `generate dagger` renders 15000 frames and `train` runs its recipe's epochs: the help
    says so (it named none of them)."""
    from experiments import datagen
    from models import train as recipe

    help_of = {}
    for cmd in ("generate", "train"):
        with pytest.raises(SystemExit):
            main([cmd, "--help"])
        help_of[cmd] = " ".join(capsys.readouterr().out.split())
    for text in help_of.values():
        assert (f"default: perception {datagen.PerceptionData().count}, control and dagger "
                f"{datagen.ControlData().count}") in text
        assert "(default data)" in text and "(default 0)" in text
    assert (f"default: perception {recipe.PerceptionConfig().epochs}, control "
            f"{recipe.ControlConfig().epochs}") in help_of["train"]


def test_a_damaged_checkpoint_or_data_chunk_is_named_with_what_to_do(tmp_path):
    """Cut short (a full disk, a copy stopped): the file and the remedy, not torch's or zipfile's traceback."""
    import torch

    from models.datasets import load_chunks

    ck = train._Checkpoint(tmp_path / "ck.pt", {"run": 1})
    ck.save(weights=torch.zeros(1000))
    np.savez(tmp_path / "chunk_00000.npz", images=np.zeros((100, 8), np.uint8))
    for f in (ck.path, tmp_path / "chunk_00000.npz"):
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    with pytest.raises(ValueError, match=r"ck.pt: unreadable checkpoint .*delete it to train from the start"):
        ck.load()
    with pytest.raises(ValueError, match=r"chunk_00000.npz: unreadable data chunk .*delete it and generate again"):
        load_chunks(tmp_path)
