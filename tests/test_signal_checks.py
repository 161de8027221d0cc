"""Physical plausibility of the inputs (brakesense.estimation.signal_checks): each check alone, the
estimator's reaction, the service's frames, and the garbage-wheel-speed replay of issue #19."""

import math
import random
import tomllib

import numpy as np
import pytest
from simcache import simulated, straight_brake
from test_config import RAV4_LOG, RAV4_TOML, needs_real

from brakesense.errors import ConfigError
from brakesense.estimation import (
    ConstantFriction,
    Estimator,
    EstimatorConfig,
    SensorSample,
    WheelFlag,
)
from brakesense.estimation.signal_checks import (
    InputFault,
    SignalCheckConfig,
    SignalChecks,
    fault_names,
)
from brakesense.service.codec import MessageCodec, load_dbc
from brakesense.service.config import (
    DEFAULT_CONFIG,
    config_from_dict,
    load_config,
    resolve_config_path,
)
from brakesense.service.core import ServiceCore, estimator_config
from brakesense.service.frames import parse_candump_line
from brakesense.service.outputs import OutputDecoder
from brakesense.sim.traffic import sensor_frames
from brakesense.units import BAR, G
from brakesense.vehicle import load_vehicle

P = load_vehicle("c_class")
DT = 0.001
R = P.r_eff_m


class Drive:
    """A car at constant deceleration ``a`` from ``v0`` in a straight line, held bus values every
    ``cycle`` ticks (as the service holds them), fed to :class:`SignalChecks`; ``override(k, d)``
    changes a tick's values (``d``: the keyword dict)."""

    def __init__(
        self, cfg=None, v0=25.0, a=0.0, cycle=10, braking=False, brake_on=None, pressure=0.0
    ):
        self.c = SignalChecks(DT, R, cfg or SignalCheckConfig(frame_period_s=cycle * DT))
        self.v0, self.a, self.cycle, self.braking = v0, a, cycle, braking
        self.brake_on = braking if brake_on is None else brake_on
        self.pressure = pressure

    def values(self, k):
        held = k - k % self.cycle
        v = max(self.v0 + self.a * held * DT, 0.0)
        return dict(
            vx=v,
            vx_age=(k - held) * DT,
            ax=self.a,
            ay=0.0,
            yaw=0.0,
            swa=0.0,
            omega=[v / R] * 4,
            omega_age=[(k - held) * DT] * 4,
            v_wx=[v] * 4,
            braking=self.braking,
            brake_on=self.brake_on,
            pressure_Pa=self.pressure,
        )

    def run(self, n, start=0, override=None):
        out = []
        for k in range(start, start + n):
            d = self.values(k)
            if override is not None:
                override(k, d)
            out.append(self.c.update(k * DT, **d))
        return np.array(out)


def test_a_steady_braking_car_raises_no_fault():
    assert not Drive(a=-9.0, braking=True, pressure=100 * BAR).run(2500).any()


@pytest.mark.parametrize(
    "key, jump, fault",
    [
        ("omega", 30.0 / R, InputFault.WHEEL_SPEED_RATE),  # 30 m/s in 10 ms: 306 g
        ("vx", 3.0, InputFault.VEHICLE_SPEED_RATE),  # 3 m/s in 10 ms: 31 g
        ("ax", 25.0, InputFault.IMU_RATE),  # 25 m/s^2 in one 10 ms frame
        ("yaw", 0.5, InputFault.IMU_RATE),  # 0.5 rad/s in 10 ms: 50 rad/s^2
        ("swa", math.radians(45.0), InputFault.STEERING_RATE),  # 4500 deg/s
    ],
)
def test_a_change_no_car_makes_is_flagged_on_its_tick_and_clears_after_the_clean_time(
    key, jump, fault
):
    drive = Drive()
    drive.run(1000)  # settled
    k_bad = 1000

    def spike(k, d):
        if k_bad <= k < k_bad + 10:  # one frame of garbage, then back
            if key == "omega":
                d["omega"] = [d["omega"][0] + jump, *d["omega"][1:]]
            else:
                d[key] = d[key] + jump

    f = drive.run(1000, start=1000, override=spike)
    assert f[0] & fault, fault_names(f[0])  # the frame's own tick
    clean = int(SignalCheckConfig().clean_s / DT)
    # the jump back is a failure too: clean from the frame after it
    assert np.all(f[: 10 + clean] & fault) and not np.any(f[11 + clean :] & fault)
    if key == "omega":
        assert drive.c.wheel_mask == 0 and f[0] == InputFault.WHEEL_SPEED_RATE
    else:
        assert not f[0] & InputFault.WHEEL_SPEED_RATE


