"""A daemon restarted while the vehicle lands or returns (a failsafe or a mission end) must leave it be."""
from __future__ import annotations

import pytest

from companion import daemon
from companion.config import load_config
from companion.vehicle_link import TelemetrySnapshot
from experiments.processes import free_port


class Model:
    def describe(self) -> str:                         # no predictions here: these flights never get a frame
        return "a stand-in"


class FakeLink:
    """In the air in `mode`; on the ground after `landed_after` telemetry reads."""

    def __init__(self, mode: str, landed_after: int = 5):
        self.mode, self.reads, self.landed_after, self.calls = mode, 0, landed_after, []

    def __call__(self, url, on_event=None, telemetry_hz=0.0):           # the link_factory
        return self

    def connect(self, timeout_s):
        self.calls.append("connect")

    def wait_healthy(self, timeout_s):
        self.calls.append("wait_healthy")

    def vehicle_in_air(self, timeout_s=3.0):
        return True

    def wait_for(self, what, timeout_s):
        return True

    def telemetry(self):
        self.reads += 1
        return TelemetrySnapshot(flight_mode=self.mode, armed=True, in_air=self.reads <= self.landed_after,
                                 connected=True)

    def __getattr__(self, name):                     # arm, takeoff, start_offboard, land, ...: recorded
        if name.startswith("_"):
            raise AttributeError(name)
        return lambda *a, **k: self.calls.append(name)

    def close(self):
        self.calls.append("close")


@pytest.fixture
def config(tmp_path):
    p = tmp_path / "m.toml"
    p.write_text(f"[camera_feed]\nconnect = []\nlisten = ['tcp/127.0.0.1:{free_port()}']\n"
                 "[logging]\nrrd = ''\n")
    return load_config(p)


@pytest.mark.parametrize("mode", ["LAND", "RETURN_TO_LAUNCH"])
def test_restart_while_landing_does_not_resume_offboard(config, mode):
    link, out = FakeLink(mode), []
    d = daemon.Daemon(config, model=Model(), out=out.append, link_factory=link)
    assert d.run() == 0, out
    assert not {"arm", "takeoff", "start_offboard", "send_setpoint", "land", "return_to_launch"} & set(link.calls), \
        link.calls
    text = "\n".join(out)
    assert f"in {mode}" in text and "not resuming offboard" in text and "landed" in text, text


def test_restart_in_the_air_otherwise_still_resumes(config):
    """Not landing (e.g. HOLD after the offboard failsafe): the resumed pilot is built as before."""
    link, out = FakeLink("HOLD"), []
    d = daemon.Daemon(config, model=Model(), out=out.append, link_factory=link)
    d._fly = lambda: setattr(d, "end_reason", "signal")       # no frames here: stop at once
    assert d.run() == 0, out
    assert "vehicle already in the air: not arming, not taking off" in "\n".join(out)
    assert d.pilot is not None and "arm" not in link.calls and "takeoff" not in link.calls


@pytest.mark.parametrize("mode", ["HOLD", "RETURN_TO_LAUNCH"])
def test_a_vehicle_that_left_offboard_is_left_be_and_watched_down_when_it_lands(config, mode):
    """The vehicle left offboard by itself mid-flight (a failsafe, an operator): nothing is commanded; while it
    lands or returns the daemon acks frames and logs until it is down (a lockstep clock stood still when the
    daemon left at once: nobody acked the descent), in HOLD it leaves at once."""
    from companion.pilot import End

    link, out = FakeLink("HOLD", landed_after=8), []

    def fly():
        d.offboard, link.mode = True, mode
        d._ending(End("left_offboard", "none", f"vehicle left offboard by itself (now {mode})"))

    d = daemon.Daemon(config, model=Model(), out=out.append, link_factory=link)
    d._fly = fly
    assert d.run() == 0, out
    assert not {"stop_offboard", "land", "return_to_launch"} & set(link.calls), link.calls
    assert ("landed" in out) == (mode == "RETURN_TO_LAUNCH"), out


def test_a_console_that_fails_mid_flight_does_not_skip_the_safe_end(config):
    """stdout gone (a journal stopped, a pipe closed) while offboard: the error is still handled, offboard
    stopped and the links closed (a raising print left the vehicle in offboard and the process hung)."""
    link = FakeLink("HOLD")

    def out(text):
        if d.offboard:
            raise BrokenPipeError(32, "Broken pipe")

    def fly():
        d.offboard = True
        raise RuntimeError("a bug mid-flight")

    import signal

    handlers = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    d = daemon.Daemon(config, model=Model(), out=out, link_factory=link)
    d._fly = fly
    try:
        assert d.run() == 1
        assert "stop_offboard" in link.calls and link.calls[-1] == "close", link.calls
    finally:                        # without the fix run() raises first: leave no session or handler behind
        if d.bus is not None and "close" not in link.calls:
            d.bus.close()
        for s, h in handlers.items():
            signal.signal(s, h)


