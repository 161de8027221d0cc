"""The friction Algorithm 3 scales the tire map with, per wheel.

:class:`FrictionFilter`: the ANN's outputs (Algorithm 2, one per completed window) kept per wheel,
and either low-passed over ``mu_filter_tau_s`` while the windows follow each other (a gap of more
than 2.5 windows starts again from the next output) or, by default, fused with the force balance and
the yaw moment by the friction observer below; an output outside ``[0, mu_max]`` or from a wheel
found implausible is not taken. The value stays valid for ``mu_valid_max_age_s`` after the last ANN
output taken.

:class:`FrictionPrior`: without a valid estimate, the friction is bounded from what the car is doing
instead of assuming mu0: the car cannot decelerate harder than the mean friction allows (``|ax| /
g``), and an ABS-controlled wheel sits near its peak slip, which the similarity method scales with
mu (``|slip| / p_peak``, the slip low-passed over ``prior_slip_tau_s`` so that the first ABS cycle's
overshoot past the peak does not count). The larger bound, within ``[mu_min, mu_prior]``, keeps a
wheel in its linear range exact and stops a braking on ice reading as twice its force.

The friction observer (not in the paper; on with ``q_per_s > 0``, in place of the low-pass): the ANN
reads a wheel's friction from what its ABS does to it (the slip it holds, the deceleration it gets),
which holds only for ABS controllers like the one it was trained under. Newton does not depend on
the ABS. So the frictions are the states of a Kalman filter, in ``ln mu`` (a relative error model;
mu stays positive): one per wheel with an estimate, and one common factor ``c`` on the prior bound
of the wheels without one (a braking on ice reads
|slip| / p_peak ~ 1 under an ABS that lets the slip run past the peak: the factor takes it down to
what the car does). Its measurements:

* each ANN output: ``ln mu_ANN,i = ln mu_i + v``, standard deviation ``ann_rel_sigma``; the four
  of one window share part of their error (one common input, the window's deceleration, which the
  ABS cycles), standard deviation ``ann_common_sigma``: such a window is measured as the mean of its
  outputs and three contrasts between them (:meth:`FrictionFilter._take_window`);
* on each braking tick where the force balance applies (:meth:`FrictionFilter.observe`), the sum of
  the forces of eq. 26: ``sum_i |F_x,i| = |m a_x + F_aero| + w``, linearised at the current friction
  with ``H_i = |dF_i/d(ln mu_i)|`` (:mod:`.brake_force`). A wheel in the tire's linear range has
  ``H_i ~ 0`` (its force does not depend on mu) and learns nothing; a wheel at its peak has ``H_i =
  |F_x,i|``. Its variance is the balance's own error model (the loads' and the slips'), times
  ``corr_s / dt``: tick after tick they are the same errors, not new ones;
* the yaw moment of the brake forces (:meth:`FrictionFilter.observe_yaw`, :mod:`.yaw_moment`), which
  the sum cannot give: which side of a split-mu road brakes harder;
* the front wheel of its side as a measurement of each rear wheel's friction, with each rear ANN
  output (on with ``track_m > 0``): going forwards a rear wheel runs in its front wheel's track (the
  off-tracking of a curve of radius R is L^2 / 2R: 6 cm for L = 2.5 m at R = 50 m), so it meets the
  road the front met a wheelbase of travel earlier. The front's state then, as it was published
  (kept per window by distance travelled, :meth:`travel`), measures the rear's now with the front's
  variance then plus ``track_rel_sigma^2`` (two tires on one road). It is not taken where the rear's
  state is beyond ``TRACK_GATE`` standard deviations of it (the rear is on another surface: an ice
  strip under it only), nor where the front's state has left it by as much since (the road changed,
  at a patch's edge or under all four wheels at once: the rear's own windows tell more).

Between measurements each state is a random walk, variance ``q_per_s`` per second (a road change),
never more uncertain than the prior (``prior_rel_sigma``). A wheel's first ANN output of a braking
(or the first after a gap) starts its state at that value with the ANN's variance.
"""

from __future__ import annotations

import math
from typing import Final

from brakesense.estimation.filters import ema_gain
from brakesense.estimation.native import finite

