"""`companion run` / `check` as real processes against the real bridge process, Zenoh and MAVSDK.

The model is M4 with random weights written into tmp_path (the shipped weights may not exist yet): what is
tested here is the daemon, not the pilot. Gating limits are wide and the command limits small, so the
random pilot drifts slowly and the flight stays predictable.
"""
from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import ROOT, LoggedProcess, free_port, lockstep_timed_out, stayed_in_lockstep, write_mission

from rrd_read import blueprint_views, frames_by_entity, read_rrd

from companion import wire
from companion.config import DEFAULT_WEIGHTS
from companion.flight_log import COMMANDS, ENTITIES

PER_FRAME = ["image", "latent", "std", "gate", *(f"cmd_{c}" for c in COMMANDS), "position", "attitude", "battery_v",
             "battery_pct", "vehicle", "trajectory_tail"]


def save_random_weights(d: Path, seed: int = 0) -> Path:
    """All four networks with random weights and cards, as models.weights writes them."""
    from models import networks as nw
    from models import weights as wt

    torch.manual_seed(seed)
    nets = {"cmvae": nw.CMVAE(decoder=None), "ensemble": nw.EnsemblePolicy(5),
            "probabilistic": nw.ProbabilisticPolicy(), "deterministic": nw.DeterministicPolicy()}
    configs = {"cmvae": {"dropout_rate": 0.2, "dropout_at": ["trunk"]}, "ensemble": {"members": 5},
               "probabilistic": {}, "deterministic": {}}
    for kind, net in nets.items():
        state = wt.cmvae_state(net) if kind == "cmvae" else net.state_dict()
        wt.save_weights(state, d / f"{kind}.pt", {"kind": kind, "config": configs[kind], "seed": seed})
    return d


def companion_tables(tmp_path: Path, zenoh_connect: str, model: str = "M4", **over) -> dict:
    """The companion's tables for a test flight (merged into the bridge's mission file)."""
    weights = tmp_path / "weights"
    if not (weights / "cmvae.pt").exists():
        save_random_weights(weights)
    doc = {
        "link": {"takeoff_altitude_m": 2.0, "connect_timeout_s": 20.0, "health_timeout_s": 20.0},
        "camera_feed": {"connect": [zenoh_connect], "stale_after_s": 0.5, "hold_after_s": 1.5},
        "model": {"name": model, "weights": str(weights)},
        "gating": {"std": [100.0, 100.0, 100.0, 100.0], "latent_dispersion": 1e6},
        "limits": {"vx": [-0.3, 0.3], "vy": [-0.3, 0.3], "vz": [-0.1, 0.1], "yaw_rate": [-0.1, 0.1]},
        "logging": {"rrd": str(tmp_path / "runs" / "{mission}-{time}.rrd")},
    }
    for k, v in over.items():
        doc[k] = {**doc.get(k, {}), **v}
    return doc


class Companion(LoggedProcess):
    """`python -m companion run` with its output collected; always stopped by the test's finalizer."""

    def __init__(self, mission: Path, log_path: Path, *extra: str):
        super().__init__(["-m", "companion", "run", "--mission", str(mission), *extra], log_path)


@pytest.fixture
def companions(tmp_path):
    started: list[Companion] = []

    def _start(mission: Path, *extra: str) -> Companion:
        c = Companion(mission, tmp_path / f"companion{len(started)}.log", *extra)
        started.append(c)
        return c

    yield _start
    for c in started:
        c.stop(signal.SIGKILL)


def bridge_mission_doc(tmp_path: Path, clock: str, **over) -> dict:
    """Bridge tables plus the companion's; the Zenoh endpoint is filled in by start_bridge's base."""
    return {"clock": {"mode": clock, "lockstep_timeout_s": 2.0}, "params": {"MIS_TAKEOFF_ALT": 2.0}, **over}


def start_pair(tmp_path, start_bridge, companions, clock: str = "realtime", bridge_over: dict | None = None,
               companion_over: dict | None = None, zenoh_connect: str | None = None):
    """A bridge process and a companion process on one mission file."""
    bridge = start_bridge(bridge_mission_doc(tmp_path, clock, **(bridge_over or {})))
    doc = _read_doc(bridge.mission_path)
    doc.update(companion_tables(tmp_path, zenoh_connect or bridge.zenoh_endpoint, **(companion_over or {})))
    doc["link"]["url"] = bridge.mavsdk_url
    mission = write_mission(tmp_path / f"flight{len(list(tmp_path.glob('flight*.toml')))}.toml", doc)
    return bridge, mission, companions(mission)


def _read_doc(path: Path) -> dict:
    import tomllib

    return tomllib.loads(path.read_text())


