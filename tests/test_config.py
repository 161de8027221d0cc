"""Service configuration: signal mapping of any DBC, unit conversion, degradation, one-line
errors."""

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from brakesense.errors import ConfigError
from brakesense.service.config import (
    CONFIG_DIR,
    INPUT_NAMES,
    UNITS,
    config_from_dict,
    load_config,
)
from brakesense.service.core import InputAggregator, run_frames
from brakesense.service.frames import parse_candump_line
from brakesense.service.outputs import OutputDecoder
from brakesense.units import BAR, G
from brakesense.vehicle import load_vehicle

REAL = Path(__file__).parent / "data" / "real"  # copied from shared/data/real (MIT; see its README)
RAV4_DBC = REAL / "toyota_new_mc_pt_generated.dbc"
RAV4_LOG = REAL / "toyota_rav4_2018_highway_60s.log"
needs_real = pytest.mark.skipif(
    not (RAV4_DBC.is_file() and RAV4_LOG.is_file()), reason="real RAV4 data not present"
)

# A user's own car: the 2017 Toyota RAV4 on opendbc's DBC, mapped per tests/data/real/README.md.
RAV4_TOML = f"""
vehicle = "c_class"            # no RAV4 parameter file: the geometry is only used for loads/wheel-axle speeds
nominal_mass_kg = 1650.0

[can]
interface = "socketcan"
channel = "can0"
dbc = "{RAV4_DBC}"

[inputs]
wheel_speed_FL = {{ message = "WHEEL_SPEEDS", signal = "WHEEL_SPEED_FL", unit = "km/h" }}
wheel_speed_FR = {{ message = "WHEEL_SPEEDS", signal = "WHEEL_SPEED_FR", unit = "km/h" }}
wheel_speed_RL = {{ message = "WHEEL_SPEEDS", signal = "WHEEL_SPEED_RL", unit = "km/h" }}
wheel_speed_RR = {{ message = "WHEEL_SPEEDS", signal = "WHEEL_SPEED_RR", unit = "km/h" }}
vx = {{ message = "SPEED", signal = "SPEED", unit = "km/h" }}
# coarse 1.5 deg steps + fine fraction, degrees at the steering wheel, positive left
swa = {{ message = "STEER_ANGLE_SENSOR", signal = ["STEER_ANGLE", "STEER_FRACTION"], unit = "deg" }}
# deg/s, positive left, bias -0.41 deg/s; the DBC's range [0|65535] is wrong for these signals
yaw_rate = {{ message = "KINEMATICS", signal = "YAW_RATE", unit = "deg/s", offset = 0.41, check_range = false }}
# specific force with the sign inverted (positive = slowing down)
ax = {{ message = "KINEMATICS", signal = "ACCEL_X", unit = "m/s^2", sign = -1, check_range = false }}
# positive for right turns: flip to ISO y-left
ay = {{ message = "KINEMATICS", signal = "ACCEL_Y", unit = "m/s^2", sign = -1, check_range = false }}
brake_switch = {{ message = "BRAKE_MODULE", signal = "BRAKE_PRESSED" }}

[output.ids]
BS_Mass = 0x700
BS_Mu = 0x701
BS_BrakeForce = 0x702
BS_WheelLoad = 0x703
BS_Status = 0x70F
"""


def shipped_dict() -> dict:
    return tomllib.loads((CONFIG_DIR / "c_class_can.toml").read_text())


def cfg_with(**changes):
    d = shipped_dict()
    for key, value in changes.items():
        node = d
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        if value is None:
            node.pop(parts[-1], None)
        else:
            node[parts[-1]] = value
    return config_from_dict(d, "test.toml", CONFIG_DIR)


def test_shipped_config():
    cfg = load_config()
    assert set(cfg.inputs) == set(INPUT_NAMES)
    assert cfg.degradations == ()
    assert cfg.has_suspension and not cfg.brake_switch_only
    assert cfg.output.cycle_ms == 10 and cfg.output.status_cycle_ms == 100
    assert cfg.output.ids["BS_Mass"] == 0x3A0
    assert cfg.vehicle == load_vehicle("c_class")
    assert cfg.inputs["wheel_speed_FL"].timeout_ms == 30.0  # 3 x the DBC's 10 ms cycle
    assert cfg.inputs["deflection_FL"].timeout_ms == 60.0
    assert cfg.method == "brakesense"


