"""Issue 8, live: bus faults (interface missing / lost, bus-off, error-passive, send buffer full),
recording faults (a real SIGKILL, disk full, unwritable directory), bus safety on a live bus
(foreign frames on our IDs, own echoes, listen-only, only configured IDs), the live path under 100 %
bus load, and running without root.

Faults are injected with a python-can ``BusABC`` subclass that fails on cue (:class:`FakeBus`) and
with the ``virtual`` interface."""

import errno
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest
from simcache import simulated
from test_reliability import RUN, estimates, flood

from brakesense.estimation import ConstantFriction, Estimator
from brakesense.io.logs import read_frames
from brakesense.io.recorder import McapRecorder, iter_messages
from brakesense.live.loop import LiveService
from brakesense.service.config import load_config
from brakesense.service.core import run_frames
from brakesense.service.frames import Frame, candump_line, frame_to_message
from brakesense.service.health import (
    CAN_ERR_BUSOFF,
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_RX_WARNING,
    CAN_ERR_CRTL_TX_PASSIVE,
    CAN_ERR_RESTARTED,
    BusState,
    KernelDrops,
    socket_drops,
)
from brakesense.service.outputs import OutputDecoder, RecorderState, ServiceState
from brakesense.sim.traffic import sensor_frames

ROOT = Path(__file__).resolve().parent.parent
MU = 0.8


@pytest.fixture(scope="module")
def cfg():
    return load_config()


@pytest.fixture(scope="module")
def frames(cfg):
    return sensor_frames(simulated(RUN), cfg)


@pytest.fixture(scope="module")
def model_dir():
    """A friction model in a world-readable directory (the unprivileged-user test reads it too)."""
    from test_friction import make_friction_onnx, random_weights

    d = Path(tempfile.mkdtemp(prefix="bs-faults-"))
    d.chmod(0o755)
    make_friction_onnx(d / "friction.onnx", random_weights(7))
    (d / "friction.onnx").chmod(0o644)
    yield d
    shutil.rmtree(d, ignore_errors=True)


class FakeBus(can.BusABC):
    """A bus that fails on cue: ``recv`` raises while ``recv_fail()`` is true, ``send`` while
    ``send_fail(n)`` is true for the n-th call; ``echo`` ("rx": loop sent frames back like
    udp_multicast, "own": with is_rx False like SocketCAN's receive_own_messages)."""

    def __init__(self, msgs=(), echo=None, recv_fail=None, send_fail=None, on_send_fail=None, **kw):
        super().__init__(channel="fake", **kw)
        self.rx: deque = deque(msgs)
        self.sent: list = []
        self.send_calls = 0
        self.echo = echo
        self.recv_fail = recv_fail or (lambda: False)
        self.send_fail = send_fail or (lambda n: False)
        self.on_send_fail = on_send_fail
        self.closed = False

    def _recv_internal(self, timeout):
        if self.recv_fail():
            time.sleep(0.002)
            raise can.CanOperationError("Failed to receive: Network is down", errno.ENETDOWN)
        if self.rx:
            return self.rx.popleft(), True
        time.sleep(min(timeout or 0.0, 0.001))
        return None, True

    def send(self, msg, timeout=None):
        self.send_calls += 1
        if self.send_fail(self.send_calls):
            if self.on_send_fail is not None:
                self.on_send_fail()
            raise can.CanOperationError(
                "Failed to transmit: No buffer space available", errno.ENOBUFS
            )
        self.sent.append(msg)
        if self.echo:
            m = can.Message(
                timestamp=msg.timestamp,
                arbitration_id=msg.arbitration_id,
                data=bytes(msg.data),
                is_extended_id=msg.is_extended_id,
                is_rx=self.echo == "rx",
            )
            self.rx.appendleft(m)  # comes straight back, ahead of the traffic still queued

    def shutdown(self):
        self.closed = True
        super().shutdown()


class FakeNotifier:
    """Collects what the service tells systemd."""

    ping_interval_s = None

    def __init__(self):
        self.msgs: list[str] = []

    def notify(self, *lines):
        self.msgs.append("\n".join(lines))
        return True

    def ready(self, status=""):
        return self.notify("READY=1", f"STATUS={status}")

    def watchdog(self):
        return self.notify("WATCHDOG=1")

    def status(self, text):
        return self.notify(f"STATUS={text}")

    def stopping(self, status="stopping"):
        return self.notify("STOPPING=1", f"STATUS={status}")


def start(svc) -> threading.Thread:
    th = threading.Thread(target=svc.run, daemon=True)
    th.start()
    return th


def wait_until(cond, timeout=120.0, step=0.005):  # a bound for a loaded machine, not an expectation
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise TimeoutError("condition not reached")
        time.sleep(step)


def msgs_of(frames, stamp=None):
    out = []
    for f in frames:
        m = frame_to_message(f)
        if stamp is not None:
            m.timestamp = stamp(f)
        out.append(m)
    return out


def decoded(cfg, sent):
    dec = OutputDecoder(cfg)
    return [d for d in (dec.decode(f) for f in sent) if d is not None]


def episode_logs(caplog, text):
    starts = [r for r in caplog.records if text in r.getMessage() and "episode" in r.getMessage()]
    ends = [r for r in caplog.records if text in r.getMessage() and "over after" in r.getMessage()]
    return starts, ends


# --- interface missing at start
# ---------------------------------------------------------------------------
def _env(**extra):
    env = dict(os.environ, PYTHONPATH=str(ROOT), **extra)
    if "NOTIFY_SOCKET" not in extra:
        env.pop("NOTIFY_SOCKET", None)
    return env