def rrd_path(output: str) -> Path:
    m = re.search(r"flight log: (\S+\.rrd)", output)
    assert m, output[-3000:]
    return Path(m.group(1))


def flown_frames(seen: dict[str, set[int]]) -> set[int]:
    """Frames with a prediction: every one must have every per-frame entity."""
    return seen[ENTITIES["latent"]]


def check_world_and_levels(path: Path, bridge_mission: Path) -> None:
    """The 3D world (the bridge's track, the whole path, vehicle, camera), the lanes, levels and views."""
    from sim_bridge.mission import load_bridge_mission

    track = load_bridge_mission(bridge_mission).track
    static, rows = read_rrd(path)
    bars = np.array(static[ENTITIES["gates"]]["Boxes3D:centers"])
    assert bars.shape == (4 * len(track.gates), 3), "the bridge's track message, logged static"
    assert np.allclose(bars.reshape(-1, 4, 3).mean(axis=1), [g.center_ned for g in track.gates], atol=1e-5)
    strips = [len(r["LineStrips3D:strips"][0]) for r in rows[ENTITIES["trajectory"]]]
    assert strips == sorted(strips) and strips[-1] == len(rows[ENTITIES["vehicle"]]), \
        "the last strip is the whole path: one point per frame with a position"
    assert static[ENTITIES["pinhole"]]["Pinhole:resolution"] and rows[ENTITIES["image"]]
    takeoff = [r for r in rows[ENTITIES["gating"]] if "take-off phase" in r["TextLog:text"][0]]
    assert takeoff and {r["TextLog:level"][0] for r in takeoff} == {"DEBUG"}, "the take-off hover is no error"
    phases = [r["StateChange:state"][0] for r in rows[ENTITIES["phase"]]]
    assert phases[:2] == ["takeoff", "offboard"], phases
    views = {(c, o) for c, o, _ in blueprint_views(path)}
    assert {("3D", "world"), ("StateTimeline", "timeline")} <= views
    assert ("TimeSeries", ENTITIES["risk"]) not in views, "no empty risk view without the dependability framework"


# -- check ------------------------------------------------------------------------------------------------

def _check(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "companion", "check", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)


def test_check_prints_the_resolved_config():
    r = _check("--mission", str(ROOT / "missions" / "companion_example.toml"), "--model", "M3")
    assert r.returncode == 0, r.stderr
    assert "model.name = 'M3'" in r.stdout and "limits.vx = [-1.0, 7.0]" in r.stdout
    assert "# model M3 on " in r.stdout and ", variances as trained: weights in" in r.stdout, r.stdout[-500:]


def test_check_says_the_shipped_m0_is_recalibrated():
    factors = json.loads((DEFAULT_WEIGHTS / "calibration.json").read_text())["models"]["M0"]["variance_scale"]
    r = _check("--model", "M0")
    assert r.returncode == 0, r.stderr
    assert "variances recalibrated x " + " / ".join(f"{v:.3g}" for v in factors) in r.stdout, r.stdout[-500:]


