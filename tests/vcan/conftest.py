"""Real-SocketCAN tests. Run them with `bash tools/vcan-vm.sh` (boots a guest kernel with vcan where the host
has none; its default command runs this folder only), or with `python -m pytest -q -n 0 -m vcan tests/vcan`
directly on a Linux host with vcan0/vcan1.

A vcan test never skips for want of an interface: a missing vcan0 is a failure that says how to run them.
Nothing here assumes how fast the machine is: processes are waited on by what they report (serve's READY=1
over a notify socket), with deadlines scaled by how long this machine takes to import brakesense."""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

VCAN = ("vcan0", "vcan1")
CLI = [sys.executable, "-m", "brakesense.cli"]


def _has(ifc: str) -> bool:
    return Path(f"/sys/class/net/{ifc}").exists()


@pytest.fixture(scope="session", autouse=True)
def vcan_interfaces():
    missing = [i for i in VCAN if not _has(i)]
    if missing:
        pytest.fail(f"no {', '.join(missing)} here: run `bash tools/vcan-vm.sh`")
    for tool in ("candump", "cansend", "canplayer", "cangen"):
        if shutil.which(tool) is None:
            pytest.fail(f"{tool} not found: install Debian's can-utils")
    return VCAN


@pytest.fixture(scope="session")
def slowness() -> float:
    """Seconds this machine takes to start a Python process that imports what `serve` imports (0.5-1 s on
    the host, 10-20 s in the emulated guest, more when the host is loaded): every deadline is a multiple."""
    t0 = time.monotonic()
    subprocess.run([sys.executable, "-c", "import brakesense.service.cli, onnxruntime, cantools, can"], check=True)
    took = time.monotonic() - t0
    print(f"\nvcan: starting Python with brakesense's imports took {took:.1f} s here")
    return max(took, 0.5)


class Serve:
    """`brakesense serve` on a vcan interface, started and waited for like systemd does (Type=notify)."""

    def __init__(self, tmp_path: Path, slowness: float, *extra: str, channel: str = "vcan0",
                 record: bool = True) -> None:
        self.log_path = tmp_path / "serve.log"
        self.rec = tmp_path / "rec"
        self.slowness = slowness
        self.status = ""
        sock_dir = Path(tempfile.mkdtemp(prefix="bs-notify-"))  # TMPDIR: a tmpfs in the guest (no 9p sockets)
        self.sock_path = sock_dir / "notify"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(self.sock_path))
        env = dict(os.environ, NOTIFY_SOCKET=str(self.sock_path))
        with self.log_path.open("w") as log:
            self.proc = subprocess.Popen([*CLI, "serve", "--interface", "socketcan", "--channel", channel,
                                          *(["--record", str(self.rec)] if record else []), *extra],
                                         stdout=log, stderr=subprocess.STDOUT, env=env)
        self.deadline_s = 30.0 + 8.0 * slowness
        self._wait_ready()

    def _notifications(self, deadline_s: float):
        """The sd_notify datagrams serve sends, until the deadline or its exit."""
        end = time.monotonic() + deadline_s
        self.sock.settimeout(0.5)
        while time.monotonic() < end and self.proc.poll() is None:
            try:
                lines = self.sock.recv(65536).decode().split("\n")
            except TimeoutError:
                continue
            for line in lines:
                if line.startswith("STATUS="):
                    self.status = line[7:]
            yield lines

    def _wait_ready(self) -> None:
        for lines in self._notifications(self.deadline_s):
            if "READY=1" in lines:
                return
        self.proc.kill()
        pytest.fail(f"serve sent no READY=1 within {self.deadline_s:.0f} s:\n{self.log_text()}")

    def wait_status(self, ok, what: str, deadline_s: float | None = None, fail: bool = True) -> bool:
        """Until ``ok(STATUS text)`` holds for serve's STATUS= (sent once a second); False (or a test failure
        with ``fail``) when it does not within the deadline."""
        deadline = self.deadline_s if deadline_s is None else deadline_s
        for _ in self._notifications(deadline):
            if self.status and ok(self.status):
                return True
        if not fail:
            return False
        pytest.fail(f"serve's STATUS= never showed {what} within {deadline:.0f} s; last STATUS={self.status}\n"
                    f"{self.log_text()}")

    def wait_received(self, n: int) -> None:
        """Until serve has taken ``n`` frames off the bus or counted them dropped by the kernel (a slow machine
        works through the kernel's receive queue long after the sender is done)."""
        def taken(status: str) -> bool:
            return status_count(status, "rx") + status_count(status, "kernel_drops") >= n

        self.wait_status(taken, f"{n} frames taken", self.deadline_s + 0.5 * self.slowness * max(n / 100.0, 1.0))

    def count(self, key: str) -> int:
        """A counter of the last STATUS= (``rx``, ``tx``, ``kernel_drops``, ...)."""
        return status_count(self.status, key)

    def log_text(self) -> str:
        return self.log_path.read_text()

    def running(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> int:
        self.proc.terminate()
        try:
            return self.proc.wait(self.deadline_s)
        finally:
            self.sock.close()
            shutil.rmtree(self.sock_path.parent, ignore_errors=True)

    def recording(self) -> Path:
        return sorted(self.rec.glob("*.mcap"))[0]


def status_count(status: str, key: str) -> int:
    """A counter of serve's STATUS= text (``rx=123 ...``), 0 when absent."""
    m = re.search(rf"\b{key}=(\d+)", status)
    return int(m.group(1)) if m else 0


@pytest.fixture
def serve(tmp_path, slowness):
    started: list[Serve] = []

    def start(*extra: str, channel: str = "vcan0", record: bool = True) -> Serve:
        s = Serve(tmp_path, slowness, *extra, channel=channel, record=record)
        started.append(s)
        return s

    yield start
    for s in started:
        if s.running():
            s.proc.kill()


class Candump:
    """candump -L into a file, started before traffic and stopped with SIGTERM (candump handles it; SIGINT
    may be ignored in a background job)."""

    def __init__(self, path: Path, spec: str, slowness: float) -> None:
        self.path = path
        self.fh = path.open("w")
        self.proc = subprocess.Popen(["candump", "-L", spec], stdout=self.fh)
        time.sleep(min(0.2 * slowness, 5.0))  # candump is C: it has its socket open long before this

    def stop(self) -> Path:
        self.proc.terminate()
        self.proc.wait(30)
        self.fh.close()
        return self.path


@pytest.fixture
def candump(slowness):
    def start(path: Path, spec: str = "vcan0,3A0:7F0") -> Candump:
        return Candump(path, spec, slowness)

    return start


def run(cmd, **kw):
    return subprocess.run(cmd, capture_output=True, text=True, **kw)