def test_the_largest_changes_real_cars_make_pass():
    """A wheel locking under ABS (40 g), a 1 g stop in 10 ms frames, a 1 kHz tick's jolt at
    standstill."""
    drive = Drive(braking=True)
    drive.run(100)

    def lock(k, d):
        if k >= 100:
            w = max(25.0 - 40 * G * (k - k % 10 - 100) * DT, 0.0)
            d["omega"] = [w / R, *d["omega"][1:]]

    assert not drive.run(200, start=100, override=lock).any()


def test_a_speed_that_contradicts_the_accelerometer_is_flagged():
    """A vehicle speed stuck while the accelerometer says 8 m/s^2 of braking."""
    drive = Drive(a=-8.0, braking=True)
    stuck = []

    def freeze(k, d):
        if k >= 500:
            d["vx"], d["vx_age"] = stuck[0] if stuck else stuck.append(d["vx"]) or d["vx"], 0.0

    f = drive.run(3000, override=freeze)
    first = np.flatnonzero(f & InputFault.SPEED_VS_ACCEL)
    assert len(first) and 500 < first[0] < 1500, first[:3]
    assert not np.any(f[:500])


def test_wheels_far_from_the_vehicle_speed_are_flagged_not_braking():
    drive = Drive()

    def scale(k, d):
        # a wrong tire size or a wheel-speed signal for another car
        d["omega"] = [w * 1.6 for w in d["omega"]]

    f = drive.run(1000, override=scale)
    assert np.all(f[300:] & InputFault.WHEELS_VS_SPEED) and not np.any(f[:150])


def test_lateral_acceleration_against_yaw_rate_flags_a_sign_error_not_a_curve():
    def curve(sign):
        def f(k, d):
            d["yaw"] = 0.2  # 0.2 rad/s at 25 m/s: a steady 5 m/s^2 curve
            d["ay"] = sign * 5.0

        return f

    assert not Drive().run(2000, override=curve(1.0)).any()
    f = Drive().run(2000, override=curve(-1.0))
    assert np.all(f[700:] & InputFault.LAT_ACCEL_VS_YAW) and not np.any(f[:400])


def test_pressure_without_the_brake_switch_is_flagged_only_where_the_car_sends_both():
    cfg = SignalCheckConfig(brake_switch=True, frame_period_s=0.01)
    f = Drive(cfg, braking=True, brake_on=False, pressure=40 * BAR).run(1000)
    assert np.all(f[400:] & InputFault.BRAKE_SWITCH) and not np.any(f[:250])
    # switch not sent
    assert not Drive(braking=True, brake_on=False, pressure=40 * BAR).run(1000).any()
    assert not Drive(cfg, braking=True, brake_on=True, pressure=40 * BAR).run(1000).any()


def test_bad_thresholds_are_refused():
    with pytest.raises(ValueError, match="clean_s must be > 0"):
        SignalCheckConfig(clean_s=0.0)


def _sample(v, a=-6.0, omega=None):
    return SensorSample(
        v,
        a,
        0.0,
        0.0,
        0.0,
        np.full(4, v / R) if omega is None else np.asarray(omega),
        True,
        80 * BAR,
    )


