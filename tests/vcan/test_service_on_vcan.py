"""brakesense serve on real SocketCAN (vcan), with can-utils as independent peers.

These run inside tools/vcan-vm.sh's guest (about 20x slower than the host, more on a loaded host):
they check function, not timing. Processes are waited on by what they report (serve's READY=1 and
STATUS= rx counts over a notify socket), frames are compared keyed by CAN ID and data time, never by
arrival order across IDs or by wall-clock gaps, and E2E is checked with an implementation
independent of brakesense's (tests/e2e_check.py: cantools + crccheck).
"""

import json
import subprocess
import sys
import time
from collections import Counter

import pytest
from e2e_check import IndependentE2E
from traffic import LOG

from brakesense.io.logs import read_frames
from brakesense.io.recorder import iter_messages
from brakesense.replay.job import ReplayOptions, replay_file
from brakesense.service.config import load_config

pytestmark = pytest.mark.vcan

CLI = [sys.executable, "-m", "brakesense.cli"]
CFG = load_config()
OUTPUT_IDS = set(CFG.output.ids.values())  # every frame brakesense sends, from its configuration
# live loop / bus health: live only
STATUS_IDS = {
    CFG.output.ids["BS_Status"],
    CFG.output.ids["BS_Diag"],
}


@pytest.fixture(scope="module")
def traffic_log():
    assert LOG.is_file(), (
        "tests/data/vcan/run.log is missing: .venv/bin/python tests/vcan/traffic.py"
    )
    return LOG


def n_frames(log) -> int:
    return sum(1 for _ in read_frames(log))


def play(log) -> None:
    subprocess.run(["canplayer", "-I", str(log), "vcan0=can0"], check=True, timeout=300)


def e2e_checked(frames) -> IndependentE2E:
    check = IndependentE2E(CFG.output.ids)
    for can_id, data in frames:
        ok, _ = check.check(can_id, data)
        assert ok, (hex(can_id), data.hex())
    return check


def test_canplayer_in_serve_estimates_candump_out(traffic_log, tmp_path, serve, candump):
    svc = serve()
    dump = candump(tmp_path / "out.log")
    play(traffic_log)
    svc.wait_received(n_frames(traffic_log))
    assert svc.stop() == 0, svc.log_text()
    sent = [
        (d["id"], bytes.fromhex(d["data"]), d["t_us"])
        for _, _, d in iter_messages(svc.recording(), {"/can/tx"})
    ]
    dump.wait_for(len(sent))
    captured = dump.stop()
    assert captured and {f.can_id for f in captured} <= OUTPUT_IDS
    # every frame on the bus has a right CRC and counts +1 per transmission of its ID
    check = e2e_checked((f.can_id, f.data) for f in captured)
    assert check.report.counter_jumps == 0, check.report.counters
    # what candump saw is exactly what the service recorded as sent, ID by ID (SocketCAN delivered
    # every frame)
    assert Counter((f.can_id, f.data) for f in captured) == Counter(
        (i, data) for i, data, _ in sent
    )
    # ... and the estimates agree with an offline replay of the same log (the live data time is the
    # kernel's receive time, so ticks fall slightly differently: compare values, not bits)
    dec = {
        CFG.output.ids["BS_Mass"]: IndependentE2E(CFG.output.ids).messages[
            CFG.output.ids["BS_Mass"]
        ]
    }
    mass_id = CFG.output.ids["BS_Mass"]
    live_mass = [
        v["Mass"]
        for v in (
            dec[mass_id].decode(f.data, decode_choices=False)
            for f in captured
            if f.can_id == mass_id
        )
        if v["MassValid"] == 1
    ]
    off = replay_file(str(traffic_log), ReplayOptions(out_dir=str(tmp_path / "replay")))
    assert live_mass and off.estimates["mass_kg"] == pytest.approx(live_mass[-1], rel=0.005)
    assert live_mass[-1] == pytest.approx(1900.0, rel=0.01)
    # replaying the service's own recording gives what it sent, keyed by (data time, ID): every
    # estimate frame the live loop sent has the same signals offline (the E2E bytes may differ where
    # a lagging live loop left cycles out and renumbered its counter)
    recording = svc.recording()
    again = replay_file(str(recording), ReplayOptions(out_dir=str(tmp_path / "replay2")))
    assert again is not None
    replayed = {
        (d["t_us"], d["id"]): bytes.fromhex(d["data"])
        for _, _, d in iter_messages(
            tmp_path / "replay2" / f"{recording.stem}.replay.mcap", {"/can/tx"}
        )
    }
    live_est = [(t, i, data) for i, data, t in sent if i not in STATUS_IDS]
    assert live_est
    # on the 10 ms cycle of the data timeline: a loop that lags may leave cycles out (then the gap
    # is a multiple of 10 ms), never sends off the grid (the guest is too slow for wall-clock
    # timing: benchmarks/ measure timing)
    mass_t = [t for t, i, _ in live_est if i == mass_id]
    gaps = {b - a for a, b in zip(mass_t, mass_t[1:])}
    assert len(mass_t) > 50 and gaps and all(g > 0 and g % 10_000 == 0 for g in gaps), sorted(gaps)
    for t, i, data in live_est:
        assert (t, i) in replayed, (t, hex(i))
        assert payload(replayed[(t, i)]) == payload(data), (t, hex(i))


