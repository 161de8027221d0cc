"""Real-SocketCAN tests. Run them with `bash tools/vcan-vm.sh` (boots a guest kernel with vcan where
the host has none; its default command runs this folder only), or with `python -m pytest -q -n 0 -m
vcan tests/vcan` directly on a Linux host with vcan0/vcan1.

A vcan test never skips for want of an interface: a missing vcan0 is a failure that says how to run
them. Nothing here assumes how fast the machine is: processes are waited on by what they report
(serve's READY=1 over a notify socket), with deadlines scaled by how long this machine takes to
import brakesense."""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from brakesense.io.logs import read_frames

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
    """Seconds this machine takes to start a Python process that imports what `serve` imports (0.5-1
    s on the host, 10-20 s in the emulated guest, more when the host is loaded): every deadline is a
    multiple."""
    t0 = time.monotonic()
    subprocess.run(
        [sys.executable, "-c", "import brakesense.commands.serve, onnxruntime, cantools, can"],
        check=True,
    )
    took = time.monotonic() - t0
    print(f"\nvcan: starting Python with brakesense's imports took {took:.1f} s here")
    return max(took, 0.5)


class Serve:
    """`brakesense serve` on a vcan interface, started and waited for like systemd does
    (Type=notify). A thread drains the notify socket all the time (an unread socket would fill up),
    keeping the last STATUS=."""

    def __init__(
        self,
        tmp_path: Path,
        slowness: float,
        *extra: str,
        channel: str = "vcan0",
        record: bool = True,
    ) -> None:
        self.log_path = tmp_path / "serve.log"
        self.rec = tmp_path / "rec"
        self.slowness = slowness
        self.deadline_s = 30.0 + 8.0 * slowness
        self.status = ""
        self.ready = threading.Event()
        self._changed = threading.Condition()
        # TMPDIR: the guest's tmpfs (not 9p)
        self._sock_dir = Path(tempfile.mkdtemp(prefix="bs-notify-"))
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(self._sock_dir / "notify"))
        self.sock.settimeout(0.2)
        env = dict(os.environ, NOTIFY_SOCKET=str(self._sock_dir / "notify"))
        with self.log_path.open("w") as log:
            self.proc = subprocess.Popen(
                [
                    *CLI,
                    "serve",
                    "--interface",
                    "socketcan",
                    "--channel",
                    channel,
                    *(["--record", str(self.rec)] if record else []),
                    *extra,
                ],
                stdout=log,
                stderr=subprocess.STDOUT,
                env=env,
            )
        self._drain = threading.Thread(target=self._read_notifications, daemon=True)
        self._drain.start()
        if not self.wait_status(lambda _: self.ready.is_set(), "READY=1", fail=False):
            self.close()
            pytest.fail(f"serve sent no READY=1 within {self.deadline_s:.0f} s:\n{self.log_text()}")

    def _read_notifications(self) -> None:
        while True:
            try:
                lines = self.sock.recv(65536).decode().split("\n")
            except TimeoutError:
                if self.proc.poll() is not None:
                    return
                continue
            except OSError:  # closed
                return
            with self._changed:
                for line in lines:
                    if line.startswith("STATUS="):
                        self.status = line[7:]
                    elif line == "READY=1":
                        self.ready.set()
                self._changed.notify_all()

    def wait_status(
        self, ok, what: str, deadline_s: float | None = None, fail: bool = True
    ) -> bool:
        """Until ``ok(STATUS text)`` holds for serve's STATUS= (sent once a second); False (or a
        test failure with ``fail``) when it does not within the deadline or serve exits."""
        end = time.monotonic() + (self.deadline_s if deadline_s is None else deadline_s)
        with self._changed:
            while not ok(self.status):
                left = end - time.monotonic()
                if left <= 0 or (self.proc.poll() is not None and not self._drain.is_alive()):
                    break
                self._changed.wait(min(left, 0.5))
            else:
                return True
        if fail:
            pytest.fail(
                f"serve's STATUS= never showed {what} within the deadline; last "
                f"STATUS={self.status}\n{self.log_text()}"
            )
        return False

    def wait_received(self, n: int) -> None:
        """Until serve has taken ``n`` frames off the bus or counted them dropped by the kernel (a
        slow machine works through the kernel's receive queue long after the sender is done). The
        deadline grows with n (the guest takes 2-50 ms per frame) up to 15 minutes."""

        def taken(status: str) -> bool:
            return status_count(status, "rx") + status_count(status, "kernel_drops") >= n

        self.wait_status(
            taken,
            f"{n} frames taken",
            min(self.deadline_s + 0.05 * self.slowness * max(n / 10.0, 1.0), 900.0),
        )

    def count(self, key: str) -> int:
        """A counter of the last STATUS= (``rx``, ``tx``, ``kernel_drops``, ...)."""
        return status_count(self.status, key)

    def log_text(self) -> str:
        return self.log_path.read_text()

    def running(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> int:
        """SIGTERM, as systemd stops it; its exit code. The last STATUS= stays in ``status``."""
        self.proc.terminate()
        try:
            return self.proc.wait(self.deadline_s)
        finally:
            self._drain.join(5)
            self.close()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(30)
        self.sock.close()
        shutil.rmtree(self._sock_dir, ignore_errors=True)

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
        s.close()


# passes candump's output filter (3A0:7F0); neither an input nor an output of brakesense
PROBE_ID = 0x3AC


class Candump:
    """candump -L into a file. Ready once a probe frame it was sent shows up in the file; stopped
    (SIGTERM, which candump handles; SIGINT may be ignored in a background job) only after the
    frames a test expects are in the file, so nothing it has not written yet is lost."""

    def __init__(self, path: Path, spec: str, deadline_s: float) -> None:
        self.path = path
        self.deadline_s = deadline_s
        self.fh = path.open("w")
        self.proc = subprocess.Popen(["candump", "-L", spec], stdout=self.fh)
        end = time.monotonic() + deadline_s
        while f"{PROBE_ID:03X}#" not in path.read_text():
            if self.proc.poll() is not None or time.monotonic() > end:
                self.proc.kill()
                pytest.fail(f"candump {spec} did not start within {deadline_s:.0f} s")
            subprocess.run(["cansend", spec.split(",")[0], f"{PROBE_ID:03X}#"], check=True)
            time.sleep(0.2)

    def frames(self):
        return [f for f in read_frames(self.path) if f.can_id != PROBE_ID]

    def wait_for(self, n: int) -> None:
        """Until the file holds ``n`` frames besides the probes."""
        end = time.monotonic() + self.deadline_s
        while len(self.frames()) < n and time.monotonic() < end:
            time.sleep(0.2)

    def stop(self) -> list:
        """Stop candump; the frames it wrote, without the probes."""
        self.proc.terminate()
        self.proc.wait(30)
        self.fh.close()
        return self.frames()


@pytest.fixture
def candump(slowness):
    def start(path: Path, spec: str = "vcan0,3A0:7F0") -> Candump:
        return Candump(path, spec, 30.0 + 8.0 * slowness)

    return start


def run(cmd, **kw):
    return subprocess.run(cmd, capture_output=True, text=True, **kw)
