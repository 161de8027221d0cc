"""The compiled core's native builtins (finiteness, order statistics, binary search) answer exactly
what the builtins they replace answer (ties, signed zeros and NaN included where the callers allow
them)."""

from __future__ import annotations

import bisect
import math

from hypothesis import given
from hypothesis import strategies as st

from brakesense.estimation.native import finite, max4, min4, sort4
from brakesense.estimation.tire_map import _bisect_right

FLOATS = st.sampled_from([0.0, -0.0, 1.0, -1.0, 2.5]) | st.floats(allow_nan=False)
ANY_FLOATS = FLOATS | st.just(math.nan)


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or (
        a == b and math.copysign(1, a) == math.copysign(1, b)
    )


@given(ANY_FLOATS | st.sampled_from([math.inf, -math.inf]))
def test_finite_is_math_isfinite(x: float) -> None:
    assert finite(x) is math.isfinite(x)


@given(st.lists(ANY_FLOATS, min_size=4, max_size=4))
def test_min4_and_max4_are_the_builtins_with_ties_signed_zeros_and_nan(v: list[float]) -> None:
    assert _same(min4(*v), min(v))
    assert _same(max4(*v), max(v))


@given(st.lists(FLOATS, min_size=4, max_size=4))
def test_sort4_is_sorted_for_values_without_nan(v: list[float]) -> None:
    got = sort4(*v)
    want = sorted(v)
    assert all(_same(a, b) for a, b in zip(got, want))


@given(
    st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=1, max_size=40).map(sorted),
    st.floats(allow_nan=False),
)
def test_bisect_right_is_bisect_bisect_right(grid: list[float], x: float) -> None:
    assert _bisect_right(grid, x) == bisect.bisect_right(grid, x)
    for g in grid:  # on the grid points themselves (ties go right)
        assert _bisect_right(grid, g) == bisect.bisect_right(grid, g)
