"""Filter helpers."""

import math

import pytest

from brakesense.estimation.filters import ema_gain


def test_ema_gain():
    assert ema_gain(0.001, 0.004) == pytest.approx(0.25)
    assert ema_gain(0.02, 0.08) == pytest.approx(0.25)
    assert ema_gain(0.01, 0.004) == 1.0  # a time constant below the step: no filter, not an overshoot
    assert ema_gain(0.001, 0.0) == 1.0 and ema_gain(0.001, -1.0) == 1.0 and ema_gain(0.001, math.nan) == 1.0
