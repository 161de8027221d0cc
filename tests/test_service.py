"""The service end to end: simulated traffic in, estimate frames out; live on a virtual bus ==
offline replay."""

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest
from simcache import simulated
from test_config import shipped_dict

from brakesense.errors import ConfigError
from brakesense.estimation import ConstantFriction, run_offline
from brakesense.estimation.pipeline import Mode
from brakesense.io.logs import read_frames
from brakesense.io.recorder import EST_KEYS, McapRecorder, iter_messages, read_inputs
from brakesense.live.loop import LiveService
from brakesense.service.config import ServiceConfig, config_from_dict, load_config
from brakesense.service.core import MAX_GAP_S, ServiceCore, build_estimator, run_frames
from brakesense.service.frames import Advance, Frame, frame_to_message
from brakesense.service.outputs import OutputDecoder, RecorderState, ServiceState
from brakesense.sim.traffic import sensor_frames
from brakesense.units import WHEELS

ROOT = Path(__file__).resolve().parent.parent
MU = 0.8
# standstill (mass), accelerate, brake to a stop on mu 0.8
BRAKE_RUN = {
    "duration_s": 6.0,
    "stop_after_halt_s": 0.3,
    "initial_speed_kph": 0.0,
    "mass_kg": 1850.0,
    "driver": [
        {"t_s": 0.0, "action": "coast"},
        {"t_s": 0.6, "action": "speed", "target_kph": 60.0},
        {"t_s": 3.2, "action": "brake", "pressure_bar": 150.0, "ramp_s": 0.15},
    ],
    "road": {"mu": MU},
    "sensors": {"noise": True, "seed": 21},
}


@pytest.fixture(scope="module")
def cfg():
    return load_config()


@pytest.fixture(scope="module")
def run():
    return simulated(BRAKE_RUN)


@pytest.fixture(scope="module")
def frames(run, cfg):
    return sensor_frames(run, cfg)


@pytest.fixture(scope="module")
def offline(frames, cfg):
    return run_frames(frames, cfg, ann=ConstantFriction(MU))


@pytest.fixture(scope="module")
def onnx_model(tmp_path_factory):
    from test_friction import make_friction_onnx, random_weights

    return make_friction_onnx(tmp_path_factory.mktemp("model") / "friction.onnx", random_weights(7))


def decode_all(cfg, out):
    dec = OutputDecoder(cfg)
    rows = [dec.decode(f) for f in out]
    assert all(r is not None for r in rows)
    assert dec.crc_errors == 0 and dec.counter_errors == 0
    return rows


def series(rows, name, key):
    sel = [r for r in rows if r.name == name]
    return np.array([r.t_us for r in sel]), np.array([r.values[key] for r in sel], dtype=float)


def is_estimate(f: Frame) -> bool:
    return f.can_id not in (0x3AF, 0x3AE)  # BS_Status, BS_Diag: service health