def test_estimator_method_selects_the_papers_algorithms():
    from brakesense.estimation import EstimatorConfig
    from brakesense.service.core import estimator_config

    ours = estimator_config(load_config())
    assert ours.force_balance.enabled and ours.mu_filter_tau_s > 0
    assert ours.brake_pressure_threshold_Pa == pytest.approx(1.0 * BAR)  # from the shipped file
    paper = estimator_config(cfg_with(**{"estimator.method": "paper"}))
    ref = EstimatorConfig.paper()
    assert not paper.force_balance.enabled
    assert (paper.vx_filter_tau_s, paper.slip_filter_q_per_s, paper.mu_filter_tau_s) == (
        0.0,
        0.0,
        0.0,
    )
    assert (
        paper.mass.accel_max_mps2 == ref.mass.accel_max_mps2
        and paper.mass.nominal_kg == ours.mass.nominal_kg
    )
    assert paper.brake_pressure_threshold_Pa == ours.brake_pressure_threshold_Pa


def test_unit_conversions():
    cfg = load_config()
    r = cfg.vehicle.r_eff_m
    ws = cfg.inputs["wheel_speed_FL"]
    assert ws.scale * 36.0 == pytest.approx(10.0 / r)  # 36 km/h = 10 m/s -> 10/r rad/s
    assert cfg.inputs["vx"].scale == pytest.approx(1 / 3.6)
    assert cfg.inputs["swa"].scale == pytest.approx(math.pi / 180)
    assert cfg.inputs["yaw_rate"].scale == pytest.approx(math.pi / 180)
    assert cfg.inputs["brake_pressure"].scale == pytest.approx(BAR)
    assert cfg.inputs["deflection_RR"].scale == pytest.approx(1e-3)
    assert UNITS["g"] == ("acceleration", G)
    c = cfg_with(
        **{
            "inputs.ax": {
                "message": "ACU_Kinematics",
                "signal": "LongAccel",
                "unit": "g",
                "sign": -1,
                "factor": 2.0,
                "offset": 0.1,
            }
        }
    )
    ax = c.inputs["ax"]
    assert ax.scale * 1.0 + ax.bias == pytest.approx(-G * (2.0 + 0.1))
    # no unit given: the DBC's unit is used
    c = cfg_with(**{"inputs.vx": {"message": "ESC_VehicleSpeed", "signal": "VehSpd"}})
    assert c.inputs["vx"].scale == pytest.approx(1 / 3.6)
    # rpm wheel speeds need no radius
    c = cfg_with(
        **{
            "inputs.wheel_speed_FL": {
                "message": "ESC_WheelSpeeds",
                "signal": "WhlSpd_FL",
                "unit": "rpm",
            }
        }
    )
    assert c.inputs["wheel_speed_FL"].scale == pytest.approx(2 * math.pi / 60)


def test_degradations_are_reported():
    d = shipped_dict()
    for w in ("FL", "FR", "RL", "RR"):
        del d["inputs"][f"deflection_{w}"]
    del d["inputs"]["brake_pressure"]
    del d["inputs"]["vx"]
    cfg = config_from_dict(d, "t.toml", CONFIG_DIR)
    text = " | ".join(cfg.degradations)
    assert "nominal 1642 kg" in text and "brake switch only" in text and "fastest wheel" in text
    assert not cfg.has_suspension and cfg.brake_switch_only


