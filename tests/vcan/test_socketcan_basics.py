"""The kernel side brakesense relies on: python-can's socketcan bus, kernel filters, can-utils as
peers."""

import subprocess
import time

import can
import pytest

pytestmark = pytest.mark.vcan


def test_python_can_socketcan_roundtrip_between_two_sockets():
    with (
        can.Bus(interface="socketcan", channel="vcan0") as tx,
        can.Bus(interface="socketcan", channel="vcan0") as rx,
    ):
        for i in range(50):
            tx.send(
                can.Message(arbitration_id=0x100 + i, data=bytes([i] * 8), is_extended_id=False)
            )
        got = [rx.recv(5.0) for _ in range(50)]
    assert [m.arbitration_id for m in got] == [0x100 + i for i in range(50)]
    assert all(m.channel == "vcan0" for m in got)


def test_kernel_receive_filters_pass_only_listed_ids():
    filters = [{"can_id": 0x1A0, "can_mask": 0x7FF, "extended": False}]
    with (
        can.Bus(interface="socketcan", channel="vcan0", can_filters=filters) as rx,
        can.Bus(interface="socketcan", channel="vcan0") as tx,
    ):
        for arb in (0x123, 0x1A0, 0x456, 0x1A0):
            tx.send(can.Message(arbitration_id=arb, data=b"\x01", is_extended_id=False))
        got = []
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            m = rx.recv(0.3)
            if m is None:
                break
            got.append(m.arbitration_id)
    assert got == [0x1A0, 0x1A0]


def test_candump_sees_what_python_can_sends(tmp_path):
    log = tmp_path / "dump.log"
    with log.open("w") as fh:
        dump = subprocess.Popen(["candump", "-L", "-n", "3", "vcan1"], stdout=fh)
        time.sleep(1.0)  # the emulated guest is slow to start candump
        with can.Bus(interface="socketcan", channel="vcan1") as tx:
            for i in range(3):
                tx.send(
                    can.Message(arbitration_id=0x7E0, data=bytes([i, 0xAA]), is_extended_id=False)
                )
        dump.wait(timeout=20)
    lines = log.read_text().split()
    assert lines.count("vcan1") == 3
    assert "7E0#00AA" in lines and "7E0#02AA" in lines