NAN: Final = float("nan")
INF: Final = float("inf")
GAP_WINDOWS: Final = 2.5  # more windows than this between two outputs: the low-pass starts again
NS: Final = 5  # observer states: ln mu of the four wheels, ln of the prior bound's factor
LINEAR_R_MAX: Final = 25.0  # an output far below the peak: at most 5 times the ANN's sigma
CMAX: Final = 3.0  # |ln| of that factor: within 1/20..20
# ticks between two balance / yaw measurements (5 ms: a quarter of their correlation time)
OBSERVE_EVERY: Final = 5
# the force sum is never believed to better than 100 N per tick (an error model set to 0)
R_MIN_N2: Final = 1.0e4
# the front wheels' states kept for the rear ones (module doc): one entry per ANN window, 1.28 s of
# 20 ms windows: a 3.5 m wheelbase down to 2.7 m/s (Algorithm 2 stops at 10 km/h)
TRACK_N: Final = 64
# an entry further than this behind the rear wheel's position is not its road [m] (windows are
# V x 20 ms apart: above 180 km/h some rear windows find none)
TRACK_MAX_GAP_M: Final = 1.0
# standard deviations beyond which the front's kept state is another road than the rear's (the
# usual 3 sigma of a Kalman innovation gate: 0.3 % of the measurements of one road)
TRACK_GATE: Final = 3.0
# an orthonormal basis of the four wheels' outputs: their mean (times 2), then three contrasts
_C1: Final = 1.0 / math.sqrt(2.0)
_C2: Final = 1.0 / math.sqrt(6.0)
_C3: Final = 1.0 / math.sqrt(12.0)
CONTRASTS: Final = (
    0.5, 0.5, 0.5, 0.5,
    _C1, -_C1, 0.0, 0.0,
    _C2, _C2, -2.0 * _C2, 0.0,
    _C3, _C3, _C3, -3.0 * _C3,
)  # fmt: skip