@pytest.mark.parametrize("iface,channel", [("socketcan", "nosuchcan7"), ("nosuchbus", "x")])
def test_missing_interface_at_start_is_one_line_exit_2(model_dir, iface, channel):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "brakesense.cli",
            "serve",
            "--interface",
            iface,
            "--channel",
            channel,
            "--friction-model",
            str(model_dir / "friction.onnx"),
        ],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and lines[0].startswith(
        "brakesense serve: error: cannot open CAN interface"
    ), r.stderr
    assert "Traceback" not in r.stderr and f"{iface}:{channel}" in lines[0]


def test_missing_interface_under_systemd_waits_with_backoff_and_reports(model_dir, tmp_path):
    sock_path = str(tmp_path / "notify.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(sock_path)
    srv.settimeout(300)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "brakesense.cli",
            "serve",
            "--interface",
            "nosuchbus",
            "--channel",
            "x",
            "--friction-model",
            str(model_dir / "friction.onnx"),
        ],
        env=_env(NOTIFY_SOCKET=sock_path),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    msgs = []
    try:
        while sum("next try in" in m for m in msgs) < 4:
            msgs.append(srv.recv(4096).decode())
        assert proc.poll() is None  # still up, waiting
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(300)
        while not any("STOPPING=1" in m for m in msgs):
            msgs.append(srv.recv(4096).decode())
    finally:
        if proc.poll() is None:
            proc.kill()
        srv.close()
    err = proc.stderr.read()
    assert rc == 0, err
    waits = [m for m in msgs if "next try in" in m]
    delays = [float(m.split("next try in ")[1].split(" s")[0]) for m in waits]
    # exponential
    assert delays[:4] == [0.2, 0.5, 1.0, 2.0] or delays[:4] == [0.25, 0.5, 1.0, 2.0], delays
    assert all(m.startswith("STATUS=waiting for CAN interface nosuchbus:x") for m in waits)
    # systemd's start timeout is pushed out
    assert sum("EXTEND_TIMEOUT_USEC=" in m for m in msgs) >= 4
    assert not any(m.startswith("READY=1") for m in msgs)
    assert sum("not available" in ln for ln in err.splitlines()) == 1  # logged once, not per retry


def test_interface_appearing_later_is_picked_up(cfg, frames):
    tries = []

    def factory():
        tries.append(time.monotonic())
        if len(tries) <= 4:
            from brakesense.errors import ConfigError

            raise ConfigError("cannot open CAN interface fake:x (No such device)")
        return FakeBus(msgs_of(frames[:300]))

    note = FakeNotifier()
    svc = LiveService(
        cfg,
        bus_factory=factory,
        ann=ConstantFriction(MU),
        wall_clock_stamps=False,
        notifier=note,
        wait_for_bus=True,
        backoff_s=0.02,
    )
    th = start(svc)
    wait_until(lambda: svc.received == 300)
    svc.stop()
    th.join(10)
    # the backoff doubles: the delays the service announces to systemd (EXTEND_TIMEOUT_USEC = delay
    # + 10 s), and the waits between tries are never shorter (a loaded machine only makes them
    # longer)
    delays = [
        int(m.split("=")[1]) / 1e6 - 10.0 for m in note.msgs if m.startswith("EXTEND_TIMEOUT_USEC=")
    ]
    assert delays == pytest.approx([0.02, 0.04, 0.08, 0.16])
    assert len(tries) == 5 and np.all(np.diff(tries) >= 0.999 * np.array(delays))
    assert any(m.startswith("READY=1") for m in note.msgs) and svc.sent > 100


# --- interface lost while running
# ---------------------------------------------------------------------------
def _play_realtime_with_one_outage(
    svc: LiveService, frames: list[Frame], outage: dict[str, bool], buses: list[FakeBus]
) -> list[str]:
    """Real-time traffic stamped with the wall clock onto the newest bus; after 0.4 s the link fails
    (frames meanwhile are lost) until the service has failed to receive 3 times, said so in its
    status and 0.4 s have passed (longer on a loaded machine: the phases follow what the service
    did, not the clock); then 0.5 s more traffic. Returns the (at most 3) status texts that
    reported the outage while it lasted."""
    status_during: list[str] = []
    t0, f0 = time.time(), frames[0].t_us
    out_since = back_at = None
    for f in frames:
        while (f.t_us - f0) * 1e-6 > time.time() - t0:
            time.sleep(0.001)
        now = time.time()
        if out_since is None and now - t0 > 0.4:
            outage["on"], out_since = True, now
        if outage["on"]:
            if "receive failing" in (text := svc.status_text()) and len(status_during) < 3:
                status_during.append(text)
            if (
                svc.rx_errors >= 3 and status_during and now - out_since >= 0.4
            ) or now - out_since > 120:
                outage["on"], back_at = False, f.t_us
            continue
        if back_at is not None and f.t_us - back_at > 500_000:
            break
        m = frame_to_message(f)
        m.timestamp = now
        buses[-1].rx.append(m)
    return status_during


def _assert_recording_went_on_through_the_outage(path: Path, svc: LiveService) -> None:
    health = [d for _, _, d in iter_messages(path, {"/brakesense/health"})]
    down = [d["t_us"] for d in health if d["bus_state"] == "DOWN"]
    assert down and health[-1]["bus_state"] == "ERROR_ACTIVE"
    # data time followed the clock, estimates were recorded
    rx_t = [f.t_us for f in read_frames(path) if isinstance(f, Frame)]
    gap_start = max(t for t in rx_t if t < min(down))
    est_t = [t for _, t, _ in iter_messages(path, {"/brakesense/estimate"})]
    assert sum(1 for t in est_t if gap_start * 1000 + 100e6 < t < gap_start * 1000 + 300e6) > 150
    events = [d for _, _, d in iter_messages(path, {"/brakesense/events"})]
    assert [e["state"] for e in events if e["event"] == "rx_failed"] == ["start", "end"]
    assert svc.received == sum(1 for _ in rx_t)