def payload(data: bytes) -> bytes:
    """A frame's bytes without its E2E fields (byte 0: CRC, low nibble of byte 1: alive counter)."""
    return bytes([data[1] & 0xF0]) + data[2:]


def test_replay_to_vcan_in_real_time_and_monitor(traffic_log, tmp_path, serve):
    """`replay --to` plays a log onto SocketCAN like canplayer; serve estimates, `monitor` decodes.
    (The simulator's own `--to` is the same player, tested on a virtual bus in the default tier:
    simulating in the emulated guest would only cost a minute.)"""
    svc = serve(record=False)
    err, out_path = tmp_path / "monitor.err", tmp_path / "monitor.jsonl"
    # files: an unread pipe would block the monitor
    with (
        err.open("w") as fh,
        out_path.open("w") as out_fh,
    ):
        mon = subprocess.Popen(
            [*CLI, "monitor", "--interface", "socketcan", "--channel", "vcan0", "--json"],
            stdout=out_fh,
            stderr=fh,
            text=True,
        )
    end = time.monotonic() + svc.deadline_s
    while "monitor ready" not in err.read_text():
        assert mon.poll() is None and time.monotonic() < end, err.read_text()
        time.sleep(0.2)
    subprocess.run(
        [*CLI, "replay", str(traffic_log), "--to", "socketcan:vcan0", "--speed", "1"],
        check=True,
        timeout=600,
        capture_output=True,
    )
    svc.wait_received(n_frames(traffic_log))
    assert svc.stop() == 0, svc.log_text()
    mon.terminate()
    assert mon.wait(svc.deadline_s) == 0, err.read_text()
    lines = [json.loads(line) for line in out_path.read_text().splitlines() if line.startswith("{")]
    names = {line.get("name") for line in lines}
    assert {"BS_Mass", "BS_Mu", "BS_BrakeForce"} <= names
    assert all(line["crc_ok"] for line in lines)
    masses = [
        d["signals"]["Mass"]
        for d in lines
        if d.get("name") == "BS_Mass" and d["signals"].get("MassValid") == 1
    ]
    assert masses and masses[-1] == pytest.approx(1900.0, rel=0.01)


