"""What the daemon tells systemd and the console: sd_notify without libsystemd (READY, WATCHDOG, STOPPING and
STATUS over $NOTIFY_SOCKET) and its console lines.

Under systemd (Type=notify, WatchdogSec=) the daemon says when it is ready and pets the watchdog from its
control loop, so a hung pipeline gets the service restarted. Outside systemd every sd_notify call is a no-op.
"""
from __future__ import annotations

import logging
import os
import socket
import sys
from typing import Callable

log = logging.getLogger(__name__)


SYSLOG_PRIORITY = {"CRITICAL": 2, "ERROR": 3, "WARN": 4, "WARNING": 4}   # journald's "<N>" prefixes; others: info


def to_journal() -> bool:
    """Whether stdout is the journal's stream (systemd sets $JOURNAL_STREAM to its device:inode)."""
    dev, _, inode = os.environ.get("JOURNAL_STREAM", "").partition(":")
    try:
        st = os.fstat(sys.stdout.fileno())
        return (st.st_dev, st.st_ino) == (int(dev), int(inode))
    except (OSError, ValueError, AttributeError):     # not set, not numbers, no stdout
        return False


def leveled(text: str, level: str) -> str:
    """``text`` as a console line of ``level``: under the journal with its priority prefix (so `journalctl -p
    warning` shows the WARN and ERROR events), elsewhere as it is."""
    priority = SYSLOG_PRIORITY.get(level)
    return f"<{priority}>{text}" if priority is not None and to_journal() else text


class _Priority(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        record.priority = f"<{SYSLOG_PRIORITY.get(record.levelname, 6)}>"
        return True


def console(prefix: str) -> Callable[[str], None]:
    """Print "prefix: text" lines, each in one write (print()'s separate newline let two threads' lines merge),
    and log records the same way; a line of ``leveled`` keeps its priority prefix first, as journald reads it."""
    journal = to_journal()
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr,
                        format=("%(priority)s" if journal else "") + f"{prefix}: %(name)s: %(message)s")
    if journal:
        for handler in logging.getLogger().handlers:
            handler.addFilter(_Priority())

    def write(text: str) -> None:
        priority = ""
        if text.startswith("<") and text[2:3] == ">" and text[1:2].isdigit():
            priority, text = text[:3], text[3:]
        print(f"{priority}{prefix}: {text}\n", end="", flush=True)
    return write


def passenger(out: Callable[[str], None]) -> Callable[[str], None]:
    """The console is a passenger: one that fails (a journal gone, a closed pipe) must not skip the safe end of
    a flight or the close of its links."""
    def write(text: str) -> None:
        try:
            out(text)
        except (OSError, ValueError):       # ValueError: a closed file
            pass
    return write


def _address() -> str | bytes | None:
    addr = os.environ.get("NOTIFY_SOCKET", "")
    if not addr:
        return None
    if addr.startswith("@"):
        return b"\0" + addr[1:].encode()          # abstract namespace
    return addr


def notify(message: str) -> bool:
    """Send one sd_notify datagram; True if sent. Failure is logged, never raised: it must not stop a flight."""
    addr = _address()
    if addr is None:
        return False
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
            s.connect(addr)
            s.sendall(message.encode())
        return True
    except OSError as e:
        log.warning("sd_notify to %r failed: %s", os.environ.get("NOTIFY_SOCKET"), e)
        return False


def ready(status: str | None = None) -> bool:
    return notify("READY=1" + (f"\nSTATUS={status}" if status else ""))


def watchdog() -> bool:
    return notify("WATCHDOG=1")


def stopping(status: str | None = None) -> bool:
    return notify("STOPPING=1" + (f"\nSTATUS={status}" if status else ""))


def status(text: str) -> bool:
    return notify(f"STATUS={text.replace(chr(10), ' ')}")


def watchdog_interval_s() -> float | None:
    """How often to pet the watchdog (half of WatchdogSec, as sd_watchdog_enabled advises); None if off.

    $WATCHDOG_PID, when set, must be this process: a child must not pet its parent's watchdog.
    """
    usec = os.environ.get("WATCHDOG_USEC", "")
    pid = os.environ.get("WATCHDOG_PID", "")
    if not usec:
        return None
    if pid and pid != str(os.getpid()):
        return None
    try:
        v = int(usec)
    except ValueError:
        log.warning("ignoring WATCHDOG_USEC=%r: not an integer", usec)
        return None
    return v / 2e6 if v > 0 else None
