"""Reference longitudinal-force map FX0(F_z, slip) at mu0 = 1 (paper Sec. 6, Fig. 6-7, eqs. 27-28).

The map is a set of curves, one per vertical load ``F_z,k`` (ascending, at least two), sampled on
one slip grid (ascending, from 0). Values are the **magnitude** of the braking force [N] (positive)
against the **magnitude** of the slip ratio (positive), at the reference friction mu0 = 1. The
brake-force step (:mod:`brakesense.estimation.brake_force`) applies the sign.

Evaluation at ``(F_z, p)``:

* slip: linear interpolation on the grid (``np.interp``), clamped at the grid ends;
* load: linear interpolation between the two bracketing curves, eqs. 27-28,
  ``FX0 = (1 - a) FX0_2 + a FX0_1`` with ``F_z = (1 - a) F_z02 + a F_z01``; outside the load range,
  linear extrapolation from the two outermost curves (``a < 0`` or ``a > 1``). The result is clipped
  at 0 (a curve extrapolated to very low load must not pull the other way) and is 0 for ``F_z <=
  0``.

File formats (``TireMap.save`` / ``TireMap.load`` pick by suffix):

* ``.npz`` (shipped default ``brakesense/data/models/tire_map_c_class.npz``), keys:
  ``format`` = ``"brakesense.tire_map/1"``, ``fz_N`` [K] loads, ``slip`` [S] slip grid, ``fx0_N``
  [K, S] force magnitudes, ``mu0`` scalar (must be 1), ``source`` (free text). Build it from arrays
  with ``np.savez(path, format="brakesense.tire_map/1", fz_N=..., slip=..., fx0_N=..., mu0=1.0,
  source="...")``.
* ``.csv``: a CarSim-style table. Header ``slip,<Fz_1>,<Fz_2>,...`` (loads in N), then one row per
  slip value: ``slip,FX0 at Fz_1,FX0 at Fz_2,...``; ``#`` lines are comments. Give magnitudes (if
  your table has negative braking forces, negate them).

Regenerate the default map with ``brakesense tire-map --out PATH`` (:func:`main_build`).
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import TYPE_CHECKING, Final

import numpy as np

from brakesense.errors import TireMapError
from brakesense.tire import DEFAULT_TIR, Pac2002Tire
from brakesense.units import G

if TYPE_CHECKING:
    from brakesense.vehicle import VehicleParams

FORMAT: Final = "brakesense.tire_map/1"
DEFAULT_MAP_PATH = (
    Path(__file__).resolve().parent.parent / "data" / "models" / "tire_map_c_class.npz"
)
DEFAULT_FZ_CURVES_N: Final = (1500.0, 3000.0, 4500.0, 6000.0, 7500.0, 9000.0)
REGEN_HINT: Final = "regenerate it with `brakesense tire-map --out PATH`"


def default_slip_grid() -> np.ndarray:
    """0..0.3 in 0.0025 steps (the peak region), then 0.32..1.02 in 0.02 steps: 157 points."""
    fine = np.round(np.arange(0, 121) * 0.0025, 10)
    coarse = np.round(0.3 + np.arange(1, 37) * 0.02, 10)
    return np.concatenate([fine, coarse])


def _bisect_right(a: list[float], x: float) -> int:
    """``bisect.bisect_right`` on floats; compiled, it compares native doubles where the module
    would call back into Python for every comparison (``x`` is never NaN here)."""
    lo = 0
    hi = len(a)
    while lo < hi:
        mid = (lo + hi) // 2
        if x < a[mid]:
            hi = mid
        else:
            lo = mid + 1
    return lo


class TireMap:
    """FX0(F_z, slip) at mu0 = 1. ``fz`` [K] ascending, ``slip`` [S] ascending >= 0, ``fx0`` [K, S]
    >= 0 [N]."""

    def __init__(
        self, fz: np.ndarray, slip: np.ndarray, fx0: np.ndarray, mu0: float = 1.0, source: str = ""
    ) -> None:
        self.fz = np.array(fz, dtype=float)
        self.slip = np.array(slip, dtype=float)
        self.fx0 = np.array(fx0, dtype=float)
        self.mu0 = float(mu0)
        self.source = str(source)
        _validate(self.fz, self.slip, self.fx0, self.mu0, "<arrays>")
        # per-tick form: Python lists and precomputed reciprocals
        self._fz_l: list[float] = self.fz.tolist()
        self._slip_l: list[float] = self.slip.tolist()
        self._rows: list[list[float]] = [row.tolist() for row in self.fx0]
        self._inv_dslip: list[float] = (1.0 / np.diff(self.slip)).tolist()
        self._inv_dfz: list[float] = (1.0 / np.diff(self.fz)).tolist()
        self._kmax = len(self._fz_l) - 2
        self._smax = len(self._slip_l) - 1

    @property
    def fz_range(self) -> tuple[float, float]:
        return self._fz_l[0], self._fz_l[-1]

    # --- evaluation -------------------------------------------------------------------------------
    def __call__(self, fz: np.ndarray | float, slip: np.ndarray | float) -> np.ndarray:
        """Vectorised FX0 [N] at loads ``fz`` [N] and slip magnitudes ``slip`` (broadcast)."""
        fz = np.asarray(fz, dtype=float)
        slip = np.asarray(slip, dtype=float)
        fz, slip = np.broadcast_arrays(fz, slip)
        k = np.clip(np.searchsorted(self.fz, fz, side="right") - 1, 0, len(self.fz) - 2)
        j = np.clip(np.searchsorted(self.slip, slip, side="right") - 1, 0, len(self.slip) - 2)
        s = np.clip(slip, self.slip[0], self.slip[-1])
        w = (s - self.slip[j]) / (self.slip[j + 1] - self.slip[j])
        lo = self.fx0[k, j] * (1.0 - w) + self.fx0[k, j + 1] * w
        hi = self.fx0[k + 1, j] * (1.0 - w) + self.fx0[k + 1, j + 1] * w
        # eq. 28 (a measured from the lower curve)
        a = (fz - self.fz[k]) / (self.fz[k + 1] - self.fz[k])
        # eq. 27; no load, no force
        return np.where(fz > 0.0, np.maximum(lo + a * (hi - lo), 0.0), 0.0)

    def eval_scalar(self, fz: float, slip: float) -> float:
        """FX0 [N] at one (F_z, slip magnitude) on Python floats (NaN slip: the first grid point, no
        error)."""
        return self.eval_with_slope(fz, slip)[0]

    def eval_with_slope(self, fz: float, slip: float) -> tuple[float, float]:
        """(FX0 [N], dFX0/dslip [N]) at one (F_z, slip magnitude) on Python floats (the estimator's
        per-tick path): the bilinear value of :meth:`__call__` and the slope of the same
        piecewise-linear interpolant in slip (the grid segment's, blended between the two load
        curves). The slope is 0 outside the slip grid (the value is clamped there) and where the
        value is clipped to 0."""
        sl = self._slip_l
        # also NaN: the first point rather than an index error on the 1 ms path
        if not slip > sl[0]:
            j, w, inside = 0, 0.0, False
        elif slip >= sl[-1]:
            j, w, inside = self._smax - 1, 1.0, False
        else:
            j = _bisect_right(sl, slip) - 1
            w = (slip - sl[j]) * self._inv_dslip[j]
            inside = True
        if not fz > 0.0:
            return 0.0, 0.0
        fzl = self._fz_l
        k = _bisect_right(fzl, fz) - 1
        if k < 0:
            k = 0
        elif k > self._kmax:
            k = self._kmax
        r0 = self._rows[k]
        r1 = self._rows[k + 1]
        d0 = r0[j + 1] - r0[j]
        d1 = r1[j + 1] - r1[j]
        a = (fz - fzl[k]) * self._inv_dfz[k]
        lo = r0[j] + w * d0
        v = lo + a * (r1[j] + w * d1 - lo)
        if not v > 0.0:
            return 0.0, 0.0
        return v, ((d0 + a * (d1 - d0)) * self._inv_dslip[j] if inside else 0.0)

    # --- files ------------------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.suffix.lower() == ".csv":
            buf = io.StringIO()
            buf.write(
                f"# {FORMAT}: FX0 magnitude [N] at mu0={self.mu0:g}; rows: slip, columns: Fz [N]\n"
            )
            if self.source:
                buf.write(f"# source: {self.source}\n")
            w = csv.writer(buf, lineterminator="\n")
            w.writerow(["slip"] + [repr(float(f)) for f in self.fz])
            for j, s in enumerate(self.slip):
                w.writerow([repr(float(s))] + [repr(float(v)) for v in self.fx0[:, j]])
            path.write_text(buf.getvalue())
        else:
            if path.suffix.lower() != ".npz":
                raise TireMapError(
                    f"{path}: unknown tire-map format '{path.suffix}'; use .npz or .csv"
                )
            with open(path, "wb") as fh:  # file handle: np.savez would otherwise append .npz
                np.savez(
                    fh,
                    format=np.array(FORMAT),
                    fz_N=self.fz,
                    slip=self.slip,
                    fx0_N=self.fx0,
                    mu0=np.array(self.mu0),
                    source=np.array(self.source),
                )
        return path

    def peak_slip(self) -> float:
        """Slip at which FX0 peaks, averaged over the load curves (the reference tire's ABS
        operating point)."""
        return float(np.mean(self.slip[np.argmax(self.fx0, axis=1)]))

    @classmethod
    def load(cls, path: str | Path = DEFAULT_MAP_PATH) -> TireMap:
        path = Path(path)
        if not path.is_file():
            raise TireMapError(f"tire map not found: {path}; {REGEN_HINT}")
        suffix = path.suffix.lower()
        if suffix == ".csv":
            fz, slip, fx0, mu0, source = _read_csv(path)
        elif suffix == ".npz":
            fz, slip, fx0, mu0, source = _read_npz(path)
        else:
            raise TireMapError(
                f"{path}: unknown tire-map format '{path.suffix}'; use .npz or .csv, or "
                f"{REGEN_HINT}"
            )
        _validate(fz, slip, fx0, mu0, str(path))
        return cls(fz, slip, fx0, mu0, source)


def _read_npz(path: Path):
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as exc:  # zipfile.BadZipFile, ValueError (pickled objects), OSError
        raise TireMapError(f"{path}: not a readable .npz tire map ({exc}); {REGEN_HINT}") from exc
    missing = [k for k in ("fz_N", "slip", "fx0_N") if k not in data]
    if missing:
        raise TireMapError(
            f"{path}: missing key(s) {', '.join(missing)} (has: {', '.join(sorted(data))}); "
            f"a tire map needs fz_N [K], slip [S], fx0_N [K,S]; {REGEN_HINT}"
        )
    fmt = str(data["format"]) if "format" in data else FORMAT
    if fmt != FORMAT:
        raise TireMapError(f"{path}: format '{fmt}' is not '{FORMAT}'; {REGEN_HINT}")
    try:
        fz = np.asarray(data["fz_N"], dtype=float)
        slip = np.asarray(data["slip"], dtype=float)
        fx0 = np.asarray(data["fx0_N"], dtype=float)
        mu0 = float(data["mu0"]) if "mu0" in data else 1.0
    except (TypeError, ValueError) as exc:
        raise TireMapError(f"{path}: non-numeric tire-map arrays ({exc}); {REGEN_HINT}") from exc
    source = str(data["source"]) if "source" in data else ""
    return fz, slip, fx0, mu0, source


def _read_csv(path: Path):
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise TireMapError(f"{path}: cannot read ({exc}); {REGEN_HINT}") from exc
    rows = [
        r
        for r in csv.reader(
            line for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")
        )
    ]
    if len(rows) < 3:
        raise TireMapError(
            f"{path}: a CSV tire map needs a header 'slip,<Fz_1>,<Fz_2>,...' and at least two "
            f"slip rows; {REGEN_HINT}"
        )
    header = rows[0]
    if header[0].strip().lower() != "slip" or len(header) < 3:
        raise TireMapError(
            f"{path}: header must be 'slip,<Fz_1 [N]>,<Fz_2 [N]>,...' (at least two loads), "
            f"got {','.join(header)!r}"
        )
    try:
        fz = np.array([float(h) for h in header[1:]])
    except ValueError as exc:
        raise TireMapError(f"{path}: header loads must be numbers in N ({exc})") from exc
    body = []
    for n, r in enumerate(rows[1:], start=2):
        if len(r) != len(header):
            raise TireMapError(
                f"{path}: data row {n} has {len(r)} columns, header has {len(header)}"
            )
        try:
            body.append([float(v) for v in r])
        except ValueError as exc:
            raise TireMapError(f"{path}: data row {n} is not numeric ({exc})") from exc
    arr = np.array(body)
    return fz, arr[:, 0], arr[:, 1:].T.copy(), 1.0, f"csv:{path.name}"


def _validate(fz: np.ndarray, slip: np.ndarray, fx0: np.ndarray, mu0: float, where: str) -> None:
    def bad(msg: str) -> TireMapError:
        return TireMapError(f"{where}: {msg}; {REGEN_HINT}")

    if fz.ndim != 1 or fz.size < 2:
        raise bad(f"needs at least two load curves (fz_N shape {fz.shape})")
    if slip.ndim != 1 or slip.size < 2:
        raise bad(f"needs at least two slip points (slip shape {slip.shape})")
    if fx0.shape != (fz.size, slip.size):
        raise bad(
            f"fx0_N has shape {fx0.shape}, expected (len(fz_N), len(slip)) = ({fz.size}, "
            f"{slip.size})"
        )
    for name, arr in (("fz_N", fz), ("slip", slip), ("fx0_N", fx0)):
        if not np.all(np.isfinite(arr)):
            raise bad(f"{name} has non-finite values")
    if not np.all(np.diff(fz) > 0) or fz[0] <= 0:
        raise bad("fz_N must be positive and strictly increasing")
    if not np.all(np.diff(slip) > 0) or slip[0] < 0:
        raise bad("slip must be >= 0 and strictly increasing (slip magnitude)")
    if np.any(fx0 < 0):
        raise bad(
            "fx0_N must hold force magnitudes (>= 0); negate a table of negative braking forces"
        )
    if not mu0 == 1.0:
        raise bad(f"mu0 must be 1 (the reference friction of the similarity method), got {mu0}")


def build_tire_map(
    tire: Pac2002Tire | None = None,
    fz_curves: np.ndarray | tuple[float, ...] = DEFAULT_FZ_CURVES_N,
    slip_grid: np.ndarray | None = None,
    source: str = "",
) -> TireMap:
    """Sample ``tire.fx0`` at mu0 = 1 on braking slip ``-slip_grid`` for each load in
    ``fz_curves``."""
    tire = tire or Pac2002Tire.from_file(DEFAULT_TIR)
    fz = np.asarray(fz_curves, dtype=float)
    slip = default_slip_grid() if slip_grid is None else np.asarray(slip_grid, dtype=float)
    fx = -tire.fx0(-slip[None, :], fz[:, None], 1.0)
    fx[:, slip == 0.0] = 0.0  # -0.0 -> 0.0
    return TireMap(fz, slip, np.maximum(fx, 0.0), 1.0, source or "PAC2002 fx0 at mu0=1")


def main_build(
    out_path: str | Path = DEFAULT_MAP_PATH,
    tire_path: str | Path | None = None,
    fz_curves: np.ndarray | tuple[float, ...] = DEFAULT_FZ_CURVES_N,
    slip_grid: np.ndarray | None = None,
) -> Path:
    """Build the reference map from a .tir file (default: the shipped sedan tire) and write it (CLI
    entry)."""
    tir = Path(tire_path) if tire_path is not None else DEFAULT_TIR
    tire = Pac2002Tire.from_file(tir)
    tmap = build_tire_map(
        tire, fz_curves, slip_grid, source=f"PAC2002 fx0 at mu0=1 from {tir.name}"
    )
    return tmap.save(out_path)


def fz_curves_for(vehicle: VehicleParams) -> tuple[float, ...]:
    """Load curves of a car's tire map: the shipped ones, extended in 1500 N steps for heavier cars.

    The shipped curves end at 9000 N, about the front-wheel load of the C-class at the design's top
    mass (1.37 x empty) braking at mu = 1; a car whose front wheel carries more then (heavier, a
    higher CG, a shorter wheelbase: m g (l_r + h) / 2 l at 1 g) gets curves up to its own.
    """
    # one front wheel, braking at 1 g
    front_share = (vehicle.lr_m + vehicle.hc_m) / (2.0 * vehicle.wheelbase_m)
    need = front_share * 1.37 * vehicle.m_empty_kg * G
    curves = list(DEFAULT_FZ_CURVES_N)
    while curves[-1] < need:
        curves.append(curves[-1] + 1500.0)
    return tuple(curves)
