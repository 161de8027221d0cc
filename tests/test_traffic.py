"""Synthetic CAN traffic from the simulator: frames, cycle times, candump, MCAP, playing onto a
bus."""

import math
import re
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest
from simcache import simulated

from brakesense.errors import ConfigError
from brakesense.io.bus import parse_bus_spec
from brakesense.service.config import config_from_dict, load_config
from brakesense.service.core import InputAggregator
from brakesense.service.frames import Frame, candump_line, parse_candump_line
from brakesense.sim.traffic import (
    BRAKE_SWITCH_PA,
    RUN_GAP_S,
    TX_DELAY_US,
    play_on_bus,
    sensor_frames,
    summary,
    write_traffic,
)

ROOT = Path(__file__).resolve().parent.parent

SHORT = {
    "duration_s": 2.0,
    "initial_speed_kph": 40.0,
    "mass_kg": 1800.0,
    "driver": [
        {"t_s": 0.0, "action": "speed", "target_kph": 40.0},
        {"t_s": 1.0, "action": "brake", "pressure_bar": 60.0, "ramp_s": 0.1},
    ],
    "road": {"mu": 0.8},
    "sensors": {"noise": True, "seed": 5},
}


@pytest.fixture(scope="module")
def run():
    return simulated(SHORT)


@pytest.fixture(scope="module")
def cfg():
    return load_config()


def test_frames_follow_the_dbc_cycle_times(run, cfg):
    frames = sensor_frames(run, cfg)
    counts = summary(frames)
    # 2 s of data (t = 0 .. 2.000 s): phase i ms for the i-th message in ID order
    assert counts == {0x0C8: 201, 0x0D0: 200, 0x0D2: 200, 0x0D8: 200, 0x0E4: 200, 0x1F4: 100}
    ts = [f.t_us for f in frames]
    assert ts == sorted(ts)
    ws = [f.t_us for f in frames if f.can_id == 0x0D0]
    assert set(np.diff(ws)) == {10_000}
    assert ws[0] == 1000 * 1 + TX_DELAY_US  # second message in ID order: phase 1 ms
    assert all(len(f.data) == 8 and not f.is_extended for f in frames)


def test_frames_decode_back_to_the_sensors(run, cfg):
    """Traffic -> the service's own decoding reproduces the simulator's sensor values to DBC
    resolution."""
    from brakesense.estimation import SensorSample

    frames = sensor_frames(run, cfg)
    agg = InputAggregator(cfg)
    s = SensorSample(0.0, 0.0, 0.0, 0.0, 0.0, [0.0] * 4, False, math.nan, [math.nan] * 4)
    dt = run.t_s[1] - run.t_s[0]
    r = cfg.vehicle.r_eff_m
    checked = 0
    for f in frames:
        agg.apply(f)
        if f.can_id == 0x0D0 and f.t_us > 30_000:
            agg.fill(f.t_us, s)
            k = int(round((f.t_us - TX_DELAY_US) * 1e-6 / dt))
            om = run.sensors["omega_radps"][k]
            assert np.allclose(s.omega_radps, om, atol=0.005 / 3.6 / r + 1e-9)
            checked += 1
    assert checked > 150
    assert sum(agg.errors.values()) == 0
    # the last values of every input
    k_last = [f for f in frames if f.can_id == 0x1F4][-1]
    agg.fill(k_last.t_us, s)
    k = int(round((k_last.t_us - TX_DELAY_US) * 1e-6 / dt))
    assert np.allclose(s.deflection_m, run.sensors["defl_m"][k], atol=5e-6)


