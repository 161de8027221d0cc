"""Reference map FX0(Fz, slip): eqs. 27-28 interpolation/extrapolation, files, errors."""

import math

import numpy as np
import pytest

from brakesense.errors import TireMapError
from brakesense.estimation.tire_map import (
    DEFAULT_FZ_CURVES_N,
    DEFAULT_MAP_PATH,
    TireMap,
    build_tire_map,
    default_slip_grid,
    main_build,
)
from brakesense.tire import Pac2002Tire

# two curves at 1000 N and 3000 N, three slip points
SMALL = TireMap([1000.0, 3000.0], [0.0, 0.1, 0.2], [[0.0, 800.0, 1000.0], [0.0, 2400.0, 3000.0]])


@pytest.mark.parametrize(
    "fz, slip, expect",
    [
        # interpolation in slip on a curve: 1000 N, slip 0.05 -> (800 + 0)/2 = 400
        (1000.0, 0.05, 400.0),
        # eq. 28: 2000 = (1-a)*3000 + a*1000 -> a = 0.5; eq. 27: FX0 = 0.5*FX02 + 0.5*FX01 at slip
        # 0.05: 0.5*1200 + 0.5*400 = 800
        (2000.0, 0.05, 800.0),
        # extrapolation above: 4000 N -> a = -0.5; slip 0.15: FX01 = 900, FX02 = 2700 -> 1.5*2700 -
        # 0.5*900 = 3600
        (4000.0, 0.15, 3600.0),
        # extrapolation below: 500 N -> a = 1.25; slip 0.1: -0.25*2400 + 1.25*800 = 400
        (500.0, 0.1, 400.0),
        # slip beyond the grid clamps to the last point: 1000 N, slip 0.5 -> 1000
        (1000.0, 0.5, 1000.0),
        # far below: 2*... would go negative: 100 N, slip 0.1 -> -0.45*2400 + 1.45*800 = 80; 0 N ->
        # 0 (no load)
        (100.0, 0.1, 80.0),
        (0.0, 0.1, 0.0),
    ],
)
def test_small_map_hand(fz, slip, expect):
    assert SMALL(fz, slip) == pytest.approx(expect)
    assert SMALL.eval_scalar(fz, slip) == pytest.approx(expect)


@pytest.mark.parametrize(
    "fz, slip, expect",
    [
        (1000.0, 0.05, (400.0, 8000.0)),  # segment 0-0.1 of the 1000 N curve: 800/0.1
        (2000.0, 0.05, (800.0, 16000.0)),  # eq. 27 blend of 8000 and 24000 at a = 0.5
        (2000.0, 0.15, (1800.0, 4000.0)),  # blend of 2000 and 6000
        (1000.0, 0.5, (1000.0, 0.0)),  # beyond the grid the value is clamped: no slope
        (0.0, 0.1, (0.0, 0.0)),
    ],
)
def test_slope_by_hand(fz, slip, expect):
    v, d = SMALL.eval_with_slope(fz, slip)
    assert (v, d) == pytest.approx(expect)
    assert v == pytest.approx(float(SMALL(fz, slip)))  # the vectorised evaluation agrees


def test_slope_matches_finite_differences(tmap):
    rng = np.random.default_rng(3)
    for fz, s in zip(rng.uniform(1000, 9000, 200), rng.uniform(0.001, 0.29, 200)):
        v, d = tmap.eval_with_slope(float(fz), float(s))
        assert v == pytest.approx(float(tmap(float(fz), float(s))), rel=1e-12)
        h = 1e-7  # inside one grid segment (0.0025 wide) almost everywhere
        fd = (
            tmap.eval_scalar(float(fz), float(s) + h) - tmap.eval_scalar(float(fz), float(s) - h)
        ) / (2 * h)
        assert (
            d == pytest.approx(fd, rel=1e-4, abs=1e-3) or abs(s / 0.0025 - round(s / 0.0025)) < 1e-4
        )


def test_negative_extrapolation_is_clipped():
    m = TireMap([1000.0, 2000.0], [0.0, 1.0], [[0.0, 1000.0], [0.0, 3000.0]])
    # 200 N: 1000 + (-0.8)*2000 = -600 -> 0
    assert m(200.0, 1.0) == 0.0 and m.eval_scalar(200.0, 1.0) == 0.0


@pytest.fixture(scope="module")
def tire():
    return Pac2002Tire.from_file()


@pytest.fixture(scope="module")
def tmap(tire):
    return build_tire_map(tire)


def test_default_grid_and_curves(tmap):
    g = default_slip_grid()
    assert g[0] == 0.0 and g[-1] == pytest.approx(1.02) and len(g) == 157
    assert np.allclose(np.diff(g[:121]), 0.0025)
    assert len(tmap.fz) == 6 and tmap.fz[0] == 1500.0 and tmap.fz[-1] == 9000.0


def test_map_nodes_equal_tire(tire, tmap):
    k = 2
    fz = DEFAULT_FZ_CURVES_N[k]
    s = tmap.slip[10:60]
    assert tmap(fz, s) == pytest.approx(-tire.fx0(-s, fz, 1.0), rel=1e-12)
    # between grid points the slip interpolation error stays far below 1 %
    mid = 0.5 * (tmap.slip[1:120] + tmap.slip[2:121])
    assert tmap(fz, mid) == pytest.approx(-tire.fx0(-mid, fz, 1.0), rel=2e-3)