def test_kernel_filters_keep_foreign_ids_out_and_outputs_use_configured_ids(
    traffic_log, tmp_path, serve, candump
):
    svc = serve(record=False)
    dump = candump(tmp_path / "all.log", "vcan0")
    # foreign traffic the service must never see: the kernel filters it out, so serve's receive
    # count is the log's frames exactly (the 300 foreign frames never reach its socket)
    subprocess.run(
        ["cangen", "vcan0", "-I", "555", "-L", "8", "-g", "1", "-n", "300"], check=True, timeout=300
    )
    play(traffic_log)
    n = n_frames(traffic_log)
    svc.wait_received(n)
    # two more STATUS= (once a second): a foreign frame let through would show in rx
    time.sleep(2.0)
    assert svc.count("rx") == n and svc.count("kernel_drops") == 0, svc.status
    assert svc.stop() == 0, svc.log_text()
    dump.wait_for(300 + n)
    on_bus = dump.stop()
    assert sum(f.can_id == 0x555 for f in on_bus) == 300  # they were on the bus
    inputs = {f.can_id for f in read_frames(traffic_log)}
    sent_ids = {f.can_id for f in on_bus} - {0x555} - inputs
    assert sent_ids == OUTPUT_IDS  # brakesense transmits only its configured IDs, and all of them


def test_interface_down_and_up_the_service_stays_and_resumes(traffic_log, tmp_path, serve, candump):
    svc = serve("--wait", record=False)
    subprocess.run(["ip", "link", "set", "vcan0", "down"], check=True)
    svc.wait_status(lambda st: "receive failing" in st or "DOWN" in st, "the link going down")
    assert svc.running(), "serve exited when the interface went down"
    subprocess.run(["ip", "link", "set", "vcan0", "up"], check=True)
    # it reopens with a backoff of at most 30 s (serve's own bound): play the log until serve takes
    # frames
    dump = candump(tmp_path / "after.log")
    end = time.monotonic() + svc.deadline_s + 30.0
    while True:
        play(traffic_log)
        if svc.wait_status(lambda st: svc.count("rx") > 0, "", 2.0 + svc.slowness, fail=False):
            break
        assert time.monotonic() < end, f"serve took no frame after the link came back: {svc.status}"
    # the play that showed it was back may have started before the reopen (its first frames lost):
    # one whole log more, so at least a log's worth of frames is taken after the reopen
    play(traffic_log)
    svc.wait_received(n_frames(traffic_log))
    assert svc.running()
    assert svc.stop() == 0, svc.log_text()
    assert any(f.can_id == CFG.output.ids["BS_Mass"] for f in dump.stop()), svc.log_text()


