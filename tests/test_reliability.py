"""Issue 8, on the data timeline: bad frames per kind, stale inputs, implausible sensors, bus safety
(foreign frames on brakesense's IDs), 100 % bus load, and configuration errors through the CLI."""

import math
import os
import random
import struct
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from simcache import simulated

from brakesense.estimation import ConstantFriction
from brakesense.estimation.pipeline import Estimator, Mode, SensorSample, WheelFlag
from brakesense.io.recorder import McapRecorder, iter_messages
from brakesense.service.codec import E_NAN, FrameDecoder, MessageCodec, load_dbc
from brakesense.service.config import config_from_dict, load_config
from brakesense.service.core import ServiceCore, run_frames
from brakesense.service.frames import Frame
from brakesense.service.health import CAN_ERR_PROT
from brakesense.service.outputs import OutputDecoder, ServiceState
from brakesense.sim.traffic import sensor_frames
from brakesense.units import WHEELS
from brakesense.vehicle import load_vehicle

ROOT = Path(__file__).resolve().parent.parent
MU = 0.8
# standstill 0-0.6 s (mass), accelerate to 60 km/h, brake at 3.2 s to a stop
RUN = {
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
ID = {
    "wheels": 0x0D0,
    "vx": 0x0D2,
    "imu": 0x0E4,
    "steering": 0x0C8,
    "brake": 0x0D8,
    "suspension": 0x1F4,
}
CYCLE_US = {
    "wheels": 10_000,
    "vx": 10_000,
    "imu": 10_000,
    "steering": 10_000,
    "brake": 10_000,
    "suspension": 20_000,
}
STATUS_IDS = (0x3AF, 0x3AE)
OUT_CYCLE_US = 10_000


@pytest.fixture(scope="module")
def cfg():
    return load_config()


@pytest.fixture(scope="module")
def run():
    return simulated(RUN)


@pytest.fixture(scope="module")
def frames(run, cfg):
    return sensor_frames(run, cfg)


@pytest.fixture(scope="module")
def clean(frames, cfg):
    return run_frames(frames, cfg, ann=ConstantFriction(MU))


def held_friction(cfg, **changes):
    """The shipped estimator with the friction observer off: the friction is the ANN's alone, so a
    fault's effect on the forces is the force balance's alone (the observer would carry the
    balance's corrections from before the fault in the friction)."""
    from brakesense.service.core import estimator_config

    ecfg = replace(estimator_config(cfg), mu_observer_q_per_s=0.0, **changes)
    return Estimator(cfg.vehicle, ecfg, ann=ConstantFriction(MU))


def unbalanced(frames, cfg):
    """The clean run without the force balance: what the healthy wheels give while another is
    implausible (the balance needs all four shares, so it is skipped then; force_balance module)."""
    from brakesense.estimation.force_balance import ForceBalanceConfig

    return run_frames(
        frames, cfg, estimator=held_friction(cfg, force_balance=ForceBalanceConfig(enabled=False))
    )


def decode(cfg, out):
    dec = OutputDecoder(cfg)
    rows = [dec.decode(f) for f in out]
    assert all(r is not None for r in rows) and dec.crc_errors == 0 and dec.counter_errors == 0
    return rows


def col(rows, name, key):
    sel = [r for r in rows if r.name == name]
    return np.array([r.t_us for r in sel]), np.array([r.values[key] for r in sel], dtype=float)


def estimates(out):
    return [f for f in out if f.can_id not in STATUS_IDS]


def recode(frames, can_id, change):
    """Frames with the signals of ``can_id`` changed by ``change(t_us, values_dict)`` (returns the
    dict)."""
    db = load_dbc()
    mc = MessageCodec(next(m for m in db.messages if m.frame_id == can_id))
    out = []
    for f in frames:
        if f.can_id == can_id:
            v = change(f.t_us, mc.decode(f.data))
            if v is not None:
                f = f._replace(data=mc.encode(v))
        out.append(f)
    return out


# --- bad frames: every kind dropped, counted per kind (status frames, recording), never a crash
# ---------
def test_bad_frames_counted_per_kind_in_status_and_recording(frames, cfg, clean, tmp_path):
    good = next(f for f in frames if f.can_id == 0x0D0).data
    kinds = {
        "dlc": lambda t: [Frame(t, 0x0D0, good[:5]), Frame(t, 0x0D0, good + b"\0")],  # short, long
        "fd": lambda t: [Frame(t, 0x0D0, good, is_fd=True)],  # CAN FD on a classic message
        # > 500 km/h
        "range": lambda t: [
            Frame(t, 0x0D0, struct.pack("<4H", 65535, 5000, 5000, 5000)),  # SNA
            Frame(t, 0x0D0, struct.pack("<4H", 50001, 5000, 5000, 5000)),
        ],
        "remote_frame": lambda t: [Frame(t, 0x0D0, b"", is_remote=True)],
        "error_frame": lambda t: [Frame(t, CAN_ERR_PROT, bytes(8), is_error=True)],
        "ignored": lambda t: [
            Frame(t, 0x555, b"\x01\x02"),
            Frame(t, 0x0D0, good, is_extended=True),
        ],
    }
    junk, injected = [], []
    for i, f in enumerate(frames):
        junk.append(f)
        if i % 40 == 7:
            for kind, make in kinds.items():
                for j in make(f.t_us):
                    junk.append(j)
                    injected.append((j.t_us, kind))
    rec = McapRecorder(tmp_path / "rec", replace(cfg.record, flush_ms=20.0)).start()
    core = ServiceCore(cfg, ann=ConstantFriction(MU), recorder=rec)
    out = []
    for item in junk:
        core.process(item, out)  # never raises
    rec.stop()
    # dropped: the estimates are exactly those of the clean traffic
    assert estimates(out) == estimates(clean)
    total = {k: sum(1 for _, kk in injected if kk == k) for k in kinds}
    errs = core.agg.errors
    assert {k: errs[k] for k in ("dlc", "fd", "range", "remote_frame", "error_frame")} == {
        k: total[k] for k in ("dlc", "fd", "range", "remote_frame", "error_frame")
    }
    assert errs["nan"] == 0 and core.agg.decoder.ignored >= total["ignored"]
    # the status frames count per kind, up to their own data time
    rows = decode(cfg, out)
    status = {r.t_us: r.values for r in rows if r.name == "BS_Status"}
    diag = {r.t_us: r.values for r in rows if r.name == "BS_Diag"}
    assert status.keys() == diag.keys() and len(diag) > 40
    for t in list(diag)[::7]:
        n = {k: sum(1 for tj, kk in injected if kk == k and tj <= t) for k in kinds}
        d, s = diag[t], status[t]
        assert (d["DlcErrors"], d["RangeErrors"], d["NanErrors"]) == (
            n["dlc"] & 0xFF,
            n["range"] & 0xFF,
            0,
        )
        assert (d["FdFrames"], d["RemoteFrames"]) == (n["fd"] & 0xF, n["remote_frame"] & 0xF)
        assert s["FramesDropped"] == n["dlc"] + n["fd"] + n["range"] + n["remote_frame"]
        assert s["ErrorFrames"] == n["error_frame"] & 0xFF
    # ... and the recording has every counter in full on /brakesense/health
    health = [d for _, _, d in iter_messages(rec.files[0], {"/brakesense/health"})]
    assert len(health) == len(diag)
    last = health[-1]
    n = {k: sum(1 for tj, kk in injected if kk == k and tj <= last["t_us"]) for k in kinds}
    assert {
        k: last["frame_errors"][k] for k in ("dlc", "fd", "range", "remote_frame", "error_frame")
    } == {k: n[k] for k in ("dlc", "fd", "range", "remote_frame", "error_frame")}
    assert last["frames_ignored"] >= n["ignored"]


FLOAT_DBC = """VERSION ""
NS_ :
BS_:
BU_: ACU BRAKESENSE
BO_ 300 ACU_Float: 8 ACU
 SG_ LongAccelF : 0|32@1- (1,0) [-30|30] "m/s^2" BRAKESENSE
 SG_ LatAccelF : 32|32@1- (1,0) [-30|30] "m/s^2" BRAKESENSE
BA_DEF_ BO_  "GenMsgCycleTime" INT 0 65535;
BA_ "GenMsgCycleTime" BO_ 300 10;
SIG_VALTYPE_ 300 LongAccelF : 1;
SIG_VALTYPE_ 300 LatAccelF : 1;
"""


def test_nan_and_inf_after_scaling_are_dropped_and_counted(tmp_path, frames):
    p = tmp_path / "float.dbc"
    p.write_text(FLOAT_DBC)
    db = load_dbc(p)
    mc = MessageCodec(db.get_message_by_name("ACU_Float"))
    for bad in (math.nan, math.inf, -math.inf):
        assert mc.decode_checked(struct.pack("<ff", bad, 1.0)) == E_NAN
        assert mc.decode_checked(struct.pack("<ff", 1.0, bad)) == E_NAN
    assert mc.decode_checked(struct.pack("<ff", 1.5, -2.0)) == (1.5, -2.0)
    fd = FrameDecoder(db)
    assert fd.decode(300, struct.pack("<ff", math.inf, 0.0)) is None and fd.errors["nan"] == 1
    # through the service: a DBC where the IMU sends IEEE floats; NaN/inf frames never reach the
    # estimator
    base = (ROOT / "brakesense" / "data" / "dbc" / "brakesense.dbc").read_text()
    msg = FLOAT_DBC[FLOAT_DBC.index("BO_ 300") : FLOAT_DBC.index("BA_DEF_")]
    cm = base.index("CM_ ")
    both = tmp_path / "both.dbc"
    both.write_text(
        base[:cm] + msg + "\n" + base[cm:] + '\nBA_ "GenMsgCycleTime" BO_ 300 10;\n'
        "SIG_VALTYPE_ 300 LongAccelF : 1;\nSIG_VALTYPE_ 300 LatAccelF : 1;\n"
    )
    d = load_config_dict()
    d["can"]["dbc"] = str(both)
    d["inputs"]["ax"] = {"message": "ACU_Float", "signal": "LongAccelF", "unit": "m/s^2"}
    d["inputs"]["ay"] = {"message": "ACU_Float", "signal": "LatAccelF", "unit": "m/s^2"}
    fcfg = config_from_dict(d, "float.toml", ROOT / "brakesense" / "data" / "configs")
    acu = MessageCodec(load_dbc().get_message_by_name("ACU_Kinematics"))
    good, bad = [], []
    for i, f in enumerate(frames):
        if f.can_id == 0x0E4:
            v = acu.decode(f.data)
            good.append(Frame(f.t_us, 300, struct.pack("<ff", v["LongAccel"], v["LatAccel"])))
            if i % 20 == 3:
                bad += [
                    Frame(f.t_us, 300, struct.pack("<ff", math.nan, 0.0)),
                    Frame(f.t_us, 300, struct.pack("<ff", 0.0, -math.inf)),
                ]
        good.append(f)  # the yaw rate still comes from ACU_Kinematics
    # stable: a bad frame after the good one of its time
    mixed = sorted(good + bad, key=lambda f: f.t_us)
    ref = run_frames(good, fcfg, ann=ConstantFriction(MU))
    core = ServiceCore(fcfg, ann=ConstantFriction(MU))
    out = []
    for f in mixed:
        core.process(f, out)
    assert bad and core.agg.errors["nan"] == len(bad) and core.agg.errors["range"] == 0
    assert estimates(out) == estimates(ref)
    assert sum(f.can_id == 0x3A2 for f in out) > 300
    diag = [r.values for r in decode(fcfg, out) if r.name == "BS_Diag"]
    assert diag[-1]["NanErrors"] == len(bad) & 0xFF


def load_config_dict() -> dict:
    import tomllib

    return tomllib.loads(
        (ROOT / "brakesense" / "data" / "configs" / "c_class_can.toml").read_text()
    )


# --- stale and missing inputs: invalid within two output cycles, valid again when they return
# --------------
@pytest.mark.parametrize(
    "group,t0,t1",
    [
        ("wheels", 2.0, 2.3),
        ("vx", 2.0, 2.3),
        ("imu", 2.0, 2.3),
        ("steering", 2.0, 2.3),
        # while braking: a stale brake signal must not read as "released, Fx = 0 valid"
        (
            "brake",
            3.6,
            3.9,
        ),
        ("suspension", 0.15, 0.4),  # at standstill (until 0.6 s): the mass estimator stops updating
    ],
)
def test_stale_input_invalidates_dependents_within_two_cycles_and_recovers(
    frames, cfg, group, t0, t1
):
    cid = ID[group]
    t0_us, t1_us = int(t0 * 1e6), int(t1 * 1e6)
    cut = [f for f in frames if not (f.can_id == cid and t0_us <= f.t_us < t1_us)]
    rows = decode(cfg, run_frames(cut, cfg, ann=ConstantFriction(MU)))
    t_last = max(f.t_us for f in frames if f.can_id == cid and f.t_us < t0_us)
    t_back = min(f.t_us for f in frames if f.can_id == cid and f.t_us >= t1_us)
    stale_at = t_last + 3 * CYCLE_US[group]  # timeout = stale_factor (3) x the DBC cycle time
    t, mode = col(rows, "BS_Mass", "Mode")
    _, active = col(rows, "BS_Mass", "MassActive")
    fxv = np.array([col(rows, "BS_BrakeForce", f"FxValid_{w}")[1] for w in WHEELS]).T
    gone = (t > stale_at) & (t < t_back)
    first = t[gone][0]
    # the first output cycle after the timeout already shows it
    assert first - stale_at <= 2 * OUT_CYCLE_US
    back = (t >= t_back + 2 * OUT_CYCLE_US) & (
        t < min(t_back + 150_000, 550_000 if group == "suspension" else 1e12)
    )
    before = (t > t_last - 200_000) & (t <= t_last)
    if group == "suspension":
        assert active[before].all() and not active[gone].any() and active[back].all()
        assert (mode[gone] == Mode.STANDSTILL_MASS).sum() == 0
    else:
        assert np.all(mode[gone] == Mode.INVALID_INPUT) and not fxv[gone].any()
        assert np.all(mode[back] != Mode.INVALID_INPUT) and fxv[back].all()
        assert np.all(mode[before] != Mode.INVALID_INPUT) and fxv[before].all()
    bit = 1 << list(ID).index(group)
    st = [r.values for r in rows if r.name == "BS_Status" and stale_at < r.t_us < t_back]
    assert st and all(
        v["InputStale"] & bit and v["ServiceState"] == ServiceState.DEGRADED for v in st
    )
    st = [r.values for r in rows if r.name == "BS_Status" and r.t_us > t_back + 2 * OUT_CYCLE_US]
    assert st[0]["InputStale"] & bit == 0


def test_missing_input_frames_are_counted(frames, cfg):
    rng = random.Random(3)
    t_end = frames[-1].t_us
    drop = {
        i
        for i, f in enumerate(frames)
        if 100_000 < f.t_us < t_end - 100_000 and rng.random() < 0.02
    }
    kept = [f for i, f in enumerate(frames) if i not in drop]
    core = ServiceCore(cfg, ann=ConstantFriction(MU))
    out = []
    for f in kept:
        core.process(f, out)
    # each missing frame, also several in a row
    assert len(drop) > 40 and core.agg.missed == len(drop)
    diag = [r for r in decode(cfg, out) if r.name == "BS_Diag"]
    # not yet seen as missing
    late = sum(1 for i in drop if frames[i].t_us > diag[-1].t_us - 60_000)
    assert len(drop) - late <= diag[-1].values["MissedFrames"] <= len(drop)
    assert diag[0].values["MissedFrames"] == 0


# --- implausible sensors: that wheel invalid, the others untouched
# ------------------------------------------
def _wheel_cols(rows, key):
    return np.array(
        [
            col(rows, "BS_BrakeForce" if key.startswith("Fx") else "BS_Mu", f"{key}_{w}")[1]
            for w in WHEELS
        ]
    ).T


T_STUCK = int(3.35e6)  # braking: the vehicle slows down, the FL sensor keeps its last value


def stuck_fl(frames):
    """The run's frames with the FL wheel speed frozen from T_STUCK on."""
    frozen = {}

    def stuck(t, v):
        if t >= T_STUCK:
            frozen.setdefault("FL", v["WhlSpd_FL"])
            v["WhlSpd_FL"] = frozen["FL"]
            return v
        return None

    return recode(frames, 0x0D0, stuck)


def test_stuck_wheel_speed_invalidates_that_wheel_only(frames, cfg):
    t_stuck = T_STUCK
    rows = decode(cfg, run_frames(stuck_fl(frames), cfg, estimator=held_friction(cfg)))
    ref = decode(cfg, run_frames(frames, cfg, estimator=held_friction(cfg)))
    t, _ = col(rows, "BS_BrakeForce", "Fx_FL")
    fx, fxv, muv = (
        _wheel_cols(rows, "Fx"),
        _wheel_cols(rows, "FxValid"),
        _wheel_cols(rows, "MuValid"),
    )
    fx0, fxv0 = _wheel_cols(ref, "Fx"), _wheel_cols(ref, "FxValid")
    # detected within 0.5 s (1.5 m/s of deceleration + 0.2 s)
    late = (t > t_stuck + 500_000) & (t < 4.3e6)
    assert late.sum() > 30
    assert not fxv[late, 0].any() and not muv[late, 0].any() and np.isnan(fx[late, 0]).all()
    # the other wheels: valid throughout; once the fault is found, exactly their unbalanced values
    assert np.array_equal(fxv[:, 1:], fxv0[:, 1:]) and fxv[late, 1:].all()
    fx_nb = _wheel_cols(decode(cfg, unbalanced(frames, cfg)), "Fx")
    assert np.array_equal(fx[late, 1:], fx_nb[late, 1:])
    early = t < t_stuck
    assert np.array_equal(fx[early], fx0[early], equal_nan=True)
    st = [
        r.values["ServiceState"]
        for r in rows
        if r.name == "BS_Status" and t_stuck + 500_000 < r.t_us < 4.3e6
    ]
    assert st and all(s == ServiceState.DEGRADED for s in st)


def test_a_stuck_wheel_under_the_friction_observer_leaves_the_other_wheels_friction_as_without_it(
    frames, cfg, clean
):
    """The shipped estimator (observer on): the stuck wheel's own friction and force go invalid, and
    what it fed the force balance before it was found does not stay in the others' friction."""
    t_stuck = T_STUCK
    rows = decode(cfg, run_frames(stuck_fl(frames), cfg, ann=ConstantFriction(MU)))
    ref = decode(cfg, clean)
    t, _ = col(rows, "BS_Mu", "Mu_FL")
    mu, muv, mu0 = _wheel_cols(rows, "Mu"), _wheel_cols(rows, "MuValid"), _wheel_cols(ref, "Mu")
    late = (t > t_stuck + 500_000) & (t < 4.3e6)
    assert late.sum() > 30 and not muv[late, 0].any()
    assert muv[late][:, 1:].all()
    # the others: as on the clean run, to within the mu target (0.22 off before a new fault made
    # them distrust what the balance had taught them)
    assert np.nanmax(np.abs(mu[late][:, 1:] - mu0[late][:, 1:])) < 0.08


def test_wheel_speed_far_from_the_others_invalidates_it_and_recovers(frames, cfg):
    t_a, t_b = int(1.5e6), int(2.2e6)  # FR reads 40 km/h too fast while driving, then right again

    def far(t, v):
        if t_a <= t < t_b:
            v["WhlSpd_FR"] = v["WhlSpd_FR"] + 40.0
            return v
        return None

    rows = decode(cfg, run_frames(recode(frames, 0x0D0, far), cfg, ann=ConstantFriction(MU)))
    t, _ = col(rows, "BS_BrakeForce", "Fx_FR")
    fxv = _wheel_cols(rows, "FxValid")
    assert fxv[(t > t_a + 250_000) & (t < t_b), 1].sum() == 0  # invalid 0.2 s after it went wrong
    assert fxv[(t > t_a) & (t < t_b)][:, [0, 2, 3]].all()
    assert fxv[
        (t > t_b + 600_000) & (t < 3.2e6), 1
    ].all()  # plausible again 0.5 s after it is right
    # while braking: a wheel faster than the car and the other wheels (cannot be braked)
    t_c = int(3.4e6)

    def far_braking(t, v):
        if t >= t_c:
            v["WhlSpd_RL"] = min(v["WhlSpd_RL"] + 30.0, 499.0)
            return v
        return None

    rows = decode(
        cfg, run_frames(recode(frames, 0x0D0, far_braking), cfg, estimator=held_friction(cfg))
    )
    ref = decode(cfg, run_frames(frames, cfg, estimator=held_friction(cfg)))
    t, _ = col(rows, "BS_BrakeForce", "Fx_RL")
    fx, fxv, fx0 = _wheel_cols(rows, "Fx"), _wheel_cols(rows, "FxValid"), _wheel_cols(ref, "Fx")
    sel = (t > t_c + 250_000) & (t < 4.3e6)
    assert sel.sum() > 50 and not fxv[sel, 2].any()
    ok = [0, 1, 3]
    assert np.array_equal(fx[t < t_c], fx0[t < t_c], equal_nan=True) and fxv[sel][:, ok].all()
    fx_nb = _wheel_cols(decode(cfg, unbalanced(frames, cfg)), "Fx")
    assert np.array_equal(fx[sel][:, ok], fx_nb[sel][:, ok])


def test_deflection_out_of_range_invalidates_that_wheel_and_holds_the_mass(frames, cfg, clean):
    # at standstill: RL reads 350 mm (in the DBC range, beyond the travel)
    t_a, t_b = (
        int(0.2e6),
        int(0.4e6),
    )

    def bad(t, v):
        if t_a <= t < t_b:
            v["Defl_RL"] = 350.0
            return v
        return None

    rows = decode(cfg, run_frames(recode(frames, 0x1F4, bad), cfg, ann=ConstantFriction(MU)))
    ref = decode(cfg, clean)
    t, mass = col(rows, "BS_Mass", "Mass")
    _, active = col(rows, "BS_Mass", "MassActive")
    fxv = _wheel_cols(rows, "FxValid")
    gone = (t >= t_a + 10_000) & (t < t_b)
    assert not fxv[gone, 2].any() and fxv[gone][:, [0, 1, 3]].all()
    assert not active[gone].any() and np.all(mass[gone] == mass[gone][0])  # held, not fed 350 mm
    held = mass[gone][0]
    _, mass0 = col(ref, "BS_Mass", "Mass")
    assert abs(held - mass0[gone][0]) < 5.0
    back = (t > t_b + 550_000) & (t < 1.2e6)
    assert fxv[back].all()
    assert abs(mass[-1] - mass0[-1]) < 0.01 * mass0[-1]


LOCKING = {
    "duration_s": 6.0,
    "stop_after_halt_s": 0.3,
    "initial_speed_kph": 60.0,
    "mass_kg": 1800.0,
    "abs": False,
    "driver": [
        {"t_s": 0.0, "action": "speed", "target_kph": 60.0},
        {"t_s": 0.3, "action": "brake", "pressure_bar": 150.0, "ramp_s": 0.15},
    ],
    "road": {"mu": 0.3},
    "sensors": {"noise": True, "seed": 5},
}


def test_plausibility_leaves_healthy_driving_alone(run, frames, cfg, clean):
    """No false alarm: ABS braking, the clean run, and a locked-wheel (no ABS) braking on a low-mu
    road."""
    rows = decode(cfg, clean)
    assert all(
        r.values["ServiceState"] != ServiceState.DEGRADED or r.values["InputStale"]
        for r in rows
        if r.name == "BS_Status" and r.t_us > 200_000
    )
    veh = load_vehicle("c_class")
    r = simulated(LOCKING)
    s = r.sensors
    assert (s["omega_radps"] == 0).any(axis=0).all()  # every wheel locks
    est = Estimator(veh, ann=ConstantFriction(0.3))
    flags = 0
    for k in range(len(r.t_s)):
        e = est.step(
            SensorSample(
                s["vx_mps"][k],
                s["ax_mps2"][k],
                s["ay_mps2"][k],
                s["yaw_rate_radps"][k],
                s["swa_rad"][k],
                s["omega_radps"][k],
                False,
                s["p_master_Pa"][k],
                s["defl_m"][k],
            )
        )
        flags |= int(np.bitwise_or.reduce(e.wheel_flags))
    assert not flags & (WheelFlag.WHEEL_SPEED_IMPLAUSIBLE | WheelFlag.DEFLECTION_IMPLAUSIBLE)


# --- bus safety: only brakesense's IDs, on its cycle; another node on them -> detected, reported,
# silent ----
def test_transmits_only_its_configured_ids_on_its_cycle(clean, cfg):
    ids = {f.can_id for f in clean}
    assert ids == set(cfg.output.ids.values())
    for cid in ids:
        ts = np.array([f.t_us for f in clean if f.can_id == cid])
        step = 100_000 if cid in STATUS_IDS else OUT_CYCLE_US
        assert np.all(np.diff(ts) == step) and np.all(ts % step == 0)


@pytest.mark.parametrize("stop", [True, False])
def test_foreign_frames_on_our_ids_are_detected_and_stop_transmission(frames, cfg, stop):
    resume_ms = 500.0
    c = cfg.with_(output=replace(cfg.output, stop_on_foreign=stop, foreign_resume_ms=resume_ms))
    t_a, t_b = int(2.0e6), int(2.2e6)
    foreign = [Frame(t, 0x3A0, bytes([0x55] * 8)) for t in range(t_a, t_b, 10_000)]
    mixed = sorted(frames + foreign, key=lambda f: f.t_us)
    core = ServiceCore(c, ann=ConstantFriction(MU))
    out = []
    for f in mixed:
        core.process(f, out)
    assert core.stats.foreign_frames == len(foreign) and core.foreign_ids == {0x3A0: len(foreign)}
    sent_t = np.array([f.t_us for f in out])
    last_foreign = foreign[-1].t_us
    rows = decode(c, [f for f in out if f.can_id == 0x3AE])
    conflict = {r.t_us: r.values["IdConflict"] for r in rows}
    resume_us = int(resume_ms * 1000)
    # IdConflict until 1 s after it is over
    shown = last_foreign + 1_000_000 + (resume_us if stop else 0)
    if stop:  # fail silent from the first foreign frame until resume_ms after the last
        assert not ((sent_t >= t_a) & (sent_t < last_foreign + resume_us)).any()
        assert (sent_t >= last_foreign + resume_us).sum() > 100  # and back afterwards
        assert core.stats.outputs_held > 0
        assert all(v == 1 for t, v in conflict.items() if last_foreign + resume_us <= t <= shown)
    else:
        assert ((sent_t >= t_a) & (sent_t < t_b)).sum() >= 4 * 20
        assert all(v == 1 for t, v in conflict.items() if t_a <= t <= shown)
    assert any(v == 1 for v in conflict.values())  # a bus consumer sees that there was a conflict
    assert all(v == 0 for t, v in conflict.items() if t < t_a or t > shown)
    assert not core.foreign.active and core.foreign.episodes == 1  # reported once, as one episode


# --- 100 % bus load: the tick schedule on the data timeline holds, what was dropped is counted
# ----------------
BIT_US = 2  # 500 kbit/s
FRAME_BITS = 111  # 11-bit ID, 8 data bytes, without stuffing


def flood(base: list[Frame], seconds: float, drop_rate: float, seed: int = 1):
    """``base`` sensor traffic repeated to ``seconds``, every free slot of a 500 kbit/s bus filled
    with other nodes' frames (and some junk on our IDs); ``drop_rate`` of the sensor frames removed
    (lost on the way)."""
    rng = random.Random(seed)
    span = (
        base[-1].t_us // 20_000
    ) * 20_000  # a multiple of every cycle: the repeats join without a gap
    base = [f for f in base if f.t_us < span]
    reps = int(math.ceil(seconds * 1e6 / span))
    sensors = [
        f._replace(t_us=f.t_us + k * span)
        for k in range(reps)
        for f in base
        if f.t_us + k * span <= seconds * 1e6
    ]
    slot = FRAME_BITS * BIT_US
    busy = {f.t_us // slot for f in sensors}
    others = []
    n_slots = int(seconds * 1e6) // slot
    for s in range(n_slots):
        if s in busy:
            continue
        t = s * slot + rng.randrange(slot)
        r = rng.random()
        if r < 0.002:
            # junk
            others.append(
                Frame(t, 0x0D0, bytes(rng.randrange(256) for _ in range(rng.randrange(8))))
            )
        else:
            others.append(
                Frame(
                    t,
                    rng.choice((0x010, 0x123, 0x2F0, 0x400, 0x555, 0x7FF)),
                    bytes(rng.randrange(256) for _ in range(8)),
                )
            )
    t_end = int(seconds * 1e6)
    dropped = {
        i
        for i, f in enumerate(sensors)
        if 100_000 < f.t_us < t_end - 100_000 and rng.random() < drop_rate
    }
    kept = [f for i, f in enumerate(sensors) if i not in dropped]
    allf = sorted(kept + others, key=lambda f: f.t_us)
    return allf, len(dropped), sensors


def _check_load(frames, cfg, seconds):
    allf, n_dropped, sensors = flood(frames, seconds, 0.005)
    rate = len(allf) / seconds
    assert rate > 0.95 * 1e6 / (FRAME_BITS * BIT_US)  # ~4500 frames/s: the bus is full
    core = ServiceCore(cfg, ann=ConstantFriction(MU))
    out = []
    for f in allf:
        core.process(f, out)
    st = core.stats
    first = -(-allf[0].t_us // 1000)
    assert st.ticks == core.next_tick - first  # every 1 ms tick ran, none skipped
    assert st.time_jumps == 0 and st.late_frames == 0
    est = np.array([f.t_us for f in out if f.can_id == 0x3A0])
    assert len(est) == sum(1 for n in range(first, core.next_tick) if n % 10 == 0)
    assert np.all(np.diff(est) == OUT_CYCLE_US)
    status = np.array([f.t_us for f in out if f.can_id == 0x3AF])
    assert np.all(np.diff(status) == 100_000)
    # what the bus dropped (sensor frames that never came) is counted; the junk is counted per kind
    assert n_dropped > 0 and core.agg.missed == n_dropped
    assert core.agg.errors["dlc"] > 0 and core.agg.decoder.ignored > 0.7 * len(allf)
    return core, out


def test_full_bus_load_keeps_the_tick_schedule_short(frames, cfg):
    _check_load(frames, cfg, 8.0)


@pytest.mark.slow
def test_full_bus_load_keeps_the_tick_schedule_60s(frames, cfg):
    _check_load(frames, cfg, 60.0)


# --- configuration errors: one line naming the key and the fix, exit 2, no traceback
# -------------------------
def _variant(tmp: Path, name: str, edit) -> str:
    text = (ROOT / "brakesense" / "data" / "configs" / "c_class_can.toml").read_text()
    p = tmp / f"{name}.toml"
    if isinstance(edit, bytes):
        p.write_bytes(edit)
    else:
        new = edit(text)
        assert new != text, name
        p.write_text(new)
    return str(p)


CONFIG_CASES = {  # name -> (edit, what the message must name)
    "unknown_signal": (
        lambda t: t.replace('signal = "WhlSpd_FL"', 'signal = "WhlSpd_XX"'),
        ["[inputs.wheel_speed_FL]", "WhlSpd_XX", "did you mean"],
    ),
    "unknown_message": (
        lambda t: t.replace(
            'message = "ESC_WheelSpeeds", signal = "WhlSpd_FR"',
            'message = "ESC_Wheels", signal = "WhlSpd_FR"',
        ),
        ["[inputs.wheel_speed_FR]", "ESC_Wheels", "did you mean"],
    ),
    "unknown_input": (
        lambda t: t.replace(
            "[inputs]\n",
            '[inputs]\nwheel_speed_XX = { message = "ESC_WheelSpeeds", signal = "WhlSpd_FL" }\n',
        ),
        ["wheel_speed_XX", "inputs are"],
    ),
    "unknown_key": (
        lambda t: t.replace("[service]\n", "[service]\ntick_msec = 1\n"),
        ["tick_msec", "valid keys"],
    ),
    "bad_value": (
        lambda t: t.replace("cycle_ms = 10 ", 'cycle_ms = "ten" '),
        ["cycle_ms", "whole number"],
    ),
    "out_of_range": (
        lambda t: t.replace("tick_ms = 1 ", "tick_ms = 0 "),
        ["tick_ms", "between 1 and 10"],
    ),
    "bad_unit": (
        lambda t: t.replace(
            'signal = "WhlSpd_FL", unit = "km/h"', 'signal = "WhlSpd_FL", unit = "furlong"'
        ),
        ["wheel_speed_FL", "furlong", "use one of"],
    ),
    "id_clash": (
        lambda t: t.replace("BS_Mass = 0x3A0", "BS_Mass = 0xD0"),
        ["BS_Mass", "choose a free CAN ID"],
    ),
    "missing_dbc": (
        lambda t: t.replace('dbc = "brakesense"', 'dbc = "nope.dbc"'),
        ["[can] dbc", "nope.dbc"],
    ),
    "missing_model": (
        lambda t: t.replace(
            '# friction_model = "../models/friction_ann_c_class.onnx"',
            'friction_model = "nope.onnx"',
        ),
        ["friction_model", "brakesense train"],
    ),
    "bad_toml": (lambda t: t.replace("[can]", "[can"), ["not valid TOML", "fix the syntax"]),
    "not_utf8": (b"\xff\xfe vehicle = 1", ["UTF-8"]),
}


def test_bad_configurations_are_one_line_errors_exit_2(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("NOTIFY_SOCKET", None)
    cases = {name: _variant(tmp_path, name, edit) for name, (edit, _) in CONFIG_CASES.items()}
    cases["missing_file"] = str(tmp_path / "does-not-exist.toml")
    expect = {name: words for name, (_, words) in CONFIG_CASES.items()}
    expect["missing_file"] = ["does-not-exist.toml", "not found"]
    procs = {
        name: subprocess.Popen(
            [
                sys.executable,
                "-m",
                "brakesense.cli",
                "serve",
                "--config",
                path,
                "--interface",
                "virtual",
                "--channel",
                "cfgtest",
                "--duration",
                "0.1",
            ],
            env=env,
            cwd=tmp_path,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for name, path in cases.items()
    }
    for name, p in procs.items():
        out, err = p.communicate(timeout=300)
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert p.returncode == 2, (name, err)
        assert len(lines) == 1 and lines[0].startswith("brakesense serve: error: "), (name, err)
        assert "Traceback" not in err and out == "", name
        for w in expect[name]:
            assert w in lines[0], (name, w, lines[0])
