"""The dependability framework's parts on cases whose answer is known: the risk network's posterior against
enumeration of its joint distribution, the tables it learns from data, the tree's choice in each situation, the
[dependability] table, and the mission pilot's safe stop."""
from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from companion.config import load_config
from companion.dependability import DependabilityConfig, DependabilityError, load_framework
from companion.dependability.behaviours import Arbiter, FrameInputs
from companion.dependability.framework import Dependability
from companion.dependability.monitors import (CALIBRATED, FEATURES, MONITORS, CameraCheck, MonitorParams, Monitors,
                                              Readout, SystemState, fit_monitors, frame_features,
                                              multimodality)
from companion.dependability.risk import CRITICAL, HAZARD_NODE, HAZARDS, LEARNED, RiskModel, learn_network, structure
from companion.gating import Decision, Limits
from companion.missionfile import MissionError
from companion.pilot import Command, MissionPilot, Phase, PilotRules

pytest.importorskip("pyagrum")
pytest.importorskip("py_trees")


def random_tables(seed: int):
    """The network's structure with random tables (a case nothing was fitted to)."""
    import pyagrum as gum
    bn = structure()
    rng = np.random.default_rng(seed)
    for n in bn.names():
        if n == CRITICAL:
            continue
        cpt = bn.cpt(n)
        vals = rng.uniform(0.05, 1.0, cpt.domainSize()).reshape(-1, bn.variable(n).domainSize())
        cpt.fillWith((vals / vals.sum(axis=1, keepdims=True)).reshape(-1).tolist())
    for c, m in itertools.product(("no", "yes"), repeat=2):
        bn.cpt(CRITICAL)[{"collision": c, "miss": m}] = [0.0, 1.0] if "yes" in (c, m) else [1.0, 0.0]
    assert isinstance(bn, gum.BayesNet)
    return bn


def enumerate_posterior(bn, likelihood: dict[str, list[float]], target: str) -> float:
    """P(target = yes | likelihood evidence) by summing the product of every table over every assignment (the
    hand computation, with numpy: a table's array axes are its variables in reverse order)."""
    names = sorted(bn.names())
    letter = {n: chr(ord("a") + i) for i, n in enumerate(names)}
    operands = []
    for n in names:
        cpt = bn.cpt(n)
        operands += [cpt.toarray(), [letter[v] for v in reversed(cpt.names)]]
    for n, lik in likelihood.items():
        operands += [np.asarray(lik, dtype=float), [letter[n]]]
    spec = ",".join("".join(sub) for sub in operands[1::2]) + "->" + letter[target]
    joint = np.einsum(spec, *operands[0::2])
    return float(joint[1] / joint.sum())


def readout(**p) -> Readout:
    return Readout({m: p.get(m, 0.5) for m in MONITORS}, {})


def test_posterior_with_soft_evidence_matches_enumeration_and_pyagrum():
    import pyagrum as gum
    bn = random_tables(3)
    model = RiskModel(bn)
    r = readout(epistemic=0.9, ood=0.2, no_gate=0.7, system=0.1)
    got = model.assess(r)
    lik = {f"m_{m}": [1 - v, v] for m, v in r.p.items()}
    ie = gum.ShaferShenoyInference(bn)
    ie.setEvidence(lik)                   # a list of likelihoods per node: pyAgrum's soft evidence
    ie.makeInference()
    for h, node in (*HAZARD_NODE.items(), (CRITICAL, CRITICAL)):
        assert got.p[h] == pytest.approx(enumerate_posterior(bn, lik, node), abs=1e-12)
        assert got.p[h] == pytest.approx(ie.posterior(node)[1], abs=1e-12)
    assert got.risk == {h: pytest.approx(got.p[h] * HAZARDS[h][0]) for h in HAZARDS}
    assert got.total == max(got.risk.values())


def test_a_monitor_left_out_of_the_arcs_is_refused_not_silently_ignored(monkeypatch):
    from companion.dependability import risk

    assert all(structure().parents(f"m_{m}") for m in MONITORS)
    monkeypatch.setattr(risk, "_ARCS", [a for a in risk._ARCS if a[1] != "m_ood"])
    with pytest.raises(risk.RiskError, match=r"\['m_ood'\] have no parent"):
        structure()