def test_scalar_equals_vectorised(tmap):
    rng = np.random.default_rng(0)
    fz = rng.uniform(-500, 11000, 500)
    sl = rng.uniform(-0.1, 1.3, 500)
    vec = tmap(fz, sl)
    sc = [tmap.eval_scalar(a, b) for a, b in zip(fz.tolist(), sl.tolist())]
    assert np.allclose(vec, sc, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("suffix", [".npz", ".csv"])
def test_save_load_roundtrip(tmp_path, tmap, suffix):
    p = tmap.save(tmp_path / f"map{suffix}")
    m = TireMap.load(p)
    assert np.array_equal(m.fz, tmap.fz) and np.array_equal(m.slip, tmap.slip)
    assert np.allclose(m.fx0, tmap.fx0, rtol=1e-15)


def test_shipped_default_map_is_regenerable(tmp_path, tmap):
    shipped = TireMap.load(DEFAULT_MAP_PATH)
    assert np.allclose(shipped.fx0, tmap.fx0) and np.array_equal(shipped.fz, tmap.fz)
    p = main_build(tmp_path / "again.npz")
    assert np.allclose(TireMap.load(p).fx0, shipped.fx0)


def _npz(path, **arrays):
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def test_bad_files_give_clear_errors(tmp_path):
    hint = "brakesense tire-map --out"
    with pytest.raises(TireMapError, match="not found.*" + hint):
        TireMap.load(tmp_path / "missing.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"\x00garbage")
    with pytest.raises(TireMapError, match="not a readable .npz.*" + hint):
        TireMap.load(junk)
    with pytest.raises(TireMapError, match="missing key.*fx0_N"):
        TireMap.load(_npz(tmp_path / "a.npz", fz_N=[1000.0, 2000.0], slip=[0.0, 0.1]))
    with pytest.raises(TireMapError, match="shape"):
        TireMap.load(
            _npz(tmp_path / "b.npz", fz_N=[1000.0, 2000.0], slip=[0.0, 0.1], fx0_N=np.zeros((3, 2)))
        )
    with pytest.raises(TireMapError, match="at least two load curves"):
        TireMap.load(
            _npz(tmp_path / "c.npz", fz_N=[1000.0], slip=[0.0, 0.1], fx0_N=np.zeros((1, 2)))
        )
    with pytest.raises(TireMapError, match="strictly increasing"):
        TireMap.load(
            _npz(tmp_path / "d.npz", fz_N=[2000.0, 1000.0], slip=[0.0, 0.1], fx0_N=np.zeros((2, 2)))
        )
    with pytest.raises(TireMapError, match="magnitudes.*negate"):
        TireMap.load(
            _npz(tmp_path / "e.npz", fz_N=[1000.0, 2000.0], slip=[0.0, 0.1], fx0_N=-np.ones((2, 2)))
        )
    with pytest.raises(TireMapError, match="non-finite"):
        TireMap.load(
            _npz(
                tmp_path / "f.npz",
                fz_N=[1000.0, 2000.0],
                slip=[0.0, 0.1],
                fx0_N=np.full((2, 2), np.nan),
            )
        )
    with pytest.raises(TireMapError, match="format"):
        TireMap.load(
            _npz(
                tmp_path / "g.npz",
                format="other/2",
                fz_N=[1000.0, 2000.0],
                slip=[0.0, 0.1],
                fx0_N=np.ones((2, 2)),
            )
        )
    bad_csv = tmp_path / "h.csv"
    bad_csv.write_text("slip,1000,2000\n0,0,0\n0.1,5,oops\n")
    with pytest.raises(TireMapError, match="row 3 is not numeric"):
        TireMap.load(bad_csv)
    bad_csv.write_text("Fz,1000,2000\n0,0,0\n0.1,5,6\n")
    with pytest.raises(TireMapError, match="header"):
        TireMap.load(bad_csv)
    with pytest.raises(TireMapError, match="unknown tire-map format"):
        (tmp_path / "x.json").write_text("{}")
        TireMap.load(tmp_path / "x.json")


def test_csv_carsim_style(tmp_path):
    p = tmp_path / "user.csv"
    p.write_text("# my CarSim table\nslip,1000,3000\n0,0,0\n0.1,800,2400\n0.2,1000,3000\n")
    m = TireMap.load(p)
    assert m(2000.0, 0.05) == pytest.approx(800.0)


def test_eval_scalar_nan_slip_is_the_first_point_not_an_error():
    from brakesense.estimation.tire_map import TireMap

    tm = TireMap.load()
    assert tm.eval_scalar(4000.0, math.nan) == tm.eval_scalar(4000.0, 0.0)
    assert tm.eval_scalar(math.nan, 0.05) == 0.0


def test_load_curves_reach_the_front_wheel_of_a_heavy_car_with_a_high_cg():
    from dataclasses import replace

    from brakesense.estimation.tire_map import fz_curves_for
    from brakesense.units import G
    from brakesense.vehicle import load_vehicle

    c = load_vehicle("c_class")
    # a loaded van: more on the front wheel
    van = replace(c, m_empty_kg=2400.0, hc_m=0.9, lf_m=1.0, lr_m=1.6)
    need = 1.37 * van.m_empty_kg * G * (van.lr_m + van.hc_m) / (2.0 * van.wheelbase_m)
    assert fz_curves_for(c)[-1] == 9000.0  # the shipped curves cover the C-class
    assert need <= fz_curves_for(van)[-1] < need + 1500.0
