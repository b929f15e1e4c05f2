"""The one child-process wrapper: output to a file and/or echoed with a prefix, always stopped."""
from __future__ import annotations

import itertools
import signal
import socket
import time

from experiments import processes
from experiments.processes import Process, ephemeral_ports_start, free_port

CHILD = """import signal, sys, time
if "stubborn" in sys.argv:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
print("up", flush=True)
time.sleep(60)
"""


def started(p: Process) -> bool:
    deadline = time.monotonic() + 20
    while "up" not in p.output() and p.running() and time.monotonic() < deadline:
        time.sleep(0.05)
    return "up" in p.output()


def test_output_goes_to_the_log_file_and_a_failure_is_its_exit_code(tmp_path):
    p = Process(["this_module_does_not_exist"], tmp_path / "child.log")
    assert p.wait(20) == 1 and not p.running()
    assert "No module named this_module_does_not_exist" in p.output() == (tmp_path / "child.log").read_text()


def test_echo_prefixes_each_line_and_stop_terminates_then_kills(tmp_path, capsys):
    (tmp_path / "child.py").write_text(CHILD)
    p = Process(["child"], echo="[child]", cwd=tmp_path)
    assert started(p) and p.wait(0.1) is None
    assert p.stop(10.0) == -signal.SIGTERM and not p.running()
    assert "[child] up" in capsys.readouterr().out and p.output() == "up\n"
    stubborn = Process(["child", "stubborn"], tmp_path / "stubborn.log", echo="[s]", cwd=tmp_path)
    assert started(stubborn)
    assert stubborn.stop(0.5) == -signal.SIGKILL, "SIGTERM ignored: killed after the timeout"
    assert (tmp_path / "stubborn.log").read_text() == "up\n"


def test_free_ports_lie_below_the_ephemeral_range_differ_until_bound_and_skip_held_ones(monkeypatch):
    # A port the kernel hands out for port 0 could go to an outgoing connection before the child binds it.
    low = ephemeral_ports_start()
    for kind in (socket.SOCK_STREAM, socket.SOCK_DGRAM):
        ports = [free_port(kind) for _ in range(50)]
        assert len(set(ports)) == 50 and all(processes.RAY_WORKER_PORTS_END <= p < low for p in ports)
    monkeypatch.setattr(processes, "_probes", itertools.count())
    first = free_port()
    monkeypatch.setattr(processes, "_probes", itertools.count())      # the same probe again, its port now held
    with socket.socket() as held:
        held.bind(("127.0.0.1", first))
        held.listen()
        assert free_port() != first
