"""PAC2002 Magic Formula tire (Pacejka, *Tire and Vehicle Dynamics*, 2nd ed., ch. 4), read from a
``.tir`` file.

Used by the simulator (the "true" tire) and to build the estimator's reference force map FX0(Fz,
slip).

Conventions (SI): slip ratio ``kappa = (r*omega - Vx) / |Vx|`` (negative when braking), slip angle
``alpha`` positive when the wheel heading points left of its velocity, which produces a positive
(leftward) lateral force. Road friction is applied through ``LMUX``/``LMUY`` so that *road mu* means
the tire's peak longitudinal friction at its nominal load FZ0: ``LMUX = mu / PDX1`` (and ``LMUY = mu
/ PDY1``). With that convention, mu = 1 gives peak Fx/Fz = 1 at FZ0, which is the paper's reference
mu0 = 1.

Left out on purpose: the horizontal and vertical shifts (S_H, S_V: ply-steer and conicity, below 0.2
% slip), so that a free-rolling tire carries no force and the left and right tires are mirror
images; camber (zero); the aligning moment (not in the file). The file has no combined-slip
coefficients, so the combined-slip weighting functions use typical MF-Tyre values (``R_BX1`` ...
below), as cosine weighting per Pacejka eq. 4.E50ff.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from brakesense.errors import TireFileError

DEFAULT_TIR = Path(__file__).parent / "data" / "tires" / "Sedan_Pac02Tire.tir"

# Combined-slip weighting coefficients (not in the .tir file): typical passenger-car MF-Tyre values.
R_BX1, R_BX2 = 12.35, -10.77
R_BY1, R_BY2 = 6.46, 4.196


def parse_tir(path: str | Path) -> dict[str, float]:
    """Read the numeric ``KEY = value`` entries of a TYDEX/.tir property file (sections
    flattened)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="latin-1")
    except OSError as exc:
        raise TireFileError(
            f"cannot read tire file {path}: {exc.strerror}; pass an existing .tir path"
        ) from exc
    values: dict[str, float] = {}
    for line in text.splitlines():
        line = line.split("$", 1)[0].strip()
        m = re.match(r"^([A-Z_][A-Z0-9_]*)\s*=\s*([-+0-9.eE]+)\s*$", line)
        if m:
            values[m.group(1)] = float(m.group(2))
    return values