def test_estimator_a_vehicle_fault_invalidates_every_wheel_and_a_wheel_fault_that_wheel():
    est = Estimator(P, EstimatorConfig(), ann=ConstantFriction(0.8))
    v = 25.0
    for _ in range(300):
        v -= 6.0 * DT
        e = est.step(_sample(v))
    assert e.fx_valid.all() and e.input_faults == 0
    e = est.step(_sample(v, omega=[v / R + 40 / R, v / R, v / R, v / R]))  # 40 m/s in a tick on FL
    assert e.input_faults == InputFault.WHEEL_SPEED_RATE and est.implausible_wheels == 1
    assert not e.fx_valid[0] and e.fx_valid[1:].all() and math.isnan(e.fx_N[0])
    est.reset()
    for _ in range(300):
        v -= 6.0 * DT
        e = est.step(_sample(v))
    e = est.step(_sample(v + 5.0))  # the vehicle speed 5 m/s up in a tick
    assert e.input_faults & InputFault.VEHICLE_SPEED_RATE
    assert not e.fx_valid.any() and not e.mu_valid.any()


def test_a_parked_car_holds_its_mass_through_a_fault():
    """At standstill the mass is read from the struts; while a vehicle-speed fault is latched (a
    speed jumping 0 <-> 2.5 m/s from one tick to the next) the deflections of a heavier car must not
    reach it. Without the checks the same inputs do (the control)."""
    defl = np.asarray(P.s0_m) * 1.1

    def parked(vx=0.0, d=defl):
        return SensorSample(vx, 0.0, 0.0, 0.0, 0.0, np.full(4, vx / R), False, 0.0, np.asarray(d))

    masses = {}
    for on in (True, False):
        est = Estimator(
            P,
            EstimatorConfig(signal_checks=SignalCheckConfig(enabled=on)),
            ann=ConstantFriction(0.8),
        )
        for _ in range(1500):
            e = est.step(parked())
        assert e.mass_valid and e.input_faults == 0
        held = e.mass_kg
        for k in range(1, 4000):
            e = est.step(parked(vx=2.5 * (k % 2), d=defl * 1.6))
            assert bool(e.input_faults & InputFault.VEHICLE_SPEED_RATE) == on, k
        masses[on] = e.mass_kg
    assert masses[True] == pytest.approx(held, rel=0.002)
    assert masses[False] > held * 1.3  # the control: 1.6x the deflection reads far heavier


def test_a_fault_clears_after_its_clean_time_also_across_invalid_ticks():
    est = Estimator(P, EstimatorConfig(), ann=ConstantFriction(0.8))
    v = 25.0
    for _ in range(100):
        e = est.step(_sample(v, a=0.0))
    e = est.step(_sample(v + 5.0, a=0.0))
    assert e.input_faults & InputFault.VEHICLE_SPEED_RATE
    bad = SensorSample(math.nan, 0.0, 0.0, 0.0, 0.0, np.full(4, v / R), True, 80 * BAR)
    # the inputs unknown for longer than the clean time
    for _ in range(int(SignalCheckConfig().clean_s / DT) + 5):
        est.step(bad)
    e = est.step(_sample(v + 5.0, a=0.0))
    assert e.input_faults == 0  # cleared while the inputs were away


def _shipped_with(checks: dict | None, drop_switch: bool = False):
    path = resolve_config_path(DEFAULT_CONFIG)
    data = tomllib.loads(path.read_text())
    if checks is not None:
        data.setdefault("estimator", {})["checks"] = checks
    if drop_switch:
        del data["inputs"]["brake_switch"]
    return config_from_dict(data, str(path), path.parent)


def test_service_config_checks_table_and_the_brake_switch_follows_the_inputs():
    assert estimator_config(
        load_config()
    ).signal_checks.brake_switch  # the shipped DBC sends switch and pressure
    assert not estimator_config(_shipped_with(None, drop_switch=True)).signal_checks.brake_switch
    sc = estimator_config(
        _shipped_with({"clean_s": 1.5, "wheel_accel_max_mps2": 600.0})
    ).signal_checks
    assert sc.clean_s == 1.5 and sc.wheel_accel_max_mps2 == 600.0 and sc.brake_switch
    with pytest.raises(ConfigError, match=r"\[estimator.checks\]: unknown key 'clean'"):
        _shipped_with({"clean": 1.0})
    with pytest.raises(ConfigError, match=r"clean_s must be > 0"):
        _shipped_with({"clean_s": -1.0})
    with pytest.raises(ConfigError, match=r"enabled must be true or false"):
        _shipped_with({"enabled": 1})