class FrictionFilter:
    __slots__ = (
        "dt",
        "alpha",
        "gap_ticks",
        "mu_max",
        "max_age_ticks",
        "mu",
        "tick",
        "age",
        "valid",
        "observer",
        "q_tick",
        "r_ann",
        "corr_ticks",
        "prior_var",
        "ln_mu_min",
        "ln_mu_max",
        "y",
        "P",
        "k_pred",
        "corr_yaw_ticks",
        "_ph",
        "_h",
        "_dy",
        "lin_slip",
        "track_m",
        "r_track",
        "s_m",
        "_trk_s",
        "_trk_y",
        "_trk_p",
        "_trk_head",
        "r_common",
        "_z",
    )

    def __init__(
        self,
        dt_s: float,
        window_s: float,
        tau_s: float,
        mu_max: float,
        max_age_s: float,
        q_per_s: float = 0.0,
        corr_s: float = 0.02,
        ann_rel_sigma: float = 0.15,
        yaw_corr_s: float = 0.05,
        prior_rel_sigma: float = 0.5,
        mu_floor: float = 0.05,
        linear_slip: float = 0.0,
        track_m: float = 0.0,
        track_rel_sigma: float = 0.1,
        ann_common_sigma: float = 0.0,
    ) -> None:
        self.dt = dt_s
        self.alpha = ema_gain(window_s, tau_s)  # run once per window
        self.gap_ticks = GAP_WINDOWS * window_s / dt_s
        self.mu_max = mu_max
        self.max_age_ticks = max_age_s / dt_s
        self.mu = [NAN, NAN, NAN, NAN]
        self.tick = [-1, -1, -1, -1]  # tick of the last update per wheel, -1: never
        self.age = [INF, INF, INF, INF]  # [s] since then
        self.valid = [False, False, False, False]
        self.observer = q_per_s > 0.0  # the observer (module doc) in place of the low-pass
        self.q_tick = q_per_s * dt_s
        self.r_ann = ann_rel_sigma * ann_rel_sigma
        # the balance and the yaw moment are measured once every OBSERVE_EVERY ticks: each
        # measurement stands for the ticks up to the next, whose errors are the same errors over the
        # correlation time
        n = float(OBSERVE_EVERY)
        self.corr_ticks = corr_s / dt_s / n if corr_s > dt_s * n else 1.0
        self.corr_yaw_ticks = yaw_corr_s / dt_s / n if yaw_corr_s > dt_s * n else 1.0
        self.prior_var = prior_rel_sigma * prior_rel_sigma
        self.ln_mu_min = math.log(mu_floor)
        self.ln_mu_max = math.log(mu_max)
        # the state: ln mu of each wheel, then ln of the factor on the prior bound (module doc)
        self.y = [0.0] * NS
        self.P = [0.0] * (NS * NS)  # its covariance, row-major
        self.P[NS * NS - 1] = self.prior_var
        self.k_pred = 0  # tick the covariance was last propagated to
        self._ph = [0.0] * NS
        self._h = [0.0] * NS
        self._dy = [0.0] * NS  # the change of the state by this tick's force-sum measurement
        # A window whose slip is well below the peak slip at the friction the network reads holds
        # little of that friction: the tire's force there is its slip stiffness's, the same on any
        # road (the similarity method, brake_force), and a network answers what its training
        # windows of that slip had on average. Below ``linear_slip`` (the normalised slip |s| mu0 /
        # mu at which that is so) its variance grows with (linear_slip / normalised slip)^2, up to
        # LINEAR_R_MAX times. 0: every output alike.
        self.lin_slip = linear_slip
        # the rear wheels measured by the fronts a wheelbase earlier (module doc); 0: off
        self.track_m = track_m if self.observer else 0.0
        self.r_track = track_rel_sigma * track_rel_sigma
        self.s_m = 0.0  # [m] travelled forwards
        self._trk_s = [-INF] * TRACK_N  # where each entry was taken [m], a ring
        self._trk_y = [NAN] * (2 * TRACK_N)  # the fronts' ln mu there (NaN: no estimate)
        self._trk_p = [NAN] * (2 * TRACK_N)  # and their variances
        self._trk_head = 0  # the next entry to write
        # the part of one window's ANN errors all four wheels share (:meth:`_take_window`); 0: each
        # output its own measurement
        self.r_common = ann_common_sigma * ann_common_sigma
        self._z = [0.0, 0.0, 0.0, 0.0]

    def reset(self) -> None:
        """No estimate on any wheel."""
        self.mu[:] = (NAN, NAN, NAN, NAN)
        self.tick[:] = (-1, -1, -1, -1)
        self.age[:] = (INF, INF, INF, INF)
        self.valid[:] = (False, False, False, False)
        P = self.P
        for j in range(NS * NS):
            P[j] = 0.0
        for j in range(NS):
            self.y[j] = 0.0
        self.k_pred = 0
        self.s_m = 0.0
        self.lose_track()
        self.end_braking()

    def travel(self, vx_mps: float) -> None:
        """One tick's distance travelled forwards at speed ``vx_mps`` (reversing, the rear wheels
        lead: no track to follow)."""
        if vx_mps > 0.0:
            self.s_m += vx_mps * self.dt

    def distrust(self) -> None:
        """A wheel was just found implausible: until then its force fed the balance, and through it
        every wheel's state. Each wheel's variance goes back to at least one ANN output's
        (uncorrelated), so that the next outputs take them back to what the networks read; the
        fronts' states kept for their rears' track held it too, and go."""
        if not self.observer:
            return
        r = self.r_ann if self.r_ann < self.prior_var else self.prior_var
        P = self.P
        for i in range(4):
            v = P[(NS + 1) * i]
            self._restart(i, self.y[i], v if v > r else r)
        self.lose_track()

    def lose_track(self) -> None:
        """No front state kept for the rear wheels' track (module doc): the distance travelled since
        they were kept is not known (ticks not run, a faulted speed) or what they hold is wrong."""
        for j in range(TRACK_N):
            self._trk_s[j] = -INF

    def forget(self, i: int) -> None:
        """Wheel ``i`` was found implausible: what the balance taught its state while it was wrong
        goes, it is as uncertain as a prior again (and uncorrelated), until its next ANN output."""
        if self.observer:
            self._restart(i, self.y[i], self.prior_var)

    def end_braking(self) -> None:
        """The prior bound's factor starts again from 1 (its own variance, no correlation) at the
        next braking."""
        if self.y[NS - 1] != 0.0 or self.P[NS * NS - 1] != self.prior_var:
            self._restart(NS - 1, 0.0, self.prior_var)

    def update(self, k: int, new: list[float], bad: int, slip: list[float] | None = None) -> int:
        """The ANN's outputs ``new`` (one per wheel) at tick ``k`` of windows of mean slip ``slip``;
        ``bad``: bitmask of wheels not to take an output from. Returns the bitmask of wheels
        updated."""
        mu = self.mu
        tick = self.tick
        mu_max = self.mu_max
        alpha = self.alpha
        observer = self.observer
        if observer:
            self._predict(k)
            if self.r_common > 0.0 and self._take_window(k, new, bad, slip):
                if self.track_m > 0.0:
                    self._follow_track(15)
                self._publish()
                return 15
        updated = 0
        for i in range(4):
            v = new[i]
            # False for NaN; not from an implausible wheel
            if 0.0 <= v <= mu_max and not bad >> i & 1:
                kt = tick[i]
                follows = kt >= 0 and k - kt <= self.gap_ticks
                if observer:
                    w = 1.0
                    if slip is not None and self.lin_slip > 0.0:
                        w = self._linear_weight(abs(slip[i]), v)
                    v = self._take_ann(i, v, follows, w)
                elif follows and alpha < 1.0:
                    v = mu[i] + alpha * (v - mu[i])
                mu[i] = v
                tick[i] = k
                updated |= 1 << i
        if observer and updated:
            if self.track_m > 0.0:
                self._follow_track(updated)
            self._publish()  # an output moves the wheels correlated with it too
        return updated

    def _take_window(self, k: int, new: list[float], bad: int, slip: list[float] | None) -> bool:
        """The four outputs of one window at once, their errors sharing a common part (the window's
        deceleration is every wheel's input) of variance ``r_common`` beside each one's own
        ``r_ann``: measured as their mean and three contrasts (orthonormal, so their noises are
        independent: the mean's ``r_ann + 4 r_common``, each contrast's ``r_ann``). Only when every
        wheel has an output that follows its last one at the ANN's own weight; False otherwise
        (nothing done)."""
        if slip is not None and self.lin_slip > 0.0:
            return False
        z = self._z
        for i in range(4):
            v = new[i]
            kt = self.tick[i]
            if not (0.0 < v <= self.mu_max) or bad >> i & 1 or kt < 0 or k - kt > self.gap_ticks:
                return False
            zi = math.log(v)
            z[i] = self.ln_mu_min if zi < self.ln_mu_min else zi
        h = self._h
        y = self.y
        for c in range(4):
            row = 4 * c
            a = 0.0
            for j in range(4):
                h[j] = CONTRASTS[row + j]
                a += h[j] * (z[j] - y[j])
            h[4] = 0.0
            self._measure(h, a, self.r_ann + 4.0 * self.r_common if c == 0 else self.r_ann)
        for i in range(4):
            self.tick[i] = k
        return True

    def _follow_track(self, updated: int) -> None:
        """Each rear wheel with an output this window measured by its side's front wheel a
        wheelbase of travel ago; then the fronts' states of this window kept (module doc)."""
        s_back = self.s_m - self.track_m
        ts = self._trk_s
        # the newest entry taken at or behind the rear wheels' position
        j = -1
        n = self._trk_head
        for _ in range(TRACK_N):
            n = n - 1 if n > 0 else TRACK_N - 1
            if ts[n] <= s_back:
                j = n
                break
        if j >= 0 and s_back - ts[j] <= TRACK_MAX_GAP_M:
            y = self.y
            P = self.P
            for i in range(2, 4):
                z = self._trk_y[2 * j + i - 2]
                if not (updated >> i & 1) or z != z:
                    continue
                r = self.r_track + self._trk_p[2 * j + i - 2]
                # not taken where the rear is already far from it: another surface
                e = z - y[i]
                if e * e > TRACK_GATE * TRACK_GATE * (P[(NS + 1) * i] + r):
                    continue
                # and only where the front met one road over the wheelbase since (its state now
                # within the gate of its state then): at a road's change the rear's own windows
                # tell more than a distance count does
                f = y[i - 2] - z
                if f * f > TRACK_GATE * TRACK_GATE * (P[(NS + 1) * (i - 2)] + r):
                    continue
                self._measure_state(i, e, r)
        w = self._trk_head
        ts[w] = self.s_m
        P = self.P
        for i in range(2):
            # a front with an output of this window: one without has no estimate of this road
            self._trk_y[2 * w + i] = self.y[i] if updated >> i & 1 else NAN
            self._trk_p[2 * w + i] = P[(NS + 1) * i]
        self._trk_head = w + 1 if w + 1 < TRACK_N else 0

    def _publish(self) -> None:
        """mu of every wheel that has had an estimate, from the state."""
        mu = self.mu
        y = self.y
        tick = self.tick
        for i in range(4):
            if tick[i] >= 0:
                mu[i] = math.exp(y[i])

    def _predict(self, k: int) -> None:
        """Random walk of each state up to tick ``k``; a variance never grows past the prior's."""
        n = k - self.k_pred
        if n > 0:
            dq = self.q_tick * n
            cap = self.prior_var
            P = self.P
            for j in range(NS):
                d = (NS + 1) * j
                v = P[d] + dq
                P[d] = cap if v > cap else v
        self.k_pred = k

    def _restart(self, i: int, value: float, var: float) -> None:
        """State ``i`` at ``value`` with variance ``var``, uncorrelated with the others."""
        P = self.P
        for j in range(NS):
            P[NS * i + j] = 0.0
            P[NS * j + i] = 0.0
        P[(NS + 1) * i] = var
        self.y[i] = value

    def _measure_state(self, i: int, e: float, r: float) -> None:
        """:meth:`_measure` of state ``i`` itself (sensitivity 1 to it, 0 to the others)."""
        h = self._h
        for j in range(NS):
            h[j] = 0.0
        h[i] = 1.0
        self._measure(h, e, r)

    def _measure(self, h: list[float], e: float, r: float) -> None:
        """Kalman update with a scalar measurement: innovation ``e``, sensitivities ``h`` to the
        state, variance ``r``."""
        P = self.P
        ph = self._ph
        s = r
        for j in range(NS):
            a = 0.0
            for m in range(NS):
                a += P[NS * j + m] * h[m]
            ph[j] = a
            s += h[j] * a
        if not (s > 0.0 and finite(e + s)):
            return
        y = self.y
        for j in range(NS):
            g = ph[j] / s
            y[j] += g * e
            for m in range(NS):
                P[NS * j + m] -= g * ph[m]
        lo = self.ln_mu_min
        hi = self.ln_mu_max
        for j in range(4):
            v = y[j]
            y[j] = lo if v < lo else (hi if v > hi else v)
        c = y[4]
        y[4] = -CMAX if c < -CMAX else (CMAX if c > CMAX else c)

    def _linear_weight(self, slip: float, mu: float) -> float:
        """How many times the ANN's variance an output of a window of mean |slip| that reads
        ``mu`` has (1 at and near the peak)."""
        p = slip / mu if mu > 0.0 else INF
        lin = self.lin_slip
        if not p < lin:  # (and NaN)
            return 1.0
        if p * p * LINEAR_R_MAX <= lin * lin:
            return LINEAR_R_MAX
        return lin * lin / (p * p)

    def _take_ann(self, i: int, v: float, follows: bool, weight: float = 1.0) -> float:
        """One ANN output into wheel ``i``'s state, its variance ``weight`` times the ANN's;
        returns the new mu. A first output (or one after a gap) starts the wheel again: its value
        as it is, with that variance (at most the prior's) and no correlation to the others."""
        z = math.log(v) if v > 0.0 else self.ln_mu_min
        z = self.ln_mu_min if z < self.ln_mu_min else z
        r = self.r_ann * weight
        if follows:
            self._measure_state(i, z - self.y[i], r)
        else:
            self._restart(i, z, r if r < self.prior_var else self.prior_var)
        return math.exp(self.y[i])

    def observe(
        self,
        k: int,
        fx: list[float],
        dmu: list[float],
        dslip: list[float],
        want: float,
        var_fz: float,
        var_slip: float,
        free: int = 15,
    ) -> None:
        """The force balance as a measurement of the friction (module doc), at braking tick ``k``:
        ``fx`` the four forces of eq. 26 [N], ``dmu`` / ``dslip`` their ``|dF/d(ln mu)|`` and
        ``|dF/d sigma|`` [N], ``want`` the total the accelerometer implies [N] (negative),
        ``var_fz`` / ``var_slip`` the balance's relative load variance and slip variance. A wheel
        with an estimate is corrected through its own state, the wheels on their prior bound through
        the bound's common factor (:meth:`prior_factor`), those of them in ``free`` (bitmask) only:
        a bound held at a limit does not move with the factor."""
        if not self.observer:
            return
        h = self._h
        r = 0.0
        have = 0.0
        hc = 0.0
        for i in range(4):
            f = fx[i]
            ds = dslip[i]
            have += f
            r += var_fz * f * f + var_slip * ds * ds
            hc = self._sensitivity(i, dmu[i], free, hc)
        h[4] = hc
        dy = self._dy
        # every wheel in its linear range: nothing to learn
        if not (h[0] + h[1] + h[2] + h[3] + hc > 0.0):
            for j in range(NS):
                dy[j] = 0.0
            return
        self._predict(k)
        y = self.y
        for j in range(NS):
            dy[j] = y[j]
        # |want| - |have|: the tires do more than the estimate says when positive
        self._measure(h, have - want, (r if r > R_MIN_N2 else R_MIN_N2) * self.corr_ticks)
        for j in range(NS):
            dy[j] = y[j] - dy[j]
        self._publish_valid()

    def observe_yaw(
        self,
        k: int,
        fx: list[float],
        dmu: list[float],
        dslip: list[float],
        half_t: list[float],
        value: float,
        var: float,
        var_fz: float,
        var_slip: float,
        free: int = 15,
    ) -> None:
        """The yaw moment of the brake forces (:mod:`.yaw_moment`) as a measurement: ``value`` [N m]
        with variance ``var``, ``half_t`` each wheel's lever arm (+ right, - left) [m]; the rest as
        in
        :meth:`observe`, right after which it runs (its prediction includes that update's
        correction). It is what tells the sides of a split-mu road apart."""
        if not self.observer:
            return
        h = self._h
        dy = self._dy
        have = 0.0
        hc = 0.0
        r = 0.0
        for i in range(4):
            a = half_t[i]
            f = fx[i]
            have += a * f
            ds = a * dslip[i]
            r += var_fz * a * a * f * f + var_slip * ds * ds  # the predicted moment's own errors
            # a braking force grows more negative with mu
            hc = self._sensitivity(i, -a * dmu[i], free, hc)
        h[4] = hc
        for j in range(NS):
            have += h[j] * dy[j]  # the force-sum update of this tick, to first order
        self._predict(k)
        self._measure(h, value - have, (var + r) * self.corr_yaw_ticks)
        self._publish_valid()

    def _sensitivity(self, i: int, d: float, free: int, hc: float) -> float:
        """Wheel ``i``'s sensitivity ``d`` to its friction: into its own state's entry of the
        measurement if it has an estimate, else (in ``free``) added to the prior factor's, ``hc``,
        which is returned."""
        if self.valid[i]:
            self._h[i] = d
            return hc
        self._h[i] = 0.0
        return hc + d if free >> i & 1 else hc

    def _publish_valid(self) -> None:
        """mu of the wheels with an estimate, from the state."""
        mu = self.mu
        y = self.y
        valid = self.valid
        for i in range(4):
            if valid[i]:
                mu[i] = math.exp(y[i])

    def prior_factor(self) -> float:
        """The factor the balance has found for the prior bound during this braking (1: none)."""
        return math.exp(self.y[4])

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
    __slots__ = ("alpha", "p_peak", "prior", "mu_min", "slip_abs", "free")

    def __init__(
        self, dt_s: float, tau_s: float, p_peak: float, prior: float, mu_min: float
    ) -> None:
        self.alpha = ema_gain(dt_s, tau_s)
        self.p_peak = p_peak
        self.prior = prior
        self.mu_min = mu_min
        self.slip_abs = [0.0, 0.0, 0.0, 0.0]  # low-passed |slip|
        self.free = 0  # fill(): wheels whose value is the scaled slip bound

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

    def value(self, i: int, decel_bound: float, slip_factor: float = 1.0) -> float:
        """Wheel ``i``'s friction without an estimate; ``decel_bound``: ``|ax| / g`` of this tick,
        ``slip_factor`` the friction observer's factor on the slip bound."""
        b = self.slip_abs[i] / self.p_peak * slip_factor
        b = decel_bound if decel_bound > b else b
        prior = self.prior
        return prior if b > prior else (b if b > self.mu_min else self.mu_min)

    def fill(
        self,
        used: list[float],
        mu: list[float],
        valid: list[bool],
        decel_bound: float,
        slip_factor: float = 1.0,
    ) -> int:
        """``used``: each wheel's estimate where valid, else :meth:`value` with its slip bound times
        ``slip_factor`` (the friction observer's); returns the mask of the latter. :attr:`free`:
        those of them whose value is that scaled slip bound, not the deceleration bound or a
        limit."""
        sa = self.slip_abs
        p_peak = self.p_peak
        prior = self.prior
        mu_min = self.mu_min
        mask = 0
        free = 0
        for i in range(4):
            if valid[i]:
                used[i] = mu[i]
                continue
            # value(i, decel_bound, slip_factor) without a call per wheel
            b = sa[i] / p_peak * slip_factor
            if b > decel_bound and mu_min < b < prior:
                free |= 1 << i
            b = decel_bound if decel_bound > b else b
            used[i] = prior if b > prior else (b if b > mu_min else mu_min)
            mask |= 1 << i
        self.free = free
        return mask