def test_unresponsive_posterior_by_hand():
    """Only the system monitor speaks (every other likelihood is [0.5, 0.5], which is no evidence):
    P(U | e) = 0.01 L1 / (0.01 L1 + 0.99 L0), L = P(e | U) with the analysis's 0.95 / 0.002."""
    model = RiskModel(learn_network({k: np.zeros(10, int) for k in LEARNED}))
    p = 0.8
    l1, l0 = 0.05 * (1 - p) + 0.95 * p, 0.998 * (1 - p) + 0.002 * p
    expected = 0.01 * l1 / (0.01 * l1 + 0.99 * l0)
    assert model.assess(readout(system=p)).p["unresponsive"] == pytest.approx(expected, rel=1e-9)
    sure = model.assess(readout(system=1.0))          # the link is down: the failsafe's default 0.5 is passed
    assert sure.p["unresponsive"] > DependabilityConfig().unresponsive_p
    # an altitude out of its band alone (p 0.9) is weak evidence: below every intervention, as the analysis says
    band = model.assess(readout(system=0.9))
    assert band.p["unresponsive"] == pytest.approx(0.079, abs=0.001)
    assert band.risk["unresponsive"] < DependabilityConfig().hover_risk


def test_learned_tables_are_the_smoothed_frequencies():
    rng = np.random.default_rng(0)
    n = 4000
    rows = {k: np.zeros(n, int) for k in LEARNED}
    rows["collision"] = (rng.uniform(size=n) < 0.2).astype(int)
    rows["m_epistemic"] = np.where(rows["collision"] == 1, rng.uniform(size=n) < 0.9,
                                   rng.uniform(size=n) < 0.1).astype(int)
    bn = learn_network(rows)
    c = rows["collision"] == 1
    for col, mask in (("yes", c), ("no", ~c)):
        # parents: collision and miss (miss always "no" here); Laplace smoothing adds 1 to each of 2 states
        want = (rows["m_epistemic"][mask].sum() + 1) / (mask.sum() + 2)
        assert bn.cpt("m_epistemic")[{"collision": col, "miss": "no"}][1] == pytest.approx(want, rel=1e-9)
    model = RiskModel(bn)
    assert model.assess(readout(epistemic=0.95)).p["collision"] > model.assess(readout(epistemic=0.05)).p["collision"]


def test_saved_network_round_trip_and_tampering(tmp_path):
    model = RiskModel(random_tables(1), {"data": "test"})
    path = tmp_path / "risk_M0.bifxml"
    model.save(path)
    again = RiskModel.load(path)
    r = readout(aleatoric=0.7)
    assert again.assess(r).p == pytest.approx(model.assess(r).p, abs=1e-5)   # BIFXML keeps 6 digits
    path.write_text(path.read_text().replace("0.", "0.0", 1))
    with pytest.raises(ValueError, match="sha256"):
        RiskModel.load(path)


# -- monitors ---------------------------------------------------------------------------------------

def test_bimodality_coefficient_of_one_gaussian_a_uniform_and_two_modes():
    one = multimodality(np.zeros((4, 4)), np.ones((4, 4)))
    assert np.allclose(one, 1.0 / 3.0)
    grid = np.linspace(-1.0, 1.0, 2001)[:, None].repeat(4, axis=1)      # a uniform, as many narrow components
    assert np.allclose(multimodality(grid, np.full_like(grid, 1e-12)), 5.0 / 9.0, atol=1e-3)
    two = np.array([[-1.0] * 4, [1.0] * 4] * 8)
    assert np.all(multimodality(two, np.full_like(two, 0.01)) > 0.95)


def columns(*prefixes: str) -> list[int]:
    """The FEATURES columns whose names start with any of ``prefixes``."""
    return [i for i, name in enumerate(FEATURES) if name.startswith(prefixes)]