GARBAGE_RUN = straight_brake(mu=0.8, speed_kph=100.0, noise=True, seed=3)


def _garbage(frames, t0_us, t1_us, seed=5):
    """ESC_WheelSpeeds frames between t0 and t1 replaced by random ones, every value within the
    DBC's range."""
    db = load_dbc()
    msg = db.get_message_by_name("ESC_WheelSpeeds")
    mc = MessageCodec(msg)
    rng = random.Random(seed)
    out = []
    for f in frames:
        if f.can_id == msg.frame_id and t0_us <= f.t_us < t1_us:
            vals = {s.name: rng.uniform(s.minimum, s.maximum) for s in msg.signals}
            f = f._replace(data=bytes(mc.encode(vals)))
        out.append(f)
    return out


def _service_out(frames, cfg):
    core = ServiceCore(
        cfg, estimator=Estimator(cfg.vehicle, estimator_config(cfg), ann=ConstantFriction(0.8))
    )
    out: list = []
    for f in frames:
        core.process(f, out)
    return out, core


def _brake_force_frames(frames, cfg):
    out, core = _service_out(frames, cfg)
    dec = OutputDecoder(cfg)
    bf = [d for d in map(dec.decode, out) if d is not None and d.name == "BS_BrakeForce"]
    mass = [d for d in map(dec.decode, out) if d is not None and d.name == "BS_Mass"]
    return bf, mass, core


def test_random_in_range_wheel_speeds_during_a_braking_give_no_valid_force():
    """Issue #19: one second of random ESC_WheelSpeeds frames (each value within the DBC's range)
    during a braking: at most 5 % of the BS_BrakeForce frames of that second claim a valid force
    (here: none on the second frame on), BS_Mass.InputFaults says why, and the clean braking around
    it raises no alarm."""
    cfg = load_config()
    run = simulated(GARBAGE_RUN)
    clean = sensor_frames(run, cfg)
    t_brake = 0.3e6
    t0, t1 = int(t_brake + 0.8e6), int(t_brake + 1.8e6)
    bf, mass, core = _brake_force_frames(_garbage(clean, t0, t1), cfg)
    during = [d for d in bf if t0 <= d.t_us < t1]
    valid = [d for d in during if any(d.values[f"FxValid_{w}"] for w in ("FL", "FR", "RL", "RR"))]
    assert len(during) >= 95 and len(valid) <= 0.05 * len(during), (len(valid), len(during))
    faults = [d.values["InputFaults"] for d in mass if t0 <= d.t_us < t1]
    assert sum(1 for f in faults if f & InputFault.WHEEL_SPEED_RATE) >= 0.95 * len(faults)
    # the same braking without the garbage: no input fault anywhere, forces valid while braking
    bf_clean, mass_clean, _ = _brake_force_frames(clean, cfg)
    assert not any(d.values["InputFaults"] for d in mass_clean)
    assert all(d.values["FxValid_FL"] for d in bf_clean if t0 <= d.t_us < t1)
    assert core.inputs_episode.episodes >= 1  # logged and recorded once per episode


@needs_real
def test_the_real_rav4_log_raises_no_input_fault(tmp_path):
    """60 s of a real car's traffic (highway, curves, speed changes) through its own mapping: no
    check fires."""
    p = tmp_path / "rav4.toml"
    p.write_text(RAV4_TOML)
    cfg = load_config(p)
    faults, wheels, ticks = [0], [0], [0]

    def sink(t_us, s, e):
        ticks[0] += 1
        faults[0] |= e.input_faults
        wheels[0] |= int(np.bitwise_or.reduce(e.wheel_flags))

    core = ServiceCore(
        cfg,
        estimator=Estimator(cfg.vehicle, estimator_config(cfg), ann=ConstantFriction(0.8)),
        tick_sink=sink,
    )
    out: list = []
    for f in filter(None, map(parse_candump_line, RAV4_LOG.read_text().splitlines())):
        core.process(f, out)
    assert ticks[0] > 55_000
    assert faults[0] == 0, fault_names(faults[0])
    assert not wheels[0] & (WheelFlag.WHEEL_SPEED_IMPLAUSIBLE | WheelFlag.DEFLECTION_IMPLAUSIBLE)


