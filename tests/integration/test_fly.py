"""`sim-bridge fly`: the bridge and the companion as two real processes in lockstep, end to end.

Each test writes the default mission with free ports (so tests never collide with a running `make fly`).
"""
from __future__ import annotations

import json
import math
import os
import re
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
from conftest import ROOT, free_port, lockstep_timed_out, stayed_in_lockstep, write_mission
from test_daemon import (PER_FRAME, check_world_and_levels, flown_frames, frames_by_entity, rrd_path,
                         save_random_weights)

from companion.config import DEFAULT_WEIGHTS
from companion.flight_log import ENTITIES
from experiments.fly import _cpus_text, lockstep_cpus
from rrd_read import blueprint_views, read_rrd
from models.catalog import missing_weights


def default_mission_with_free_ports(tmp_path: Path, seed: int | None = None, **tables) -> Path:
    doc = tomllib.loads((ROOT / "missions" / "default.toml").read_text())
    if seed is not None:
        doc["seed"] = seed
    mav, zen = free_port(socket.SOCK_DGRAM), f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    over = {"mavlink": {"target": f"127.0.0.1:{mav}"}, "zenoh": {"listen": [zen]},
            "link": {"url": f"udpin://127.0.0.1:{mav}"}, "camera_feed": {"connect": [zen]},
            "logging": {"rrd": str(tmp_path / "runs" / "{mission}-{model}.rrd")}}
    for k, v in tables.items():
        over[k] = {**over.get(k, {}), **v}
    for k, v in over.items():
        doc[k] = {**doc.get(k, {}), **v}
    return write_mission(tmp_path / "fly.toml", doc)