def test_every_feature_lands_in_its_named_column():
    from models.navigation import Prediction

    rng = np.random.default_rng(3)
    z, means, variances = rng.normal(size=(32, 10)), rng.normal(size=(160, 4)), rng.uniform(0.1, 1.0, (160, 4))
    ale, epi = variances.mean(axis=0), means.var(axis=0)
    pred = Prediction(latent=z, means=means, variances=variances, mean=means.mean(axis=0), variance=ale + epi,
                      aleatoric=ale, epistemic=epi, gate_pose=None)
    got = dict(zip(FEATURES, frame_features(pred)))
    want = {"latent_entropy": 0.5 * np.log(z.var(axis=0) + 1e-6).sum(),
            "mutual_info": 0.5 * np.log((ale + epi) / ale).sum(),
            **{f"latent_mean_{i}": v for i, v in enumerate(z.mean(axis=0))},
            **{f"aleatoric_std_{i}": v for i, v in enumerate(np.sqrt(ale))},
            **{f"epistemic_std_{i}": v for i, v in enumerate(np.sqrt(epi))},
            **{f"multimodal_{i}": v for i, v in enumerate(multimodality(means, variances))}}
    assert set(got) == set(want), "a feature without its check here"
    for name, value in want.items():
        assert got[name] == pytest.approx(value, rel=1e-9, abs=1e-12), name


def synthetic_params() -> MonitorParams:
    rng = np.random.default_rng(1)
    n = 600
    f = rng.normal(0.0, 1.0, (n, len(FEATURES)))
    stds = columns("aleatoric_std", "epistemic_std")
    f[:, stds] = np.abs(f[:, stds]) * 0.1
    f[:, columns("multimodal")] = rng.uniform(0, 0.2, (n, 4))
    f[:, columns("mutual_info")] = np.abs(f[:, columns("mutual_info")])
    views = np.where(f[:, 0] > 1.0, 0, np.where(f[:, 0] < -1.0, 2, 1))
    return fit_monitors(f, np.ones(n, bool), views, "M0", {"data": "synthetic"}), f


def test_fitted_monitors_flag_what_they_were_fitted_against(tmp_path):
    params, f = synthetic_params()
    mon = Monitors(params)
    p = mon.probabilities(f)
    for k in CALIBRATED:                               # centred at the 95th percentile of nominal frames
        assert 0.03 < np.mean(p[k] >= 0.5) < 0.07, k
    far = f[:1].copy()
    far[0, :10] = 8.0                                  # a latent far from every fitted one
    assert mon.probabilities(far)["ood"][0] > 0.99
    assert np.mean(p["no_gate"][f[:, 0] > 1.5] > 0.5) > 0.9
    assert np.mean(p["several_gates"][f[:, 0] < -1.5] > 0.5) > 0.9
    path = tmp_path / "monitors_M0.json"
    params.save(path)
    assert MonitorParams.load(path) == params
    path.write_text(path.read_text().replace('"latent_mean"', '"latent_meen"'))
    with pytest.raises(ValueError, match="monitors_M0.json.*latent_mean"):
        MonitorParams.load(path)


def test_system_monitor_rules():
    mon = Monitors(synthetic_params()[0], camera_period_s=0.1, altitude_band=(0.5, 10.0))
    assert mon.system_p(SystemState(0.1))[0] < 0.01
    assert mon.system_p(SystemState(0.5))[0] > 0.99
    assert mon.system_p(SystemState(0.1, connected=False))[0] == 1.0
    assert mon.system_p(SystemState(0.1, altitude_m=12.0))[0] >= 0.9


def test_an_unreadable_prediction_hovers_rather_than_searching():
    """A dead pipeline (predict failed: no prediction) violates every calibrated monitor; the gate context is
    unknown, so the tree hovers on the perception hazard instead of yawing in a search."""
    params, f = synthetic_params()
    mon = Monitors(params)
    r = mon.read(None, SystemState(None))
    assert all(r.p[k] == 1.0 for k in CALIBRATED) and r.p["no_gate"] == 0.5
    bn = learn_network({**{k: np.zeros(40, int) for k in LEARNED},
                        "image_shift": np.r_[np.zeros(20, int), np.ones(20, int)],
                        "m_ood": np.r_[np.zeros(20, int), np.ones(20, int)],
                        "m_latent": np.r_[np.zeros(20, int), np.ones(20, int)]})
    fw = Dependability(DependabilityConfig(enabled=True), mon, RiskModel(bn))
    tick = fw.tick(1.0, Decision(np.zeros(4), "hold", ("model failed",)), None)
    assert tick.behaviour == "hover", (tick.behaviour, tick.risk)