@pytest.mark.parametrize("reopen", [False, True])
def test_interface_lost_while_running_stays_up_reports_and_resumes(
    cfg, frames, tmp_path, caplog, reopen
):
    caplog.set_level(logging.INFO, logger="brakesense")
    c = cfg.with_(silence_timeout_ms=50.0)
    outage = {"on": False}
    buses = []

    def make():
        b = FakeBus(recv_fail=lambda: outage["on"])
        buses.append(b)
        return b

    rec = McapRecorder(tmp_path / "rec", replace(c.record, flush_ms=20.0)).start()
    note = FakeNotifier()
    kw = {"bus_factory": make} if reopen else {"bus": make(), "apply_filters": False}
    svc = LiveService(
        c,
        ann=ConstantFriction(MU),
        recorder=rec,
        notifier=note,
        backoff_s=0.02,
        backoff_max_s=0.1,
        **kw,
    )
    th = start(svc)
    status_during = _play_realtime_with_one_outage(svc, frames, outage, buses)
    try:
        wait_until(lambda: not buses[-1].rx)
        time.sleep(0.2)
        assert th.is_alive()  # the daemon stayed up
    finally:
        svc.stop()
        th.join(10)
        rec.stop()
    starts, ends = episode_logs(caplog, "receiving on socketcan:can0 fails")
    assert len(starts) == 1 and len(ends) == 1  # once per episode, not per failed recv
    # backoff 0.02, 0.04, 0.08, 0.1 s: the outage lasted until 3 failed receives; several of them
    # against one log line is the point
    assert svc.rx_errors >= 3
    assert status_during and all("receive failing" in s for s in status_during)
    assert not svc.core.link_down and svc.core.bus_state == BusState.ERROR_ACTIVE  # resumed
    if reopen:
        assert len(buses) >= 2 and svc.reopens >= 1 and buses[0].closed
    _assert_recording_went_on_through_the_outage(rec.files[0], svc)


# --- bus-off / error-passive
# --------------------------------------------------------------------------------
def _err(t_us, cls, d1=0):
    return Frame(t_us, cls, bytes([0, d1, 0, 0, 0, 0, 0, 0]), is_error=True)


def test_bus_off_and_error_passive_are_reported_once_and_recover(cfg, frames, caplog):
    caplog.set_level(logging.INFO, logger="brakesense")
    errs = [
        _err(t, CAN_ERR_CRTL, CAN_ERR_CRTL_TX_PASSIVE) for t in range(1_000_000, 1_500_000, 25_000)
    ]
    errs += [_err(1_500_000 + k, CAN_ERR_BUSOFF) for k in range(3)]
    errs += [_err(1_800_000, CAN_ERR_RESTARTED)]
    errs += [_err(2_500_000, CAN_ERR_CRTL, CAN_ERR_CRTL_RX_WARNING)]
    # bus-off: the controller hears nothing
    off_bus = [f for f in frames if not 1_500_000 <= f.t_us < 1_800_000]
    out = run_frames(sorted(off_bus + errs, key=lambda f: f.t_us), cfg, ann=ConstantFriction(MU))
    rows = decoded(cfg, out)
    diag = {r.t_us: r.values for r in rows if r.name == "BS_Diag"}
    status = {r.t_us: r.values for r in rows if r.name == "BS_Status"}

    def at(t0, t1):
        return [(diag[t]["BusState"], status[t]["ServiceState"]) for t in diag if t0 < t < t1]

    assert set(at(0, 1_000_000)) == {(BusState.ERROR_ACTIVE, ServiceState.RUNNING)}
    assert set(at(1_000_000, 1_500_000)) == {(BusState.ERROR_PASSIVE, ServiceState.DEGRADED)}
    assert set(at(1_500_010, 1_800_000)) == {(BusState.BUS_OFF, ServiceState.FAULT)}
    assert set(at(1_800_000, 2_500_000)) == {(BusState.ERROR_ACTIVE, ServiceState.RUNNING)}
    assert set(at(2_500_000, 4_500_000)) == {(BusState.ERROR_WARNING, ServiceState.DEGRADED)}
    # 2 s quiet: decayed
    assert set(at(4_600_000, 6e6)) == {(BusState.ERROR_ACTIVE, ServiceState.RUNNING)}
    assert status[max(status)]["ErrorFrames"] == len(errs)
    starts, ends = episode_logs(caplog, "CAN bus error state")
    # passive..bus-off..restarted, warning..decay: 2 episodes
    assert len(starts) == 2 and len(ends) == 2
    # not per error frame
    assert sum("state now BUS_OFF" in r.getMessage() for r in caplog.records) == 1
    assert len(estimates(out)) > 2000  # it kept estimating throughout


def test_error_frames_reach_the_service_on_a_virtual_bus(cfg, frames):
    channel = "faults-errframes"
    svc_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    tx = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    svc = LiveService(cfg, bus=svc_bus, ann=ConstantFriction(MU), wall_clock_stamps=False)
    th = start(svc)
    try:
        for f in frames[:500]:
            tx.send(frame_to_message(f))
        t = frames[499].t_us
        tx.send(frame_to_message(_err(t + 1, CAN_ERR_BUSOFF)))
        wait_until(lambda: svc.core.bus.state == BusState.BUS_OFF)
        assert "bus BUS_OFF" in svc.status_text()
        for f in frames[500:800]:
            tx.send(frame_to_message(f))
        wait_until(lambda: svc.received == 801)
    finally:
        svc.stop()
        th.join(10)
        svc_bus.shutdown()
        tx.shutdown()
    # frames after the bus-off: the controller is back
    assert svc.core.bus.state == BusState.ERROR_ACTIVE


