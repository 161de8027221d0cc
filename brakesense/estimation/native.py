"""Builtins the compiled core needs on native floats: the finiteness test, and the order
statistics of four per-wheel values.

``math.isfinite``, ``min``, ``max`` and ``sorted`` are Python callables to mypyc: every call on the
1 ms tick looks the function up, boxes its floats (``sorted`` also allocates a list) and calls back
into Python; these compare native doubles. Each returns what the builtin returns, ties and NaN
included: the first of equal values, and a NaN only where the builtin's comparisons would keep it.
"""

from __future__ import annotations


def finite(x: float) -> bool:
    """``math.isfinite(x)``: ``x - x`` is 0 for every finite double and NaN for inf and NaN."""
    return x - x == 0.0


def min4(a0: float, a1: float, a2: float, a3: float) -> float:
    """``min(a0, a1, a2, a3)``."""
    m = a0
    if a1 < m:
        m = a1
    if a2 < m:
        m = a2
    if a3 < m:
        m = a3
    return m


def max4(a0: float, a1: float, a2: float, a3: float) -> float:
    """``max(a0, a1, a2, a3)``."""
    m = a0
    if a1 > m:
        m = a1
    if a2 > m:
        m = a2
    if a3 > m:
        m = a3
    return m


def sort4(a0: float, a1: float, a2: float, a3: float) -> tuple[float, float, float, float]:
    """``tuple(sorted((a0, a1, a2, a3)))`` for values without NaN (insertion sort: stable, as
    ``sorted``)."""
    s0, s1, s2, s3 = a0, a1, a2, a3
    if s1 < s0:
        s0, s1 = s1, s0
    if s2 < s1:
        s1, s2 = s2, s1
        if s1 < s0:
            s0, s1 = s1, s0
    if s3 < s2:
        s2, s3 = s3, s2
        if s2 < s1:
            s1, s2 = s2, s1
            if s1 < s0:
                s0, s1 = s1, s0
    return s0, s1, s2, s3