# -- behaviour tree ------------------------------------------------------------------------------------

CFG = DependabilityConfig(enabled=True, cautious_risk=0.3, cautious_factor=0.5, hover_risk=0.6, search_p=0.8,
                          search_after_s=0.0,
                          search_yaw_rate=0.4, failsafe_after_s=2.0, unresponsive_p=0.5)
SP = np.array([2.0, 0.2, -0.1, 0.3])


def inputs(t=10.0, risk=0.0, unresp=0.0, no_gate=0.0, side=1.0, since=None, camera=None) -> FrameInputs:
    return FrameInputs(t, SP, risk, unresp, no_gate, side, since, camera, None if camera is None else t - 0.2)


@pytest.mark.parametrize("case, behaviour, setpoint, end", [
    (dict(), "fly", SP, False),
    (dict(risk=0.35), "cautious", SP * 0.5, False),
    (dict(risk=0.7), "hover", np.zeros(4), False),
    (dict(no_gate=0.9, side=-1.0), "search", [0, 0, 0, -0.4], False),
    (dict(no_gate=0.9, risk=0.9), "search", [0, 0, 0, 0.4], False),          # search comes before hover
    (dict(risk=0.7, since=7.9), "failsafe", np.zeros(4), True),               # stopped for 2.1 s
    (dict(unresp=0.6), "failsafe", np.zeros(4), True),
    (dict(camera="black", no_gate=0.9, risk=0.9), "blind", np.zeros(4), False),     # before search and hover
    (dict(camera="frozen"), "blind", np.zeros(4), False),
    (dict(camera="black", since=7.9), "failsafe", np.zeros(4), True),
])
def test_tree_chooses_per_situation(case, behaviour, setpoint, end):
    name, out = Arbiter(CFG.tree_params()).tick(inputs(**case))
    assert name == behaviour
    assert np.allclose(out.setpoint, setpoint)
    assert out.end is end


def camera_verdict(image: np.ndarray, previous: np.ndarray | None, moving: bool) -> str | None:
    check = CameraCheck()
    if previous is not None:
        check(previous, moving)
    return check(image, moving)


def test_the_camera_check_tells_black_and_frozen_frames_from_sound_ones():
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    dark = rng.integers(0, 12, (64, 64, 3), dtype=np.uint8)                  # mean 5.5: no light, sensor noise
    assert camera_verdict(frame, None, moving=True) is None
    assert camera_verdict(np.zeros_like(frame), frame, moving=True) == "black"
    assert camera_verdict(dark, None, moving=False) == "black"
    assert camera_verdict(frame, frame.copy(), moving=True) == "frozen"
    assert camera_verdict(frame, frame.copy(), moving=False) is None           # hovering: the view may stand still
    nudged = frame.copy()
    nudged[0, 0, 0] ^= 1
    assert camera_verdict(frame, nudged, moving=True) is None


