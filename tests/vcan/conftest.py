"""Real-SocketCAN tests. Run them with `tools/vcan-vm.sh .venv/bin/python -m pytest -q -m vcan` (boots a
guest kernel with vcan where the host has none), or with `-m vcan` directly on a Linux host with vcan0/vcan1.

A vcan test never skips for want of an interface: a missing vcan0 is a failure that says how to run them."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

VCAN = ("vcan0", "vcan1")


def _has(ifc: str) -> bool:
    return Path(f"/sys/class/net/{ifc}").exists()


@pytest.fixture(scope="session", autouse=True)
def vcan_interfaces():
    missing = [i for i in VCAN if not _has(i)]
    if missing:
        pytest.fail(f"no {', '.join(missing)} here: run `tools/vcan-vm.sh .venv/bin/python -m pytest -q -m vcan`")
    for tool in ("candump", "cansend", "canplayer", "cangen"):
        if shutil.which(tool) is None:
            pytest.fail(f"{tool} not found: install Debian's can-utils")
    return VCAN


@pytest.fixture
def brakesense_cmd():
    """Command prefix that runs the brakesense CLI of this checkout."""
    return [sys.executable, "-m", "brakesense.cli"]


def run(cmd, **kw):
    return subprocess.run(cmd, capture_output=True, text=True, **kw)
