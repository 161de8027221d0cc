"""systemd integration without dependencies: sd_notify over ``$NOTIFY_SOCKET``, watchdog interval,
realtime.

``Type=notify`` units get ``READY=1`` once the service is receiving, ``WATCHDOG=1`` from the loop
itself (at half of ``WatchdogSec``: a stuck loop stops pinging and systemd restarts the service),
``STATUS=...`` once a second and ``STOPPING=1`` on shutdown. Outside systemd every call is a no-op.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import socket

log = logging.getLogger(__name__)


class Notifier:
    def __init__(self, environ: dict | None = None) -> None:
        env = os.environ if environ is None else environ
        addr = env.get("NOTIFY_SOCKET") or ""
        self.addr: str | None = None
        self.sock: socket.socket | None = None
        if addr:
            self.addr = "\0" + addr[1:] if addr.startswith("@") else addr
            try:
                # non-blocking: the live loop sends STATUS= once a second; a notify socket nobody
                # reads (its queue holds net.unix.max_dgram_qlen datagrams, 10 by default) must drop
                # notifications, never stall the 1 ms loop
                self.sock = socket.socket(
                    socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC | socket.SOCK_NONBLOCK
                )
            except OSError as exc:
                log.warning(
                    "NOTIFY_SOCKET set but no AF_UNIX socket (%s); systemd notifications off", exc
                )
        usec = env.get("WATCHDOG_USEC")
        pid = env.get("WATCHDOG_PID")
        self.watchdog_s: float | None = None
        if usec and (not pid or pid == str(os.getpid())):
            try:
                self.watchdog_s = int(usec) / 1e6
            except ValueError:
                log.warning("ignoring WATCHDOG_USEC=%r", usec)
        self._warned = False

    @property
    def enabled(self) -> bool:
        return self.sock is not None

    @property
    def ping_interval_s(self) -> float | None:
        return None if self.watchdog_s is None else self.watchdog_s / 2.0

    def notify(self, *lines: str) -> bool:
        if self.sock is None:
            return False
        try:
            self.sock.sendto("\n".join(lines).encode(), self.addr)
            return True
        except OSError as exc:
            if not self._warned:
                log.warning("sd_notify to %r failed: %s", self.addr, exc)
                self._warned = True
            return False

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1", *([f"STATUS={status}"] if status else []))

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")

    def stopping(self, status: str = "stopping") -> bool:
        return self.notify("STOPPING=1", f"STATUS={status}")

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


def enable_realtime(priority: int = 50, lock_memory: bool = False) -> list[str]:
    """SCHED_FIFO for the calling thread (and threads it starts later); ``lock_memory``: also lock
    the pages mapped now (``mlockall(MCL_CURRENT)``; not MCL_FUTURE, which would make later
    allocations fail at the memlock limit). Returns the problems (empty: all done)."""
    problems = []
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        problems.append(
            f"cannot set SCHED_FIFO priority {priority} ({exc}); grant CAP_SYS_NICE or LimitRTPRIO"
        )
    if lock_memory:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            if libc.mlockall(1) != 0:  # MCL_CURRENT
                problems.append(
                    f"mlockall failed ({os.strerror(ctypes.get_errno())}); raise LimitMEMLOCK"
                )
        except OSError as exc:
            problems.append(f"mlockall unavailable ({exc})")
    return problems