def test_a_part_of_the_frame_that_stops_changing_while_moving_is_stuck_until_it_changes_again():
    """An occluder on the lens (a block the same on every frame) while the view moves: stuck from its second
    frame for as long as it stays; a part that never changed (a flat sky on a noise-free render) and a view that
    stops while hovering are not."""
    rng = np.random.default_rng(2)
    views = rng.integers(0, 256, (12, 64, 64, 3), dtype=np.uint8)        # a moving, noisy view
    occluded = views.copy()
    occluded[4:9, 10:50, 12:52] = 110                                    # 39 % of the frame, frames 4-8
    check = CameraCheck()
    got = [check(f, moving=True) for f in occluded]
    assert got == [None] * 5 + ["stuck"] * 4 + [None] * 3, got          # frame 4 differs from frame 3 still
    small = views.copy()
    small[4:9, 10:30, 12:52] = 110                                       # 20 % of the frame: not enough
    check = CameraCheck()
    assert [check(f, moving=True) for f in small] == [None] * 12
    sky = views.copy()
    sky[:, :32] = (90, 140, 220)                                         # half the frame never changes
    check = CameraCheck()
    assert [check(f, moving=True) for f in sky] == [None] * 12
    check = CameraCheck()
    assert [check(f, moving=False) for f in occluded] == [None] * 12    # hovering: the view may stand still
    check = CameraCheck()
    assert [check(f, moving=True) for f in views[:3]] + [check(views[2], moving=True)] == [None] * 3 + ["frozen"]


def test_a_failed_camera_hovers_until_it_is_back_or_the_stop_fails_safe():
    """Frames 0-4 sound, then black: hover at once (not what the pipeline makes of a black frame), and the
    failsafe once the stop has lasted failsafe_after_s (2 s here); a frozen frame while moving is blind too, and so
    is a stuck part (an occluder), a sound frame flies on."""
    fw = Dependability(CFG, FixedMonitors(), RiskModel(learn_network({k: np.zeros(10, int) for k in LEARNED})))
    sound = np.random.default_rng(1).integers(0, 256, (6, 64, 64, 3), dtype=np.uint8)   # a moving view
    black = np.zeros_like(sound[0])
    ticks = [fw.tick(i / 10, Decision(SP.copy(), "pass"), None, image=sound[i] if i < 5 else black)
             for i in range(40)]
    names = [t.behaviour for t in ticks]
    stop = names.index("failsafe")
    assert names[:5] == ["fly"] * 5 and set(names[5:stop]) == {"blind"}, names
    assert all(np.allclose(t.decision.setpoint, 0.0) for t in ticks[5:stop]) and ticks[stop].end == "land"
    assert abs((stop - 5) / 10 - CFG.failsafe_after_s) < 0.11
    fw = Dependability(CFG, FixedMonitors(), RiskModel(learn_network({k: np.zeros(10, int) for k in LEARNED})))
    frames = [sound[0], black, black, sound[1], sound[1], sound[1], sound[2]]
    names = [fw.tick(i / 10, Decision(SP.copy(), "pass"), None, image=f).behaviour for i, f in enumerate(frames)]
    assert names == ["fly", "blind", "blind", "fly", "blind", "blind", "fly"]        # frames 4, 5: frozen
    fw = Dependability(CFG, FixedMonitors(), RiskModel(learn_network({k: np.zeros(10, int) for k in LEARNED})))
    frames = np.random.default_rng(3).integers(0, 256, (9, 64, 64, 3), dtype=np.uint8)
    frames[3:7, 8:48, 8:48] = 110                                    # an occluder, frames 3-6
    names = [fw.tick(i / 10, Decision(SP.copy(), "pass"), None, image=f).behaviour for i, f in enumerate(frames)]
    assert names == ["fly"] * 4 + ["blind"] * 3 + ["fly"] * 2, names              # frames 4-6: stuck


class FixedRisk:
    """A risk model giving a scripted total risk per call (the tree's timing is under test, not the network)."""

    def __init__(self, totals):
        self.totals = list(totals)

    def assess(self, r):
        from companion.dependability.risk import Risk
        t = self.totals.pop(0)
        return Risk({"collision": t, "miss": 0.0, "unresponsive": 0.0, "perception": 0.0, CRITICAL: t},
                    {"collision": t, "miss": 0.0, "unresponsive": 0.0, "perception": 0.0})


class FixedMonitors:
    def read(self, prediction, system):
        return readout(no_gate=0.0)


class SystemOnly:
    """The real system monitor (frame lateness, link, altitude band); every other monitor silent."""
    camera_period_s, altitude_band = 1.0 / 15.0, (0.5, 10.0)

    def read(self, prediction, system):
        return readout(no_gate=0.0, system=Monitors.system_p(self, system)[0])