# --- send buffer full
# -----------------------------------------------------------------------------------
def test_send_buffer_full_is_counted_reported_once_and_resumes(cfg, frames, tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="brakesense")
    status_seen = []
    svc = None

    def note_status():
        if len(status_seen) < 2:
            status_seen.append((svc.status_text(), svc.core.state))

    bus = FakeBus(msgs_of(frames), send_fail=lambda n: 300 < n <= 500, on_send_fail=note_status)
    rec = McapRecorder(tmp_path / "rec", replace(cfg.record, flush_ms=20.0)).start()
    svc = LiveService(
        cfg,
        bus=bus,
        ann=ConstantFriction(MU),
        recorder=rec,
        wall_clock_stamps=False,
        apply_filters=False,
    )
    th = start(svc)
    wait_until(lambda: svc.received == len(frames))
    svc.stop()
    th.join(10)
    rec.stop()
    assert svc.tx_errors == 200 and svc.core.tx_errors == 200
    assert svc.sent == len(bus.sent) == bus.send_calls - 200
    starts, ends = episode_logs(caplog, "sending on socketcan:can0 fails")
    assert len(starts) == 1 and len(ends) == 1 and "No buffer space" in starts[0].getMessage()
    assert "send failing" in status_seen[-1][0]
    # FAULT from the first failed send on, not from the next tick
    assert status_seen[-1][0].startswith("fault") and status_seen[-1][1] == ServiceState.FAULT
    rows = decoded(
        cfg, [Frame(int(m.timestamp * 1e6), m.arbitration_id, bytes(m.data)) for m in bus.sent]
    )
    diag = [r.values for r in rows if r.name == "BS_Diag"]
    assert diag[0]["TxErrors"] == 0 and diag[-1]["TxErrors"] == 200
    st = [r.values["ServiceState"] for r in rows if r.name == "BS_Status"]
    # resumed, healthy again
    assert st[-1] == ServiceState.STOPPING and ServiceState.FAULT not in st[-5:]
    # the recording went on: every received frame, every frame actually sent
    rx = [f for f in read_frames(rec.files[0]) if isinstance(f, Frame)]
    tx = list(iter_messages(rec.files[0], {"/can/tx"}))
    assert len(rx) == len(frames) and len(tx) == svc.sent


# --- bus safety, live
# ------------------------------------------------------------------------------------
def test_only_configured_ids_are_ever_sent(cfg, caplog):
    bus = FakeBus()
    svc = LiveService(
        cfg, bus=bus, ann=ConstantFriction(MU), wall_clock_stamps=False, apply_filters=False
    )
    svc._send([Frame(0, 0x123, bytes(8)), Frame(0, 0x3A0, bytes(8), is_extended=True)])
    svc._send([Frame(10, 0x7FF, bytes(8))])
    svc._send([Frame(20, 0x3A0, bytes(8))])
    assert [m.arbitration_id for m in bus.sent] == [0x3A0] and svc.refused == 3
    assert sum("refusing to send" in r.getMessage() for r in caplog.records) == 1


def test_foreign_frames_on_our_ids_stop_transmission_live(cfg, frames):
    c = cfg.with_(output=replace(cfg.output, foreign_resume_ms=300.0))
    channel = "faults-foreign"
    svc_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    tx = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    sent = []
    svc = LiveService(
        c, bus=svc_bus, ann=ConstantFriction(MU), wall_clock_stamps=False, on_output=sent.append
    )
    th = start(svc)
    t_f = frames[1500].t_us
    try:
        for i, f in enumerate(frames):
            tx.send(frame_to_message(f))
            if i == 1500:  # another node sends on BS_Mu's ID
                tx.send(frame_to_message(Frame(t_f, 0x3A1, bytes(range(8)))))
        wait_until(lambda: svc.received == len(frames) + 1)
    finally:
        svc.stop()
        th.join(10)
        svc_bus.shutdown()
        tx.shutdown()
    ts = np.array([f.t_us for f in sent])
    assert svc.core.stats.foreign_frames == 1
    assert not ((ts > t_f) & (ts < t_f + 300_000)).any()  # silent ...
    assert (ts >= t_f + 300_000).sum() > 100  # ... then back
    assert (ts < t_f).sum() > 500


@pytest.mark.parametrize("echo", ["rx", "own"])
def test_own_frames_coming_back_are_not_foreign(cfg, frames, echo):
    bus = FakeBus(msgs_of(frames[:1500]), echo=echo)
    svc = LiveService(
        cfg, bus=bus, ann=ConstantFriction(MU), wall_clock_stamps=False, apply_filters=False
    )
    th = start(svc)
    wait_until(lambda: svc.received == 1500 and not bus.rx)
    svc.stop()
    th.join(10)
    assert (
        svc.own_echoes > 300
        and svc.core.stats.foreign_frames == 0
        and svc.core.stats.outputs_held == 0
    )


def test_listen_only_never_transmits(cfg, frames):
    bus = FakeBus(msgs_of(frames[:2000]))
    svc = LiveService(
        cfg,
        bus=bus,
        ann=ConstantFriction(MU),
        wall_clock_stamps=False,
        apply_filters=False,
        listen_only=True,
    )
    th = start(svc)
    wait_until(lambda: svc.received == 2000)
    svc.stop()
    th.join(10)
    assert bus.send_calls == 0 and svc.sent == 0 and svc.core.stats.ticks > 1000
    assert "listen-only" in svc.status_text()


def test_serve_listen_only_sends_nothing_on_the_bus(frames, model_dir):
    from brakesense.cli import main

    channel = "faults-listen"
    mon = can.Bus(interface="virtual", channel=channel)

    def feed():
        from can.interfaces import virtual

        wait_until(lambda: len(virtual.channels.get(channel, [])) >= 2)
        b = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
        for f in frames[:1500]:
            b.send(frame_to_message(f))
        b.shutdown()

    th = threading.Thread(target=feed, daemon=True)
    th.start()
    rc = main(
        [
            "serve",
            "--listen-only",
            "--interface",
            "virtual",
            "--channel",
            channel,
            "--friction-model",
            str(model_dir / "friction.onnx"),
            "--duration",
            "3.0",  # wall time: a loaded machine processes less data in it
        ]
    )
    th.join(5)
    got = []
    while (m := mon.recv(0.05)) is not None:
        got.append(m)
    mon.shutdown()
    assert rc == 0
    assert len(got) == 1500 and not [m for m in got if 0x3A0 <= m.arbitration_id <= 0x3AF]