def test_held_values_carry_their_age(run, cfg):
    """The service holds a value between frames and tells the estimator how old it is: data time of
    the tick minus that of the frame that brought it."""
    from brakesense.estimation import SensorSample

    agg = InputAggregator(cfg)
    s = SensorSample(0.0, 0.0, 0.0, 0.0, 0.0, [0.0] * 4, False, math.nan, [math.nan] * 4)
    last = {}
    checked = 0
    for f in sensor_frames(run, cfg):
        agg.apply(f)
        last[f.can_id] = f.t_us
        if 0x0D0 in last and 0x0D2 in last:
            for lag in (0, 3000, 9000):
                t = f.t_us + lag
                if t - last[0x0D0] <= 10_000:
                    agg.fill(t, s)
                    assert s.omega_age_s == pytest.approx([(t - last[0x0D0]) * 1e-6] * 4, abs=1e-12)
                    assert s.vx_age_s == pytest.approx((t - last[0x0D2]) * 1e-6, abs=1e-12)
                    checked += 1
    assert checked > 300


def test_brake_switch_and_pressure(run, cfg):
    frames = [f for f in sensor_frames(run, cfg) if f.can_id == 0x0D8]
    from brakesense.service.codec import MessageCodec, load_dbc

    db_msg = MessageCodec(load_dbc(cfg.dbc_path).get_message_by_name("ESC_Brake"))  # all signals
    vals = [db_msg.decode(f.data) for f in frames]
    dt = run.t_s[1] - run.t_s[0]
    for f, v in zip(frames, vals):
        k = int(round((f.t_us - TX_DELAY_US) * 1e-6 / dt))
        p = run.sensors["p_master_Pa"][k]
        assert v["BrkPress_Master"] == pytest.approx(p / 1e5, abs=0.051)
        assert v["BrkSwitch"] == (1 if p > BRAKE_SWITCH_PA else 0)
        assert v["BrkPress_Valid"] == 1  # unmapped signal: its DBC start value


def test_candump_log_format_and_round_trip(tmp_path, run, cfg):
    path = tmp_path / "run.log"
    n = write_traffic([run, run], path)
    lines = path.read_text().splitlines()
    assert len(lines) == n == 2 * len(sensor_frames(run, cfg))
    pat = re.compile(r"^\(\d+\.\d{6}\) can0 [0-9A-F]{3}#[0-9A-F]{16}$")
    assert all(pat.match(line) for line in lines), lines[0]
    # python-can reads it back exactly
    msgs = list(can.CanutilsLogReader(str(path)))
    assert len(msgs) == n
    ours = [parse_candump_line(line) for line in lines]
    assert [m.arbitration_id for m in msgs] == [f.can_id for f in ours]
    assert [bytes(m.data) for m in msgs] == [f.data for f in ours]
    assert all(abs(m.timestamp - f.t_us * 1e-6) < 1e-6 for m, f in zip(msgs, ours))
    # the second run starts RUN_GAP_S after the first one ends
    first2 = [f for f in ours if f.t_us > (run.t_s[-1] + 1.0) * 1e6][0]
    assert first2.t_us * 1e-6 == pytest.approx(run.t_s[-1] + RUN_GAP_S, abs=0.01)


def test_candump_line_helpers():
    f = Frame(12_345_678, 0x1ABCDE0, b"\x01\x02", True)
    assert candump_line(f, "vcan0") == "(12.345678) vcan0 01ABCDE0#0102"
    assert parse_candump_line(candump_line(f)) == f
    remote = Frame(2_000_001, 0x123, b"", False, True)
    assert (
        candump_line(remote) == "(2.000001) can0 123#R"
        and parse_candump_line(candump_line(remote)) == remote
    )
    assert parse_candump_line("garbage") is None
    assert parse_candump_line("(1.000000) can0 351#") == Frame(1_000_000, 0x351, b"")


def test_frames_mcap_round_trip(tmp_path, run, cfg):
    from brakesense.io.logs import read_frames

    path = tmp_path / "run.mcap"
    n = write_traffic([run], path)
    back = list(read_frames(path))
    assert len(back) == n
    assert back == sensor_frames(run, cfg)


