"""The held inputs (the compiled core's sample-and-hold at data time): what a tick's sample reads
for fresh, stale and unconfigured inputs, and that the service's own sample copies nothing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from brakesense.estimation import SensorSample
from brakesense.estimation.held_inputs import HeldInputs, InputSlots

SLOTS = InputSlots(14, (0, 1, 2, 3), (10, 11, 12, 13), 4, 5, 6, 7, 8, 9, 9)


def held(configured: list[bool] | None = None) -> HeldInputs:
    # slot 9 doubles as pressure and switch here: only its configured flag and value matter
    h = HeldInputs(SLOTS, configured or [True] * 14, [(1, [0, 1, 2, 3]), (4, [5])], 0.3)
    for i in range(14):
        h.values[i] = 10.0 + i
        h.stamp[i] = 1000
        h.until[i] = 20_000
    return h


def test_fresh_values_are_read_with_the_wheels_ages_and_nothing_is_stale() -> None:
    h = held()
    s = h.new_sample()
    assert h.fill(6000, s) == 0
    assert s.omega_radps == [10.0, 11.0, 12.0, 13.0] and s.omega_age_s == [0.005] * 4
    assert (s.vx_mps, s.ax_mps2, s.ay_mps2, s.yaw_rate_radps, s.swa_rad) == (14, 15, 16, 17, 18)
    assert s.vx_age_s == pytest.approx(0.005)
    assert s.brake_on and s.brake_valid and s.brake_pressure_Pa == 19.0
    assert s.deflection_m == [20.0, 21.0, 22.0, 23.0]
    assert h.ever_fresh


def test_a_stale_value_reads_nan_and_sets_its_groups_bit() -> None:
    h = held()
    h.until[2] = 5000  # RL wheel speed: fresh until 5 ms
    h.until[5] = 5000
    s = h.new_sample()
    assert h.fill(6000, s) == 1 | 4
    assert math.isnan(s.omega_radps[2]) and math.isnan(s.ax_mps2)
    assert not h.ever_fresh  # never all four wheels fresh


def test_an_unconfigured_input_reads_zero_and_no_vehicle_speed_takes_the_fastest_wheel() -> None:
    configured = [True] * 14
    configured[5] = configured[4] = False  # no a_x, no vehicle speed signal
    h = held(configured)
    h.values[1] = 99.0  # FR fastest
    h.stamp[1] = 4000
    s = h.new_sample()
    h.fill(6000, s)
    assert s.ax_mps2 == 0.0
    assert s.vx_mps == pytest.approx(99.0 * 0.3) and s.vx_age_s == pytest.approx(0.002)
    h.fill(6000, s, bad_wheels=0b0010)  # FR implausible: the next fastest wheel
    assert s.vx_mps == pytest.approx(13.0 * 0.3)


def test_no_brake_input_fresh_makes_braking_unknown() -> None:
    h = held()
    h.until[9] = 0
    s = h.new_sample()
    h.fill(6000, s)
    assert not s.brake_valid and not s.brake_on and math.isnan(s.brake_pressure_Pa)


def test_the_services_sample_holds_the_lists_and_another_sample_gets_copies() -> None:
    h = held()
    own = h.new_sample()
    assert own.omega_radps is h.omega and own.deflection_m is h.deflection
    other = SensorSample(0.0, 0.0, 0.0, 0.0, 0.0, np.zeros(4), deflection_m=np.zeros(4))
    h.fill(6000, own)
    h.fill(6000, other)
    assert other.omega_radps.tolist() == own.omega_radps
    assert other.deflection_m.tolist() == own.deflection_m
    assert other.omega_age_s.tolist() == own.omega_age_s


def test_a_configured_list_of_the_wrong_length_is_refused() -> None:
    with pytest.raises(ValueError, match="13 configured flags for 14 slots"):
        HeldInputs(SLOTS, [True] * 13, [], 0.3)