# --- recording faults
# -------------------------------------------------------------------------------------
KILL_CHILD = r"""
import argparse, sys, threading, time
from pathlib import Path
import can
from brakesense.commands.serve import build_service
from brakesense.service.frames import frame_to_message, parse_candump_line

log_path, rec_dir, channel, model = sys.argv[1:5]
frames = [f for f in map(parse_candump_line, open(log_path)) if f is not None]
args = argparse.Namespace(
    config="c_class_can", interface="virtual", channel=channel, record=Path(rec_dir),
    realtime=False, rt_priority=50, friction_model=Path(model), listen_only=False,
    duration=None, wait=False,
)
svc = build_service(args)  # what `brakesense serve` runs: service, recorder, bus
svc.recorder.start()
threading.Thread(target=svc.run, daemon=True).start()
bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
time.sleep(0.2)
print("READY", flush=True)
t0, f0 = time.time(), frames[0].t_us
sent = 0


def send(f):
    global sent
    m = frame_to_message(f)
    m.timestamp = time.time()
    bus.send(m)
    sent += 1
    sys.stdout.write(f"SENT {int(round(m.timestamp * 1e6))}\n")
    sys.stdout.flush()


# 2 s of traffic in real time; then, once the service has taken every frame and the recorder has
# written them and flushed every one of them (its `flushed` count), a few frames more and the kill
# comes while those are at most in an open chunk: what was flushed must be there, only what came
# after may be lost (on a loaded machine the recorder lags, so a kill at a wall-clock instant would
# lose more: that is not this property)
head = [f for f in frames if f.t_us - f0 <= 2_000_000]
for f in head:
    d = t0 + (f.t_us - f0) * 1e-6 - time.time()
    if d > 0:
        time.sleep(d)
    send(f)
def settled():
    r = svc.recorder
    return svc.received == sent and not r.q and r.flushed == r.written


# twice, 0.2 s apart: nothing in between
while not (settled() and time.sleep(0.2) is None and settled()):
    time.sleep(0.01)
print("FLUSHED", flush=True)
for f in frames[len(head):len(head) + 5]:
    send(f)
print("KILLME", flush=True)
time.sleep(600)
"""