def run_fly(mission: Path, *extra: str, timeout: float = 300,
            cpus: dict[str, set[int]] | None = None) -> subprocess.CompletedProcess:
    """`sim-bridge fly`; ``cpus`` is filled while it runs with the CPUs the kernel lets its children use (by
    "sim_bridge" and "companion"), as last read while each ran."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "experiments.cli", "fly", "--mission", str(mission), *extra]
    if cpus is None:
        return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    out, err = (mission.parent / "fly.stdout"), (mission.parent / "fly.stderr")
    with open(out, "w") as o, open(err, "w") as e:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=o, stderr=e)
        deadline = time.monotonic() + timeout
        while proc.poll() is None:
            if time.monotonic() > deadline:
                proc.kill()
                raise subprocess.TimeoutExpired(cmd, timeout)
            for pid in [int(d) for d in os.listdir("/proc") if d.isdigit()]:
                try:
                    argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
                    module = argv[argv.index(b"-m") + 1].decode()
                    if str(mission).encode() in argv and module in ("sim_bridge", "companion"):
                        cpus[module] = os.sched_getaffinity(pid)         # the last reading: after the pinning
                except (OSError, ValueError, IndexError):    # gone, or not one of ours
                    continue
            time.sleep(0.2)
    return subprocess.CompletedProcess(cmd, proc.returncode, out.read_text(), err.read_text())


def summary(out: str) -> dict:
    m = re.search(r"^fly: referee summary: (\{.*\})$", out, re.M)
    assert m, out[-4000:]
    return json.loads(m.group(1))


def test_without_weights_fly_says_why_and_flies_the_demo_square(tmp_path):
    (tmp_path / "none").mkdir()
    mission = default_mission_with_free_ports(tmp_path, model={"weights": str(tmp_path / "none")})
    cpus: dict[str, set[int]] = {}
    r = run_fly(mission, "--no-pin", cpus=cpus)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-4000:]
    mine = os.sched_getaffinity(0)
    assert cpus == {"sim_bridge": mine, "companion": mine} and "fly: lockstep:" not in out, "--no-pin: anywhere"
    assert "fly: no weights for M0" in out and "cmvae.pt" in out and "scripted demo" in out, out[-4000:]
    for step in ("offboard square: 4 x", "s: forward [2, 0, 0, 0]", "s: turn [0, 0, 0, 0.785]", "landing", "landed"):
        assert step in out, f"{step!r} missing:\n{out[-4000:]}"
    assert "[bridge] [" in out and "mode OFFBOARD" in out and "mode AUTO_LAND" in out, out[-4000:]
    # the referee's events as lines for people, on sim time (programs read the referee topic)
    assert re.search(r"^\[bridge\] \[ *\d+\.\d{3}\] referee: summary: \d+ gates, \d+ laps", out, re.M), out[-3000:]
    assert "fly: companion exit 0, sim-bridge exit 0" in out
    assert not lockstep_timed_out(out), "the demo acks every frame after its setpoint went out"
    assert "its ack does not name" not in out, "the last hover is a frame's decision, acked as such"
    # its flight log, as the daemon's: named in fly's closing lines; camera, setpoints, telemetry, phases, track,
    # referee and console lines
    assert re.search(r"^fly: companion: flight log: \S+\.rrd$", out.split("fly: mission default")[1], re.M), out[-2000:]
    static, rows = read_rrd(rrd_path(out))
    seen = frames_by_entity(rrd_path(out))
    for key in ("image", "cmd_vx", "cmd_yaw_rate", "position", "battery_v", "vehicle"):
        assert len(seen[ENTITIES[key]]) > 200, (key, len(seen[ENTITIES[key]]))
    assert [r["StateChange:state"][0] for r in rows[ENTITIES["phase"]]] == ["takeoff", "offboard", "ended"]
    # no gating judged the square: its verdict lane says so ("pass" read as if a model had been judged)
    assert [r["StateChange:state"][0] for r in rows[ENTITIES["verdict"]]] == ["no setpoint", "scripted", "no setpoint"]
    gating = [r["TextLog:text"][0] for r in rows[ENTITIES["gating"]]]
    assert gating == ["scripted: the demo's square: no model, no gating"], gating
    forward = [r["Scalars:scalars"][0] for r in rows[ENTITIES["cmd_vx"]] if r["Scalars:scalars"][0] == 2.0]
    assert len(forward) > 100, "the square's 2 m/s sides"
    said = " ".join(r["TextLog:text"][0] for r in rows[ENTITIES["companion"]])
    assert "offboard square: 4 x" in said and "landing" in said and "landed" in said, said
    assert ENTITIES["gates"] in static and rows[ENTITIES["events"]], "the track and the referee's events"
    views = blueprint_views(rrd_path(out))
    assert not any(o in (ENTITIES["latent"], ENTITIES["risk"]) for _, o, _ in views), "no model, no framework views"
    assert any(name == "vx (m/s): sent red" for _, _, name in views), views


@pytest.mark.timeout(300)
def test_fly_runs_the_daemon_in_lockstep_and_reports_summary_and_log(tmp_path):
    weights = save_random_weights(tmp_path / "weights")
    mission = default_mission_with_free_ports(
        tmp_path, model={"weights": str(weights)}, link={"takeoff_altitude_m": 2.0},
        gating={"std": [100.0, 100.0, 100.0, 100.0], "latent_dispersion": 1e6},
        limits={"vx": [-0.3, 0.3], "vy": [-0.3, 0.3], "vz": [-0.1, 0.1], "yaw_rate": [-0.1, 0.1]})
    cpus: dict[str, set[int]] = {}
    r = run_fly(mission, "--model", "M4", cpus=cpus)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-4000:]
    assert "fly: companion flies M4" in out
    # the bridge and the companion each on CPUs of their own, where there are two (experiments.processes.cpu_groups)
    mine = os.sched_getaffinity(0)
    assert set(cpus) == {"sim_bridge", "companion"}, cpus
    if len(mine) >= 2:
        assert not cpus["sim_bridge"] & cpus["companion"] and cpus["sim_bridge"] | cpus["companion"] == mine, cpus
        said = (f"fly: lockstep: the bridge on {_cpus_text(cpus['sim_bridge'])}, the companion on "
                f"{_cpus_text(cpus['companion'])} (--no-pin: anywhere)\n")
        assert said in out, out[:2000]
    else:
        assert cpus["sim_bridge"] == cpus["companion"] == mine, cpus
    result = summary(out)
    assert result["kind"] == "summary"
    # the companion says the result for people (its journal); fly's line above is the one for programs
    assert f"companion: referee summary: {result['detail']}\n" in out, out[-3000:]
    assert "lockstep: timeout" not in out.split("companion: landed")[0], "every frame acked until landed"
    # MAVSDK's own lines come through the companion's log (no colour codes, no debug lines), each line whole
    assert "\x1b[" not in out and "|Debug]" not in out, out[-3000:]
    assert not re.search(r"\S(companion|sim-bridge): ", out), "two lines printed into one"
    gone = "lockstep: no companion left"
    if gone in out:               # the bridge saw the token go before fly stopped it: its waits are said once
        assert "lockstep: timeout" not in out.split(gone)[1], out[-3000:]
    assert stayed_in_lockstep(out), out[-3000:]
    m = re.search(r"^fly: companion: flight log: (\S+\.rrd)$", out, re.M)
    assert m and Path(m.group(1)).name == "default-M4.rrd", out[-3000:]
    check_world_and_levels(Path(m.group(1)), mission)


# The one-command flight through the real processes with the shipped M0 (MC-dropout CMVAE, 5-member ensemble).
FLYING_MODEL = "M0"


# `make fly` must pass every gate (issue 13): mission seeds 0-9 pass all 32 on 1 and on 2 torch threads where
# this was measured (README), and the same seeds pass 32 in process with the torch backend instead of ONNX
# Runtime (other kernels, other last bits), so these two are not on a knife's edge.
@pytest.mark.timeout(600)
@pytest.mark.skipif(bool(missing_weights(FLYING_MODEL, DEFAULT_WEIGHTS)),
                    reason=f"no shipped {FLYING_MODEL} weights in {DEFAULT_WEIGHTS.name}/")
@pytest.mark.parametrize("seed, threads", [(0, 1), (7, 2)])
def test_shipped_model_flies_all_32_gates_of_the_default_mission_in_lockstep(tmp_path, seed, threads):
    mission = default_mission_with_free_ports(tmp_path, seed=seed, model={"name": FLYING_MODEL, "threads": threads})
    r = run_fly(mission, timeout=580)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-4000:]
    # pinned only where the companion's CPUs hold its threads: on 2 CPUs, with 1 thread and not with 2
    assert ("fly: lockstep: the bridge on" in out) == (lockstep_cpus([threads]) is not None), out[:2000]
    s = summary(out)
    assert s["gates_passed"] == 32, s
    assert "lockstep: timeout" not in out.split("companion: landed")[0], "every frame acked until landed"
    assert stayed_in_lockstep(out), out[-3000:]
    seen = frames_by_entity(rrd_path(out))
    flown = flown_frames(seen)
    assert len(flown) > 0.9 * s["time_s"] * 15, f"{len(flown)} frames with a prediction in {s['time_s']} s"
    for key in PER_FRAME:
        assert flown <= seen[ENTITIES[key]], ENTITIES[key]
    # frames with referee events: one per gate; the last gate and the summary fall on the same frame
    assert len(seen[ENTITIES["events"]]) >= 32, "every gate and the summary are in the log"
    check_world_and_levels(rrd_path(out), mission)
    _, rows = read_rrd(rrd_path(out))
    labels = rows[ENTITIES["markers"]][-1]["Points3D:labels"]
    assert sum(lbl.startswith("gate_passed") for lbl in labels) == 32, "a marker where each gate was passed"


@pytest.mark.timeout(400)
@pytest.mark.skipif(bool(missing_weights(FLYING_MODEL, DEFAULT_WEIGHTS)),
                    reason=f"no shipped {FLYING_MODEL} weights in {DEFAULT_WEIGHTS.name}/")
def test_the_daemon_runs_the_dependability_framework_in_sitl(tmp_path):
    """[dependability] on: the companion process ticks the same framework as the in-process campaign on every
    commanded frame, and its .rrd carries the risk, the monitors and the behaviour lane for each of them."""
    from companion.dependability import DependabilityConfig, framework_files
    if not all(p.is_file() for p in framework_files(DependabilityConfig(), FLYING_MODEL)):
        pytest.skip("no fitted dependability framework for M0 (python -m models dependability fit)")
    mission = default_mission_with_free_ports(tmp_path, referee={"max_gates": 2}, model={"name": FLYING_MODEL},
                                              dependability={"enabled": True})
    r = run_fly(mission, timeout=380)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-4000:]
    assert summary(out)["kind"] == "summary"
    path = rrd_path(out)
    seen = frames_by_entity(path)
    assert ("TimeSeries", ENTITIES["risk"]) in {(c, o) for c, o, _ in blueprint_views(path)}
    commanded = seen[ENTITIES["risk"]]
    assert commanded and commanded == seen[ENTITIES["monitors"]]
    assert min(commanded) in seen[ENTITIES["behaviour"]], "the behaviour lane starts with the first tick"
    assert commanded <= flown_frames(seen), "the framework ticks on frames with a prediction"
    _, rows = read_rrd(path)
    phases = [(r["frame"], r["StateChange:state"][0]) for r in rows[ENTITIES["phase"]]]
    start = next(f for f, phase in phases if phase == "offboard")
    end = next((f for f, phase in phases if phase == "ended"), math.inf)
    want = {f for f in flown_frames(seen) if start <= f < end}
    assert commanded == want, (phases, sorted(commanded ^ want)[:10])
    assert len(commanded) >= 30, "it ticked on every commanded frame of the flight to gate 2"


def summaries(out: str) -> dict[str, dict]:
    found = [json.loads(m) for m in re.findall(r"^fly: referee summary: (\{.*\})$", out, re.M)]
    return {s["vehicle"]: s for s in found}


@pytest.mark.timeout(300)
def test_a_companion_that_cannot_start_ends_the_flight_with_its_name(tmp_path):
    """f450a's MAVLink port is taken by another program, so its companion cannot listen there and exits; the
    lockstep clock would wait at t = 0 for its first ack for ever, so fly stops the flight and says whose it was
    (it used to wait for f450b's companion, which waited for frames, until fly's own timeout)."""
    doc = tomllib.loads((ROOT / "missions" / "multi.toml").read_text())
    zen = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    for v in doc["vehicles"]:
        v["mavlink_port"] = free_port(socket.SOCK_DGRAM)
    doc.update(zenoh={"listen": [zen]}, camera_feed={"connect": [zen]},
               logging={"rrd": str(tmp_path / "runs" / "{mission}-{vehicle}.rrd")})
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as squatter:
        squatter.bind(("127.0.0.1", doc["vehicles"][0]["mavlink_port"]))
        r = run_fly(write_mission(tmp_path / "multi.toml", doc), timeout=240)
    out = r.stdout + r.stderr
    assert r.returncode != 0, out[-4000:]
    assert re.search(r"^fly: a companion failed \(f450a's exited [1-9]\d*; its output is above\): stopping the "
                     r"flight$", out, re.M), out[-4000:]
    assert "still running after" not in out, out[-4000:]


@pytest.mark.timeout(600)
@pytest.mark.skipif(bool(missing_weights(FLYING_MODEL, DEFAULT_WEIGHTS)),
                    reason=f"no shipped {FLYING_MODEL} weights in {DEFAULT_WEIGHTS.name}/")
def test_two_vehicles_fly_one_world_each_with_its_companion(tmp_path):
    """missions/multi.toml (free ports): a companion per vehicle, one summary line each; both pass 8 gates, and
    the first flies exactly as it does alone in lockstep (the other does not change its frames or its clock)."""
    doc = tomllib.loads((ROOT / "missions" / "multi.toml").read_text())
    zen = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    for v in doc["vehicles"]:
        v["mavlink_port"] = free_port(socket.SOCK_DGRAM)
    doc.update(zenoh={"listen": [zen]}, camera_feed={"connect": [zen]},
               referee={**doc["referee"], "max_gates": 8},
               logging={"rrd": str(tmp_path / "runs" / "{mission}-{vehicle}.rrd")})
    r = run_fly(write_mission(tmp_path / "multi.toml", doc), timeout=580)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-4000:]
    both = summaries(out)
    assert sorted(both) == ["f450a", "f450b"], out[-4000:]
    for name, s in both.items():
        assert s["gates_passed"] >= 8, (name, s)
        assert (tmp_path / "runs" / f"multi-{name}.rrd").is_file()
    assert not lockstep_timed_out(out), "every frame acked by both"
    alone = dict(doc, vehicles=doc["vehicles"][:1])
    r = run_fly(write_mission(tmp_path / "alone.toml", alone), timeout=580)
    solo = summaries(r.stdout + r.stderr)["f450a"]
    assert {k: solo[k] for k in ("stamp_ns", "gates_passed", "path_m")} == \
           {k: both["f450a"][k] for k in ("stamp_ns", "gates_passed", "path_m")}
