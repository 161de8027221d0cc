"""ANN training set: simulated (or recorded) brakings -> averaged windows (inputs) + true road
friction (labels).

Features come from exactly the code the live estimator runs: each run's sensor signals go through
the evaluation's sample source (:func:`brakesense.evaluation.sources.samples_from_sim`, the same
mapping the evaluation uses) into a real :class:`brakesense.estimation.Estimator` (friction stand-in
:class:`~brakesense.estimation.ConstantFriction`, since the windows do not depend on the ANN), tick
by tick, like :func:`brakesense.estimation.extract_windows`. Each completed window
(``Estimate.window_ready``) gives the averager's outputs ``out_v0, out_decel, out_slip[4]`` and the
mass, normalised by
:func:`brakesense.estimation.ann_inputs` with the estimator's :data:`DEFAULT_FEATURES`. So a window
seen in training is bit-for-bit the window the live estimator would feed its network.

Label of wheel i = mean of the true road friction of wheel i (simulator truth ``mu``) over exactly
the ticks the averager accumulated into that window.

Mass feature: the run's *true* mass when the recording has it (what a working Algorithm 1 delivers;
the training runs start at speed, so the estimator itself never sees a standstill there and would
report the nominal mass), else the estimator's own estimate.

Training data (default)
-----------------------
1. ``training_set.toml`` (shipped): the paper's Sec. 8.1 design, 3 masses x 3 speeds x 10 mu, 90
   runs.
2. :func:`extra_training_scenarios` (``--no-extra`` to leave out), all with ESC sensor noise and
   their own seeds, deterministic (fixed RNG seed 2022):

   * constant-mu brakings at the in-between levels 0.15 ... 0.95 and speeds 40/60/90/120 km/h,
     masses 1742/2142 kg (fills the paper's grid, which has only 25/79/107 km/h and 3 masses);
   * mid-braking friction steps (the situation of Figs. 13-14, which the constant-mu grid never
     shows): full brakings from 60-120 km/h where mu jumps between random levels in [0.1, 1.0] every
     0.7-2.0 s while the car still moves, masses 1642-2242 kg;
   * split-mu brakings (left/right different, Figs. 15-16 situation), constant and with per-side
     steps;
   * low-mu road patches met by the front wheels before the rear (distance-based).

   None of them copies an evaluation scenario (evaluation uses other seeds, friction patterns,
   masses 1700/2300 kg, speeds 50/130 km/h and stronger noise).

Recorded runs (``--csv``)
-------------------------
A CSV as written by ``brakesense simulate SCENARIO --out run.csv`` (:mod:`brakesense.sim.io`), or a
user's own CarSim-style export with these columns (one row per sample, fixed sample rate, SI units,
wheel signals suffixed ``_fl _fr _rl _rr``):

* ``run`` (required): run index (integer; rows of one run contiguous, any order of runs)
* ``t_s`` (required): time [s], fixed step (the sample period is taken from it)
* ``vx_mps`` (required): vehicle longitudinal speed [m/s]
* ``ax_mps2``, ``ay_mps2`` (required): accelerations [m/s^2], ax < 0 braking, ay > 0 left
* ``yaw_rate_radps`` (required): yaw rate [rad/s], > 0 left
* ``swa_rad`` (required): steering-wheel angle [rad]
* ``omega_radps_*`` (required): wheel spin speeds [rad/s]
* ``p_master_Pa`` (required): master-cylinder pressure [Pa] (brake on above 1 bar)
* ``true_mu_*`` (required): road friction of each wheel (label), mu0 = 1 convention
* ``defl_m_*``: spring deflections [m] (mass estimation); NaN if absent
* ``true_mass_kg``: vehicle mass [kg] (mass feature; else the estimator's estimate)
* ``p_wheel_Pa_*``, ``true_*``: ignored by training (evaluation uses wheel pressures and forces)

CarSim names to map: ``Vx`` (km/h -> /3.6), ``Ax``/``Ay`` (g -> *9.80665), ``AVz`` (deg/s -> rad),
``Steer_SW`` (deg -> rad), ``AVy_L1 ... AVy_R2`` (rpm -> *2pi/60), ``PbkCh_Mstr`` (MPa -> *1e6),
``MuX_L1 ... MuX_R2`` (road friction), ``CmpS_L1 ...`` (spring compression, mm -> /1000).
"""

from __future__ import annotations