def test_sigkill_mid_recording_loses_only_what_came_after_the_last_flush(
    frames, model_dir, tmp_path
):
    log = tmp_path / "traffic.log"
    log.write_text("".join(candump_line(f) + "\n" for f in frames))
    (tmp_path / "child.py").write_text(KILL_CHILD)
    proc = subprocess.Popen(
        [
            sys.executable,
            str(tmp_path / "child.py"),
            str(log),
            str(tmp_path / "rec"),
            "kill",
            str(model_dir / "friction.onnx"),
        ],
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()
    try:
        wait_until(lambda: any(ln.startswith("KILLME") for ln in lines), timeout=600)
        os.kill(proc.pid, signal.SIGKILL)  # the real thing: no handler, no flush, no summary
        proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
    reader.join(5)
    sent = [int(ln.split()[1]) for ln in lines if ln.startswith("SENT")]
    # frames sent before it
    flushed = sum(ln.startswith("SENT") for ln in lines[: lines.index("FLUSHED\n")])
    files = sorted((tmp_path / "rec").glob("*.mcap"))
    assert len(files) == 1 and flushed > 1000
    got = [f for f in read_frames(files[0]) if isinstance(f, Frame)]
    assert [f.t_us for f in got] == sent[: len(got)]  # what is there is intact and in order
    assert len(got) >= flushed  # every frame recorded before the last flush survived the kill
    print(
        f"SIGKILL after {len(sent)} frames: {len(sent) - len(got)} of the 5 sent after the last "
        "flush lost"
    )


class FullDisk:
    """File wrapper: ENOSPC once ``limit['bytes']`` have been written in total (set it to None:
    space again)."""

    def __init__(self, fh, limit):
        self.fh = fh
        self.limit = limit

    def write(self, b):
        lim = self.limit["bytes"]
        if lim is not None and self.limit["used"] + len(b) > lim:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.limit["used"] += len(b)
        return self.fh.write(b)

    def tell(self):
        return self.fh.tell()

    def flush(self):
        self.fh.flush()

    def close(self):
        self.fh.close()


def _run_with_pauses(core, frames, pause_every=400, pause_s=0.01, between=None):
    out = []
    for i, f in enumerate(frames):
        core.process(f, out)
        if i % pause_every == 0:
            time.sleep(pause_s)  # let the recorder thread write
            if between is not None:
                between(i)
    return out


def test_disk_full_keeps_estimating_reports_and_recovers(cfg, frames, tmp_path, caplog):
    from brakesense.service.core import ServiceCore

    caplog.set_level(logging.INFO, logger="brakesense")
    limit = {"bytes": 120_000, "used": 0}
    rec = McapRecorder(
        tmp_path / "rec",
        replace(cfg.record, flush_ms=10.0, chunk_kib=8, retry_s=0.05),
        opener=lambda p: FullDisk(p.open("wb"), limit),
    ).start()
    core = ServiceCore(cfg, ann=ConstantFriction(MU), recorder=rec)
    errors_seen = []

    def free_space(i):
        # the 120 kB fill by frame ~400 when idle; a loaded writer lags
        if i == 1400 and not errors_seen:
            wait_until(lambda: rec.error is not None, timeout=120, step=0.01)
        if rec.error is not None:
            errors_seen.append((i, rec.error))
        if errors_seen and i - errors_seen[0][0] >= 600 and limit["bytes"] is not None:
            # some time later the disk has space again: recording resumes by itself
            limit["bytes"] = None
            wait_until(
                lambda: rec.put(("event", 0, {"event": "probe"})) or rec.error is None,
                timeout=60,
                step=0.01,
            )

    out = _run_with_pauses(core, frames, pause_every=100, pause_s=0.01, between=free_space)
    time.sleep(0.2)
    rec.stop()
    ref = run_frames(frames, cfg, ann=ConstantFriction(MU))
    assert estimates(out) == estimates(ref)  # estimation never noticed
    assert (
        errors_seen and "No space left on device" in errors_seen[0][1] and errors_seen[0][0] <= 1400
    )
    rows = decoded(cfg, out)
    rs = [
        (r.values["RecorderState"], r.values["ServiceState"]) for r in rows if r.name == "BS_Status"
    ]
    assert (RecorderState.ERROR, ServiceState.DEGRADED) in rs  # reported on the bus
    assert rs[-1][0] in (RecorderState.RECORDING, RecorderState.DROPPING)  # and recording again
    assert len(rec.files) >= 2 and rec.error is None and rec.lost > 0
    msgs = [r.getMessage() for r in caplog.records]
    assert sum("estimation goes on without recording" in m for m in msgs) == 1
    assert sum("recording again" in m for m in msgs) == 1
    assert list(read_frames(rec.files[-1]))  # the new file is readable


def _tmpfs(path: Path, size: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True
    )
    return r.returncode == 0


def test_disk_full_on_a_real_tmpfs(cfg, frames, tmp_path):
    from brakesense.service.core import ServiceCore

    mnt = tmp_path / "small"
    if not _tmpfs(mnt, "96k"):
        pytest.skip("cannot mount a tmpfs here (needs root and mount)")
    try:
        rec = McapRecorder(
            mnt, replace(cfg.record, flush_ms=10.0, chunk_kib=8, retry_s=0.05)
        ).start()
        core = ServiceCore(cfg, ann=ConstantFriction(MU), recorder=rec)
        seen = []
        out = _run_with_pauses(core, frames, between=lambda i: seen.append(rec.state))
        rec.stop()
        assert RecorderState.ERROR in seen and "No space left" in (rec.error or "") + str(
            rec.write_errors and rec.error
        )
        assert estimates(out) == estimates(run_frames(frames, cfg, ann=ConstantFriction(MU)))
        assert list(read_frames(rec.files[0]))  # what fitted is readable
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_unwritable_record_directory_keeps_serving_and_reports(frames, model_dir, tmp_path, caplog):
    from brakesense.cli import main

    caplog.set_level(logging.INFO, logger="brakesense")
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    channel = "faults-norecord"
    mon = can.Bus(interface="virtual", channel=channel)
    mon.set_filters([{"can_id": 0x3AF, "can_mask": 0x7FF}])

    def feed():
        from can.interfaces import virtual

        wait_until(lambda: len(virtual.channels.get(channel, [])) >= 2)
        b = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
        for f in frames[:1500]:
            b.send(frame_to_message(f))
        b.shutdown()

    th = threading.Thread(target=feed, daemon=True)
    th.start()
    rc = main(
        [
            "serve",
            "--interface",
            "virtual",
            "--channel",
            channel,
            "--record",
            str(blocker / "rec"),
            "--friction-model",
            str(model_dir / "friction.onnx"),
            "--duration",
            "1.2",
        ]
    )
    th.join(5)
    got = []
    while (m := mon.recv(0.05)) is not None:
        got.append(m)
    mon.shutdown()
    assert rc == 0
    cfg = load_config()
    st = [
        d.values
        for d in decoded(cfg, [Frame(0, m.arbitration_id, bytes(m.data)) for m in got])
        if d.name == "BS_Status"
    ]
    # it kept serving (status every 100 ms of data) and every status says the recorder failed
    assert len(st) >= 3 and all(v["RecorderState"] == RecorderState.ERROR for v in st)
    # logged once (retries are quiet)
    assert (
        sum(
            "cannot start recording" in r.getMessage()
            for r in caplog.records
            if r.name == "brakesense.io.recorder"
        )
        == 1
    )


# --- the live path at 100 % bus load
# -----------------------------------------------------------------------
def _live_load(cfg, frames, seconds):
    allf, n_dropped, _ = flood(frames, seconds, 0.005, seed=4)
    channel = f"faults-load-{seconds}"
    svc_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    tx = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    sent = []
    svc = LiveService(
        cfg, bus=svc_bus, ann=ConstantFriction(MU), wall_clock_stamps=False, on_output=sent.append
    )
    th = start(svc)
    msgs = msgs_of(allf)
    lag = []
    try:
        t0, f0 = time.monotonic(), allf[0].t_us
        for i, (f, m) in enumerate(zip(allf, msgs)):
            d = (f.t_us - f0) * 1e-6 - (time.monotonic() - t0)
            if d > 0.002:
                time.sleep(d)
            tx.send(m)
            if i % 2000 == 0:
                lag.append(i - svc.received)  # frames waiting for the service
        t_end = time.monotonic()
        wait_until(lambda: svc.received == len(allf), timeout=300)
        catch_up = time.monotonic() - t_end
    finally:
        svc.stop()
        th.join(10)
        svc_bus.shutdown()
        tx.shutdown()
    assert len(allf) / seconds > 4000  # a full 500 kbit/s bus
    ref = run_frames(allf, cfg, ann=ConstantFriction(MU))
    # the same ticks, in order, as the data timeline says
    assert estimates(sent[:-1]) == estimates(ref)
    assert svc.core.agg.missed == n_dropped and svc.core.stats.time_jumps == 0
    est = np.array([f.t_us for f in sent if f.can_id == 0x3A0])
    assert np.all(np.diff(est) == 10_000)
    # a figure, not a test: benchmarks/ time it
    print(
        f"live, {len(allf) / seconds:.0f} frames/s for {seconds:g} s: max backlog {max(lag)} "
        f"frames, caught up {catch_up * 1e3:.0f} ms after the last frame"
    )


def test_live_full_bus_load_on_a_virtual_bus_short(cfg, frames):
    _live_load(cfg, frames, 2.0)


@pytest.mark.slow
def test_live_full_bus_load_on_a_virtual_bus_60s(cfg, frames):
    _live_load(cfg, frames, 60.0)


# --- what the kernel dropped
# ------------------------------------------------------------------------------
def test_kernel_socket_drops_are_read_from_the_kernel():
    """SO_MEMINFO's drop counter, on a real socket the kernel drops datagrams for (what SocketCAN
    reports too)."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024)
    rx.bind(("127.0.0.1", 0))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    before = socket_drops(rx)
    assert before is not None
    for _ in range(500):
        tx.sendto(b"x" * 64, rx.getsockname())
    after = socket_drops(rx)
    rx.close()
    tx.close()
    assert after - before > 100

    # what KernelDrops looks for: python-can's SocketCAN bus with its raw socket
    class SocketcanBus:
        def __init__(self, sock):
            self.socket = sock

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024)
    rx.bind(("127.0.0.1", 0))
    kd = KernelDrops(SocketcanBus(rx), "lo")
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for _ in range(500):
        tx.sendto(b"x" * 64, rx.getsockname())
    assert kd.available and kd.poll() > 100
    rx.close()
    tx.close()


# --- least privilege
# ----------------------------------------------------------------------------------------
@pytest.mark.skipif(
    os.geteuid() != 0 or shutil.which("setpriv") is None, reason="needs root and setpriv"
)
def test_serve_runs_as_an_unprivileged_user(model_dir):
    d = Path(tempfile.mkdtemp(prefix="bs-nobody-"))
    try:
        d.chmod(0o777)
        r = subprocess.run(
            [
                "setpriv",
                "--reuid=65534",
                "--regid=65534",
                "--clear-groups",
                "--inh-caps=-all",
                "--bounding-set=-all",
                "--no-new-privs",
                "--",
                sys.executable,
                "-m",
                "brakesense.cli",
                "serve",
                "--interface",
                "virtual",
                "--channel",
                "nobody",
                "--friction-model",
                str(model_dir / "friction.onnx"),
                "--record",
                str(d / "rec"),
                "--duration",
                "1.0",
            ],
            env=_env(HOME=str(d)),
            capture_output=True,
            text=True,
            timeout=300,
            cwd=d,
        )
        assert r.returncode == 0, r.stderr[-2000:]
        files = list((d / "rec").glob("*.mcap"))
        assert files and files[0].stat().st_uid == 65534
    finally:
        shutil.rmtree(d, ignore_errors=True)


def test_catch_up_skips_cycles_but_the_alive_counter_stays_plus_one_per_transmission(cfg, frames):
    """A stall makes the core emit many output cycles in one batch; the loop sends only the newest
    MAX_BURST per ID, and the frames it sends still count +1 per transmission with right CRCs
    (checked by an independent E2E implementation): a receiver sees no lost frame where none was
    lost."""
    from e2e_check import IndependentE2E

    from brakesense.live.loop import MAX_BURST

    bus = FakeBus()
    svc = LiveService(cfg, bus=bus, ann=ConstantFriction(MU), wall_clock_stamps=False)
    check = IndependentE2E(cfg.output.ids)
    # normal, a long stall, normal again
    batches = (
        frames[:300],
        frames[300:2000],
        frames[2000:2300],
    )
    for batch in batches:
        out: list = []
        for f in batch:
            svc.core.process(f, out)
            if batch is not batches[1]:
                svc._send(out)  # the loop sends after every frame when it keeps up
        svc._send(out)
    assert svc.tx_skipped > 0
    ok = [check.check(m.arbitration_id, bytes(m.data))[0] for m in bus.sent]
    assert all(ok) and check.report.counter_jumps == 0, check.report.counters
    mass_id = cfg.output.ids["BS_Mass"]
    assert (
        len(check.report.counters[mass_id])
        < len({f.t_us // 10_000 for f in frames[:2300]}) - MAX_BURST
    )
    bus.shutdown()


def test_a_node_repeating_our_frames_later_is_foreign_not_our_echo(cfg, frames):
    """The echo rule takes back the bytes of a frame brakesense sent only once: a node that replays
    brakesense's frames after their echo came back is another node on its IDs (fail silent)."""
    bus = FakeBus(msgs_of(frames[:1500]), echo="rx")
    svc = LiveService(
        cfg, bus=bus, ann=ConstantFriction(MU), wall_clock_stamps=False, apply_filters=False
    )
    th = start(svc)
    try:
        wait_until(lambda: svc.received == 1500 and not bus.rx)
        echoes = svc.own_echoes
        # the immediate loop-backs are echoes
        assert echoes > 300 and svc.core.stats.foreign_frames == 0
        last_mu = next(m for m in reversed(bus.sent) if m.arbitration_id == 0x3A1)
        # the bytes brakesense sent, later
        bus.rx.append(
            can.Message(
                timestamp=last_mu.timestamp,
                arbitration_id=0x3A1,
                is_extended_id=False,
                data=bytes(last_mu.data),
                is_rx=True,
            )
        )
        wait_until(lambda: svc.received == 1501)
    finally:
        svc.stop()
        th.join(10)
    assert svc.own_echoes == echoes
    assert svc.core.stats.foreign_frames == 1 and svc.core.foreign_ids == {0x3A1: 1}


def test_an_outage_while_behind_keeps_the_backlog_and_the_estimator(cfg, frames, caplog):
    """Issue #19: a service 4 s behind the bus loses the link for ~2 s. The frames still queued are
    read and processed before the interface is closed, data time follows the wall clock through the
    outage, and the first frame after the reopen (6 s of data time later) neither resets the
    estimator nor loses a frame."""
    caplog.set_level(logging.INFO, logger="brakesense")
    c = cfg.with_(silence_timeout_ms=50.0)
    f0 = frames[0].t_us
    t_lag = time.time() - 4.0
    a = [f for f in frames if f.t_us - f0 < 400_000]  # 0.4 s, stamped 4 s in the past: a backlog
    b = [f for f in frames if 400_000 <= f.t_us - f0 < 900_000]
    state = {"popped": 0, "failed": False, "opened": 0, "down_until": None}

    def msgs(fs, t0):
        out = []
        for f in fs:
            m = frame_to_message(f)
            m.timestamp = t0 + (f.t_us - fs[0].t_us) * 1e-6
            out.append(m)
        return out

    class Lagging(FakeBus):
        def _recv_internal(self, timeout):
            # half read: the link goes down once
            if not state["failed"] and state["popped"] == len(a) // 2:
                state["failed"] = True
                state["down_until"] = time.monotonic() + 2.0
                raise can.CanOperationError("Failed to receive: Network is down", errno.ENETDOWN)
            m, filtered = super()._recv_internal(timeout)
            if m is not None:
                state["popped"] += 1
            return m, filtered

    def make():
        state["opened"] += 1
        if state["opened"] == 1:
            return Lagging(msgs(a, t_lag))
        if time.monotonic() < state["down_until"]:
            from brakesense.errors import ConfigError

            raise ConfigError("CAN interface can0 not found")
        return FakeBus(msgs(b, time.time()))

    svc = LiveService(
        c, ann=ConstantFriction(MU), bus_factory=make, backoff_s=0.05, backoff_max_s=0.2
    )
    th = start(svc)
    try:
        wait_until(lambda: svc.received == len(a) + len(b), timeout=30)
    finally:
        svc.stop()
        th.join(10)
    assert state["failed"] and svc.reopens >= 1
    assert svc.backlog_drained == len(a) - len(a) // 2  # the queued half, read before closing
    assert svc.core.stats.time_jumps == 0  # no reset across the outage
    assert any("still queued" in r.getMessage() for r in caplog.records)


def test_a_long_advance_skips_ticks_and_keeps_the_estimator_state(cfg, frames):
    """Time that really passed (an Advance of the live loop) beyond MAX_GAP_S is skipped, not a
    reset: mass and friction stay, aged by the skipped time; a frame-driven jump that far still
    resets."""
    from brakesense.service.core import MAX_GAP_S, ServiceCore
    from brakesense.service.frames import Advance

    est = Estimator(cfg.vehicle, ann=ConstantFriction(MU))
    core = ServiceCore(cfg, estimator=est)
    out: list = []
    for f in frames:
        core.process(f, out)
    tick = est._tick
    assert est.mass.state.valid
    t_end = frames[-1].t_us
    core.process(Advance(t_end + int((MAX_GAP_S + 5.0) * 1e6)), out)
    assert core.stats.ticks_skipped > (MAX_GAP_S + 4.0) * 1000 and core.stats.time_jumps == 0
    assert est._tick >= tick + core.stats.ticks_skipped and est.mass.state.valid
    core.process(frames[0]._replace(t_us=t_end + int((2 * MAX_GAP_S + 30.0) * 1e6)), out)
    # a frame that far ahead: a log concatenation, the estimator starts over
    assert core.stats.time_jumps == 1
    assert not est.mass.state.valid


def test_overload_sheds_the_per_tick_records_first_and_says_so(cfg, frames, caplog):
    """Issue #17: a loop behind the bus drops recording detail first: while it is more than 20 ms
    behind, no input or estimate records are made (frames are still recorded, estimates and output
    frames go on), BS_Status says RecorderState DROPPING, the diagnostics count the shed ticks and
    one log line covers the episode."""
    from brakesense.service.core import ServiceCore
    from brakesense.service.outputs import OutputDecoder

    class Rec:
        state = RecorderState.RECORDING
        dropped = 0

        def __init__(self):
            self.recs = []

        def put(self, r):
            self.recs.append(r)

    caplog.set_level(logging.INFO, logger="brakesense")
    behind = {"us": 0}
    rec = Rec()
    core = ServiceCore(
        cfg,
        estimator=Estimator(cfg.vehicle, ann=ConstantFriction(MU)),
        recorder=rec,
        clock_us=lambda: current["t"] + behind["us"],
    )
    current = {"t": 0}
    out: list = []
    t_mid0, t_mid1 = frames[len(frames) // 3].t_us, frames[2 * len(frames) // 3].t_us
    for f in frames:
        current["t"] = f.t_us
        # 200 ms behind in the middle third
        behind["us"] = 200_000 if t_mid0 <= f.t_us < t_mid1 else 0
        core.process(f, out)
    ticks_in = [r[1] for r in rec.recs if r[0] == "in"]
    rx = [r for r in rec.recs if r[0] == "rx"]
    assert len(rx) == len(frames)  # every received frame recorded
    gap = [t for t in ticks_in if t_mid0 + 20_000 < t < t_mid1 - 20_000]
    assert not gap and ticks_in[-1] > t_mid1  # shed in the middle, recorded again after
    assert core.stats.shed_ticks > 0.9 * (t_mid1 - t_mid0) / 1000
    dec = OutputDecoder(cfg)
    status = [d for d in map(dec.decode, out) if d is not None and d.name == "BS_Status"]
    states = {d.values["RecorderState"] for d in status if t_mid0 + 50_000 < d.t_us < t_mid1}
    assert states == {RecorderState.DROPPING}
    n_est = sum(1 for d in map(dec.decode, out) if d is not None and d.name == "BS_BrakeForce")
    # estimate frames every 10 ms throughout
    assert n_est >= (frames[-1].t_us - frames[0].t_us) / 10_000 - 2
    starts = [
        r
        for r in caplog.records
        if "per-tick input and estimate records shed" in r.getMessage()
        and "episode" in r.getMessage()
    ]
    assert len(starts) == 1