def test_the_monitor_names_the_implausible_inputs():
    from brakesense.live.monitor import MonitorState

    cfg = load_config()
    frames = _garbage(sensor_frames(simulated(GARBAGE_RUN), cfg), int(1.1e6), int(2.1e6))
    out, _ = _service_out(frames, cfg)
    state = MonitorState(cfg)
    for f in out:
        if f.t_us < 1.6e6:
            state.add(f)
    assert "IMPLAUSIBLE INPUTS: wheel_speed_rate (estimates not valid)" in state.summary()
    state = MonitorState(cfg)
    for f in out:
        if f.t_us < 1.0e6:
            state.add(f)
    assert "IMPLAUSIBLE" not in state.summary()


# --- E2E protection of input messages ([e2e.<message>])
# ------------------------------------------------
def _e2e_config(tmp_path, e2e: dict):
    """The shipped configuration on a copy of the shipped DBC whose ESC_Brake carries a counter and
    a CRC."""
    from brakesense.service.codec import DBC_DIR

    text = (DBC_DIR / "brakesense.dbc").read_text()
    anchor = ' SG_ BrkPress_Valid : 13|1@1+ (1,0) [0|1] "" BRAKESENSE\n'
    assert anchor in text
    text = text.replace(
        anchor,
        anchor + ' SG_ BrkCounter : 48|4@1+ (1,0) [0|14] "" BRAKESENSE\n'
        ' SG_ BrkCRC : 56|8@1+ (1,0) [0|255] "" BRAKESENSE\n',
    )
    (tmp_path / "e2e.dbc").write_text(text)
    path = resolve_config_path(DEFAULT_CONFIG)
    data = tomllib.loads(path.read_text())
    data["can"]["dbc"] = str(tmp_path / "e2e.dbc")
    data["e2e"] = {"ESC_Brake": e2e}
    # the shipped configuration's relative paths stay relative to it
    for k, v in list(data.items()):
        if k == "vehicle" and isinstance(v, str) and v.endswith(".toml"):
            data[k] = str(path.parent / v)
    return config_from_dict(data, "e2e.toml", path.parent)


def _protect(frames, cfg, corrupt=lambda k, counter, payload: (counter, payload)):
    """ESC_Brake frames with counter +1 per frame and a valid CRC; ``corrupt(k, counter, payload)``
    may change the k-th frame's counter and payload (after the CRC, for a CRC error)."""
    from brakesense.service.codec import E2EProtector

    db = load_dbc(cfg.dbc_path)
    msg = db.get_message_by_name("ESC_Brake")
    mc = MessageCodec(msg)
    prot = E2EProtector(0x0D8, 7, 8)
    out, k = [], 0
    for f in frames:
        if f.can_id == msg.frame_id:
            v = mc.decode(f.data)
            c = k % 15
            v["BrkCounter"], v["BrkCRC"] = c, 0
            payload = prot.protect(bytearray(mc.encode(v)))
            c2, payload = corrupt(k, c, payload)
            if c2 != c:
                v["BrkCounter"] = c2
                payload = prot.protect(bytearray(mc.encode(v)))
            f = f._replace(data=bytes(payload))
            k += 1
        out.append(f)
    return out


def _stale_brake_ticks(frames, cfg):
    """Data times [us] of the ticks whose brake inputs were stale (InputStale bit 4), and the
    core."""
    stale = []
    core = ServiceCore(
        cfg,
        estimator=Estimator(cfg.vehicle, estimator_config(cfg), ann=ConstantFriction(0.8)),
        tick_sink=lambda t, s, e: None,
    )
    out: list = []
    for f in frames:
        core.process(f, out)
        if core.stale_mask & 16:
            stale.append(f.t_us)
    return stale, core