import tomllib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from brakesense.errors import ConfigError
from brakesense.estimation import (
    DEFAULT_FEATURES,
    BrakeWindowAverager,
    ConstantFriction,
    Estimator,
    EstimatorConfig,
    SensorSample,
    ann_inputs,
)
from brakesense.evaluation.sources import samples_from_sim, sensors_to_samples
from brakesense.progress import bar
from brakesense.sim.engine import simulate
from brakesense.sim.io import read_csv
from brakesense.sim.scenario import (
    SCENARIO_DIR,
    for_vehicle,
    load_scenario,
    resolve_scenario_path,
    scale_design_masses,
    scenario_runs,
)
from brakesense.units import KPH, WHEELS, G
from brakesense.vehicle import VehicleParams, load_vehicle

DEFAULT_TRAINING_SCENARIO = "training_set"
EXTRA_SEED = 2022
_SAMPLE_KEYS = (
    "vx_mps",
    "ax_mps2",
    "ay_mps2",
    "yaw_rate_radps",
    "swa_rad",
    "omega_radps",
    "brake_on",
    "brake_pressure_Pa",
    "deflection_m",
)


@dataclass
class Recording:
    """One run ready for feature extraction: estimator inputs + true friction (+ true mass)."""

    name: str
    dt_s: float
    samples: dict[str, np.ndarray]  # SensorSample fields
    mu_true: np.ndarray  # [T, 4]
    mass_kg: float | None = None  # true mass if known
    vehicle: VehicleParams = field(default_factory=load_vehicle)


@dataclass
class WindowSet:
    """Training windows: ``x [W, 4, 4]`` float32 normalised inputs (wheel, feature), ``y [W, 4]``
    labels."""

    x: np.ndarray
    y: np.ndarray
    run: np.ndarray  # [W] run index into ``names``
    t_s: np.ndarray  # [W] window end time
    y_spread: np.ndarray  # [W, 4] max - min of the true mu inside the window (0: constant friction)
    names: list[str]
    raw: dict[str, np.ndarray]  # un-normalised features: v0_mps, decel_mps2, slip [W,4], mass_kg

    @property
    def n(self) -> int:
        return len(self.y)

    def subset(self, mask: np.ndarray) -> WindowSet:
        return WindowSet(
            self.x[mask],
            self.y[mask],
            self.run[mask],
            self.t_s[mask],
            self.y_spread[mask],
            self.names,
            {k: v[mask] for k, v in self.raw.items()},
        )

    @staticmethod
    def concat(sets: Sequence[WindowSet]) -> WindowSet:
        names: list[str] = []
        runs = []
        for s in sets:
            runs.append(s.run + len(names))
            names += s.names
        cat = lambda attr: np.concatenate([getattr(s, attr) for s in sets])  # noqa: E731
        raw = {k: np.concatenate([s.raw[k] for s in sets]) for k in sets[0].raw}
        return WindowSet(
            cat("x"), cat("y"), np.concatenate(runs), cat("t_s"), cat("y_spread"), names, raw
        )


# --- recordings
# ---------------------------------------------------------------------------------------
def recording_from_sim(result, source: Callable = samples_from_sim) -> Recording:
    """A :class:`brakesense.sim.engine.RunResult` as a training recording (labels from its
    truth)."""
    return Recording(
        name=result.spec.name,
        dt_s=float(result.spec.dt_s),
        samples=source(result),
        mu_true=np.asarray(result.truth["mu"], dtype=float),
        mass_kg=float(result.spec.mass_kg),
        vehicle=result.spec.vehicle,
    )


def recordings_from_csv(path: str | Path, vehicle: VehicleParams | None = None) -> list[Recording]:
    """Runs of a CSV in the column format of the module doc (``brakesense simulate --out
    x.csv``)."""
    vehicle = vehicle or load_vehicle()
    out = []
    for i, run in enumerate(read_csv(path)):
        need = [
            "t_s",
            "vx_mps",
            "ax_mps2",
            "ay_mps2",
            "yaw_rate_radps",
            "swa_rad",
            "omega_radps",
            "p_master_Pa",
            "true_mu",
        ]
        missing = [k for k in need if k not in run]
        if missing:
            cols = [f"{k}_fl.._rr" if k in ("omega_radps", "true_mu") else k for k in missing]
            raise ConfigError(
                f"{path}: run {i} lacks column(s) {', '.join(cols)}; see "
                "brakesense.training.dataset for the CSV format"
            )
        t = run["t_s"]
        if len(t) < 2:
            raise ConfigError(f"{path}: run {i} has fewer than 2 samples")
        steps = np.diff(t)
        dt = float(np.median(steps))
        if not dt > 0 or np.max(np.abs(steps - dt)) > 0.01 * dt + 1e-6:
            raise ConfigError(
                f"{path}: run {i}: t_s must advance by a fixed step (found steps "
                f"{steps.min():g} ... {steps.max():g} s); resample to a fixed rate"
            )
        mass = run.get("true_mass_kg")
        out.append(
            Recording(
                name=f"{Path(path).stem}#{i}",
                dt_s=round(dt, 9),
                samples=sensors_to_samples(run),
                mu_true=run["true_mu"],
                mass_kg=None if mass is None else float(np.median(mass)),
                vehicle=vehicle,
            )
        )
    return out