BAD = [
    ({"inputs.wheel_speed_FL": None}, "wheel_speed_FL"),
    (
        {"inputs.brake_pressure": None, "inputs.brake_switch": None},
        "brake_pressure or brake_switch",
    ),
    ({"inputs.deflection_FL": None}, "all four deflection"),
    (
        {"inputs.speed": {"message": "ESC_VehicleSpeed", "signal": "VehSpd"}},
        "unknown input '\\[inputs.speed\\]'",
    ),
    (
        {"inputs.vx": {"message": "ESC_VehSpeed", "signal": "VehSpd"}},
        "did you mean 'ESC_VehicleSpeed'",
    ),
    ({"inputs.vx": {"message": "ESC_VehicleSpeed", "signal": "Speed"}}, "no signal 'Speed'"),
    (
        {"inputs.vx": {"message": "ESC_VehicleSpeed", "signal": "VehSpd", "unit": "furlong/s"}},
        "unknown unit",
    ),
    (
        {"inputs.vx": {"message": "ESC_VehicleSpeed", "signal": "VehSpd", "unit": "bar"}},
        "pressure unit but vx",
    ),
    (
        {"inputs.vx": {"message": "ESC_VehicleSpeed", "signal": "VehSpd", "sign": 2}},
        "sign must be 1 or -1",
    ),
    (
        {"inputs.vx": {"message": "ESC_VehicleSpeed", "signal": "VehSpd", "gain": 2}},
        "unknown key 'gain'",
    ),
    (
        {"inputs.vx": {"message": "ESC_VehicleSpeed", "signal": "VehSpd", "timeout_ms": 0}},
        "timeout_ms must be",
    ),
    (
        {"inputs.vx": {"message": "ESC_VehicleSpeed", "signal": "VehSpd", "range": [5, 1]}},
        "range must be",
    ),
    ({"inputs.vx": {"message": "ESC_VehicleSpeed"}}, "needs 'message' and 'signal'"),
    ({"inputs.vx": "ESC_VehicleSpeed.VehSpd"}, "must be a table"),
    (
        {"inputs.swa": {"message": "SAS_SteeringAngle", "signal": "SteerWhlRate"}},
        "angular_rate unit but swa",
    ),
    ({"output.cycle_ms": 0}, "cycle_ms must be between 1 and 1000"),
    ({"output.cycle_ms": 1500}, "cycle_ms must be between 1 and 1000"),
    ({"output.cycle_ms": 2.5}, "whole number"),
    ({"output.ids": {"BS_Mass": 0x3A1}}, "both use CAN ID 0x3a1"),
    ({"output.ids": {"BS_Mass": 0x0D0}}, "also the input message ESC_WheelSpeeds"),
    ({"output.ids": {"BS_Mass": 0x800}}, "must be between 0 and 2047"),
    ({"output.ids": {"BS_Foo": 0x600}}, "unknown message 'BS_Foo'"),
    ({"output.enabled": "yes"}, "must be true or false"),
    ({"can.dbc": "nosuch.dbc"}, "DBC 'nosuch.dbc' not found"),
    ({"vehicle": "nosuchcar"}, "vehicle 'nosuchcar' not found"),
    ({"nominal_mass_kg": -5}, "nominal_mass_kg must be"),
    ({"colour": "red"}, "unknown key 'colour'"),
    ({"service.tick_ms": 0}, "tick_ms must be between 1 and 10"),
    ({"record.chunk_kib": 1}, "chunk_kib must be"),
    ({"record.indexes": "no"}, "indexes must be true or false"),
    ({"record.compression_level": 30}, "compression_level must be between 1 and 19"),
    ({"estimator.mu_prior": 0}, "mu_prior must be"),
    ({"estimator.method": "carsim"}, r"method = 'carsim'; use one of \['brakesense', 'paper'\]"),
]


@pytest.mark.parametrize("changes,match", BAD, ids=[m for _, m in BAD])
def test_bad_values_are_one_line_config_errors(changes, match):
    with pytest.raises(ConfigError, match=match) as exc:
        cfg_with(**changes)
    assert "\n" not in str(exc.value)


