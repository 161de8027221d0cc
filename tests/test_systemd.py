"""systemd units: `systemd-analyze verify` clean, Type=notify with watchdog, least privilege."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
UNITS = ROOT / "systemd"
INSTALLED = "/opt/brakesense/.venv/bin/brakesense"
ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(
    ANALYZE is None, reason="systemd-analyze not installed on this machine"
)


def _unit(name: str) -> dict[str, dict[str, list[str]]]:
    """Unit file -> section -> key -> values (repeated keys kept in order)."""
    out: dict[str, dict[str, list[str]]] = {}
    section = None
    for raw in (UNITS / name).read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            out[section] = {}
            continue
        k, _, v = line.partition("=")
        out[section].setdefault(k, []).append(v)
    return out


def _local_copy(tmp_path: Path, name: str, extra_service_lines: str = "") -> Path:
    """The unit with ExecStart pointing at this checkout's brakesense (verify checks the binary
    exists)."""
    exe = Path(sys.executable).parent / "brakesense"
    text = (UNITS / name).read_text().replace(INSTALLED, str(exe))
    if extra_service_lines:
        text = text.replace("[Install]", extra_service_lines + "\n[Install]")
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("name", ["brakesense.service", "brakesense@.service"])
def test_unit_contents(name):
    u = _unit(name)
    unit, svc, inst = u["Unit"], u["Service"], u["Install"]
    dev = "can0" if "@" not in name else "%i"
    assert unit["BindsTo"] == [f"sys-subsystem-net-devices-{dev}.device"]
    assert f"sys-subsystem-net-devices-{dev}.device" in unit["After"][0]
    assert inst["WantedBy"] == [f"sys-subsystem-net-devices-{dev}.device"]
    assert svc["Type"] == ["notify"] and svc["NotifyAccess"] == ["main"]
    assert svc["WatchdogSec"] and svc["Restart"] == ["on-failure"]
    assert svc["ExecStart"][0].startswith(
        INSTALLED + " serve --interface socketcan --channel " + dev
    )
    for key, value in (
        ("DynamicUser", "yes"),
        ("NoNewPrivileges", "yes"),
        ("ProtectSystem", "strict"),
        ("ProtectHome", "yes"),
        ("PrivateTmp", "yes"),
        ("PrivateDevices", "yes"),
        ("RestrictAddressFamilies", "AF_CAN AF_UNIX AF_NETLINK"),
        ("CapabilityBoundingSet", ""),
        ("AmbientCapabilities", ""),
        ("RestrictRealtime", "yes"),
        ("StateDirectory", "brakesense"),
        ("PrivateUsers", "yes"),
        ("PrivateMounts", "yes"),
        ("UMask", "0077"),
    ):
        assert svc[key] == [value], key
    assert "PrivateNetwork" not in svc  # it must see the host's CAN interfaces
    assert "User" not in svc and "Group" not in svc  # never root: a transient unprivileged user


def test_template_and_plain_unit_agree():
    plain = (UNITS / "brakesense.service").read_text()
    tmpl = (UNITS / "brakesense@.service").read_text()

    def strip(t):
        return [
            line
            for line in t.replace("%i", "can0").replace("%I", "can0").splitlines()
            if line and not line.startswith("#")
        ]

    assert strip(plain) == strip(tmpl)


@needs_analyze
@pytest.mark.parametrize(
    "name,arg",
    [
        ("brakesense.service", "brakesense.service"),
        ("brakesense@.service", "brakesense@can0.service"),
    ],
)
def test_systemd_analyze_verify(tmp_path, name, arg):
    _local_copy(tmp_path, name)
    r = subprocess.run(
        [ANALYZE, "verify", f"./{arg}"], cwd=tmp_path, capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr
    problems = [line for line in r.stderr.splitlines() if "brakesense" in line]
    assert problems == [], r.stderr  # verify reports unknown or bad settings as warnings only


@needs_analyze
def test_realtime_drop_in_verifies(tmp_path):
    extra = "\n".join(
        line
        for line in (UNITS / "realtime.conf").read_text().splitlines()
        if line and not line.startswith(("#", "["))
    )
    _local_copy(tmp_path, "brakesense.service", extra)
    r = subprocess.run(
        [ANALYZE, "verify", "./brakesense.service"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0 and not [
        line for line in r.stderr.splitlines() if "brakesense" in line
    ], r.stderr
    assert "LimitRTPRIO=50" in extra and "--realtime" in extra


@needs_analyze
def test_security_exposure_is_low(tmp_path):
    _local_copy(tmp_path, "brakesense.service")
    r = subprocess.run(
        [ANALYZE, "security", "--offline=yes", "./brakesense.service"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    if (
        r.returncode != 0
        and "offline" in (r.stderr + r.stdout).lower()
        and "unrecognized" in r.stderr.lower()
    ):
        pytest.skip("systemd-analyze security --offline not supported by this systemd")
    last = [line for line in (r.stdout + r.stderr).splitlines() if "Overall exposure level" in line]
    assert last, r.stdout + r.stderr
    level = float(last[-1].split(":")[-1].split()[0])
    # 0.9 "SAFE" with systemd 252; what is left needs the host's CAN devices
    assert level <= 1.0, last[-1]