# --- feature extraction (the live estimator's code path)
# -----------------------------------------------
def extract_labelled_windows(
    rec: Recording, config: EstimatorConfig | None = None, tire_map=None, use_true_mass: bool = True
) -> dict[str, np.ndarray]:
    """Run a fresh :class:`Estimator` over the recording; one row per completed window.

    Same loop as :func:`brakesense.estimation.extract_windows` (a test checks the features agree bit
    for bit), plus the labels: the mean true mu of each wheel over the ticks the averager
    accumulated.
    """
    cfg = config or EstimatorConfig(dt_s=rec.dt_s)
    if abs(cfg.dt_s - rec.dt_s) > 1e-12:
        raise ConfigError(
            f"{rec.name}: recording sampled at {rec.dt_s} s but estimator dt_s={cfg.dt_s}"
        )
    est = Estimator(rec.vehicle, cfg, ann=ConstantFriction(1.0), tire_map=tire_map)
    avg = est.averager
    s = rec.samples
    n = len(s["vx_mps"])
    cols = [_column(s, k, n) for k in _SAMPLE_KEYS]
    mu = np.asarray(rec.mu_true, dtype=float)
    mass_override = rec.mass_kg if (use_true_mass and rec.mass_kg is not None) else None
    sample = SensorSample(0.0, 0.0, 0.0, 0.0, 0.0, [0.0] * 4)
    rows: dict[str, list] = {
        k: [] for k in ("t_s", "v0_mps", "decel_mps2", "slip", "mass_kg", "y", "spread")
    }
    cur: list[int] = []
    step = est.step
    for k in range(n):
        (
            sample.vx_mps,
            sample.ax_mps2,
            sample.ay_mps2,
            sample.yaw_rate_radps,
            sample.swa_rad,
            sample.omega_radps,
            sample.brake_on,
            sample.brake_pressure_Pa,
            sample.deflection_m,
        ) = (
            cols[0][k],
            cols[1][k],
            cols[2][k],
            cols[3][k],
            cols[4][k],
            cols[5][k],
            cols[6][k],
            cols[7][k],
            cols[8][k],
        )
        prev = avg.count
        e = step(sample)
        if avg.ready:  # a window completed on this tick (counters already reset)
            cur.append(k)
            if e.window_ready:
                mass = e.mass_kg if mass_override is None else mass_override
                _append_window(rows, e.t_s, avg, mass, mu[cur])
            cur = []
        elif avg.count == prev + 1:
            cur.append(k)
        elif avg.count == 0:
            cur = []  # window dropped (release, steering, invalid input, completed at low speed)
    return _window_arrays(rows)


def _append_window(
    rows: dict[str, list], t_s: float, avg: BrakeWindowAverager, mass_kg: float, mu: np.ndarray
) -> None:
    """Add the window ``avg`` just completed to ``rows``; ``mu``: the true mu ``[ticks, 4]`` of
    the ticks it accumulated."""
    rows["t_s"].append(t_s)
    rows["v0_mps"].append(avg.out_v0)
    rows["decel_mps2"].append(avg.out_decel)
    rows["slip"].append(list(avg.out_slip))
    rows["mass_kg"].append(mass_kg)
    rows["y"].append(mu.mean(axis=0))
    rows["spread"].append(mu.max(axis=0) - mu.min(axis=0))