def test_input_e2e_good_frames_pass_and_a_bad_crc_or_counter_stales_the_message_for_its_clean_time(
    tmp_path,
):
    cfg = _e2e_config(
        tmp_path, {"counter": "BrkCounter", "crc": "BrkCRC", "data_id": 0x0D8, "clean_ms": 200.0}
    )
    assert cfg.e2e[0].counter_max == 14 and cfg.e2e[0].max_delta == 1
    frames = sensor_frames(simulated(GARBAGE_RUN), cfg)
    stale, core = _stale_brake_ticks(_protect(frames, cfg), cfg)
    # all good: never stale
    assert core.agg.errors["e2e"] == 0 and not [t for t in stale if t > 100_000]

    def bad_crc(k, c, p):
        if k == 100:  # ESC_Brake every 10 ms: at 1.0 s
            p = bytearray(p)
            p[7] ^= 0x55
        return c, p

    stale, core = _stale_brake_ticks(_protect(frames, cfg, bad_crc), cfg)
    assert core.agg.errors["e2e"] == 1
    late = [t for t in stale if t > 100_000]
    assert late and abs(late[0] - 1_000_000) <= 10_000  # stale from the failing frame on
    assert 1_190_000 <= late[-1] <= 1_230_000  # and fresh again after the 200 ms clean time

    def repeated(k, c, p):
        return (
            (c - 1) % 15 if k == 150 else c
        ), p  # the frame of 1.5 s repeats the counter of the one before

    stale, core = _stale_brake_ticks(_protect(frames, cfg, repeated), cfg)
    assert core.agg.errors["e2e"] >= 1 and min(t for t in stale if t > 100_000) >= 1_490_000


def test_input_e2e_counter_steps_within_max_delta_are_frames_lost_not_faults(tmp_path):
    def two_lost(cfg):
        frames = _protect(sensor_frames(simulated(GARBAGE_RUN), cfg), cfg)
        brake = [i for i, f in enumerate(frames) if f.can_id == 0x0D8]
        lost = {brake[100], brake[101]}
        return [f for i, f in enumerate(frames) if i not in lost]

    cfg = _e2e_config(tmp_path, {"counter": "BrkCounter", "max_delta": 3})
    _, core = _stale_brake_ticks(two_lost(cfg), cfg)
    assert core.agg.errors["e2e"] == 0 and core.missed_frames >= 2  # counted as missing frames
    # max_delta 1: a step of 3 is a wrong sequence
    cfg = _e2e_config(tmp_path, {"counter": "BrkCounter"})
    _, core = _stale_brake_ticks(two_lost(cfg), cfg)
    assert core.agg.errors["e2e"] == 1


@pytest.mark.parametrize(
    "e2e, match",
    [
        ({"counter": "NoSuch"}, r"\[e2e.ESC_Brake\] counter: ESC_Brake has no signal 'NoSuch'"),
        ({}, r"needs 'counter' or 'crc'"),
        ({"counter": "BrkCounter", "max_delta": 0}, r"max_delta must be between 1 and 14"),
        ({"crc": "BrkPress_Master"}, r"crc: 'BrkPress_Master' must be one whole byte"),
        ({"counter": "BrkCounter", "bogus": 1}, r"unknown key 'bogus'"),
    ],
)
def test_input_e2e_configuration_errors_name_the_fix(tmp_path, e2e, match):
    with pytest.raises(ConfigError, match=match):
        _e2e_config(tmp_path, e2e)


def test_input_e2e_only_for_input_messages(tmp_path):
    cfg = _e2e_config(tmp_path, {"counter": "BrkCounter"})
    path = resolve_config_path(DEFAULT_CONFIG)
    data = tomllib.loads(path.read_text())
    data["can"]["dbc"] = str(cfg.dbc_path)
    data["e2e"] = {"BS_Mass": {"counter": "AliveCounter"}}
    with pytest.raises(ConfigError, match="'BS_Mass' is not an input message"):
        config_from_dict(data, "e2e.toml", path.parent)