@pytest.mark.parametrize("doc, field, allowed", [
    ({"model": {"name": "M9"}}, "[model.name]", "M0"),
    ({"gating": {"action": "brake"}}, "[gating.action]", "slow"),
    ({"limits": {"vx": [1.0, 7.0]}}, "[limits.vx]", "must contain 0"),
    ({"failsafe": {"camera_lost": "panic"}}, "[failsafe.camera_lost]", "hold"),
    ({"logging": {"rrd": "runs/{date}.rrd"}}, "[logging.rrd]", "{mission}"),
])
def test_check_errors_name_file_field_and_allowed_values(tmp_path, doc, field, allowed):
    path = write_mission(tmp_path / "bad.toml", doc)
    r = _check("--mission", str(path))
    assert r.returncode == 2, r.stdout + r.stderr
    assert str(path) in r.stderr and field in r.stderr and allowed in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def test_run_without_weights_says_which_files_are_missing(tmp_path):
    (tmp_path / "empty").mkdir()
    path = write_mission(tmp_path / "m.toml", {"model": {"weights": str(tmp_path / "empty")},
                                               "link": {"connect_timeout_s": 1.0}})
    r = subprocess.run([sys.executable, "-m", "companion", "run", "--mission", str(path)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, "the mission's fault, as check says: systemd does not restart it (exit 1 was retried)"
    assert "[model.weights]" in r.stderr and "no weights in" in r.stderr and "cmvae.pt" in r.stderr, r.stderr


# -- flights ----------------------------------------------------------------------------------------------

@pytest.mark.timeout(240)
def test_lockstep_flight_ends_on_the_referee_summary_with_a_complete_log(tmp_path, start_bridge, companions):
    # A random pilot cannot pass a gate: the referee ends the trial (gate timeout), the daemon lands.
    bridge, _, comp = start_pair(tmp_path, start_bridge, companions, clock="lockstep")
    assert comp.proc.wait(200) == 0, comp.output()[-4000:]
    out = comp.output()
    for step in ("arm", "takeoff", "take-off done: offboard", "referee summary", "mission end (referee summary)",
                 "offboard stopped (Hold)", "landed"):
        assert step in out, f"{step!r} missing:\n{out[-4000:]}"
    assert not lockstep_timed_out(bridge.output()), bridge.output()[-3000:]
    assert stayed_in_lockstep(bridge.output()), bridge.output()[-3000:]
    seen = frames_by_entity(rrd_path(out))
    flown = flown_frames(seen)
    assert len(flown) > 100, f"{len(flown)} frames flown"
    for key in PER_FRAME:
        assert flown <= seen[ENTITIES[key]], f"{ENTITIES[key]} misses {sorted(flown - seen[ENTITIES[key]])[:5]}"
    assert seen[ENTITIES["events"]], "referee events not logged"
    assert seen[ENTITIES["markers"]] == seen[ENTITIES["events"]], "each referee event has its marker"
    check_world_and_levels(rrd_path(out), bridge.mission_path)


@pytest.mark.timeout(180)
def test_sigterm_mid_flight_holds_and_writes_a_complete_log(tmp_path, start_bridge, companions):
    bridge, _, comp = start_pair(tmp_path, start_bridge, companions)
    assert comp.wait_for("take-off done: offboard", 60), comp.output()[-3000:]
    time.sleep(1.5)
    assert comp.stop(signal.SIGTERM) == 0, comp.output()[-3000:]
    out = comp.output()
    assert "signal: stopping offboard (Hold)" in out and "offboard stopped (Hold)" in out, out[-3000:]
    assert "mode AUTO_LOITER" in bridge.output().split("mode OFFBOARD", 1)[1], bridge.output()[-3000:]
    seen = frames_by_entity(rrd_path(out))
    flown = flown_frames(seen)
    assert len(flown) > 20
    for key in PER_FRAME:
        assert flown <= seen[ENTITIES[key]], ENTITIES[key]


@pytest.mark.timeout(240)
def test_killed_companion_triggers_the_failsafe_and_a_restart_does_not_take_off_again(
        tmp_path, start_bridge, companions):
    # real time: a restart on a loaded machine may take longer than the referee's usual 15 s gate timeout
    bridge, mission, comp = start_pair(tmp_path, start_bridge, companions,
                                       bridge_over={"params": {"MIS_TAKEOFF_ALT": 2.0, "COM_OBL_RC_ACT": 5},
                                                    "referee": {"gate_timeout_s": 120.0}})
    assert comp.wait_for("take-off done: offboard", 60), comp.output()[-3000:]
    time.sleep(1.0)
    comp.proc.kill()
    comp.proc.wait(10)
    deadline = time.monotonic() + 10
    while "failsafe: offboard setpoints lost" not in bridge.output() and time.monotonic() < deadline:
        time.sleep(0.1)
    after_kill = bridge.output().split("mode OFFBOARD", 1)[1]
    assert "failsafe: offboard setpoints lost" in after_kill and "mode AUTO_LOITER" in after_kill, after_kill
    # the autopilot's own clock: from the last setpoint the killed companion's MAVSDK sent to the failsafe
    lost_for = float(re.search(r"offboard setpoints lost for ([0-9.]+) s", after_kill).group(1))
    assert lost_for <= 1.0 + 0.2, f"failsafe {lost_for} s after the last setpoint (COM_OF_LOSS_T 1.0 + 0.2)"

    again = companions(mission)
    assert again.wait_for("resumed in the air: offboard", 60), again.output()[-3000:]
    out = again.output()
    assert "vehicle already in the air: not arming, not taking off" in out, out[-3000:]
    restart = bridge.output().split("failsafe: offboard setpoints lost", 1)[1]
    assert "armed" not in restart.replace("disarmed", "") and "takeoff" not in restart, restart
    assert "mode OFFBOARD" in restart
    assert again.stop(signal.SIGTERM) == 0


class FramePublisher:
    """A camera of the test's own on a Zenoh endpoint it listens on: frames at 15 Hz until stopped."""

    def __init__(self, vehicle: str = "f450"):
        self.endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
        self.session = wire.open_session((), (self.endpoint,))
        self.pub = self.session.declare_publisher(wire.camera_key(vehicle))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.sent = 0

    def _run(self) -> None:
        rng = np.random.default_rng(0)
        t0 = time.monotonic()
        while not self._stop.is_set():
            img = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
            payload, att = wire.encode_frame(self.sent, int((time.monotonic() - t0) * 1e9), img)
            self.pub.put(payload, attachment=att)
            self.sent += 1
            self._stop.wait(1 / 15)

    def start(self) -> "FramePublisher":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def close(self) -> None:
        self.stop()
        self.session.close()


@pytest.mark.timeout(180)
def test_stale_camera_hovers_then_holds(tmp_path, start_bridge, companions):
    camera = FramePublisher().start()
    try:
        bridge, _, comp = start_pair(tmp_path, start_bridge, companions, zenoh_connect=camera.endpoint,
                                     bridge_over={"zenoh": {"enabled": False}})
        assert comp.wait_for("take-off done: offboard", 60), comp.output()[-3000:]
        time.sleep(1.0)
        camera.stop()
        assert comp.wait_for("camera lost", 10), comp.output()[-3000:]
        out = comp.output()
        stale, lost = out.index("camera stale"), out.index("camera lost")
        assert "-> hover" in out[stale:lost] and "-> hold" in out[lost:], out[-3000:]
        assert comp.wait_for("offboard stopped (Hold)", 5)
        deadline = time.monotonic() + 5
        while "mode AUTO_LOITER" not in bridge.output().split("mode OFFBOARD", 1)[1] and time.monotonic() < deadline:
            time.sleep(0.1)
        assert "mode AUTO_LOITER" in bridge.output().split("mode OFFBOARD", 1)[1], bridge.output()[-2000:]
        assert comp.stop(signal.SIGTERM) == 0
    finally:
        camera.close()


class StallingModel:
    """The configured model, except that one predict() mid-flight hangs for ``stall_s`` (a stuck pipeline)."""

    def __init__(self, model, stall_at: int, stall_s: float):
        self.model, self.stall_at, self.stall_s, self.calls = model, stall_at, stall_s, 0

    def predict(self, image):
        self.calls += 1
        if self.calls == self.stall_at:
            time.sleep(self.stall_s)
        return self.model.predict(image)

    def describe(self) -> str:
        return f"{self.model.describe()}, stalling {self.stall_s:g} s at call {self.stall_at}"


@pytest.mark.timeout(240)
def test_a_hung_pipeline_hovers_within_the_deadline_then_holds_and_resumes(tmp_path, start_bridge):
    """MAVSDK would resend the last setpoint for as long as the pipeline hangs: the deadline replaces it by a hover
    after 0.3 s and stops offboard (Hold) after 0.8 s, before PX4's COM_OF_LOSS_T (1.0 s)."""
    from companion.config import load_config
    from companion.daemon import Daemon, load_navigation_model

    bridge = start_bridge(bridge_mission_doc(tmp_path, "realtime", referee={"gate_timeout_s": 120.0}))
    doc = _read_doc(bridge.mission_path)
    doc.update(companion_tables(tmp_path, bridge.zenoh_endpoint, limits={"max_duration_s": 16.0},
                                failsafe={"mission_end": "hold"}))
    doc["link"]["url"] = bridge.mavsdk_url
    cfg = load_config(write_mission(tmp_path / "stall.toml", doc))
    # take-off lasts 6 s of frames at 15 Hz (about 90 decisions); stall about 2.5 s into offboard
    model = StallingModel(load_navigation_model(cfg), stall_at=130, stall_s=2.0)
    lines: list[str] = []
    assert Daemon(cfg, model=model, out=lines.append).run() == 0, "\n".join(lines[-40:])
    out = "\n".join(lines)
    hover = re.search(r"pipeline deadline: no decision for ([0-9.]+) s -> hover", out)
    hold = re.search(r"pipeline deadline: no decision for ([0-9.]+) s -> Hold", out)
    assert hover and hold, out[-3000:]
    assert 0.3 <= float(hover.group(1)) <= 0.3 + 0.1, hover.group(0)       # the watcher polls every 20 ms
    assert 0.8 <= float(hold.group(1)) <= 0.8 + 0.15 < 1.0, hold.group(0)   # before COM_OF_LOSS_T (1.0 s)
    assert "pipeline back: offboard" in out.split("-> Hold", 1)[1], out[-3000:]
    flown = bridge.output().split("mode OFFBOARD", 1)[1]
    assert "mode AUTO_LOITER" in flown and "mode OFFBOARD" in flown.split("mode AUTO_LOITER", 1)[1], flown[-2000:]
