"""The systemd units (verified by systemd-analyze where it exists) and sd_notify over a real socket."""
import configparser
import os
import shutil
import socket
import subprocess
from pathlib import Path

import pytest

from companion import notify

UNITS = Path(__file__).resolve().parents[2] / "systemd"
HARDENING = {"NoNewPrivileges": "yes", "ProtectSystem": "strict", "ProtectHome": "yes", "PrivateTmp": "yes",
             "DynamicUser": "yes", "Restart": "on-failure"}


def unit(name: str) -> configparser.ConfigParser:
    p = configparser.ConfigParser(strict=False, interpolation=None)
    p.optionxform = str
    p.read(UNITS / name)
    return p


@pytest.mark.parametrize("name", ["companion.service", "sim-bridge.service"])
def test_required_keys(name):
    svc = unit(name)["Service"]
    for k, v in HARDENING.items():
        assert svc.get(k) == v, f"{name}: {k} should be {v}"
    assert svc["StateDirectory"] and svc["LogsDirectory"]
    assert svc["ExecStart"].startswith("/opt/gatepilot/.venv/bin/")
    assert "--mission /etc/gatepilot/mission.toml" in svc["ExecStart"]
    assert unit(name)["Install"]["WantedBy"] == "multi-user.target"


def test_companion_is_a_watched_notify_service():
    svc = unit("companion.service")["Service"]
    assert svc["Type"] == "notify" and svc["NotifyAccess"] == "main"
    assert svc["WatchdogSec"].rstrip("s").isdigit() and int(svc["WatchdogSec"].rstrip("s")) > 0
    assert svc["ExecStart"].split()[:2] == ["/opt/gatepilot/.venv/bin/companion", "run"]
    assert "sim-bridge.service" in unit("companion.service")["Unit"]["After"]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed (apt-get install systemd)")
def test_systemd_analyze_verify(tmp_path):
    # The program lives under /opt only once installed: verify a copy that runs /bin/true with the same
    # arguments, and check separately that the missing program is the only complaint about the original.
    copies = []
    for name in ("companion.service", "sim-bridge.service"):
        text = (UNITS / name).read_text()
        lines = [("ExecStart=/bin/true " + ln.split(None, 1)[1] if ln.startswith("ExecStart=") else ln)
                 for ln in text.splitlines()]
        (tmp_path / name).write_text("\n".join(lines) + "\n")
        copies.append(str(tmp_path / name))
    r = subprocess.run(["systemd-analyze", "verify", *copies], capture_output=True, text=True, timeout=60)
    ours = [ln for ln in (r.stdout + r.stderr).splitlines() if "companion" in ln or "sim-bridge" in ln]
    assert r.returncode == 0 and not ours, r.stdout + r.stderr
    r = subprocess.run(["systemd-analyze", "verify", str(UNITS / "companion.service")],
                       capture_output=True, text=True, timeout=60)
    ours = [ln for ln in (r.stdout + r.stderr).splitlines() if "companion.service" in ln]
    assert all("/opt/gatepilot/.venv/bin/companion" in ln and "not executable" in ln for ln in ours), ours


# --- sd_notify ------------------------------------------------------------------------------------------