def test_simulate_cli_writes_candump(tmp_path):
    from brakesense.cli import main

    scen = tmp_path / "s.toml"
    scen.write_text('duration_s = 0.5\n[[driver]]\nt_s = 0.0\naction = "coast"\n[road]\nmu = 0.9\n')
    out = tmp_path / "s.log"
    assert main(["simulate", str(scen), "--out", str(out), "--quiet"]) == 0
    lines = out.read_text().splitlines()
    # 0..500 ms: 10 ms messages at phases 0..4 ms, the 20 ms one at 5 ms
    assert len(lines) == 51 + 4 * 50 + 25


def test_any_dbc_via_its_config(run, tmp_path):
    """The generator inverts any configuration's mapping: RAV4-format traffic, multi-signal steering
    included."""
    from test_config import RAV4_DBC, RAV4_TOML

    if not RAV4_DBC.is_file():
        pytest.skip("real RAV4 DBC not present")
    import tomllib

    rav4 = config_from_dict(tomllib.loads(RAV4_TOML), "rav4.toml")
    frames = sensor_frames(run, rav4, cycles_ms={"WHEEL_SPEEDS": 12.0})
    counts = summary(frames)
    assert counts[0xAA] == 167  # overridden cycle time
    from brakesense.estimation import SensorSample

    agg = InputAggregator(rav4)
    s = SensorSample(0.0, 0.0, 0.0, 0.0, 0.0, [0.0] * 4, False, math.nan, [math.nan] * 4)
    dt = run.t_s[1] - run.t_s[0]
    for f in frames:
        agg.apply(f)
    assert sum(agg.errors.values()) == 0
    last = frames[-1].t_us
    agg.fill(last, s)
    assert s.vx_mps == pytest.approx(run.sensors["vx_mps"][-1], abs=0.02)
    swa_frames = [f for f in frames if f.can_id == 0x25]
    k = int(round((swa_frames[-1].t_us - TX_DELAY_US) * 1e-6 / dt))
    assert s.swa_rad == pytest.approx(run.sensors["swa_rad"][k], abs=math.radians(0.1))
    with pytest.raises(ConfigError, match="not an input message"):
        sensor_frames(run, rav4, cycles_ms={"NOPE": 10})


def test_parse_bus_spec():
    assert parse_bus_spec("virtual:ch0") == ("virtual", "ch0")
    assert parse_bus_spec("udp_multicast:ff15:7079:7468:6f6e:6465:6d6f:6d63:6173") == (
        "udp_multicast",
        "ff15:7079:7468:6f6e:6465:6d6f:6d63:6173",
    )
    for bad in ("can0", ":x", "virtual:"):
        with pytest.raises(ConfigError, match="INTERFACE:CHANNEL"):
            parse_bus_spec(bad)


def test_play_on_bus_real_time_and_fast(run, cfg, player_clock):
    frames = sensor_frames(run, cfg)[:300]  # ~0.5 s of data
    rx = can.Bus(interface="virtual", channel="traffic-test", preserve_timestamps=True)
    try:
        # real time at 2x (a fake clock: the schedule exactly, whatever the machine's load): each
        # frame is stamped and sent at its data time / 2 after the start
        t0 = player_clock.now
        n = play_on_bus(run, "virtual:traffic-test", frames=frames, realtime=True, speed=2.0)
        assert n == 300
        got = [rx.recv(1.0) for _ in range(300)]
        assert [m.arbitration_id for m in got] == [f.can_id for f in frames]
        np.testing.assert_allclose(
            [m.timestamp - t0 for m in got],
            [(f.t_us - frames[0].t_us) * 1e-6 / 2.0 for f in frames],
            atol=1e-6,
        )
        # fast mode: data-time stamps survive on the virtual bus
        n = play_on_bus(run, "virtual:traffic-test", frames=frames, realtime=False)
        got = [rx.recv(1.0) for _ in range(300)]
        assert [round(m.timestamp * 1e6) for m in got] == [f.t_us for f in frames]
    finally:
        rx.shutdown()


