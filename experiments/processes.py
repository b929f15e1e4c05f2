"""Child processes of an experiment: `python -m <module> ...` with its output kept, always stopped.

One wrapper for `sim-bridge fly`, the campaign's SITL trials and the tests: the output goes to a log file
(kept for a post-mortem) and/or is echoed line by line with a prefix (for a person watching), and ``stop``
leaves the child ended whatever state it is in; ``cpus`` keeps a child on some of this machine's CPUs (see
``cpu_groups``). The processes report to each other over Zenoh
(experiments/recorder.py); the output is for people and logs, not parsed for decisions.
"""
from __future__ import annotations

import itertools
import os
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


# A child runs as `python -c CHILD -m <module> <args>`: it asks the kernel for SIGTERM when its launcher dies
# (Linux's PR_SET_PDEATHSIG; elsewhere nothing), then runs the module as `python -m` would. A launcher killed with
# SIGKILL (a campaign, `fly`, a CI job's timeout) then leaves no bridge waiting for acks forever, nor a companion.
_CHILD = """import ctypes, os, runpy, signal, sys
try:
    ctypes.CDLL(None).prctl(1, signal.SIGTERM)
except (AttributeError, OSError):
    pass
if os.getppid() != {launcher}:
    sys.exit(128 + signal.SIGTERM)
del sys.argv[:2]
runpy.run_module(sys.argv[0], run_name="__main__", alter_sys=True)"""
RAY_WORKER_PORTS_END = 20000        # Ray's workers bind 10002-19999 unless told otherwise
_probes = itertools.count()         # free_port's probes in this process, in turn


def ephemeral_ports_start() -> int:
    """The first port the kernel hands out for port 0 (Linux's setting; elsewhere IANA's dynamic range's)."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 49152


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port free on 127.0.0.1 now (SOCK_STREAM for Zenoh's tcp, SOCK_DGRAM for MAVLink's udp), for a child
    to listen on. It lies below the ephemeral range: a port the kernel can hand out for port 0 (an outgoing
    connection, a socket bound to port 0) may be taken between this probe and the child's bind, one below it
    only by a socket that names it; and above Ray's worker ports (10002-19999 by default), which Ray's
    processes bind as they start. Each call in a process probes the next port, so two calls differ before
    either is bound; processes start their probes apart (by pid)."""
    low = ephemeral_ports_start()
    first = RAY_WORKER_PORTS_END if low > RAY_WORKER_PORTS_END + 1024 else 1024
    span = low - first
    start = os.getpid() * 997
    for _ in range(span):
        port = first + (start + next(_probes)) % span
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:                  # held (or lingering): the next one
                continue
        return port
    raise OSError(f"no free port on 127.0.0.1 in {first}-{low - 1}")


def cpu_groups(n: int) -> list[set[int]] | None:
    """This process's CPUs in ``n`` groups, one for each process of a lockstep flight (the later ones, the
    companions, get more when they do not divide); None with fewer CPUs than processes, or where the OS has no
    affinity. The groups are cut from the CPUs ordered by core, so a core's hardware threads stay in one group
    where the counts divide.
    Why: a lockstep frame goes back and forth between the bridge and the companion, each idle while the other
    works; on CPUs of their own, likely because each CPU's caches then keep one process's code and data, lockstep
    flew faster on the README's 2-core VM, though not in every quarter hour (docs/frame-to-setpoint.md). In real
    time, where neither waits for the other, it cost latency instead."""
    if not hasattr(os, "sched_getaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0), key=_core_of)
    if n < 1 or len(cpus) < n:
        return None
    return [set(cpus[len(cpus) * i // n:len(cpus) * (i + 1) // n]) for i in range(n)]


def _core_of(cpu: int) -> tuple[int, int, int]:
    """(package, core, cpu): sorted by it, a core's hardware threads are neighbours (Linux numbers a core's second
    thread far from its first); without sysfs, the CPU's number alone."""
    topology = Path(f"/sys/devices/system/cpu/cpu{cpu}/topology")
    try:
        return int((topology / "physical_package_id").read_text()), int((topology / "core_id").read_text()), cpu
    except (OSError, ValueError):
        return 0, cpu, cpu


def pin(pid: int, cpus: set[int] | None) -> None:
    """Keep a child just started on ``cpus`` (None: leave it be); set while its interpreter starts, so the threads
    it starts later inherit it."""
    if cpus:
        try:
            os.sched_setaffinity(pid, cpus)
        except OSError:                      # exited already (its output says why), or refused: it runs anywhere
            pass


class Process:
    """``python -m <args>`` (see _CHILD): stdout and stderr to ``log_path`` and/or echoed as ``<echo> <line>``.

    ``cwd`` None keeps the caller's working directory (relative paths in a user's mission stay valid); ``cpus``
    the CPUs the child (and the threads it starts) may run on, None: any."""

    def __init__(self, args: list[str], log_path: Path | None = None, echo: str | None = None,
                 cwd: Path | None = None, cpus: set[int] | None = None):
        self.args = list(args)
        self.log_path = Path(log_path) if log_path is not None else None
        self._lines: list[str] = []
        self._pump: threading.Thread | None = None
        cmd = [sys.executable, "-c", _CHILD.format(launcher=os.getpid()), "-m", *self.args]
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        if echo is None and self.log_path is not None:
            with open(self.log_path, "w") as log:         # the child keeps its own descriptor
                self.proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=cwd)
        else:
            self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                         errors="replace", env=env, cwd=cwd)
        pin(self.proc.pid, cpus)
        if self.proc.stdout is not None:
            self._pump = threading.Thread(target=self._read, args=(echo,), daemon=True)
            self._pump.start()

    def _read(self, echo: str | None) -> None:
        log = open(self.log_path, "w") if self.log_path is not None else None
        try:
            for raw in self.proc.stdout:
                line = raw.rstrip("\n")
                if log is not None:
                    log.write(raw)
                    log.flush()
                else:
                    self._lines.append(line)
                if echo is not None:                  # one write a line: print's two let another child's in between
                    sys.stdout.write(f"{echo} {line}\n")
                    sys.stdout.flush()
        finally:
            if log is not None:
                log.close()

    def output(self) -> str:
        """Everything the child printed so far."""
        if self.log_path is not None:
            try:
                return self.log_path.read_text(errors="replace")
            except FileNotFoundError:                      # the pump has not opened it yet
                return ""
        return "\n".join(self._lines) + ("\n" if self._lines else "")

    def running(self) -> bool:
        return self.proc.poll() is None

    @property
    def returncode(self) -> int | None:
        return self.proc.poll()

    def wait(self, timeout: float | None = None) -> int | None:
        """The exit code, or None if the child still runs after ``timeout`` seconds."""
        try:
            rc = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None
        self._join()
        return rc

    def stop(self, timeout: float = 10.0, sig: int = signal.SIGTERM) -> int:
        """``sig`` (SIGTERM), then SIGKILL after ``timeout`` s; returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._join()
        return self.proc.returncode

    def _join(self) -> None:
        if self._pump is not None:
            self._pump.join(5.0)                           # the rest of the output, up to EOF