@dataclass(frozen=True)
class Pac2002Tire:
    """Longitudinal and lateral PAC2002 coefficients needed here (pure and combined slip, zero
    camber)."""

    unloaded_radius_m: float
    FNOMIN: float
    LFZO: float
    PCX1: float
    PDX1: float
    PDX2: float
    PEX1: float
    PEX2: float
    PEX3: float
    PEX4: float
    PKX1: float
    PKX2: float
    PKX3: float
    PCY1: float
    PDY1: float
    PDY2: float
    PEY1: float
    PEY2: float
    PEY3: float
    PKY1: float
    PKY2: float
    LCX: float = 1.0
    LEX: float = 1.0
    LKX: float = 1.0
    LCY: float = 1.0
    LEY: float = 1.0
    LKY: float = 1.0

    @classmethod
    def from_file(cls, path: str | Path = DEFAULT_TIR) -> Pac2002Tire:
        v = parse_tir(path)
        required = [
            f
            for f in cls.__dataclass_fields__
            if f != "unloaded_radius_m" and not f.startswith("L")
        ]
        missing = [k for k in required + ["UNLOADED_RADIUS"] if k not in v]
        if missing:
            raise TireFileError(
                f"tire file {path} lacks {', '.join(missing)}; give a complete PAC2002 .tir file"
            )
        kwargs = {k: v[k] for k in required}
        for k in ("LFZO", "LCX", "LEX", "LKX", "LCY", "LEY", "LKY"):
            kwargs[k] = v.get(k, 1.0)
        return cls(unloaded_radius_m=v["UNLOADED_RADIUS"], **kwargs)

    @property
    def fz0(self) -> float:
        """Scaled nominal load FZ0' = FNOMIN * LFZO [N]."""
        return self.FNOMIN * self.LFZO

    def lmux(self, mu: np.ndarray | float) -> np.ndarray | float:
        """LMUX that makes the peak Fx/Fz at FZ0 equal to the road mu."""
        return mu / self.PDX1

    # --- longitudinal -------------------------------------------------------------------------
    def _fx_coeffs(
        self, fz: np.ndarray, mu: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        dfz = (fz - self.fz0) / self.fz0
        cx = self.PCX1 * self.LCX
        dx = (self.PDX1 + self.PDX2 * dfz) * (mu / self.PDX1) * fz
        kx = fz * (self.PKX1 + self.PKX2 * dfz) * np.exp(self.PKX3 * dfz) * self.LKX
        bx = kx / np.maximum(cx * dx, 1e-9)
        ex_base = (self.PEX1 + self.PEX2 * dfz + self.PEX3 * dfz * dfz) * self.LEX
        return bx, cx, dx, ex_base

    def fx0(self, kappa: np.ndarray, fz: np.ndarray, mu: np.ndarray | float = 1.0) -> np.ndarray:
        """Pure-slip longitudinal force Fx0(kappa, Fz) at road friction mu [N]."""
        kappa = np.asarray(kappa, dtype=float)
        fz = np.maximum(np.asarray(fz, dtype=float), 0.0)
        mu = np.asarray(mu, dtype=float)
        bx, cx, dx, ex_base = self._fx_coeffs(fz, mu)
        ex = np.minimum(ex_base * (1.0 - self.PEX4 * np.sign(kappa)), 1.0)
        bk = bx * kappa
        return dx * np.sin(cx * np.arctan(bk - ex * (bk - np.arctan(bk))))

    def fx0_with_slope(
        self, kappa: np.ndarray, fz: np.ndarray, mu: np.ndarray | float = 1.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """(Fx0, dFx0/dkappa): the slope lets the simulator integrate the stiff wheel-spin equation
        implicitly."""
        kappa = np.asarray(kappa, dtype=float)
        fz = np.maximum(np.asarray(fz, dtype=float), 0.0)
        bx, cx, dx, ex_base = self._fx_coeffs(fz, np.asarray(mu, dtype=float))
        ex = np.minimum(ex_base * (1.0 - self.PEX4 * np.sign(kappa)), 1.0)
        bk = bx * kappa
        phi = bk - ex * (bk - np.arctan(bk))
        c_atan = cx * np.arctan(phi)
        dphi = bx * (1.0 - ex + ex / (1.0 + bk * bk))
        return dx * np.sin(c_atan), dx * np.cos(c_atan) * cx / (1.0 + phi * phi) * dphi

    def peak_slip(
        self, fz: np.ndarray, mu: np.ndarray | float = 1.0, braking: bool = True
    ) -> np.ndarray:
        """|kappa| at which |Fx0| peaks, solved from C*atan(phi) = pi/2 by Newton iterations."""
        fz = np.maximum(np.asarray(fz, dtype=float), 1.0)
        bx, cx, _, ex_base = self._fx_coeffs(fz, np.asarray(mu, dtype=float))
        ex = np.minimum(ex_base * (1.0 + self.PEX4 if braking else 1.0 - self.PEX4), 0.999)
        target = np.tan(np.pi / (2.0 * cx))
        x = np.full_like(fz, target)
        for _ in range(6):
            f = (1.0 - ex) * x + ex * np.arctan(x) - target
            x = x - f / ((1.0 - ex) + ex / (1.0 + x * x))
        return x / bx

    # --- lateral ------------------------------------------------------------------------------
    def cornering_stiffness(self, fz: float) -> float:
        """dFy0/dalpha at alpha = 0 [N/rad] at load ``fz`` [N] (the Magic Formula's K_y, no
        camber)."""
        fz = max(float(fz), 0.0)
        return float(
            abs(self.PKY1)
            * self.fz0
            * np.sin(2.0 * np.arctan(fz / (self.PKY2 * self.fz0)))
            * self.LKY
        )

    def cornering_stiffness_curve(self) -> tuple[float, float]:
        """``(A, B)`` of :meth:`cornering_stiffness`: ``K_y(Fz) = A sin(2 atan(Fz / B))``."""
        return abs(self.PKY1) * self.fz0 * self.LKY, self.PKY2 * self.fz0

    def fy0(self, alpha: np.ndarray, fz: np.ndarray, mu: np.ndarray | float = 1.0) -> np.ndarray:
        """Pure-slip lateral force Fy0(alpha, Fz) [N], positive for positive alpha (see module
        doc)."""
        alpha = np.asarray(alpha, dtype=float)
        fz = np.maximum(np.asarray(fz, dtype=float), 0.0)
        dfz = (fz - self.fz0) / self.fz0
        cy = self.PCY1 * self.LCY
        dy = (self.PDY1 + self.PDY2 * dfz) * (np.asarray(mu) / self.PDX1) * fz
        ky = (
            abs(self.PKY1)
            * self.fz0
            * np.sin(2.0 * np.arctan(fz / (self.PKY2 * self.fz0)))
            * self.LKY
        )
        by = ky / np.maximum(cy * dy, 1e-9)
        ey = np.minimum(
            (self.PEY1 + self.PEY2 * dfz) * (1.0 - self.PEY3 * np.sign(alpha)) * self.LEY, 1.0
        )
        ba = by * alpha
        return dy * np.sin(cy * np.arctan(ba - ey * (ba - np.arctan(ba))))

    # --- combined -----------------------------------------------------------------------------
    @staticmethod
    def combined_weights(kappa: np.ndarray, alpha: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cosine weighting functions (G_xa, G_yk) that reduce Fx under slip angle and Fy under slip
        ratio."""
        g_xa = np.cos(np.arctan(R_BX1 * np.cos(np.arctan(R_BX2 * kappa)) * alpha))
        g_yk = np.cos(np.arctan(R_BY1 * np.cos(np.arctan(R_BY2 * alpha)) * kappa))
        return g_xa, g_yk

    def forces(
        self, kappa: np.ndarray, alpha: np.ndarray, fz: np.ndarray, mu: np.ndarray | float = 1.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """Combined-slip (Fx, Fy) [N]."""
        g_xa, g_yk = self.combined_weights(kappa, alpha)
        return self.fx0(kappa, fz, mu) * g_xa, self.fy0(alpha, fz, mu) * g_yk