@pytest.fixture
def receiver(tmp_path, monkeypatch):
    path = str(tmp_path / "notify.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.settimeout(2.0)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    yield s
    s.close()


def test_notify_ready_watchdog_stopping_status(receiver):
    assert notify.ready("flying M0")
    assert receiver.recv(4096) == b"READY=1\nSTATUS=flying M0"
    assert notify.watchdog()
    assert receiver.recv(4096) == b"WATCHDOG=1"
    assert notify.status("gate 3\nof 8")
    assert receiver.recv(4096) == b"STATUS=gate 3 of 8"
    assert notify.stopping()
    assert receiver.recv(4096) == b"STOPPING=1"


def test_notify_abstract_namespace(monkeypatch):
    name = f"gatepilot-test-{os.getpid()}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        s.bind(b"\0" + name.encode())
        s.settimeout(2.0)
        monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
        assert notify.ready()
        assert s.recv(4096) == b"READY=1"


def test_notify_without_socket_is_a_no_op(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert notify.ready() is False
    assert notify.watchdog() is False


def test_notify_dead_socket_is_reported_not_raised(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "nobody-listens.sock"))
    assert notify.watchdog() is False
    assert "sd_notify" in caplog.text


def test_watchdog_interval(monkeypatch):
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    assert notify.watchdog_interval_s() is None
    monkeypatch.setenv("WATCHDOG_USEC", "10000000")
    assert notify.watchdog_interval_s() == pytest.approx(5.0)
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert notify.watchdog_interval_s() == pytest.approx(5.0)
    monkeypatch.setenv("WATCHDOG_PID", "1")
    assert notify.watchdog_interval_s() is None, "another process's watchdog"
    monkeypatch.delenv("WATCHDOG_PID")
    monkeypatch.setenv("WATCHDOG_USEC", "soon")
    assert notify.watchdog_interval_s() is None


@pytest.mark.parametrize("name", ["companion.service", "sim-bridge.service"])
def test_units_are_hardened_and_keep_bad_missions_from_a_restart_loop(name):
    svc = unit(name)["Service"]
    for k, v in {"IPAddressAllow": "localhost", "IPAddressDeny": "any", "ProtectProc": "invisible",
                 "ProcSubset": "pid", "UMask": "0077", "PrivateUsers": "yes", "DevicePolicy": "closed",
                 "CapabilityBoundingSet": "", "RestartPreventExitStatus": "2"}.items():
        assert svc.get(k) == v, f"{name}: {k} should be {v!r}"
    text = (UNITS / name).read_text()
    assert "SystemCallFilter=@system-service" in text and "SystemCallFilter=~@privileged @resources" in text
    assert f"Environment=HOME=%S/{svc['StateDirectory']}\n" in text, "a writable home: the state directory"


def test_restart_prevent_status_is_the_exit_code_for_a_bad_mission(tmp_path):
    """Both CLIs exit 2 for a mission they refuse, the status the units do not restart on."""
    import sys

    bad = tmp_path / "bad.toml"
    bad.write_text("[gatting]\n")
    for argv in (["-m", "companion", "check"], ["-m", "sim_bridge", "run"]):
        r = subprocess.run([sys.executable, *argv, "--mission", str(bad)], capture_output=True, text=True,
                           timeout=60, cwd=UNITS.parent)
        assert r.returncode == 2 and str(bad) in r.stderr, (argv, r.stdout + r.stderr)


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed (apt-get install systemd)")
@pytest.mark.parametrize("name", ["companion.service", "sim-bridge.service"])
def test_exposure_level_at_most_1_3(name):
    import re

    r = subprocess.run(["systemd-analyze", "security", "--offline=true", str(UNITS / name)],
                       capture_output=True, text=True, timeout=60)
    m = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?)", r.stdout + r.stderr)
    if m is None and "offline" in r.stderr:
        pytest.skip(f"this systemd-analyze cannot analyse unit files offline: {r.stderr.strip()[:200]}")
    assert m, r.stdout + r.stderr
    assert float(m.group(1)) <= 1.3, r.stdout


def test_under_the_journal_warn_and_error_lines_carry_their_priority(tmp_path):
    """journald reads a "<N>" line prefix as the line's priority: `journalctl -p warning` showed nothing, as
    every line was info. Only when stdout is the journal's stream ($JOURNAL_STREAM): a console stays plain."""
    import sys

    script = ("import logging; from companion import notify\n"
              "out = notify.console('companion')\n"
              "out(notify.leveled('camera lost -> hold', 'ERROR')); out(notify.leveled('camera stale', 'WARN'))\n"
              "out(notify.leveled('take-off done', 'INFO')); out('vehicle healthy')\n"
              "logging.getLogger('companion.vehicle_link').warning('MAVSDK: Sending message failed')\n")
    for journal in (True, False):
        stdout, stderr = tmp_path / f"out{journal}", tmp_path / f"err{journal}"
        with open(stdout, "w") as o, open(stderr, "w") as e:
            st = os.fstat(o.fileno())
            env = {**os.environ, "JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}" if journal else ""}
            subprocess.run([sys.executable, "-c", script], stdout=o, stderr=e, env=env, cwd=UNITS.parent,
                           check=True, timeout=60)
        want = [("<3>", "camera lost -> hold"), ("<4>", "camera stale"), ("", "take-off done"), ("", "vehicle healthy")]
        assert stdout.read_text().splitlines() == [f"{pre * journal}companion: {text}" for pre, text in want]
        logged = "companion: companion.vehicle_link: MAVSDK: Sending message failed\n"
        assert stderr.read_text() == "<4>" * journal + logged