def test_a_zenoh_declaration_that_fails_at_start_does_not_leave_the_process_hanging(config, tmp_path):
    """The session was left open when a declaration after it raised: `companion run` printed its error and
    then never exited (systemd's stop timeout, or forever under a plain shell)."""
    import subprocess
    import sys
    from pathlib import Path

    script = tmp_path / "start.py"
    script.write_text(f"""
import dataclasses, sys
sys.path[:0] = [{str(Path(__file__).resolve().parents[2])!r}, {str(Path(__file__).resolve().parent)!r}]
from companion import daemon
from companion.config import load_config
from test_daemon_restart import FakeLink, Model
cfg = load_config({str(config.path)!r})
cfg = dataclasses.replace(cfg, lockstep=dataclasses.replace(cfg.lockstep, enabled=True, ack_key="bad/"))
d = daemon.Daemon(cfg, model=Model(), out=print, link_factory=FakeLink("HOLD"))
print("rc", d.run())
""")
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "rc 1" in r.stdout and "Invalid Key Expr" in r.stdout, r.stdout + r.stderr


@pytest.mark.parametrize("arrived", [False, True])      # none within MODE_WAIT_S; one MAVSDK cannot name
def test_restart_in_the_air_with_the_flight_mode_unknown_leaves_the_vehicle_be(config, arrived):
    """It may be landing or returning, so the daemon neither resumes offboard (the mode read as UNKNOWN, i.e. not
    landing, did before) nor commands anything; exit 1 (systemd retries)."""
    link, out = FakeLink("UNKNOWN"), []
    link.wait_for = lambda what, timeout_s: arrived
    d = daemon.Daemon(config, model=Model(), out=out.append, link_factory=link)
    assert d.run() == 1
    assert link.calls == ["connect", "wait_healthy", "close"], link.calls
    assert "flight mode unknown" in "\n".join(out)


def _logged(tmp_path):
    p = tmp_path / "m.toml"
    p.write_text(f"[camera_feed]\nconnect = []\nlisten = ['tcp/127.0.0.1:{free_port()}']\n"
                 f"[logging]\nrrd = '{tmp_path.as_posix()}/logs/{{mission}}.rrd'\n")
    return load_config(p)


def test_a_start_that_fails_before_the_vehicle_is_up_leaves_no_flight_log(tmp_path):
    """systemd restarts a daemon whose vehicle is not up yet every RestartSec: each attempt left a small .rrd
    with nothing of a flight in it (hundreds a day). The log starts once the vehicle is healthy."""
    from companion.vehicle_link import LinkError

    link, out = FakeLink("HOLD"), []

    def connect(timeout_s):
        raise LinkError("no heartbeat from udpin://127.0.0.1:14540 within 1 s")
    link.connect = connect
    d = daemon.Daemon(_logged(tmp_path), model=Model(), out=out.append, link_factory=link)
    assert d.run() == 1
    assert "error: no heartbeat" in "\n".join(out)
    assert not (tmp_path / "logs").exists()


def test_a_flight_that_fails_says_why_in_its_flight_log(tmp_path, monkeypatch):
    """... and on the status topic as kind "error", not as an "event" (which a SITL campaign counts as noticing a
    fault, in-process trials having no such error)."""
    from rrd_read import read_rrd

    statuses = []

    class Bus(daemon.Bus):
        def status(self, stamp_ns, kind, text="", **fields):
            statuses.append((kind, text))
            super().status(stamp_ns, kind, text, **fields)
    monkeypatch.setattr(daemon, "Bus", Bus)
    link, out = FakeLink("HOLD"), []
    d = daemon.Daemon(_logged(tmp_path), model=Model(), out=out.append, link_factory=link)

    def fly():
        raise RuntimeError("a bug mid-flight")
    d._fly = fly
    assert d.run() == 1
    _, rows = read_rrd(tmp_path / "logs" / "m.rrd")
    texts = [t for r in sum(rows.values(), []) for t in (r.get("TextLog:text") or [])]
    assert "error: unexpected RuntimeError: a bug mid-flight" in texts, texts
    assert "Traceback" in "\n".join(out)
    assert [k for k, text in statuses if "a bug mid-flight" in text] == ["error"], statuses


class OnTheGround(FakeLink):
    def vehicle_in_air(self, timeout_s=3.0):
        return False

    def telemetry(self):
        return TelemetrySnapshot(flight_mode="HOLD", armed=False, in_air=False, connected=True)


def test_no_camera_frame_no_arming(tmp_path):
    """A camera feed pointed where no bridge publishes: the daemon armed, took off and hovered, silent. Now it
    waits for a frame ([link] health_timeout_s) and stops on the ground, naming the key and the endpoint."""
    p = tmp_path / "m.toml"
    port = free_port()
    p.write_text(f"[camera_feed]\nconnect = ['tcp/127.0.0.1:{port}']\n[link]\nhealth_timeout_s = 0.5\n"
                 "[logging]\nrrd = ''\n")
    link, out = OnTheGround("HOLD"), []
    d = daemon.Daemon(load_config(p), model=Model(), out=out.append, link_factory=link)
    assert d.run() == 1
    assert not {"arm", "takeoff"} & set(link.calls), link.calls
    text = "\n".join(out)
    assert (f"no camera frame on sim/f450/camera/front (via tcp/127.0.0.1:{port}) within 0.5 s ([link] "
            "health_timeout_s): not arming" in text) and "landed" not in text, text


def test_an_error_event_is_the_services_status(config, monkeypatch):
    """systemctl status showed "connected ..., healthy" while the camera was lost and the vehicle held."""
    said = []
    monkeypatch.setattr(daemon.notify, "status", said.append)
    d = daemon.Daemon(config, model=Model(), out=lambda text: None)
    d.event("camera stale: no valid frame for 0.50 s -> hover", "WARN")
    d.event("camera lost: no valid frame for 2.0 s -> hold", "ERROR")
    assert said == ["camera lost: no valid frame for 2.0 s -> hold"]