def _window_arrays(rows: dict[str, list]) -> dict[str, np.ndarray]:
    """The collected window rows as arrays, with the network's normalised inputs ``x``."""
    v0 = np.array(rows["v0_mps"], dtype=float)
    dv = np.array(rows["decel_mps2"], dtype=float)
    # reshape: with no window at all the empty arrays still have their 4 wheel columns
    slip = np.array(rows["slip"], dtype=float).reshape(-1, 4)
    m = np.array(rows["mass_kg"], dtype=float)
    return {
        "t_s": np.array(rows["t_s"], dtype=float),
        "v0_mps": v0,
        "decel_mps2": dv,
        "slip": slip,
        "mass_kg": m,
        "x": ann_inputs(v0, dv, slip, m, DEFAULT_FEATURES),
        "y": np.array(rows["y"], dtype=float).reshape(-1, 4),
        "y_spread": np.array(rows["spread"], dtype=float).reshape(-1, 4),
    }


def _column(samples: dict, key: str, n: int) -> list:
    if key in samples:
        a = np.asarray(samples[key], dtype=bool if key == "brake_on" else float)
    elif key == "brake_on":
        a = np.zeros(n, bool)
    else:
        a = np.full((n, 4) if key == "deflection_m" else n, np.nan)
    return a.tolist()


def windows_from_recordings(
    recs: Iterable[Recording],
    config: EstimatorConfig | None = None,
    progress: bool = False,
    tire_map=None,
) -> WindowSet:
    """Labelled windows of all runs; ``tire_map``: the car's FX0 map (default: the shipped one)."""
    recs = list(recs)
    it = recs
    if progress:
        it = bar(recs, desc="features", unit="run")
    parts = []
    for i, rec in enumerate(it):
        w = extract_labelled_windows(rec, config, tire_map=tire_map)
        parts.append((i, w))
    x = np.concatenate([w["x"] for _, w in parts]).astype(np.float32).reshape(-1, 4, 4)
    y = np.concatenate([w["y"] for _, w in parts]).reshape(-1, 4)
    run = np.concatenate([np.full(len(w["t_s"]), i, dtype=np.int64) for i, w in parts])
    raw = {
        k: np.concatenate([w[k] for _, w in parts])
        for k in ("v0_mps", "decel_mps2", "slip", "mass_kg")
    }
    raw["slip"] = raw["slip"].reshape(-1, 4)
    return WindowSet(
        x=x,
        y=y,
        run=run,
        t_s=np.concatenate([w["t_s"] for _, w in parts]),
        y_spread=np.concatenate([w["y_spread"] for _, w in parts]).reshape(-1, 4),
        names=[r.name for r in recs],
        raw=raw,
    )


# --- extra simulated runs
# ------------------------------------------------------------------------------
def _braking(
    name: str,
    speed_kph: float,
    mass: float,
    mu,
    seed: int,
    t_brake: float = 0.5,
    pressure_bar: float = 150.0,
    duration: float = 40.0,
    **extra,
) -> dict:
    d = {
        "name": name,
        "duration_s": duration,
        "stop_after_halt_s": 0.3,
        "mass_kg": float(mass),
        "initial_speed_kph": float(speed_kph),
        "abs": True,
        "driver": [
            {"t_s": 0.0, "action": "speed", "target_kph": float(speed_kph)},
            {"t_s": t_brake, "action": "brake", "pressure_bar": pressure_bar, "ramp_s": 0.15},
        ],
        "road": {"mu": mu},
        "sensors": {"noise": True, "seed": int(seed)},
        # a driver keeps the lane: on split mu an unheld car yaws away and its data is not a braking
        "steering": {"t_s": [0.0], "swa_deg": [0.0], "hold_heading": True},
    }
    d.update(extra)
    return d


def _step_schedule(
    rng: np.random.Generator, v0_mps: float, t0: float, mu0: float, dwell=(0.7, 2.0)
):
    """Random mu steps while the car (decelerating at ~0.85 mu g) is still above 15 km/h."""
    t, v, mu = t0, v0_mps, mu0
    steps = []
    while True:
        d = float(rng.uniform(*dwell))
        v_next = v - 0.85 * mu * G * d
        if v_next < 15.0 * KPH:
            break
        t, v = t + d, v_next
        mu_new = mu
        while abs(mu_new - mu) < 0.15:
            mu_new = round(float(rng.uniform(0.1, 1.0)), 2)
        mu = mu_new
        steps.append((round(t, 3), mu))
    return steps


SPLIT_RUNS = 108  # split-mu extra runs, half of them with per-side mu steps