def test_play_on_bus_stops_on_event(run, cfg):
    stop = threading.Event()
    stop.set()
    assert play_on_bus(run, "virtual:traffic-stop", frames=sensor_frames(run, cfg), stop=stop) == 0


def test_missing_interface_is_a_config_error(run):
    with pytest.raises(ConfigError, match="cannot open CAN interface"):
        play_on_bus(run, "nosuchinterface:can0", frames=[])


def test_simulate_cli_plays_onto_a_bus(tmp_path):
    from brakesense.cli import main

    scen = tmp_path / "s.toml"
    scen.write_text('duration_s = 0.3\n[[driver]]\nt_s = 0.0\naction = "coast"\n[road]\nmu = 0.9\n')
    rx = can.Bus(interface="virtual", channel="simulate-to")
    try:
        t0 = time.monotonic()
        assert main(["simulate", str(scen), "--to", "virtual:simulate-to", "--quiet"]) == 0
        assert time.monotonic() - t0 >= 0.25  # real time
        got = []
        while (m := rx.recv(0.05)) is not None:
            got.append(m)
    finally:
        rx.shutdown()
    assert len(got) == 31 + 4 * 30 + 15
    assert {m.arbitration_id for m in got} == {0x0C8, 0x0D0, 0x0D2, 0x0D8, 0x0E4, 0x1F4}


def test_held_value_ages_are_never_negative_and_the_fallback_speed_has_its_wheels_age(cfg):
    from brakesense.estimation import SensorSample
    from brakesense.service.core import INPUT_SLOTS

    _VX, _W = INPUT_SLOTS.vx, INPUT_SLOTS.wheels
    agg = InputAggregator(cfg)
    s = SensorSample(
        0.0, 0.0, 0.0, 0.0, 0.0, [0.0] * 4, False, math.nan, [math.nan] * 4, True, 0.0, [0.0] * 4
    )
    for k, i in enumerate(_W):
        agg.values[i] = 50.0 + k  # RR fastest
        agg.stamp[i] = 1000 * k
        agg.until[i] = 1_000_000
    agg.values[_VX] = 20.0
    agg.stamp[_VX] = 9000
    agg.until[_VX] = 1_000_000
    agg.fill(5000, s)  # the speed's frame is stamped after this tick (a clock that stepped back)
    assert s.vx_age_s == 0.0 and s.omega_age_s == pytest.approx([0.005, 0.004, 0.003, 0.002])
    agg.configured[_VX] = False  # no speed signal: the fastest wheel's speed, with that wheel's age
    agg.fill(5000, s)
    assert s.vx_mps == pytest.approx(53.0 * cfg.vehicle.r_eff_m) and s.vx_age_s == pytest.approx(
        0.002
    )
    agg.fill(5000, s, bad_wheels=0b1000)  # RR implausible: RL
    assert s.vx_mps == pytest.approx(52.0 * cfg.vehicle.r_eff_m) and s.vx_age_s == pytest.approx(
        0.003
    )


def test_the_vcan_suites_stored_traffic_is_what_the_simulator_makes(tmp_path):
    """tests/data/vcan/run.log (played in the slow guest instead of simulating there) is regenerated
    and compared: the same frames at the same instants; payloads may differ in a rare last bit where
    numpy's last digit moves a value across a DBC quantisation step."""
    import importlib.util

    from brakesense.io.logs import read_frames

    spec = importlib.util.spec_from_file_location(
        "vcan_traffic", ROOT / "tests" / "vcan" / "traffic.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    stored = list(read_frames(mod.LOG))
    fresh = list(read_frames(mod.write(tmp_path / "run.log")))
    assert [(f.t_us, f.can_id) for f in fresh] == [(f.t_us, f.can_id) for f in stored]
    assert sum(a.data != b.data for a, b in zip(fresh, stored)) <= 0.005 * len(stored), (
        "the simulator changed: regenerate with .venv/bin/python tests/vcan/traffic.py"
    )