def test_bad_toml_and_missing_file(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("vehicle = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(p)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "none.toml")


def test_cli_prints_config_errors_as_one_line(tmp_path, capsys):
    from brakesense.cli import main

    p = tmp_path / "c.toml"
    p.write_text(
        'vehicle = "c_class"\n[inputs]\nwheel_speed_FL = { message = "ESC_WheelSpeeds", signal = '
        '"X" }\n'
    )
    assert main(["serve", "--config", str(p)]) == 2
    err = capsys.readouterr().err.strip()
    assert (
        err.count("\n") == 0
        and "no signal 'X'" in err
        and err.startswith("brakesense serve: error:")
    )


# --- a DBC brakesense did not write: the real RAV4
# --------------------------------------------------------
@pytest.fixture(scope="module")
def rav4(tmp_path_factory):
    p = tmp_path_factory.mktemp("rav4") / "rav4.toml"
    p.write_text(RAV4_TOML)
    return load_config(p)


@pytest.fixture(scope="module")
def rav4_frames():
    return [f for f in map(parse_candump_line, RAV4_LOG.read_text().splitlines()) if f is not None]


@needs_real
def test_rav4_mapping_degrades_as_documented(rav4):
    text = " | ".join(rav4.degradations)
    assert "no suspension" in text and "brake switch only" in text
    assert "no vehicle speed" not in text


@needs_real
def test_rav4_log_decodes_through_the_mapping(rav4, rav4_frames):
    from brakesense.estimation import SensorSample

    agg = InputAggregator(rav4)
    s = SensorSample(0.0, 0.0, 0.0, 0.0, 0.0, [0.0] * 4, False, math.nan, [math.nan] * 4)
    rows = []
    next_t = rav4_frames[0].t_us
    for f in rav4_frames:
        agg.apply(f)
        if f.t_us >= next_t:  # sample the inputs every 10 ms
            agg.fill(f.t_us, s)
            rows.append(
                (
                    s.vx_mps,
                    s.ax_mps2,
                    s.ay_mps2,
                    s.yaw_rate_radps,
                    s.swa_rad,
                    *s.omega_radps,
                    s.brake_on,
                )
            )
            next_t += 10_000
    a = np.array(rows[20:], dtype=float)  # skip the first 0.2 s (not all messages seen yet)
    assert not np.isnan(a).any()
    assert sum(agg.errors.values()) == 0
    r = rav4.vehicle.r_eff_m
    wheel_v = a[:, 5:9] * r
    assert 7.5 < wheel_v.min() < 8.5 and 19.5 < wheel_v.max() < 20.2  # README: 7.9-19.9 m/s
    assert np.all(a[:, 0] > 7.0) and np.all(a[:, 0] < 21.0)
    swa_deg = np.degrees(a[:, 4])
    assert -4.7 <= swa_deg.min() < -4.0 and 2.0 < swa_deg.max() <= 2.6  # README: -4.6 .. +2.5 deg
    yaw_deg = np.degrees(a[:, 3])
    assert abs(np.median(yaw_deg)) < 0.3  # bias removed (raw median is about -0.41 deg/s)
    # ax is acceleration forward after the sign flip: it follows dv/dt (1 s means)
    v = a[:, 0]
    n = len(v) // 100 * 100
    vv = v[:n].reshape(-1, 100)
    dv = (vv[:, -1] - vv[:, 0]) / 0.99  # speed change over each 1 s window
    axm = a[:n, 1].reshape(-1, 100).mean(axis=1)
    assert np.corrcoef(dv, axm)[0, 1] > 0.8  # not 1: the road grade is in the specific force too
    # steering left goes with yaw left (same sign convention after mapping)
    assert np.corrcoef(swa_deg, yaw_deg)[0, 1] > 0.3
    assert not a[:, 9].any()  # no driver braking in this log


@needs_real
def test_rav4_log_runs_through_the_service(rav4, rav4_frames):
    from brakesense.estimation import ConstantFriction
    from brakesense.estimation.pipeline import Mode

    out = run_frames(rav4_frames, rav4, ann=ConstantFriction(0.9))
    dec = OutputDecoder(rav4)
    decoded = [dec.decode(f) for f in out]
    assert all(d is not None for d in decoded) and dec.crc_errors == 0 and dec.counter_errors == 0
    mass = [d.values for d in decoded if d.name == "BS_Mass"]
    assert len(mass) == pytest.approx(6000, abs=10)  # 60 s at 10 ms
    modes = [int(m["Mode"]) for m in mass[10:]]
    assert modes.count(Mode.DRIVING) > 0.98 * len(modes)
    assert all(
        m["MassNominal"] == 1 and m["BrakeSwitchOnly"] == 1 and m["Mass"] == 1650.0 for m in mass
    )
    assert {f.can_id for f in out} == {0x700, 0x701, 0x702, 0x703, 0x70F}
    status = [d.values for d in decoded if d.name == "BS_Status"]
    assert status[-1]["FramesDropped"] == 0 and status[-1]["InputStale"] == 0


def test_an_unknown_key_suggests_the_closest_valid_one(tmp_path):
    from brakesense.service.config import DEFAULT_CONFIG, resolve_config_path

    path = resolve_config_path(DEFAULT_CONFIG)
    text = path.read_text().replace("tick_ms = 1 ", "tickms = 1 ", 1)
    p = tmp_path / "typo.toml"
    p.write_text(
        text.replace(
            'dbc = "brakesense"', f'dbc = "{path.parent.parent / "dbc" / "brakesense.dbc"}"'
        )
    )
    with pytest.raises(
        ConfigError, match=r"\[service\]: unknown key 'tickms' \(did you mean 'tick_ms'\?\)"
    ):
        load_config(p)


@needs_real
def test_output_ids_that_a_message_of_the_cars_dbc_uses_are_refused(tmp_path):
    """0x2E4 is STEERING_LKA in the RAV4's DBC (not an input here): another node sends on it, so
    brakesense must not (at run time it would see that node on its own ID and fall silent)."""
    p = tmp_path / "rav4.toml"
    p.write_text(RAV4_TOML.replace("BS_Mu = 0x701", "BS_Mu = 0x2E4"))
    with pytest.raises(
        ConfigError, match=r"ids.BS_Mu = 0x2e4 is message STEERING_LKA of the car's DBC"
    ):
        load_config(p)


def test_record_indexes_and_compression_level_are_read():
    rec = cfg_with(**{"record.indexes": False, "record.compression_level": 9}).record
    assert rec.indexes is False and rec.compression_level == 9
    default = load_config().record
    assert default.indexes is True and default.compression_level == 3