def extra_training_scenarios(seed: int = EXTRA_SEED) -> list[dict]:
    """The extra simulated runs of the module doc, as scenario dicts (deterministic for a given
    seed)."""
    rng = np.random.default_rng(seed)
    runs: list[dict] = []
    s = 10_000
    # 1. constant mu: in-between levels, speeds and masses
    for mass in (1742.0, 2142.0):
        for speed in (40.0, 60.0, 90.0, 120.0):
            for mu in (0.15, 0.25, 0.35, 0.45, 0.55, 0.65, 0.75, 0.85, 0.95):
                s += 1
                runs.append(
                    _braking(f"extra_const_m{mass:.0f}_v{speed:.0f}_mu{mu:.2f}", speed, mass, mu, s)
                )
    # 2. mid-braking mu steps, all wheels
    for j in range(36):
        s += 1
        speed = float(rng.choice([60.0, 75.0, 90.0, 105.0, 120.0]))
        mass = round(float(rng.uniform(1642.0, 2242.0)), 0)
        mu0 = round(float(rng.uniform(0.1, 1.0)), 2)
        t_brake = 0.5
        steps = _step_schedule(rng, speed * KPH, t_brake + float(rng.uniform(0.3, 1.2)), mu0)
        runs.append(
            _braking(
                f"extra_steps_{j:02d}",
                speed,
                mass,
                mu0,
                s,
                t_brake,
                road={"mu": mu0, "change": [{"t_s": t, "mu": m} for t, m in steps]},
            )
        )
    # 3. split mu: constant, then with per-side steps. Plenty of them: on a uniform road the
    #    vehicle's
    # deceleration alone tells mu, and a net trained mostly on those reads every wheel of a split
    # road as the mean; split runs teach it the per-wheel slip cue. With 36 of them the low side of
    # an unseen 0.8/0.2 road still read ~0.35; with 108 far less (`brakesense evaluate`,
    # eval_split_mu_08_02_2000kg), for ~0.01 more mu MAE on uniform roads.
    for j in range(SPLIT_RUNS):
        s += 1
        speed = float(rng.choice([70.0, 90.0, 110.0, 120.0]))
        mass = round(float(rng.uniform(1642.0, 2242.0)), 0)
        left, right = (round(float(v), 2) for v in rng.uniform(0.1, 1.0, size=2))
        road: dict = {"mu": [left, right, left, right]}
        if j >= SPLIT_RUNS // 2:
            side = ["FL", "RL"] if j % 2 else ["FR", "RR"]
            steps = _step_schedule(
                rng, speed * KPH, 1.2 + float(rng.uniform(0.0, 1.0)), min(left, right)
            )
            road["change"] = [{"t_s": t, "mu": m, "wheels": side} for t, m in steps[:3]]
        runs.append(_braking(f"extra_split_{j:02d}", speed, mass, road["mu"], s, road=road))
    # 4. distance-based low-mu patches (front wheels meet them first)
    for j in range(8):
        s += 1
        speed = float(rng.choice([60.0, 80.0, 100.0]))
        mass = round(float(rng.uniform(1642.0, 2242.0)), 0)
        base = round(float(rng.uniform(0.6, 1.0)), 2)
        start = float(rng.uniform(speed * KPH * 1.0, speed * KPH * 1.6))
        patch = {
            "start_m": round(start, 1),
            "end_m": round(start + float(rng.uniform(8.0, 25.0)), 1),
            "mu": round(float(rng.uniform(0.1, 0.45)), 2),
            "side": ["both", "left", "right"][j % 3],
        }
        runs.append(
            _braking(
                f"extra_patch_{j:02d}", speed, mass, base, s, road={"mu": base, "patch": [patch]}
            )
        )
    return runs


# --- the training design for a given car
# -------------------------------------------------------------
# shipped scenario name, path to a scenario file, or a parsed scenario table
ScenarioRef = str | Path | dict


def _is_shipped_design(sc: ScenarioRef) -> bool:
    """Tables built in code (the extra runs, the tiny design) and the shipped scenario files are the
    design written for the C-class; any other file is the user's."""
    if isinstance(sc, dict):
        return True
    return resolve_scenario_path(sc).resolve().parent == SCENARIO_DIR.resolve()


def _scenario_table(sc: ScenarioRef) -> tuple[dict, str, Path | None]:
    if isinstance(sc, dict):
        return sc, str(sc.get("name", "<scenario>")), None
    path = resolve_scenario_path(sc)
    try:
        return tomllib.loads(path.read_text()), str(path), path.parent
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc}); fix the syntax") from exc