def tc(*args: str) -> None:
    done = subprocess.run(["tc", *args], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, f"tc {' '.join(args)}: {done.stderr.strip()}"


def test_full_send_buffer_loses_frames_counted_reports_and_resumes(
    traffic_log, tmp_path, serve, candump
):
    """A transmit queue that takes no more frames, as a controller's full TX FIFO: a plugged qdisc
    of four frames on vcan0, after which the kernel answers ENOBUFS. Each frame that cannot go out
    is counted (tx_errors), serve reports the fault (FAULT, "send failing", one log line for the
    episode) and keeps running, and sends again as soon as the queue drains."""
    svc = serve(record=False)
    play(traffic_log)
    svc.wait_received(n_frames(traffic_log))
    # plugged from the start; 4 CAN frames of 16 bytes, then every send fails. The bus is silent
    # now, so data time follows the wall clock and serve keeps sending its cycles.
    tc("qdisc", "add", "dev", "vcan0", "root", "plug", "limit", "64")
    try:
        svc.wait_status(lambda st: "send failing" in st, "the full send buffer")
        assert svc.status.startswith("fault"), svc.status
        assert "No buffer space" in svc.status, svc.status  # ENOBUFS, as the kernel says it
        assert svc.running()
        tx_before = svc.count("tx")
        svc.wait_status(lambda st: svc.count("tx_errors") >= 10, "10 frames lost")
        assert svc.count("tx") == tx_before  # nothing goes out while the queue is full
    finally:
        tc("qdisc", "change", "dev", "vcan0", "root", "plug", "release_indefinite")
    svc.wait_status(
        lambda st: "send failing" not in st and svc.count("tx") > tx_before, "sending again"
    )
    lost = svc.count("tx_errors")  # final: a frame went out since (STATUS= comes once a second)
    tc("qdisc", "del", "dev", "vcan0", "root")
    dump = candump(tmp_path / "after.log")
    play(traffic_log)
    svc.wait_received(2 * n_frames(traffic_log))
    assert svc.running()
    assert svc.count("tx_errors") == lost  # nothing lost once the queue drained
    assert svc.stop() == 0, svc.log_text()
    assert any(f.can_id == CFG.output.ids["BS_Mass"] for f in dump.stop()), svc.log_text()
    # one line when the episode starts and one when it ends, not one per lost frame
    lines = svc.log_text().splitlines()
    starts = [line for line in lines if "fails: " in line and "(episode " in line]
    assert len(starts) == 1 and "No buffer space" in starts[0], lines
    assert sum("fails: over after" in line for line in lines) == 1, lines


def test_cangen_flood_service_keeps_working(traffic_log, tmp_path, serve, candump):
    svc = serve(record=False)
    # 20000 wheel-speed frames of random bytes back to back; -p: wait when the send queue is full
    # (ENOBUFS) instead of giving up, so all of them go out
    flood = subprocess.run(
        ["cangen", "vcan0", "-I", "0D0", "-L", "8", "-g", "0", "-p", "1000", "-n", "20000"],
        timeout=900,
    )
    assert flood.returncode == 0
    assert svc.running(), svc.log_text()
    dump = candump(tmp_path / "after.log")
    play(traffic_log)
    svc.wait_received(20000 + n_frames(traffic_log))  # taken, or counted as dropped by the kernel
    assert svc.stop() == 0
    assert any(f.can_id == CFG.output.ids["BS_Mass"] for f in dump.stop())
    assert "stopped" in svc.log_text()


def test_a_local_node_sending_on_our_ids_is_foreign_and_silences_us(traffic_log, tmp_path, serve):
    """cangen on this host sending random bytes on BS_Mu's ID (a babbling node; python-can marks a
    frame made on this host is_rx False, so that flag cannot mean "our own echo"): another node on
    brakesense's IDs, the fail-silent rule holds transmission, serve keeps running."""
    svc = serve(record=False)
    flood = subprocess.run(
        ["cangen", "vcan0", "-I", "3A1", "-L", "8", "-g", "5", "-n", "40"], timeout=300
    )
    assert flood.returncode == 0
    svc.wait_status(lambda st: "another node sends on" in st, "the foreign sender on 0x3a1")
    assert svc.running(), svc.log_text()
    assert svc.stop() == 0
    assert "another node sends on brakesense's output IDs: ID 0x3a1" in svc.log_text()


def test_controller_error_frames_are_counted_bus_off_reported_and_recovered(tmp_path, serve):
    """Error frames as a CAN controller's driver sends them (cansend with CAN_ERR_FLAG): bus-off is
    reported (ServiceState FAULT, `bus BUS_OFF` in STATUS=), a controller restart ends it, serve
    keeps running."""
    svc = serve(record=False)
    subprocess.run(["cansend", "vcan0", "20000040#0000000000000000"], check=True)  # CAN_ERR_BUSOFF
    svc.wait_status(lambda st: "BUS_OFF" in st, "bus-off")
    assert svc.status.startswith("fault")
    # CAN_ERR_RESTARTED
    subprocess.run(["cansend", "vcan0", "20000100#0000000000000000"], check=True)
    svc.wait_status(
        lambda st: "BUS_OFF" not in st and svc.count("frame_errors") >= 2, "the restart"
    )
    assert svc.running()
    assert svc.stop() == 0
    assert "CAN bus error state: BUS_OFF" in svc.log_text()