def test_a_frame_after_a_gap_resumes_the_flight_and_frames_late_twice_running_fail_safe():
    """A camera gap is the pilot's no-frame rules' to hold through; the first frame after it shows the stream is
    back, so it must not end the mission as an unresponsive vehicle (it did: a 1 s drop-out ended every flight
    with a safe stop). Frames that keep arriving late are a stream that stays slow: that fails safe."""
    fw = Dependability(CFG, SystemOnly(), RiskModel(learn_network({k: np.zeros(10, int) for k in LEARNED})))
    dec = Decision(SP.copy(), "pass")
    times = [i / 15 for i in range(15)] + [2.0 + i / 15 for i in range(15)]          # 1 s without a frame
    ticks = [fw.tick(t, dec, None) for t in times]
    assert [t.behaviour for t in ticks] == ["fly"] * len(times)
    ends = [fw.tick(3.5 + 0.5 * i, dec, None).end for i in range(2)]                # 0.5 s apart, twice
    assert ends == [None, "land"]


def test_framework_counts_interventions_and_fails_safe_after_failsafe_after_s():
    risks = [0.0, 0.7, 0.7, 0.0] + [0.35] * 30 + [0.7] * 40
    fw = Dependability(CFG, FixedMonitors(), FixedRisk(risks))
    dec = Decision(SP.copy(), "pass")
    ticks = [fw.tick(i / 10.0, dec, None) for i in range(len(risks))]
    names = [t.behaviour for t in ticks]
    assert names[:6] == ["fly", "hover", "hover", "fly", "cautious", "cautious"]
    assert fw.interventions == 2                     # fly -> hover, fly -> cautious (-> hover is the same one)
    ends = [i for i, t in enumerate(ticks) if t.end]
    assert ends and ends[0] == 34 + 20               # cautious never fails safe; hovering from 3.4 s: at 5.4 s
    assert ticks[ends[0]].end == "land"
    assert fw.peak_risk == 0.7


def test_mission_pilot_ends_in_a_safe_stop_when_the_framework_says_so():
    risks = [0.9] * 100
    fw = Dependability(CFG, FixedMonitors(), FixedRisk(risks))
    rules = PilotRules(offboard_after_s=0.1, takeoff_altitude_m=1.0)
    pilot = MissionPilot(rules, lambda img, alt: (Decision(SP.copy(), "pass"), None), dependability=fw)
    steps = [pilot.frame(np.zeros((64, 64, 3), np.uint8), i / 10.0, 1.0) for i in range(40)]
    flown = [s for s in steps if s.command is not Command.NONE]
    assert flown[0].command is Command.START_OFFBOARD and flown[0].setpoint == [0.0, 0.0, 0.0, 0.0]
    assert flown[0].phase is Phase.UNCERTAIN
    end = next(s.end for s in steps if s.end is not None)
    assert end.reason == "safe_stop" and end.action == "land"
    assert pilot.phase is Phase.ENDED


class GateLost(FixedMonitors):
    def read(self, prediction, system):
        return readout(no_gate=0.99)


def test_the_frameworks_own_setpoints_keep_the_missions_limits():
    """A search turns at search_yaw_rate (0.4 rad/s here); a mission that allows 0.2 rad/s gets 0.2."""
    fw = Dependability(CFG, GateLost(), FixedRisk([0.0] * 40))
    rules = PilotRules(offboard_after_s=0.1, takeoff_altitude_m=1.0,
                       limits=Limits((-1.0, -3.0, -3.0, -0.2), (7.0, 3.0, 3.0, 0.2)))
    pilot = MissionPilot(rules, lambda img, alt: (Decision(SP.copy(), "pass"), None), dependability=fw)
    rng = np.random.default_rng(0)                  # a sound camera: frames that are neither black nor frozen
    steps = [pilot.frame(rng.integers(0, 256, (64, 64, 3), np.uint8), i / 10.0, 1.0) for i in range(20)]
    searching = [s for s in steps if s.dependability is not None and s.dependability.behaviour == "search"]
    assert searching and all(s.setpoint == [0.0, 0.0, 0.0, pytest.approx(0.2)] for s in searching)