def training_batches(
    scenarios: Sequence[ScenarioRef], extra: bool = True, vehicle: str | Path | None = None
) -> list[list]:
    """The run specs of each scenario (and, if ``extra``, of the extra runs), on ``vehicle`` when
    given."""
    batches = []
    for sc in scenarios:
        if vehicle is None and not isinstance(sc, dict):
            batches.append(load_scenario(sc))
            continue
        data, source, base = _scenario_table(sc)
        if vehicle is not None:
            data = for_vehicle(data, vehicle, scale_masses=_is_shipped_design(sc))
        batches.append(scenario_runs(data, source=source, base_dir=base))
    if extra:
        extras = extra_training_scenarios()
        if vehicle is not None:
            extras = [for_vehicle(d, vehicle) for d in extras]
        batches.append(
            [spec for d in extras for spec in scenario_runs(d, source="<extra training run>")]
        )
    return batches


def simulate_batches(
    batches: Sequence[Sequence], progress: bool = False, source: Callable = samples_from_sim
) -> list[Recording]:

    # one simulate() call per scenario file (and one for the extras): the simulator seeds a run's
    # sensor noise with (scenario seed, index of the run in the call), so each file's data stays the
    # same whatever else is simulated with it
    return [
        recording_from_sim(r, source)
        for specs in batches
        if specs
        for r in simulate(specs, progress=progress)
    ]


def simulate_scenarios(
    scenarios: Sequence[ScenarioRef],
    extra: bool = True,
    progress: bool = False,
    source: Callable = samples_from_sim,
    vehicle: str | Path | None = None,
) -> list[Recording]:
    """Simulate the given scenarios (shipped names, paths or tables) and, if ``extra``, the extra
    runs.

    ``vehicle``: simulate every run, extras included, on this car (vehicle file path or shipped
    name), with the design's masses scaled to it (:func:`scale_design_masses`); default: the car
    each scenario names.
    """
    return simulate_batches(training_batches(scenarios, extra, vehicle), progress, source)


def build_window_set(
    scenarios: Sequence[ScenarioRef] = (DEFAULT_TRAINING_SCENARIO,),
    csvs: Sequence[str | Path] = (),
    extra: bool = True,
    progress: bool = False,
    vehicle: VehicleParams | str | Path | None = None,
    tire_map=None,
) -> WindowSet:
    """The complete training set: simulated scenarios (+ extras) and recorded CSV runs.

    ``vehicle`` (a path or shipped name): the car the scenarios are simulated on and the CSV runs
    were recorded with; ``tire_map``: that car's FX0 map for the feature extraction (default: the
    shipped map).
    """
    vref = None if vehicle is None or isinstance(vehicle, VehicleParams) else vehicle
    params = (
        vehicle
        if isinstance(vehicle, VehicleParams)
        else (load_vehicle(vref) if vref is not None else None)
    )
    recs = simulate_scenarios(scenarios, extra=extra, progress=progress, vehicle=vref)
    for path in csvs:
        recs += recordings_from_csv(path, params)
    if not recs:
        raise ConfigError("no training data: give --scenario and/or --csv")
    ws = windows_from_recordings(recs, progress=progress, tire_map=tire_map)
    if ws.n == 0:
        raise ConfigError(
            "the training runs produced no friction windows (no braking from above ~6 km/h "
            "with |SWA| <= 20 deg?)"
        )
    return ws


def describe(ws: WindowSet) -> dict:
    """Summary numbers for the training report."""
    return {
        "windows": int(ws.n),
        "runs": len(ws.names),
        "label_mu_range": [float(ws.y.min()), float(ws.y.max())],
        "v0_kph_range": [float(ws.raw["v0_mps"].min() / KPH), float(ws.raw["v0_mps"].max() / KPH)],
        "mass_kg_range": [float(ws.raw["mass_kg"].min()), float(ws.raw["mass_kg"].max())],
        "transition_windows": int((ws.y_spread.max(axis=1) > 1e-6).sum()),
        "wheels": list(WHEELS),
    }


__all__ = [
    "Recording",
    "WindowSet",
    "build_window_set",
    "describe",
    "extra_training_scenarios",
    "for_vehicle",
    "scale_design_masses",
    "simulate_batches",
    "training_batches",
    "extract_labelled_windows",
    "recording_from_sim",
    "recordings_from_csv",
    "simulate_scenarios",
    "windows_from_recordings",
    "DEFAULT_TRAINING_SCENARIO",
]
