"""dbc/brakesense.dbc: what an automotive engineer checks in a DBC before putting it on a bus."""

import os
import subprocess
from pathlib import Path

import cantools
import pytest

from brakesense.service.codec import DEFAULT_DBC, crc8_sae_j1850, signal_layout

ROOT = Path(__file__).resolve().parent.parent
LINK = ROOT / "dbc" / "brakesense.dbc"
SENSOR_MSGS = {
    "SAS_SteeringAngle",
    "ESC_WheelSpeeds",
    "ESC_VehicleSpeed",
    "ESC_Brake",
    "ACU_Kinematics",
    "SUS_Deflection",
}
OUTPUT_MSGS = {"BS_Mass", "BS_Mu", "BS_BrakeForce", "BS_WheelLoad", "BS_Status", "BS_Diag"}


@pytest.fixture(scope="module")
def db():
    # strict: no overlapping signals
    return cantools.database.load_file(str(DEFAULT_DBC), strict=True)


def test_dbc_dir_is_a_relative_symlink_to_the_packaged_file():
    assert LINK.is_symlink()
    target = os.readlink(LINK)
    assert not os.path.isabs(target)  # works from any clone location
    assert LINK.resolve() == DEFAULT_DBC.resolve()
    tracked = subprocess.run(
        ["git", "ls-files", "-s", "dbc/brakesense.dbc"], cwd=ROOT, capture_output=True, text=True
    )
    if tracked.returncode == 0 and tracked.stdout.strip():
        assert tracked.stdout.split()[0] == "120000"  # git stores it as a symlink, not a copy


def test_messages_and_ids(db):
    names = {m.name for m in db.messages}
    assert names == SENSOR_MSGS | OUTPUT_MSGS
    for m in db.messages:
        assert not m.is_extended_frame and 0 < m.frame_id <= 0x7FF, m.name
        assert m.length == 8, m.name
        assert m.cycle_time and m.cycle_time > 0, f"{m.name}: GenMsgCycleTime"
        assert m.comment, f"{m.name}: comment"
        assert m.senders, f"{m.name}: transmitter"
    ids = {m.name: m.frame_id for m in db.messages}
    # sensor frames have higher priority (lower IDs) than brakesense's own frames
    assert max(ids[n] for n in SENSOR_MSGS) < min(ids[n] for n in OUTPUT_MSGS)
    assert {
        db.get_message_by_name(n).cycle_time for n in OUTPUT_MSGS - {"BS_Status", "BS_Diag"}
    } == {10}
    assert db.get_message_by_name("BS_Status").cycle_time == 100
    assert db.get_message_by_name("BS_Diag").cycle_time == 100


def test_signals_units_ranges_and_sna(db):
    for m in db.messages:
        for s in m.signals:
            lay = signal_layout(s, m.length)
            raw_min = -(1 << (s.length - 1)) if s.is_signed else 0
            raw_max = (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1
            assert s.minimum is not None and s.maximum is not None, f"{m.name}.{s.name}: range"
            # the range is representable
            assert raw_min * s.scale + s.offset <= s.minimum + 1e-9, f"{m.name}.{s.name}"
            assert raw_max * s.scale + s.offset >= s.maximum - 1e-9, f"{m.name}.{s.name}"
            # SNA lies outside the range, so receivers drop it
            if s.choices and lay.sna_raw is not None:
                sna_phys = lay.sna_raw * s.scale + s.offset
                assert not (s.minimum <= sna_phys <= s.maximum), (
                    f"{m.name}.{s.name}: SNA inside the range"
                )
            # friction is dimensionless
            if (
                s.length > 1
                and s.name
                not in (
                    "CRC",
                    "AliveCounter",
                    "Mode",
                    "ServiceState",
                    "RecorderState",
                    "InputStale",
                    "InputFaults",
                    "LateTicks",
                    "FramesDropped",
                    "ErrorFrames",
                    "BusState",
                )
                and not s.name.startswith("Mu_")
            ):
                assert s.unit, f"{m.name}.{s.name}: unit"
            assert s.byte_order == "little_endian"


def test_sensor_resolutions_and_ranges(db):
    def sig(m, s):
        return db.get_message_by_name(m).get_signal_by_name(s)

    w = sig("ESC_WheelSpeeds", "WhlSpd_FL")
    assert (w.scale, w.unit, w.minimum, w.maximum) == (0.01, "km/h", 0, 500)
    a = sig("SAS_SteeringAngle", "SteerWhlAngle")
    assert (
        a.is_signed and (a.scale, a.unit) == (0.1, "deg") and a.minimum <= -720 and a.maximum >= 720
    )
    p = sig("ESC_Brake", "BrkPress_Master")
    assert (p.scale, p.unit) == (0.1, "bar") and p.maximum >= 250
    assert sig("ESC_Brake", "BrkSwitch").length == 1
    for s in ("LongAccel", "LatAccel", "YawRate"):
        assert sig("ACU_Kinematics", s).is_signed
    d = sig("SUS_Deflection", "Defl_FL")
    assert d.unit == "mm" and d.scale <= 0.1
    assert sig("SUS_Deflection", "Defl_FL").comment


def test_output_frames_carry_e2e(db):
    data_ids = set()
    for name in OUTPUT_MSGS:
        m = db.get_message_by_name(name)
        crc = m.get_signal_by_name("CRC")
        cnt = m.get_signal_by_name("AliveCounter")
        assert (crc.start, crc.length) == (0, 8)
        assert (cnt.start, cnt.length, cnt.maximum) == (8, 4, 14)
        data_ids.add(m.dbc.attributes["BS_E2E_DataID"].value)
    assert len(data_ids) == len(OUTPUT_MSGS)  # one data ID per message
    mode = db.get_message_by_name("BS_Mass").get_signal_by_name("Mode")
    from brakesense.estimation.pipeline import Mode

    assert {int(k): str(v) for k, v in mode.choices.items()} == {m.value: m.name for m in Mode}


def test_crc_polynomial_is_documented_and_matches_check_value():
    text = DEFAULT_DBC.read_text()
    assert "CRC-8/SAE-J1850" in text and "0x1D" in text and "0x4B" in text
    assert crc8_sae_j1850(b"123456789") == 0x4B  # the catalogue check value of CRC-8/SAE-J1850


def test_package_data_includes_the_dbc():
    # hatchling packages brakesense/ with its data; the DBC must be a real file there (not a link)
    assert DEFAULT_DBC.is_file() and not DEFAULT_DBC.is_symlink()
