"""The friction Algorithm 3 scales the tire map with, per wheel.

:class:`FrictionFilter`: the ANN's outputs (Algorithm 2, one per completed window) kept per wheel and low-passed
over ``mu_filter_tau_s`` while the windows follow each other (a gap of more than 2.5 windows starts again from
the next output); an output outside ``[0, mu_max]`` or from a wheel found implausible is not taken. The value
stays valid for ``mu_valid_max_age_s`` after its last update.

:class:`FrictionPrior`: without a valid estimate, the friction is bounded from what the car is doing instead of
assuming mu0: the car cannot decelerate harder than the mean friction allows (``|ax| / g``), and an
ABS-controlled wheel sits near its peak slip, which the similarity method scales with mu (``|slip| / p_peak``,
the slip low-passed over ``prior_slip_tau_s`` so that the first ABS cycle's overshoot past the peak does not
count). The larger bound, within ``[mu_min, mu_prior]``, keeps a wheel in its linear range exact and stops a
braking on ice reading as twice its force.
"""

from __future__ import annotations

from brakesense.estimation.filters import ema_gain

NAN = float("nan")
INF = float("inf")
GAP_WINDOWS = 2.5  # more windows than this between two outputs: the low-pass starts again


class FrictionFilter:
    __slots__ = ("dt", "alpha", "gap_ticks", "mu_max", "max_age_ticks", "mu", "tick", "age", "valid")

    def __init__(self, dt_s: float, window_s: float, tau_s: float, mu_max: float, max_age_s: float) -> None:
        self.dt = dt_s
        self.alpha = ema_gain(window_s, tau_s)  # run once per window
        self.gap_ticks = GAP_WINDOWS * window_s / dt_s
        self.mu_max = mu_max
        self.max_age_ticks = max_age_s / dt_s
        self.mu = [NAN, NAN, NAN, NAN]
        self.tick = [-1, -1, -1, -1]  # tick of the last update per wheel, -1: never
        self.age = [INF, INF, INF, INF]  # [s] since then
        self.valid = [False, False, False, False]

    def reset(self) -> None:
        """No estimate on any wheel."""
        self.mu[:] = (NAN, NAN, NAN, NAN)
        self.tick[:] = (-1, -1, -1, -1)
        self.age[:] = (INF, INF, INF, INF)
        self.valid[:] = (False, False, False, False)

    def update(self, k: int, new, bad: int) -> int:
        """The ANN's outputs ``new`` (one per wheel) at tick ``k``; ``bad``: bitmask of wheels not to take an
        output from. Returns the bitmask of wheels updated."""
        mu = self.mu
        tick = self.tick
        mu_max = self.mu_max
        alpha = self.alpha
        updated = 0
        for i in range(4):
            v = new[i]
            if 0.0 <= v <= mu_max and not bad >> i & 1:  # False for NaN; not from an implausible wheel
                kt = tick[i]
                if alpha < 1.0 and kt >= 0 and k - kt <= self.gap_ticks:
                    v = mu[i] + alpha * (v - mu[i])
                mu[i] = v
                tick[i] = k
                updated |= 1 << i
        return updated

    def refresh(self, k: int) -> None:
        """Each wheel's age and validity at tick ``k``."""
        tick = self.tick
        age = self.age
        valid = self.valid
        for i in range(4):
            kt = tick[i]
            if kt >= 0:
                n = k - kt
                age[i] = n * self.dt
                valid[i] = n <= self.max_age_ticks
            else:
                age[i] = INF
                valid[i] = False


class FrictionPrior:
    __slots__ = ("alpha", "p_peak", "prior", "mu_min", "slip_abs")

    def __init__(self, dt_s: float, tau_s: float, p_peak: float, prior: float, mu_min: float) -> None:
        self.alpha = ema_gain(dt_s, tau_s)
        self.p_peak = p_peak
        self.prior = prior
        self.mu_min = mu_min
        self.slip_abs = [0.0, 0.0, 0.0, 0.0]  # low-passed |slip|

    def reset(self) -> None:
        self.slip_abs[:] = (0.0, 0.0, 0.0, 0.0)

    def update(self, slip: list[float]) -> None:
        """One tick of the |slip| low-pass (the slip the brake force is read at)."""
        sa = self.slip_abs
        a = self.alpha
        for i in range(4):
            si = slip[i]
            f = sa[i] + a * ((-si if si < 0.0 else si) - sa[i])
            sa[i] = f if f == f else 0.0  # an absurd input's overflow must not stick

    def value(self, i: int, decel_bound: float) -> float:
        """Wheel ``i``'s friction without an estimate; ``decel_bound``: ``|ax| / g`` of this tick."""
        b = self.slip_abs[i] / self.p_peak
        b = decel_bound if decel_bound > b else b
        prior = self.prior
        return prior if b > prior else (b if b > self.mu_min else self.mu_min)

    def fill(self, used: list[float], mu: list[float], valid: list[bool], decel_bound: float) -> int:
        """``used``: each wheel's estimate where valid, else :meth:`value`; returns the mask of the latter."""
        sa = self.slip_abs
        p_peak = self.p_peak
        prior = self.prior
        mu_min = self.mu_min
        mask = 0
        for i in range(4):
            if valid[i]:
                used[i] = mu[i]
                continue
            b = sa[i] / p_peak  # the same as value(i, decel_bound), without a call per wheel on the 1 ms path
            b = decel_bound if decel_bound > b else b
            used[i] = prior if b > prior else (b if b > mu_min else mu_min)
            mask |= 1 << i
        return mask
