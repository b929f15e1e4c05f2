"""The one child-process wrapper: output to a file and/or echoed with a prefix, always stopped."""
from __future__ import annotations

import signal
import time

from experiments.processes import Process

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
