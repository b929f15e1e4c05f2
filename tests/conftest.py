"""Shared fixtures: free ports, mission files, and the real sim-bridge process."""
from __future__ import annotations

import signal
import socket
import time
from pathlib import Path

import pytest

from companion.missionfile import write_toml
from experiments.processes import ROOT, Process, free_port


def write_mission(path: Path, doc: dict) -> Path:
    return write_toml(path, doc)


def lockstep_timed_out(bridge_log: str) -> bool:
    """Whether a lockstep frame timed out while its companion was there. Once the last companion has left, the
    bridge's clock advances only by timeouts (so PX4's failsafe can run), and on a loaded machine one may fall
    between the companion leaving and the test stopping the bridge: those are not the flight's."""
    return "lockstep: timeout" in bridge_log.split("companion left (its token is gone)")[0]


def stayed_in_lockstep(bridge_log: str) -> bool:
    """The bridge started on the lockstep clock and never left it for real time (which it does when a vehicle is
    armed before the first acks with no lockstep companion present): once the clock is real time, no frame timing
    out says nothing."""
    return "clock: lockstep: after each frame" in bridge_log and "clock: lockstep -> real time" not in bridge_log


class LoggedProcess(Process):
    """``python -m ...`` (args start with "-m") run from the repository, its output in a log file; stop()
    always leaves it ended."""

    def __init__(self, args: list[str], log_path: Path):
        if args[:1] != ["-m"]:
            raise ValueError(f"LoggedProcess runs `python -m <module> ...`, got {args!r}")
        super().__init__(args[1:], log_path, cwd=ROOT)

    def wait_for(self, text: str, timeout: float) -> bool:
        """Whether ``text`` appeared in the output within ``timeout`` s (tests read the console)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if text in self.output():
                return True
            if not self.running():
                return text in self.output()
            time.sleep(0.05)
        return False

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 20.0) -> int:
        return super().stop(timeout, sig)


class BridgeProcess(LoggedProcess):
    """`python -m sim_bridge run` on free ports."""

    def __init__(self, mission_path: Path, log_path: Path, mavlink_port: int, zenoh_endpoint: str):
        super().__init__(["-m", "sim_bridge", "run", "--mission", str(mission_path)], log_path)
        self.mission_path = mission_path
        self.mavlink_port = mavlink_port       # the UDP port the companion (MAVSDK) listens on
        self.zenoh_endpoint = zenoh_endpoint   # where the bridge listens for Zenoh peers

    @property
    def mavsdk_url(self) -> str:
        return f"udpin://127.0.0.1:{self.mavlink_port}"


def start_bridge_process(tmp_path: Path, doc: dict | None = None, ready_timeout: float = 20.0) -> BridgeProcess:
    """Start `python -m sim_bridge run` on free ports with the given mission tables (merged over defaults)."""
    mav_port = free_port(socket.SOCK_DGRAM)
    zport = free_port(socket.SOCK_STREAM)
    zenoh_endpoint = f"tcp/127.0.0.1:{zport}"
    base = {"name": "test", "clock": {"mode": "realtime"},
            "mavlink": {"target": f"127.0.0.1:{mav_port}"},
            "zenoh": {"listen": [zenoh_endpoint]}}
    for k, v in (doc or {}).items():
        base[k] = {**base.get(k, {}), **v} if isinstance(v, dict) else v
    n = len(list(tmp_path.glob("mission*.toml")))
    mission = write_mission(tmp_path / f"mission{n}.toml", base)
    bp = BridgeProcess(mission, tmp_path / f"bridge{n}.log", mav_port, zenoh_endpoint)
    if not bp.wait_for("sim-bridge: mission", ready_timeout):
        bp.stop()
        raise RuntimeError(f"sim-bridge did not start:\n{bp.output()}")
    return bp


@pytest.fixture
def start_bridge(tmp_path):
    """Factory fixture: start_bridge({"params": {...}, "clock": {...}}) -> BridgeProcess; stopped at teardown."""
    started: list[BridgeProcess] = []

    def _start(doc: dict | None = None, **kw) -> BridgeProcess:
        bp = start_bridge_process(tmp_path, doc, **kw)
        started.append(bp)
        return bp

    yield _start
    for bp in started:
        bp.stop()


@pytest.fixture
def one_torch_thread():
    """As in a campaign worker: two torch threads on shared cores mostly spin."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