# --- offline: ticks, cycles, E2E
# ---------------------------------------------------------------------------
def test_output_cycle_ids_counters(offline, frames, cfg):
    rows = decode_all(cfg, offline)
    first_slot = -(-frames[0].t_us // 1000)
    # the last frame's own slot never runs (no later frame)
    last_tick = -(-frames[-1].t_us // 1000) - 1
    n_est = sum(1 for n in range(first_slot, last_tick + 1) if n % 10 == 0)
    n_status = sum(1 for n in range(first_slot, last_tick + 1) if n % 100 == 0)
    by_id = {}
    for f in offline:
        by_id.setdefault(f.can_id, []).append(f)
    assert {k: len(v) for k, v in by_id.items()} == {
        0x3A0: n_est,
        0x3A1: n_est,
        0x3A2: n_est,
        0x3A3: n_est,
        0x3AF: n_status,
        0x3AE: n_status,
    }
    for _cid, fl in by_id.items():
        ts = [f.t_us for f in fl]
        assert all(t % (10_000 if is_estimate(fl[0]) else 100_000) == 0 for t in ts)
        assert np.all(np.diff(ts) == (10_000 if is_estimate(fl[0]) else 100_000))
    counters = [r.values["AliveCounter"] for r in rows if r.name == "BS_Mass"]
    assert counters[:16] == list(range(15)) + [0]  # 0..14, 15 never sent
    assert all(len(f.data) == 8 for f in offline)


def test_end_to_end_estimates_match_truth(offline, run, cfg):
    """What a bus consumer decodes, against the simulator's truth (and against the 1 kHz
    estimator)."""
    from brakesense.estimation import run_offline
    from brakesense.service.core import build_estimator

    rows = decode_all(cfg, offline)
    t, mass = series(rows, "BS_Mass", "Mass")
    _, valid = series(rows, "BS_Mass", "MassValid")
    assert valid[t < 0.6e6].any(), "mass valid during the standstill"
    m_true = run.truth["mass_kg"][0]
    assert abs(mass[valid > 0][0] - m_true) < 0.01 * m_true
    assert abs(mass[-1] - m_true) < 0.01 * m_true
    first_valid = t[np.argmax(valid > 0)] * 1e-6
    assert first_valid < 0.35  # convergence within 0.3 s of the first frames (+ one output cycle)

    _, mode = series(rows, "BS_Mass", "Mode")
    assert Mode.BRAKE_ESTIMATING in set(mode.astype(int))
    assert Mode.INVALID_INPUT not in set(mode[5:].astype(int))
    k = np.round(t * 1e-3).astype(int)
    brake = (run.sensors["p_master_Pa"][k] > 1e5) & (run.truth["vx_mps"][k] > 5 / 3.6)
    assert brake.sum() > 100
    # the same run at 1 kHz straight into the estimator, sampled at the frames' times
    est = build_estimator(cfg, ann=ConstantFriction(MU))
    s = run.sensors
    direct = run_offline(
        est,
        {
            "vx_mps": s["vx_mps"],
            "ax_mps2": s["ax_mps2"],
            "ay_mps2": s["ay_mps2"],
            "yaw_rate_radps": s["yaw_rate_radps"],
            "swa_rad": s["swa_rad"],
            "omega_radps": s["omega_radps"],
            "brake_pressure_Pa": s["p_master_Pa"],
            "deflection_m": s["defl_m"],
        },
    )
    report = {}
    for i, w in enumerate(WHEELS):
        _, fx = series(rows, "BS_BrakeForce", f"Fx_{w}")
        truth = run.truth["fx_N"][k, i]
        c_bus = np.corrcoef(fx[brake], truth[brake])[0, 1]
        c_1khz = np.corrcoef(direct["fx_N"][k, i][brake], truth[brake])[0, 1]
        nrmse = np.sqrt(np.mean((fx[brake] - truth[brake]) ** 2)) / np.ptp(truth[brake])
        report[w] = (round(c_bus, 3), round(c_1khz, 3), round(nrmse, 3))
        assert c_bus > (0.9 if i < 2 else 0.7), report
        assert c_bus > c_1khz - 0.08, report  # 10 ms frames cost little against 1 kHz sensors
        assert nrmse < 0.15, report
    total = sum(series(rows, "BS_BrakeForce", f"Fx_{w}")[1] for w in WHEELS)
    assert np.corrcoef(total[brake], run.truth["fx_N"][k].sum(axis=1)[brake])[0, 1] > 0.9, report
    print("Fx per wheel (corr bus, corr 1 kHz, NRMSE bus):", report)
    _, mu = series(rows, "BS_Mu", "Mu_FL")
    # the stand-in network says MU, the road's friction; the friction observer keeps it near (the
    # issue-3 target)
    assert np.isfinite(mu).sum() > 50 and np.abs(mu[np.isfinite(mu)] - MU).max() < 0.08


def test_end_to_end_with_the_trained_friction_model(frames, cfg, run):
    from brakesense.estimation.friction import DEFAULT_MODEL_PATH
    from brakesense.evaluation.metrics import score_frames

    if not DEFAULT_MODEL_PATH.is_file():
        pytest.skip("no trained friction model yet (brakesense train)")
    m = score_frames(decode_all(cfg, run_frames(frames, cfg)), run)
    assert abs(m["mass_error_pct"]) < 1.0
    for w, v in m["wheels"].items():
        assert v["mu_mae"] <= 0.08, (w, v)  # the issue-3 target, here through CAN frames at 10 ms
        assert v["fx_corr"] > (0.85 if w in ("FL", "FR") else 0.7), (w, v)


def test_late_ticks_are_caught_up_in_order(cfg, frames):
    core = ServiceCore(cfg, ann=ConstantFriction(MU))
    out = []
    for f in frames[:30]:
        core.process(f, out)
    n_before = core.next_tick
    gap = Frame(frames[30].t_us + 55_000, 0x123, b"")  # a frame 55 ms later: 55 ticks run at once
    core.process(gap, out)
    assert core.next_tick == -(-gap.t_us // 1000)
    assert core.stats.ticks == core.next_tick - (-(-frames[0].t_us // 1000))
    est = [f.t_us for f in out if f.can_id == 0x3A0]
    assert est == sorted(est) and len(set(est)) == len(est)
    assert core.next_tick - n_before >= 55
    # stale after the gap: the inputs timed out inside the catch-up
    assert core.stale_mask & 1
    assert core.est.estimate.state == Mode.INVALID_INPUT


def test_same_frames_any_arrival_pattern_same_output(frames, cfg, offline):
    """Ticks come from timestamps only: Advance markers in between change nothing."""
    mixed = []
    for i, f in enumerate(frames):
        mixed.append(f)
        if i % 7 == 0:
            mixed.append(Advance(f.t_us))  # "nothing earlier than this is still to come": true here
    assert run_frames(mixed, cfg, ann=ConstantFriction(MU)) == offline


def test_bad_frames_are_dropped_and_counted(frames, cfg, offline):
    import struct

    junk = []
    for i, f in enumerate(frames):
        junk.append(f)
        if i % 50 == 10:
            t = f.t_us
            # another 29-bit frame
            junk += [
                Frame(t, 0x0D0, f.data[:6]),  # short
                Frame(t, 0x0D0, struct.pack("<4H", 65535, 65535, 65535, 65535)),  # SNA
                Frame(t, 0x0E4, struct.pack("<3h", -32768, 0, 0) + b"\0\0"),  # SNA accel
                Frame(t, 0x0D0, b"", is_remote=True),
                Frame(t, 0, b"", is_error=True),
                Frame(t, 0x555, b"\x01\x02"),  # someone else's frame
                Frame(t, 0x0D0, bytes(8), is_extended=True),
            ]
    out = run_frames(junk, cfg, ann=ConstantFriction(MU))
    assert [f for f in out if is_estimate(f)] == [f for f in offline if is_estimate(f)]
    rows = decode_all(cfg, out)
    last = [r for r in rows if r.name == "BS_Status"][-1].values
    n = sum(1 for i in range(len(frames)) if i % 50 == 10)
    # short, 2 x SNA, remote; the 29-bit frame is just ignored
    assert 0 < last["FramesDropped"] <= 4 * n
    assert 0 < last["ErrorFrames"] <= n


def test_stale_inputs_invalidate_and_recover(frames, cfg):
    cut0, cut1 = 2.0e6, 2.2e6  # no wheel speeds for 200 ms
    out = run_frames(
        [f for f in frames if not (f.can_id == 0x0D0 and cut0 < f.t_us < cut1)],
        cfg,
        ann=ConstantFriction(MU),
    )
    rows = decode_all(cfg, out)
    t, mode = series(rows, "BS_Mass", "Mode")
    gap = (t > cut0 + 40_000) & (t < cut1)
    assert np.all(mode[gap] == Mode.INVALID_INPUT)
    assert mode[(t > cut1 + 20_000) & (t < cut1 + 50_000)].min() > Mode.INVALID_INPUT
    st = [r for r in rows if r.name == "BS_Status" and cut0 + 40_000 < r.t_us < cut1]
    assert st and all(
        r.values["InputStale"] & 1 and r.values["ServiceState"] == ServiceState.DEGRADED for r in st
    )
    st = [r for r in rows if r.name == "BS_Status" and r.t_us > cut1 + 50_000]
    assert st and all(
        r.values["InputStale"] == 0 and r.values["ServiceState"] == ServiceState.RUNNING for r in st
    )


def test_time_jumps_and_late_frames(frames, cfg):
    core = ServiceCore(cfg, ann=ConstantFriction(MU))
    out = []
    for f in frames[:500]:
        core.process(f, out)
    core.process(frames[495], out)  # a little late: applied to the next tick
    assert core.stats.late_frames == 1 and core.stats.time_jumps == 0
    ticks = core.stats.ticks
    # forward jump: new grid, estimator reset, the gap not ticked through
    shift = int((MAX_GAP_S + 10) * 1e6)
    for f in frames[:500]:
        core.process(f._replace(t_us=f.t_us + shift), out)
    assert core.stats.time_jumps == 1 and core.stats.ticks < 2 * ticks + 10
    back = int(0.5e6)  # the clock steps back by 0.5 s: new grid, state kept
    mass = core.est.estimate.mass_kg
    core.process(frames[499]._replace(t_us=frames[499].t_us + shift - back), out)
    assert core.stats.time_jumps == 2 and core.next_tick == -(
        -(frames[499].t_us + shift - back) // 1000
    )
    assert core.est.estimate.mass_kg == mass


def test_degraded_configuration_still_estimates(run, frames):
    d = shipped_dict()
    for w in WHEELS:
        del d["inputs"][f"deflection_{w}"]
    del d["inputs"]["brake_pressure"]
    d["nominal_mass_kg"] = 1700.0
    cfg = config_from_dict(d, "degraded.toml", ROOT / "brakesense" / "data" / "configs")
    rows = decode_all(cfg, run_frames(frames, cfg, ann=ConstantFriction(MU)))
    mass = [r.values for r in rows if r.name == "BS_Mass"]
    assert all(
        m["Mass"] == 1700.0
        and m["MassValid"] == 0
        and m["MassNominal"] == 1
        and m["BrakeSwitchOnly"] == 1
        for m in mass
    )
    t, fx = series(rows, "BS_BrakeForce", "Fx_FL")
    k = np.round(t * 1e-3).astype(int)
    brake = (run.sensors["p_master_Pa"][k] > 5e5) & (run.truth["vx_mps"][k] > 2)
    assert np.corrcoef(fx[brake], run.truth["fx_N"][k, 0][brake])[0, 1] > 0.85


def test_output_configuration(frames, cfg):
    fast = cfg.with_(
        output=replace(cfg.output, cycle_ms=1, ids={**cfg.output.ids, "BS_Mass": 0x600})
    )
    out = run_frames(frames[:200], fast, ann=ConstantFriction(MU))
    mass = [f.t_us for f in out if f.can_id == 0x600]
    assert np.all(np.diff(mass) == 1000) and 0x3A0 not in {f.can_id for f in out}
    silent = cfg.with_(output=replace(cfg.output, enabled=False))
    assert run_frames(frames[:200], silent, ann=ConstantFriction(MU)) == []
    with pytest.raises(ConfigError, match="multiples of"):
        ServiceCore(cfg.with_(tick_ms=3), ann=ConstantFriction(MU))


# --- live on a virtual bus == offline replay
# --------------------------------------------------------------
def _wait_connected(channel: str, n: int, timeout: float = 20.0) -> None:
    from can.interfaces import virtual

    t0 = time.monotonic()
    while len(virtual.channels.get(channel, [])) < n:
        if time.monotonic() - t0 > timeout:
            raise TimeoutError(f"{n} buses on {channel}")
        time.sleep(0.01)


def _send_in_bursts_until_received(
    tx_bus: can.BusABC, frames: list[Frame], svc: LiveService
) -> None:
    for i, f in enumerate(frames):  # bursts and pauses: arrival times must not matter
        tx_bus.send(frame_to_message(f))
        if i % 500 == 0:
            time.sleep(0.02)
    t0 = time.monotonic()
    # a bound for a loaded machine
    while svc.received < len(frames) and time.monotonic() - t0 < 300:
        time.sleep(0.01)
    time.sleep(0.05)


def _drain(bus: can.BusABC) -> list[can.Message]:
    seen = []
    while (m := bus.recv(0.2)) is not None:
        seen.append(m)
    return seen


def _assert_status_frames_equal_but_for_live_health(
    cfg: ServiceConfig, sent: list[Frame], offline: list[Frame]
) -> None:
    live_st = [r for r in decode_all(cfg, sent) if r.name == "BS_Status"]
    off_st = [r for r in decode_all(cfg, offline) if r.name == "BS_Status"]
    assert len(live_st) == len(off_st)
    for a, b in zip(live_st, off_st):
        assert a.t_us == b.t_us and a.values["RecorderState"] == RecorderState.RECORDING
        va = {k: v for k, v in a.values.items() if k not in ("RecorderState", "CRC")}
        vb = {k: v for k, v in b.values.items() if k not in ("RecorderState", "CRC")}
        assert va == vb


def _assert_every_channel_recorded(path: Path, n_rx: int, n_tx: int, n_ticks: int) -> None:
    """Frames, inputs and estimates as protobuf, the rest JSON; as many messages on each as went
    through the service."""
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        topics = {c.topic for c in summary.channels.values()}
        assert {"/can/rx", "/can/tx", "/brakesense/inputs", "/brakesense/estimate"} <= topics
        enc = {
            summary.channels[cid].topic: summary.channels[cid].message_encoding
            for cid in summary.channels
        }
        assert {
            enc[t] for t in ("/can/rx", "/can/tx", "/brakesense/inputs", "/brakesense/estimate")
        } == {"protobuf"}
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema", "protobuf"}
        counts = {
            summary.channels[cid].topic: n
            for cid, n in summary.statistics.channel_message_counts.items()
        }
    assert counts["/can/rx"] == n_rx
    assert counts["/can/tx"] == n_tx
    assert counts["/brakesense/estimate"] == counts["/brakesense/inputs"] == n_ticks


def _assert_recorded_inputs_give_the_recorded_estimates(
    path: Path, cfg: ServiceConfig, n_ticks: int, est: list[dict]
) -> None:
    """Offline, bit for bit: the recorded inputs are held values with their ages."""
    inputs = read_inputs(path)
    # 10 ms frames held
    assert len(inputs.t_s) == n_ticks and inputs.samples["omega_age_s"].max() > 0.005
    assert len(inputs.breaks) == 0
    off = run_offline(build_estimator(cfg, ann=ConstantFriction(MU)), inputs.samples)
    for key in EST_KEYS:  # every recorded field, NaN and inf as they were (protobuf doubles)
        np.testing.assert_array_equal(
            np.asarray(off[key], dtype=float),
            np.array([d[key] for d in est], dtype=float),
            err_msg=key,
        )


def test_live_virtual_bus_equals_offline_replay(frames, cfg, offline, run, tmp_path):
    channel = "svc-live-test"
    cfg_v = cfg.with_(interface="virtual", channel=channel)
    svc_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    mon_bus = can.Bus(interface="virtual", channel=channel)
    tx_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    mon_bus.set_filters([{"can_id": 0x3A0, "can_mask": 0x7F0}])
    rec = McapRecorder(tmp_path / "rec", cfg.record).start()
    sent = []
    svc = LiveService(
        cfg_v,
        bus=svc_bus,
        ann=ConstantFriction(MU),
        recorder=rec,
        wall_clock_stamps=False,
        on_output=sent.append,
    )
    th = threading.Thread(target=svc.run, daemon=True)
    th.start()
    try:
        _send_in_bursts_until_received(tx_bus, frames, svc)
    finally:
        svc.stop()
        th.join(10)
        rec.stop()
    assert svc.received == len(frames)
    seen = _drain(mon_bus)
    for b in (svc_bus, mon_bus, tx_bus):
        b.shutdown()
    last = sent.pop()  # the STOPPING status frame at shutdown
    assert OutputDecoder(cfg).decode(last).values["ServiceState"] == ServiceState.STOPPING
    # 1) live output == offline output: estimate frames bit for bit, status frames but for the live
    # health
    assert [f for f in sent if is_estimate(f)] == [f for f in offline if is_estimate(f)]
    _assert_status_frames_equal_but_for_live_health(cfg, sent, offline)
    # 2) what a consumer on the bus receives is what the service sent
    assert [(m.arbitration_id, bytes(m.data)) for m in seen] == [
        (f.can_id, f.data) for f in sent + [last]
    ]
    # 3) the recording replays to the same output
    files = rec.files
    assert len(files) == 1
    replayed = run_frames(read_frames(files[0]), cfg, ann=ConstantFriction(MU))
    assert [f for f in replayed if is_estimate(f)] == [f for f in sent if is_estimate(f)]
    # 4) the recording has every channel
    n_ticks = svc.core.stats.ticks
    _assert_every_channel_recorded(files[0], len(frames), len(sent) + 1, n_ticks)
    est = [d for _, _, d in iter_messages(files[0], {"/brakesense/estimate"})]
    # protobuf keeps NaN as NaN
    assert np.isnan(est[0]["v0_mps"]) and isinstance(est[-1]["mass_kg"], float)
    assert {"state_name", "mu", "fx_N"} <= set(est[0])
    # 5) the recorded inputs give the recorded estimates offline, bit for bit
    _assert_recorded_inputs_give_the_recorded_estimates(files[0], cfg_v, n_ticks, est)


def test_the_live_loop_runs_with_the_start_up_heap_frozen(frames, cfg):
    """What start-up built is out of the collector's generations while the loop runs (a full
    collection of it stalls the loop ~50 ms), and back in them after it stopped."""
    import gc

    channel = "svc-gc-test"
    svc_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    tx_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    svc = LiveService(
        cfg.with_(interface="virtual", channel=channel),
        bus=svc_bus,
        ann=ConstantFriction(MU),
        wall_clock_stamps=False,
    )
    frozen: list[int] = []
    svc.core.set_tick_sink(lambda t, s, e: frozen.append(gc.get_freeze_count()))
    th = threading.Thread(target=svc.run, daemon=True)
    th.start()
    try:
        _send_in_bursts_until_received(tx_bus, frames[:300], svc)
    finally:
        svc.stop()
        th.join(10)
    for b in (svc_bus, tx_bus):
        b.shutdown()
    assert frozen and min(frozen) > 10_000
    assert gc.get_freeze_count() == 0


# --- recorder
# -------------------------------------------------------------------------------------------
def test_recorder_survives_kill_rotates_and_prunes(tmp_path, frames, cfg):
    rc = replace(cfg.record, flush_ms=50.0)
    rec = McapRecorder(tmp_path / "a", rc).start()
    for f in frames[:1000]:
        rec.put(("rx", f))
    deadline = time.monotonic() + 300  # a bound for a loaded machine
    # the first 1000 are in flushed chunks
    while rec.flushed < 1000 and time.monotonic() < deadline:
        time.sleep(0.01)
    for f in frames[1000:1010]:
        rec.put(("rx", f))
    snapshot = tmp_path / "killed.mcap"
    # what a SIGKILL would leave: no summary, maybe a partial chunk
    shutil.copy(rec.files[0], snapshot)
    rec.stop()
    recovered = list(read_frames(snapshot))
    assert len(recovered) >= 1000 and recovered == frames[: len(recovered)]
    assert list(read_frames(rec.files[0])) == frames[:1010]
    # rotation by size: several complete files, nothing lost
    rec = McapRecorder(tmp_path / "b", replace(cfg.record, rotate_mib=0.02, flush_ms=10.0)).start()
    for i, f in enumerate(frames):
        rec.put(("rx", f))
        if i % 200 == 0:
            time.sleep(0.02)
    rec.stop()
    assert len(rec.files) >= 3
    assert [f for p in rec.files for f in read_frames(p)] == frames
    # retention: the oldest files go once the directory holds more than keep_mib
    rec = McapRecorder(tmp_path / "b", replace(cfg.record, keep_mib=0.05)).start()
    rec.stop()
    left = sorted((tmp_path / "b").glob("*.mcap"))
    assert sum(p.stat().st_size for p in left if p != rec.files[0]) <= 0.05 * 1024 * 1024
    assert rec.files[0] in left


def test_recorder_queue_full_drops_and_reports(tmp_path, cfg):
    rec = McapRecorder(tmp_path, replace(cfg.record, queue_size=1000))
    for i in range(1500):  # not started: nothing drains
        rec.put(("adv", i))
    assert rec.dropped == 500 and rec.state == RecorderState.OFF
    rec.start()
    rec._dropping_since = time.monotonic()
    assert rec.state == RecorderState.DROPPING
    rec.stop()


# --- the commands
# ---------------------------------------------------------------------------------------
def _feed_when_connected(channel, frames, n_buses):
    def go():
        _wait_connected(channel, n_buses)
        bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
        from brakesense.service.frames import frame_to_message

        for f in frames:
            bus.send(frame_to_message(f))
        bus.shutdown()

    th = threading.Thread(target=go, daemon=True)
    th.start()
    return th


def test_serve_command_on_a_virtual_bus(frames, onnx_model, tmp_path):
    from brakesense.cli import main

    channel = "svc-serve-cmd"
    mon = can.Bus(interface="virtual", channel=channel)
    mon.set_filters([{"can_id": 0x3A0, "can_mask": 0x7F0}])
    th = _feed_when_connected(channel, frames[:2000], 2)  # the monitor bus + the service's bus
    # wall time: 2000 frames take ~0.1 s when idle
    rc = main(
        [
            "serve",
            "--interface",
            "virtual",
            "--channel",
            channel,
            "--friction-model",
            onnx_model,
            "--record",
            str(tmp_path),
            "--duration",
            "4",
        ]
    )
    th.join(60)
    got = []
    while (m := mon.recv(0.1)) is not None:
        got.append(m)
    mon.shutdown()
    assert rc == 0
    assert len([m for m in got if m.arbitration_id == 0x3A0]) > 50
    files = list(tmp_path.glob("*.mcap"))
    assert len(files) == 1
    rec = list(read_frames(files[0]))
    assert [r for r in rec if isinstance(r, Frame)] == frames[:2000]
    # frames with their own data time: no clock advances
    assert not any(isinstance(r, Advance) for r in rec)


def test_serve_missing_interface_is_one_line(onnx_model, capsys):
    from brakesense.cli import main

    assert (
        main(
            ["serve", "--interface", "nosuchbus", "--channel", "x", "--friction-model", onnx_model]
        )
        == 2
    )
    err = capsys.readouterr().err.strip()
    assert "cannot open CAN interface nosuchbus:x" in err and "\n" not in err


def test_serve_process_notifies_systemd_and_stops_on_sigterm(onnx_model, tmp_path):
    sock_path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(sock_path)
    sock.settimeout(300)  # a bound for a cold start on a loaded machine
    env = dict(os.environ, NOTIFY_SOCKET=sock_path, WATCHDOG_USEC="400000", PYTHONPATH=str(ROOT))
    env.pop("WATCHDOG_PID", None)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "brakesense.cli",
            "serve",
            "--interface",
            "virtual",
            "--channel",
            "x",
            "--friction-model",
            onnx_model,
            "--record",
            str(tmp_path / "rec"),
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    msgs = []
    try:
        while not any("WATCHDOG=1" in m for m in msgs):
            msgs.append(sock.recv(4096).decode())
        assert msgs[0].startswith("READY=1")
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(300)
        while not any("STOPPING=1" in m for m in msgs):
            msgs.append(sock.recv(4096).decode())
    finally:
        if proc.poll() is None:
            proc.kill()
        sock.close()
    err = proc.stderr.read()
    assert rc == 0, err
    assert "signal 15: stopping" in err
    files = list((tmp_path / "rec").glob("*.mcap"))
    from mcap.reader import make_reader

    with open(files[0], "rb") as fh:
        assert make_reader(fh).get_summary() is not None  # finished cleanly


def test_notifier_abstract_socket_and_watchdog_env():
    from brakesense.io.systemd import Notifier

    name = f"brakesense-test-{os.getpid()}"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind("\0" + name)
    srv.settimeout(2)
    n = Notifier(
        {"NOTIFY_SOCKET": "@" + name, "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}
    )
    assert n.enabled and n.ping_interval_s == 1.0
    assert n.ready("up")
    assert srv.recv(100) == b"READY=1\nSTATUS=up"
    n.close()
    srv.close()
    off = Notifier({"WATCHDOG_USEC": "1000", "WATCHDOG_PID": "1"})
    assert not off.enabled and off.ping_interval_s is None and not off.watchdog()


def test_a_notify_socket_nobody_reads_drops_notifications_instead_of_blocking():
    """A full notify queue (net.unix.max_dgram_qlen, 10 by default without systemd) must not stall
    the live loop: sends fail at once and are dropped (warned once)."""
    import threading

    from brakesense.io.systemd import Notifier

    name = f"brakesense-full-{os.getpid()}"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind("\0" + name)
    n = Notifier({"NOTIFY_SOCKET": "@" + name})
    results: list[bool] = []
    t = threading.Thread(
        target=lambda: results.extend(n.status(f"s{i}") for i in range(2000)), daemon=True
    )
    t.start()
    t.join(60)  # a bound: blocking sends would never return
    assert not t.is_alive() and len(results) == 2000
    # the first went through; once the queue was full, sends dropped
    assert results[0] and not all(results)
    n.close()
    srv.close()


def test_monitor_json_and_summary(offline, cfg, capsys):
    import argparse

    from brakesense.commands import monitor as monitor_command
    from brakesense.live import monitor

    channel = "svc-monitor"
    th = _feed_when_connected(channel, offline[:300], 1)
    # duration is wall time; decoding the 300 frames takes ~10 ms on an idle machine
    args = argparse.Namespace(
        config="c_class_can",
        interface="virtual",
        channel=channel,
        json=True,
        duration=3.0,
        interval=1.0,
    )
    assert monitor_command.run(args) == 0
    th.join(60)
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(lines) == 300
    assert all(d["crc_ok"] and d["counter_ok"] for d in lines)
    assert {d["name"] for d in lines} == {
        "BS_Mass",
        "BS_Mu",
        "BS_BrakeForce",
        "BS_WheelLoad",
        "BS_Status",
        "BS_Diag",
    }
    mass = [d for d in lines if d["name"] == "BS_Mass"]
    assert mass[-1]["signals"]["V0"] is None  # SNA -> null
    state = monitor.MonitorState(cfg)
    for f in offline:
        state.add(f)
    text = state.summary()
    assert "mass 18" in text and "Fx [N]" in text and "BS_Mu" in text and "crc 0" in text


@pytest.mark.parametrize(
    "ignore_int, sig", [(False, signal.SIGINT), (False, signal.SIGTERM), (True, signal.SIGTERM)]
)
def test_monitor_stops_cleanly_on_sigterm_and_ctrl_c(tmp_path, ignore_int, sig):
    """SIGTERM or SIGINT: exit 0 with the final summary. SIGTERM also when the monitor runs as a
    background job of a non-interactive shell (SIGINT ignored: Python then never raises
    KeyboardInterrupt)."""
    err = tmp_path / "monitor.err"
    # SIGINT's disposition set explicitly before exec, whatever this process inherited (a CI job
    # started in the background has it ignored, and sh cannot reset an inherited ignore)
    disposition = "SIG_IGN" if ignore_int else "SIG_DFL"
    cmd = [
        sys.executable,
        "-c",
        f"import os, signal, sys; signal.signal(signal.SIGINT, signal.{disposition}); "
        "os.execv(sys.executable, [sys.executable, *sys.argv[1:]])",
        "-m",
        "brakesense.cli",
        "monitor",
        "--interface",
        "virtual",
        "--channel",
        "mon-sig",
    ]
    with err.open("w") as fh:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=fh, text=True)
    try:
        deadline = time.monotonic() + 300
        while (
            "monitor ready" not in err.read_text()
            and proc.poll() is None
            and time.monotonic() < deadline
        ):
            time.sleep(0.05)
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err.read_text()
    assert "virtual:mon-sig" in out  # the final summary


def test_monitor_summary_while_another_thread_adds_frames(offline, cfg):
    # the demo's receiving thread adds frames while the main thread renders: that once raised "deque
    # mutated during iteration" out of the rate count and killed the demo
    import threading

    from brakesense.live import monitor

    state = monitor.MonitorState(cfg)
    stop = threading.Event()
    errors = []

    def feed():
        try:
            t = 0.0
            while not stop.is_set():
                for f in offline[:600]:
                    t += 0.001
                    state.add(f, t)
        except BaseException as exc:  # checked below
            errors.append(exc)

    th = threading.Thread(target=feed, daemon=True)
    th.start()
    try:
        for _ in range(300):
            text = state.summary(now=1e9)
            assert "frames" in text
    finally:
        stop.set()
        th.join(10)
    assert not errors and state.frames > 0


def test_demo_writes_recording_and_report(run, tmp_path):
    from brakesense.live.demo import run_demo

    res = run_demo(tmp_path / "demo", "brake-run", ann=ConstantFriction(MU), results=[run])
    m = res.metrics
    for name in ("report.png", "report.json", "report.md", "traffic.log", "estimates.jsonl"):
        assert (tmp_path / "demo" / name).stat().st_size > 0, name
    assert len(res.recordings) == 1 and res.recordings[0].stat().st_size > 10_000
    assert m["crc_errors"] == 0 and m["counter_errors"] == 0 and m["recorder_dropped"] == 0
    assert abs(m["mass_error_pct"]) < 1.0
    assert m["wheels"]["FL"]["fx_corr"] > 0.9
    assert "mode" in res.summary and m["frames_in"] == len(res.input_frames)
    # faster than real time: said, and the rates are per second of data (BS_Mass every 10 ms: ~100 a
    # second)
    assert "faster than real time): input stopped (end of the scenario), not a fault" in res.summary
    rate = int(re.search(r"BS_Mass (\d+)/s of data", res.summary)[1])
    assert 90 <= rate <= 110, res.summary


@pytest.mark.slow
def test_demo_command_default_scenario(tmp_path):
    from brakesense.cli import main
    from brakesense.estimation.friction import DEFAULT_MODEL_PATH

    if not DEFAULT_MODEL_PATH.is_file():
        pytest.skip("no trained friction model yet (brakesense train)")
    assert main(["demo", "--out", str(tmp_path), "--quiet"]) == 0
    m = json.loads((tmp_path / "report.json").read_text())
    assert abs(m["mass_error_pct"]) < 1.0
    w = m["wheels"]
    assert all(v["mu_mae"] <= 0.08 for v in w.values()), w
    # measured 0.93 with 10 ms frames
    assert w["FL"]["fx_corr"] > 0.9 and w["FR"]["fx_corr"] > 0.9, w
    assert w["RL"]["fx_corr"] > 0.8 and w["RR"]["fx_corr"] > 0.8, w  # 0.83 (0.85 with 1 kHz data)


# --- three processes over udp_multicast (serve, simulated traffic, monitor)
# ---------------------------------
UDP_SCRIPT = r"""
import json, os, re, signal, socket, subprocess, sys, time
subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
subprocess.run(["ip", "route", "add", "224.0.0.0/4", "dev", "lo"], check=True)
exe = [sys.executable, "-m", "brakesense.cli"]
grp = "239.74.163.2"
model, scen, mon_path, rec = sys.argv[1:5]
out = os.path.dirname(mon_path)
# every output to a file: a pipe nobody reads until the end fills up and blocks its writer (a
# loaded machine makes both processes log more)
serve_log = open(os.path.join(out, "serve.log"), "w")
mon_err = open(os.path.join(out, "monitor.err"), "w")
# the frames simulate will send (the same run as a log): serve is stopped only once it has taken
# them all
same = os.path.join(out, "same.log")
subprocess.run(exe + ["simulate", scen, "--out", same, "--quiet"], check=True, timeout=600)
n_frames = sum(1 for line in open(os.path.join(out, "same.log")) if line.startswith("("))
notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
notify.bind(os.path.join(out, "notify"))
notify.settimeout(1.0)
serve = subprocess.Popen(
    exe + ["serve", "--interface", "udp_multicast", "--channel", grp, "--friction-model", model,
           "--record", rec],
    stderr=serve_log, text=True, env=dict(os.environ, NOTIFY_SOCKET=os.path.join(out, "notify")),
)
mon_out = open(mon_path, "w")
mon = subprocess.Popen(
    exe + ["monitor", "--interface", "udp_multicast", "--channel", grp, "--json"],
    stdout=mon_out, stderr=mon_err, text=True,
)
end = time.monotonic() + 300
def waiting(log, proc, text):
    return text not in open(log.name).read() and proc.poll() is None and time.monotonic() < end


while waiting(serve_log, serve, "receiving"):
    time.sleep(0.1)
while waiting(mon_err, mon, "monitor ready"):
    time.sleep(0.1)
sim = subprocess.run(
    exe + ["simulate", scen, "--to", "udp_multicast:" + grp, "--quiet"],
    capture_output=True, text=True, timeout=600,
)
rx = 0
while rx < n_frames and serve.poll() is None and time.monotonic() < end + 300:
    try:
        msg = notify.recv(65536).decode()
    except TimeoutError:
        continue
    m = re.search(r"STATUS=\S+ rx=(\d+)", msg)
    rx = int(m.group(1)) if m else rx
serve.send_signal(signal.SIGTERM)
rc_serve = serve.wait(300)  # generous: a loaded machine is slow, not broken
mon.send_signal(signal.SIGTERM)
rc_mon = mon.wait(300)
print(json.dumps({"rc_serve": rc_serve, "rc_sim": sim.returncode, "rc_mon": rc_mon,
                  "serve_log": open(serve_log.name).read()[-2000:], "sim_err": sim.stderr[-2000:],
                  "mon_err": open(mon_err.name).read()[-2000:]}))
"""


def _udp_possible() -> str | None:
    if os.geteuid() != 0 or shutil.which("unshare") is None or shutil.which("ip") is None:
        return "needs root, unshare and ip (private network namespace with a multicast route on lo)"
    try:
        import msgpack  # noqa: F401 - python-can's udp_multicast needs it
    except ImportError:
        return "python-can's udp_multicast needs msgpack (pip install msgpack)"
    r = subprocess.run(["unshare", "-n", "true"], capture_output=True)
    return None if r.returncode == 0 else f"unshare -n failed: {r.stderr.decode().strip()}"


SHORT_RUN_TOML = """duration_s = 2.5
initial_speed_kph = 0.0
mass_kg = 1800.0
[[driver]]
t_s = 0.0
action = "coast"
[[driver]]
t_s = 0.4
action = "speed"
target_kph = 40.0
[[driver]]
t_s = 1.6
action = "brake"
pressure_bar = 100.0
ramp_s = 0.1
[road]
mu = 0.8
"""


def _run_udp_script_in_a_private_network(
    onnx_model: str, scen: Path, mon_out: Path, rec: Path
) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run(
        [
            "unshare",
            "-n",
            sys.executable,
            "-c",
            UDP_SCRIPT,
            onnx_model,
            str(scen),
            str(mon_out),
            str(rec),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )


def _sent_signals_checked_by_independent_e2e(
    recording: Path, cfg_ids: dict[str, int]
) -> dict[int, list[str]]:
    """Per ID: every decoded signal of each frame the service sent (its recording), in order, each
    frame checked by an independent E2E implementation: right CRCs and +1 per transmission, however
    far the service fell behind on a loaded machine."""
    from e2e_check import IndependentE2E

    sent_check = IndependentE2E(cfg_ids)
    decoder = OutputDecoder(load_config())
    sent: dict[int, list[str]] = {}
    for _, _, d in iter_messages(recording, {"/can/tx"}):
        data = bytes.fromhex(d["data"])
        ok, _ = sent_check.check(d["id"], data)
        assert ok, d
        signals = decoder.decode(Frame(d["t_us"], d["id"], data)).as_dict()["signals"]
        sent.setdefault(d["id"], []).append(json.dumps(signals, sort_keys=True))
    assert sent_check.report.counter_jumps == 0, sent_check.report.counters
    return sent


def _assert_monitor_got_a_subsequence_flagging_each_loss(
    sent: dict[int, list[str]], lines: list[dict]
) -> None:
    """Multicast on a loaded machine may lose datagrams, and the monitor flags a counter jump
    exactly where one was lost."""
    for cid, frames in sent.items():
        got = [d for d in lines if d["id"] == cid]
        pos, i = [], 0
        for d in got:
            key = json.dumps(d["signals"], sort_keys=True)
            while i < len(frames) and frames[i] != key:
                i += 1
            assert i < len(frames), (
                f"{cid:#x}: the monitor decoded a frame the service never sent: {d}"
            )
            pos.append(i)
            i += 1
        # a counter jump where frames were lost; 15 k lost frames bring the 0..14 counter round
        # again
        lost_before = [(b - a) % 15 != 1 for a, b in zip(pos, pos[1:], strict=False)]
        assert [not d["counter_ok"] for d in got[1:]] == lost_before, cid


@pytest.mark.skipif(_udp_possible() is not None, reason=str(_udp_possible()))
def test_three_processes_over_udp_multicast(onnx_model, tmp_path):
    scen = tmp_path / "short.toml"
    scen.write_text(SHORT_RUN_TOML)
    mon_out, rec = tmp_path / "monitor.jsonl", tmp_path / "rec"
    r = _run_udp_script_in_a_private_network(onnx_model, scen, mon_out, rec)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.splitlines()[-1])
    assert res["rc_serve"] == 0 and res["rc_sim"] == 0 and res["rc_mon"] == 0, res
    cfg_ids = load_config().output.ids
    recording = next(rec.glob("*.mcap"))
    sent = _sent_signals_checked_by_independent_e2e(recording, cfg_ids)
    # what the monitor received in another process: a subsequence of what was sent, per ID
    lines = [json.loads(line) for line in mon_out.read_text().splitlines()]
    assert all(d["crc_ok"] for d in lines)
    _assert_monitor_got_a_subsequence_flagging_each_loss(sent, lines)
    # the service took every frame (the script waited for it) and estimated the run: mass at rest,
    # then the braking, in the frames it sent (what reached the monitor depends on multicast under
    # load: checked above)
    mass_id = cfg_ids["BS_Mass"]
    sent_mass = [json.loads(x) for x in sent[mass_id]]
    mass_t = [d["t_us"] for _, _, d in iter_messages(recording, {"/can/tx"}) if d["id"] == mass_id]
    assert mass_t[-1] - mass_t[0] >= 2_400_000
    valid = [d["Mass"] for d in sent_mass if d["MassValid"]]
    assert valid and abs(valid[-1] - 1800.0) < 18.0
    assert any(d["BrakeActive"] for d in sent_mass)
    assert any(d["name"] == "BS_Mass" for d in lines)


def test_non_finite_estimates_go_out_as_sna_never_an_exception(cfg):
    """An overflowing load or force (absurd inputs) is not a number a frame can carry: SNA, like
    NaN."""
    import math

    from brakesense.estimation.pipeline import Estimate
    from brakesense.service.outputs import OutputDecoder, OutputEncoder

    e = Estimate()
    e.fz_N[:] = [math.inf, -math.inf, math.nan, 4000.0]
    e.fx_N[:] = [-math.inf, math.nan, -1000.0, 0.0]
    out = []
    OutputEncoder(cfg).estimate_frames(e, 0, out)
    rows = {r.name: r.values for r in (OutputDecoder(cfg).decode(f) for f in out)}
    load, force = rows["BS_WheelLoad"], rows["BS_BrakeForce"]
    assert [math.isnan(load[f"Fz_{w}"]) for w in ("FL", "FR", "RL")] == [True, True, True]
    assert load["Fz_RR"] == pytest.approx(4000.0, abs=10.0)
    assert (
        math.isnan(force["Fx_FL"])
        and math.isnan(force["Fx_FR"])
        and force["Fx_RL"] == pytest.approx(-1000.0, abs=10)
    )


def test_demo_with_a_missing_friction_model_fails_before_it_simulates(tmp_path):
    from brakesense.live.demo import run_demo

    t0 = time.monotonic()
    with pytest.raises(ConfigError, match="friction model not found"):
        run_demo(tmp_path / "d", friction_model=tmp_path / "none.onnx")
    assert time.monotonic() - t0 < 10 and not (tmp_path / "d" / "traffic.log").exists()