# -- the [dependability] table --------------------------------------------------------------------------

def write_mission(tmp_path: Path, table: str) -> Path:
    p = tmp_path / "m.toml"
    p.write_text(f"name = 'm'\n[dependability]\n{table}\n")
    return p


def test_dependability_table_is_read_and_shown(tmp_path):
    cfg = load_config(write_mission(tmp_path, "cautious_risk = 0.05\nfailsafe_action = 'hold'"))
    assert cfg.dependability.cautious_risk == 0.05 and cfg.dependability.failsafe_action == "hold"
    assert cfg.dependability.enabled is False and cfg.framework() is None
    assert "dependability.cautious_risk = 0.05" in cfg.describe()


@pytest.mark.parametrize("table, field", [
    ("enabled = 1", "dependability.enabled"),
    ("cautious_risk = 1.5", "dependability.cautious_risk"),
    ("hover_risk = 0.05", "dependability.hover_risk"),              # below cautious_risk (0.07)
    ("failsafe_action = 'crash'", "dependability.failsafe_action"),
    ("threshold = 0.2", "dependability.threshold"),
])
def test_bad_dependability_fields_are_named(tmp_path, table, field):
    with pytest.raises(MissionError, match=field.replace(".", r"\.")):
        load_config(write_mission(tmp_path, table))


def test_enabled_without_fitted_files_is_refused_before_flight(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(MissionError, match="no fitted monitors_M0.json"):
        load_config(write_mission(tmp_path, "enabled = true\nparams_dir = 'empty'"))
    with pytest.raises(DependabilityError, match="no fitted"):
        load_framework(DependabilityConfig(enabled=True, params_dir=str(tmp_path / "empty")), "M0", 0.1, (0.5, 10))


def test_framework_refuses_parameters_fitted_for_another_model(tmp_path):
    params, _ = synthetic_params()
    params.save(tmp_path / "monitors_M4.json")
    RiskModel(random_tables(0)).save(tmp_path / "risk_M4.bifxml")
    with pytest.raises(DependabilityError, match="fitted for M0, not M4"):
        load_framework(DependabilityConfig(enabled=True, params_dir=str(tmp_path)), "M4", 0.1, (0.5, 10))


def test_files_fitted_for_other_monitors_say_how_to_fit_them_again(tmp_path):
    import json

    params, _ = synthetic_params()
    d = params.to_json()
    del d["calibration"]["multimodal"]                 # fitted before that monitor existed
    (tmp_path / "monitors_M0.json").write_text(json.dumps(d))
    RiskModel(random_tables(0)).save(tmp_path / "risk_M0.bifxml")
    with pytest.raises(DependabilityError, match=r"calibration lacks \['multimodal'\].*fit them again with "
                                                 r"`python -m models dependability fit --model M0`"):
        load_framework(DependabilityConfig(enabled=True, params_dir=str(tmp_path)), "M0", 0.1, (0.5, 10))


def test_the_tree_tries_the_behaviours_in_their_named_order():
    from companion.dependability.behaviours import BEHAVIOURS
    from companion.dependability.framework import STOPPED

    root = Arbiter(CFG.tree_params()).root
    assert tuple(c.name for c in root.children) == BEHAVIOURS, "the log's lanes and colours are named by BEHAVIOURS"
    assert set(STOPPED) < set(BEHAVIOURS)


def test_search_waits_for_the_gate_to_stay_out_of_view_for_search_after_s():
    from dataclasses import replace as dc_replace
    arbiter = Arbiter(dc_replace(CFG, search_after_s=0.3).tree_params())
    seen = [(t, ng, arbiter.tick(inputs(t=t, no_gate=ng))[0]) for t, ng in
            [(0.0, 0.9), (0.2, 0.9), (0.33, 0.9), (0.4, 0.1), (0.47, 0.9), (0.6, 0.9), (0.8, 0.9)]]
    assert [b for _, _, b in seen] == ["fly", "fly", "search", "fly", "fly", "fly", "search"], seen
