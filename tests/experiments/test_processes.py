"""The one child-process wrapper: output to a file and/or echoed with a prefix, always stopped."""
from __future__ import annotations

import itertools
import os
import signal
import socket
import sys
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


def test_cpu_groups_split_this_process_cpus_into_disjoint_groups_of_whole_cores(monkeypatch):
    monkeypatch.setattr(processes.os, "sched_getaffinity", lambda pid: {4, 1, 2, 3, 0})
    monkeypatch.setattr(processes, "_core_of", lambda cpu: (0, cpu, cpu))      # one hardware thread a core
    assert processes.cpu_groups(2) == [{0, 1}, {2, 3, 4}]         # the later groups (companions) get more
    assert processes.cpu_groups(5) == [{0}, {1}, {2}, {3}, {4}]
    assert processes.cpu_groups(1) == [{0, 1, 2, 3, 4}]
    assert processes.cpu_groups(6) is None, "fewer CPUs than processes: no pinning"
    # two threads a core, numbered as Linux does: core 0 is CPUs 0 and 2, core 1 CPUs 1 and 3
    monkeypatch.setattr(processes.os, "sched_getaffinity", lambda pid: {0, 1, 2, 3})
    monkeypatch.setattr(processes, "_core_of", lambda cpu: (0, cpu % 2, cpu))
    assert processes.cpu_groups(2) == [{0, 2}, {1, 3}]
    monkeypatch.delattr(processes.os, "sched_getaffinity")
    assert processes.cpu_groups(2) is None, "no affinity on this OS: no pinning"


PRINT_CPUS = """import os, threading
print(sorted(os.sched_getaffinity(0)), flush=True)
t = threading.Thread(target=lambda: print(sorted(os.sched_getaffinity(0)), flush=True))
t.start(); t.join()
"""


def test_a_pinned_child_and_the_threads_it_starts_run_only_on_its_cpus(tmp_path):
    (tmp_path / "cpus.py").write_text(PRINT_CPUS)
    one = min(os.sched_getaffinity(0))
    p = Process(["cpus"], tmp_path / "pinned.log", cwd=tmp_path, cpus={one})
    assert p.wait(20) == 0, p.output()
    assert p.output() == f"[{one}]\n[{one}]\n"
    free = Process(["cpus"], tmp_path / "free.log", cwd=tmp_path)
    assert free.wait(20) == 0 and free.output() == f"{sorted(os.sched_getaffinity(0))}\n" * 2


def test_two_echoed_children_never_print_into_each_others_lines(tmp_path, capsys):
    (tmp_path / "chatty.py").write_text("import sys\nfor i in range(20000):\n    print(sys.argv[1] * 20)\n")
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)              # threads switch often: a line written in two parts gets split
    try:
        kids = [Process(["chatty", c], echo=f"[{c}]", cwd=tmp_path) for c in "ab"]
        assert all(k.wait(30) == 0 for k in kids)
        for k in kids:
            k._pump.join(10)
    finally:
        sys.setswitchinterval(interval)
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 40000
    assert all(line in ("[a] " + "a" * 20, "[b] " + "b" * 20) for line in lines), \
        next(line for line in lines if line not in ("[a] " + "a" * 20, "[b] " + "b" * 20))


def test_children_end_with_their_launcher_even_when_it_is_killed(tmp_path):
    """kill -9 of a campaign or of `sim-bridge fly` left its bridge (waiting for acks forever) and companion."""
    import subprocess

    (tmp_path / "child.py").write_text(CHILD)
    launcher = subprocess.Popen([sys.executable, "-c", f"""import sys, time
sys.path.insert(0, {str(processes.ROOT)!r})
from experiments.processes import Process
p = Process(["child"], {str(tmp_path / "child.log")!r}, cwd={str(tmp_path)!r})
print(p.proc.pid, flush=True)
time.sleep(60)
"""], stdout=subprocess.PIPE, text=True)
    child = int(launcher.stdout.readline())
    deadline = time.monotonic() + 20
    while "up" not in (tmp_path / "child.log").read_text() and time.monotonic() < deadline:
        time.sleep(0.05)
    launcher.kill()
    launcher.wait()

    def alive() -> bool:                    # a zombie nobody reaps (a container's init may not) has ended too
        try:
            return open(f"/proc/{child}/stat").read().rsplit(")", 1)[1].split()[0] not in "ZX"
        except (FileNotFoundError, ProcessLookupError):
            return False

    deadline = time.monotonic() + 10
    while alive() and time.monotonic() < deadline:
        time.sleep(0.05)
    if alive():
        os.kill(child, signal.SIGKILL)
        raise AssertionError("the child outlived its killed launcher")
