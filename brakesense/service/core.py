"""The service core: frames in, 1 ms estimator ticks of data time, estimate frames out.

One class, :class:`ServiceCore`, drives both the live loop (:mod:`brakesense.live.loop`) and
offline replay (:func:`run_frames`), so the same frames give the same output frames bit for bit.
(One exception, live only: after a stall the live loop sends only the newest frames of each ID and
renumbers the alive counter so it stays +1 per transmission; from then on that ID's counter and CRC
bytes differ from a replay's, the signals do not.)

Ticks. Data time is the frames' timestamps in integer microseconds. Tick ``n`` stands for data time
``T_n = n * tick`` and sees every frame stamped ``<= T_n``. A frame stamped ``t`` belongs to slot
``ceil(t / tick)``; when it arrives, every tick before its slot is run first, in order (late ticks
are caught up, never skipped), then the frame is applied. Nothing depends on the wall clock: tick
boundaries come only from frame timestamps (and from :class:`~.frames.Advance` records, which the
live loop emits and records when the bus is silent). The first tick is the first frame's slot. A
forward jump of more than ``MAX_GAP_S`` in data time (log concatenation, clock step) restarts the
tick grid and resets the estimator; a frame stamped more than ``MAX_BACK_S`` before the current tick
(the clock stepped back) restarts the grid and keeps the estimator's state (both counted in
``stats.time_jumps``); a frame stamped slightly before the current tick is applied to the next tick
and counted (``stats.late_frames``).

Inputs (:class:`InputAggregator`). Each decoded signal updates the latest value of its input (SI
units, via the configuration's conversion) and the time until which it stays fresh (frame time +
timeout, the timeout defaulting to ``stale_factor`` times the message's DBC cycle time). At a tick,
stale inputs read NaN (brake switch: released), which makes the estimator report ``INVALID_INPUT``
(no valid forces) from the first tick after the timeout; when every configured brake input is stale
the brake state is unknown and the tick is invalid too (``SensorSample.brake_valid``); stale
deflections hold the mass (``MassActive = 0``). Inputs the configuration does not map use the
fallbacks documented in :mod:`brakesense.service.config` (the vehicle-speed fallback leaves out
wheels the estimator found implausible). A fresh value is held between its frames and goes to the
estimator with its age (data time of the tick minus that of its frame: ``SensorSample.omega_age_s``,
``vx_age_s``), so that a wheel speed is compared with the vehicle speed of the instant it was
measured and the slip filter takes each frame once.

Bad and missing frames. Every kind of bad frame (wrong length, CAN FD on a classic message, value
out of range or SNA, NaN/inf, remote frame, error frame) is dropped and counted per kind
(:attr:`~.codec.FrameDecoder.errors`); frames of other IDs are ignored (counted). Gaps in the cyclic
input messages (more than 1.5 cycle times between two good frames of one message) count the frames
that never arrived (``InputAggregator.missed``, ``BS_Diag.MissedFrames``), wherever they were lost;
the live loop reports the kernel's own drop counters beside it (``kernel_drops``), the error frames
the controller's overruns.

Bus health. Error frames drive :class:`~.health.BusMonitor` (bus-off, error-passive, warnings). A
frame on one of brakesense's own output IDs was sent by another node (the live loop never passes
brakesense's own frames in): it is counted and, with ``[output] stop_on_foreign`` (default), all
transmission stops until no such frame has been seen for ``foreign_resume_ms`` of data time. All of
this runs on data time, so a replay reproduces it.

Outputs. Every ``cycle_ms`` (ticks with ``n % cycle_ticks == 0``) the four estimate frames, every
``status_cycle_ms`` the status frame and ``BS_Diag`` (per-kind counters, bus state); stamped with
the tick's data time. With a recorder, each status cycle also records a ``health`` record (every
counter in full).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path

from brakesense.errors import ConfigError, FrictionModelError, FrictionModelNotFound, TireMapError
from brakesense.estimation import DEFAULT_MODEL_PATH, Estimator, EstimatorConfig, SensorSample
from brakesense.estimation.friction import META_VEHICLE, META_VEHICLE_SHA
from brakesense.estimation.held_inputs import NEVER_US, HeldInputs, InputSlots
from brakesense.estimation.signal_checks import fault_names
from brakesense.service.codec import EXT_FLAG, E2EProtector, FrameDecoder, load_dbc, signal_layout
from brakesense.service.config import (
    DEFLECTION_INPUTS,
    INPUT_GROUPS,
    INPUT_NAMES,
    WHEEL_SPEED_INPUTS,
    ServiceConfig,
)
from brakesense.service.frames import Advance, Frame, as_frame
from brakesense.service.health import BusMonitor, BusState, Episode
from brakesense.service.outputs import OutputEncoder, RecorderState, ServiceState
from brakesense.vehicle import file_sha256

log = logging.getLogger("brakesense.serve")
# a forward jump of data time beyond this restarts the tick grid and resets the estimator
MAX_GAP_S = 5.0
# live: this far behind the bus, the per-tick records are shed (recording detail first)
SHED_LAG_US = 20_000
RESUME_LAG_US = 5_000  # and recorded again once the loop is this close
# a frame stamped this much before the current tick: the clock stepped back, restart the grid
MAX_BACK_S = 0.1
SLOT = {name: i for i, name in enumerate(INPUT_NAMES)}
_W = tuple(SLOT[k] for k in WHEEL_SPEED_INPUTS)
_D = tuple(SLOT[k] for k in DEFLECTION_INPUTS)
INPUT_SLOTS = InputSlots(
    len(INPUT_NAMES),
    (_W[0], _W[1], _W[2], _W[3]),
    (_D[0], _D[1], _D[2], _D[3]),
    SLOT["vx"],
    SLOT["ax"],
    SLOT["ay"],
    SLOT["yaw_rate"],
    SLOT["swa"],
    SLOT["brake_pressure"],
    SLOT["brake_switch"],
)
FOREVER_US = 1 << 62
# BS_Diag.IdConflict stays set this long after the last foreign frame
CONFLICT_REPORT_US = 1_000_000


class _E2ECheck:
    """The receiver's side of one input message's E2E protection (``[e2e.<message>]``, AUTOSAR E2E
    profile 1 like): a wrong CRC, a repeated counter (a replayed or stuck frame) or a counter step
    beyond ``max_delta`` drops the frame; after a failure the message's frames are used again only
    after ``clean_ms`` of data time (the counter resynchronises on the failing frame). ``check`` is
    on every frame of that message."""

    __slots__ = ("spec", "crc", "counter_at", "modulo", "last", "blocked_until", "failures")

    def __init__(self, spec, msg) -> None:
        self.spec = spec
        self.crc = None
        if spec.crc is not None:
            sig = msg.get_signal_by_name(spec.crc)
            self.crc = E2EProtector(spec.data_id, sig.start // 8, msg.length)
        self.counter_at = None
        if spec.counter is not None:
            lay = signal_layout(msg.get_signal_by_name(spec.counter), msg.length, check_range=False)
            self.counter_at = lay
        self.modulo = spec.counter_max + 1
        self.failures = 0
        self.restart()

    def restart(self) -> None:
        """Data time restarted: the counter resynchronises on the next frame, nothing stays
        blocked."""
        self.last: int | None = None
        self.blocked_until = -(1 << 62)

    def _counter(self, data: bytes) -> int:
        # pos: the LSB in the payload read as one integer of the signal's byte order
        lay = self.counter_at
        return (int.from_bytes(data, "big" if lay.big_endian else "little") >> lay.pos) & lay.mask

    def check(self, data: bytes, t: int) -> int:
        """E2E_OK, E2E_FAILED (this frame) or E2E_BLOCKED (a good frame within the clean time of a
        failure)."""
        ok = True
        if self.crc is not None and not self.crc.check(data):
            ok = False
            # its counter is not to be trusted: count it as the next one, lost
            if self.last is not None:
                self.last = (self.last + 1) % self.modulo
        elif self.counter_at is not None:
            c = self._counter(data)
            if self.last is not None:
                d = (c - self.last) % self.modulo
                ok = 1 <= d <= self.spec.max_delta and c < self.modulo
            self.last = c
        if not ok:
            self.failures += 1
            self.blocked_until = t + int(self.spec.clean_ms * 1000)
            return E2E_FAILED
        return E2E_OK if t >= self.blocked_until else E2E_BLOCKED


E2E_OK, E2E_FAILED, E2E_BLOCKED = 0, 1, 2


class InputAggregator:
    """Latest value and freshness per estimator input, fed by decoded frames."""

    def __init__(self, cfg: ServiceConfig, db=None) -> None:
        db = db if db is not None else load_dbc(cfg.dbc_path)
        wanted: dict[str, list[str]] = {}
        ranges: dict[str, dict] = {}
        unchecked: dict[str, list[str]] = {}
        for spec in cfg.inputs.values():
            sigs = wanted.setdefault(spec.message, [])
            for s in spec.signals:
                if s not in sigs:
                    sigs.append(s)
                if spec.range is not None:
                    ranges.setdefault(spec.message, {})[s] = spec.range
                if not spec.check_range:
                    unchecked.setdefault(spec.message, []).append(s)
        self.decoder = FrameDecoder(db, wanted, ranges, unchecked)
        configured = [False] * len(INPUT_NAMES)
        # per input message: the inputs that are one scaled signal (the common case, a tight loop in
        # apply) and the others (sums of several signals, the brake switch)
        plain: dict[int, list] = {}
        other: dict[int, list] = {}
        for spec in cfg.inputs.values():
            i = SLOT[spec.name]
            mc = self.decoder.by_name[spec.message]
            pos = tuple(mc.signal_names.index(s) for s in spec.signals)
            configured[i] = True
            tmo = int(round(spec.timeout_ms * 1000))
            switch = spec.name == "brake_switch"
            key = mc.frame_id | (EXT_FLAG if mc.is_extended else 0)
            plain.setdefault(key, [])
            other.setdefault(key, [])
            if len(pos) == 1 and not switch:
                plain[key].append((i, pos[0], spec.scale, spec.bias, tmo))
            else:
                other[key].append(
                    (i, pos, spec.scale, spec.bias, switch, spec.on_values if switch else None, tmo)
                )
        self.routes = {k: (self.decoder.by_key[k], tuple(plain[k]), tuple(other[k])) for k in plain}
        # input messages with E2E protection: their checks and the inputs they carry (made stale on
        # a failure)
        self.e2e: dict[int, tuple[_E2ECheck, tuple[int, ...]]] = {}
        for spec in cfg.e2e:
            mc = self.decoder.by_name[spec.message]
            key = mc.frame_id | (EXT_FLAG if mc.is_extended else 0)
            slots = tuple(e[0] for e in plain[key]) + tuple(e[0] for e in other[key])
            self.e2e[key] = (_E2ECheck(spec, db.get_message_by_name(spec.message)), slots)
        # missing-frame detection: the DBC cycle time per input message (0: not cyclic, not checked)
        self.cycle_us = {
            k: int(round((mc.cycle_time_ms or 0) * 1000)) for k, (mc, _, _) in self.routes.items()
        }
        self.last_rx: dict[int, int | None] = {k: None for k in self.routes}
        # input messages seen at least once (decodable), whatever came after
        self.ever_rx: set[int] = set()
        self.missed = 0
        groups = [
            (1 << bit, [SLOT[k] for k in names if configured[SLOT[k]]])
            for bit, names in INPUT_GROUPS.items()
        ]
        # the held values and the tick's sample from them (compiled with the estimation core)
        self.held = HeldInputs(
            INPUT_SLOTS, configured, [(b, g) for b, g in groups if g], cfg.vehicle.r_eff_m
        )
        # the held lists themselves: apply_keyed() writes into them
        self.values = self.held.values
        self.until = self.held.until
        self.stamp = self.held.stamp
        self.configured = self.held.configured
        self.applied = 0

    @property
    def ever_fresh(self) -> bool:
        """All four wheel speeds were fresh on some tick."""
        return self.held.ever_fresh

    @property
    def frame_ids(self) -> list[tuple[int, bool]]:
        return [(mc.frame_id, mc.is_extended) for mc, _, _ in self.routes.values()]

    @property
    def errors(self) -> dict[str, int]:
        return self.decoder.errors

    def reset_gaps(self) -> None:
        """Data time restarted (a jump): the next frame of each message starts a new gap count and a
        new E2E counter sequence."""
        for k in self.last_rx:
            self.last_rx[k] = None
        for chk, _slots in self.e2e.values():
            chk.restart()

    def apply(self, f: Frame) -> bool:
        """Decode one frame into the inputs; False when it was dropped or not an input frame."""
        if f.is_error:
            self.decoder.errors["error_frame"] += 1
            return False
        return self.apply_keyed(f, f.can_id | EXT_FLAG if f.is_extended else f.can_id)

    def apply_keyed(self, f: Frame, key: int) -> bool:
        """:meth:`apply` of a frame that is not an error frame, its decoder key (ID | EXT_FLAG)
        computed."""
        entry = self.routes.get(key)
        if entry is None:
            self.decoder.ignored += 1
            return False
        mc, plain, other = entry
        if f.is_remote:
            self.decoder.errors["remote_frame"] += 1
            return False
        if f.is_fd and not mc.is_fd:
            self.decoder.errors["fd"] += 1
            return False
        r = mc.decode_checked(f.data)
        if type(r) is int:
            self.decoder.errors[("dlc", "range", "nan")[r - 1]] += 1
            return False
        t = f.t_us
        last = self.last_rx[key]
        # gaps between the decodable frames of a message: frames that never came
        if last is None or t > last:
            cyc = self.cycle_us[key]
            if last is not None and cyc:
                gap = t - last
                if gap > cyc + (cyc >> 1):  # more than 1.5 cycles: (gap / cycle - 1) frames missing
                    self.missed += (gap + (cyc >> 1)) // cyc - 1
            elif last is None:
                self.ever_rx.add(key)
            self.last_rx[key] = t
        if self.e2e and key in self.e2e:  # it arrived (no gap), but its contents are not to be used
            chk, slots = self.e2e[key]
            r_e2e = chk.check(f.data, t)
            if r_e2e:
                if r_e2e == E2E_FAILED:
                    self.decoder.errors["e2e"] += 1
                # not fresh from now until the clean time has passed: stale on the next tick
                for i in slots:
                    self.until[i] = NEVER_US
                return False
        self.decoder.decoded += 1
        values = self.values
        until = self.until
        stamp = self.stamp
        for i, p, scale, bias, tmo in plain:
            values[i] = r[p] * scale + bias
            until[i] = t + tmo
            stamp[i] = t
        for i, pos, scale, bias, switch, on, tmo in other:  # usually none
            if len(pos) == 1:
                v = r[pos[0]]
            else:
                v = 0.0
                for p in pos:
                    v += r[p]
            if switch:
                v = (1.0 if v != 0 else 0.0) if on is None else (1.0 if v in on else 0.0)
            else:
                v = v * scale + bias
            values[i] = v
            until[i] = t + tmo
            stamp[i] = t
        self.applied += 1
        return True

    def fill(self, t: int, s: SensorSample, bad_wheels: int = 0) -> int:
        """Write the inputs at data time ``t`` into SensorSample ``s``; returns the stale-group
        bitmask (:meth:`HeldInputs.fill`)."""
        return self.held.fill(t, s, bad_wheels)


@dataclass
class CoreStats:
    frames: int = 0
    ticks: int = 0
    late_frames: int = 0
    time_jumps: int = 0
    advances: int = 0
    late_ticks: int = 0  # live only: ticks run more than late_ms behind the bus
    lag_max_us: int = 0
    # <0.1, <0.3, <1, <3, <10, <30, <100 ms, more
    lag_hist: list = field(default_factory=lambda: [0] * 8)
    outputs: int = 0
    # output frames not produced while transmission was held (foreign frames on our IDs)
    outputs_held: int = 0
    foreign_frames: int = 0  # frames on brakesense's output IDs that another node sent
    # data time that passed in one Advance beyond MAX_GAP_S (an outage): not run, state kept
    ticks_skipped: int = 0
    # live: ticks whose input and estimate records were shed while the loop was behind
    shed_ticks: int = 0

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


_LAG_EDGES_US = (100, 300, 1000, 3000, 10000, 30000, 100000)


def estimator_config(cfg: ServiceConfig):
    """The :class:`~brakesense.estimation.EstimatorConfig` a service configuration asks for
    ([estimator] table; ``method = "paper"``: the paper's estimators without brakesense's additions,
    :meth:`EstimatorConfig.paper`)."""
    kw = dict(
        dt_s=cfg.tick_ms * 1e-3,
        brake_pressure_threshold_Pa=cfg.brake_pressure_threshold_Pa,
        mu_prior=cfg.mu_prior,
    )
    base = EstimatorConfig.paper(**kw) if cfg.method == "paper" else EstimatorConfig(**kw)
    # the switch is checked against the pressure only where the car sends both
    # the rate checks without sample times (IMU, steering) count a change over at most one frame
    # period
    periods = [
        cfg.inputs[n].cycle_ms * 1e-3
        for n in ("ax", "yaw_rate", "swa")
        if n in cfg.inputs and cfg.inputs[n].cycle_ms
    ]
    checks = replace(
        base.signal_checks,
        **dict(cfg.signal_checks),
        brake_switch="brake_switch" in cfg.inputs and "brake_pressure" in cfg.inputs,
        frame_period_s=max(periods, default=base.signal_checks.frame_period_s),
    )
    return replace(
        base, mass=replace(base.mass, nominal_kg=cfg.nominal_mass_kg), signal_checks=checks
    )


def input_record(t_us: int, s, stale_mask: int) -> tuple:
    """The recorder's ``in`` record of one tick (the values copied: the sample is reused)."""
    return (
        "in",
        t_us,
        s.vx_mps,
        s.ax_mps2,
        s.ay_mps2,
        s.yaw_rate_radps,
        s.swa_rad,
        list(s.omega_radps),
        s.brake_on,
        s.brake_pressure_Pa,
        list(s.deflection_m),
        s.brake_valid,
        s.vx_age_s,
        list(s.omega_age_s),
        stale_mask,
    )


def estimate_record(t_us: int, e) -> tuple:
    """The recorder's ``est`` record of one tick (``recorder.EST_KEYS`` in order; the estimate is
    reused)."""
    return (
        "est",
        t_us,
        int(e.state),
        e.mass_kg,
        e.mass_valid,
        e.mass_active,
        e.brake_active,
        e.window_ready,
        e.v0_mps,
        e.mu.tolist(),
        e.mu_valid.tolist(),
        e.mu_age_s.tolist(),
        e.mu_used.tolist(),
        e.fx_N.tolist(),
        e.fx_valid.tolist(),
        e.fz_N.tolist(),
        e.slip.tolist(),
        e.wheel_flags.tolist(),
        e.input_faults,
    )


def build_estimator(cfg: ServiceConfig, ann=None, tire_map=None):
    """The estimation core for a configuration (friction model and tire map files are read here,
    once)."""
    ecfg = estimator_config(cfg)
    try:
        est = Estimator(
            cfg.vehicle,
            ecfg,
            model_path=cfg.friction_model,
            tire_map_path=cfg.tire_map,
            ann=ann,
            tire_map=tire_map,
        )
    except FrictionModelNotFound as exc:
        path = cfg.friction_model or DEFAULT_MODEL_PATH
        raise ConfigError(
            f"friction model not found: {path}; train and export it with `brakesense train`, or "
            f"point [estimator] friction_model in {cfg.source} (or --friction-model) at an ONNX "
            "model"
        ) from exc
    except (FrictionModelError, TireMapError) as exc:
        raise ConfigError(f"{exc} (configuration {cfg.source}: [estimator])") from exc
    warning = model_vehicle_mismatch(cfg, getattr(est.ann, "metadata", {}) or {})
    if warning and (cfg.source, warning) not in _WARNED:
        # once per process: replay builds one estimator per input file
        _WARNED.add((cfg.source, warning))
        log.warning("%s", warning)
    return est


_WARNED: set[tuple[str, str]] = set()


def model_vehicle_mismatch(cfg: ServiceConfig, meta: dict[str, str]) -> str | None:
    """One line when the friction model was trained for another car than the configuration's, else
    None.

    Compared: the vehicle name, and the sha256 of the vehicle file's text when the model records one
    (a renamed copy of another car's file, or an edited file under the old name). A model without
    the metadata (older exports) is not judged.
    """
    trained = meta.get(META_VEHICLE)
    if not trained:
        return None
    model = cfg.friction_model or "the shipped friction model"
    vehicle = cfg.vehicle.source or cfg.vehicle_ref
    fix = f"calibrate one with `brakesense calibrate {vehicle} --out DIR`"
    if trained != cfg.vehicle.name:
        return (
            f"{model} was trained for vehicle '{trained}' but {cfg.source} configures "
            f"'{cfg.vehicle.name}'; its friction estimates are for the other car ({fix})"
        )
    sha = meta.get(META_VEHICLE_SHA)
    src = cfg.vehicle.source
    if sha and src and Path(src).is_file() and file_sha256(src) != sha:
        return (
            f"{model} was trained for another version of vehicle '{trained}' (vehicle file sha256 "
            f"{sha[:12]}, {src} has {file_sha256(src)[:12]}); retrain it or {fix}"
        )
    return None


def _check_output_cycles(cfg: ServiceConfig) -> None:
    tick_ms = cfg.tick_ms
    if cfg.output.cycle_ms % tick_ms or cfg.output.status_cycle_ms % tick_ms:
        raise ConfigError(
            f"{cfg.source}: [output] cycle_ms ({cfg.output.cycle_ms}) and status_cycle_ms "
            f"({cfg.output.status_cycle_ms}) must be multiples of [service] tick_ms ({tick_ms})"
        )


def _check_estimator_dt(est, tick_ms: int) -> None:
    if abs(est.dt - tick_ms * 1e-3) > 1e-12:
        raise ConfigError(f"estimator dt {est.dt} s differs from [service] tick_ms = {tick_ms}")


class ServiceCore:
    """Frames -> ticks -> estimator -> output frames (see the module doc). Not thread-safe: one
    owner."""

    def __init__(
        self,
        cfg: ServiceConfig,
        *,
        estimator=None,
        ann=None,
        recorder=None,
        clock_us=None,
        tick_sink=None,
    ) -> None:
        """``tick_sink(t_us, sample, estimate)``, if given, is called after every tick (the
        evaluation's view of what the estimator saw and said; both objects are reused: copy what you
        keep)."""
        self.cfg = cfg
        _check_output_cycles(cfg)
        self.agg = InputAggregator(cfg)
        self.est = estimator if estimator is not None else build_estimator(cfg, ann=ann)
        _check_estimator_dt(self.est, cfg.tick_ms)
        self.enc = OutputEncoder(cfg)
        self.out_keys = {cid | EXT_FLAG if ext else cid for cid, ext in self.enc.keys}
        self._init_tick_grid(cfg)
        self.stats = CoreStats()
        self.recorder = recorder
        self.clock_us = clock_us  # live: wall clock in the frames' time base (late-tick accounting)
        self.tick_sink = tick_sink
        self.late_us = int(cfg.late_ms * 1000)
        self._init_tick_state(cfg, recorder)
        self._init_bus_safety(cfg)
        self._init_episodes()
        # set by the live loop (not known offline)
        self.tx_errors = 0
        self.tx_blocked = False  # sending fails at the moment (transmit buffer full, bus-off)
        self.link_down = False  # the interface is gone or down
        self.kernel_drops = 0

    def _init_tick_grid(self, cfg: ServiceConfig) -> None:
        """The tick length, the output cycles in ticks and the data-time jump limits."""
        tick_ms = cfg.tick_ms
        self.tick_us = tick_ms * 1000
        self.cycle_ticks = cfg.output.cycle_ms // tick_ms
        self.status_ticks = cfg.output.status_cycle_ms // tick_ms
        self.outputs_enabled = cfg.output.enabled
        self.max_gap_ticks = int(MAX_GAP_S * 1e6) // self.tick_us
        self.max_back_ticks = int(MAX_BACK_S * 1e6) // self.tick_us
        self.next_tick: int | None = None

    def _init_tick_state(self, cfg: ServiceConfig, recorder) -> None:
        """The sample reused by every tick, the service state and what each tick records."""
        self.sample = self.agg.held.new_sample()  # holds the held lists: a tick copies nothing
        self.stale_mask = 0
        self.state = ServiceState.INIT
        self.last_estimate = None
        # decided once: the 1 ms path tests one flag per record kind, not the recorder's settings
        self._rec_inputs = recorder is not None and cfg.record.inputs
        self._rec_est = recorder is not None and cfg.record.estimates
        self._rec_raw = recorder is not None and cfg.record.raw
        self._plaus = hasattr(self.est, "implausible_wheels")
        # the per-tick records as the recorder writes them: a protobuf recorder encodes them here
        # (records_pb.TickRecords, the estimate's arrays in its message bytes), others take tuples
        make = getattr(recorder, "tick_records", None)
        wanted = self._rec_inputs or self._rec_est
        records = make(self.est) if make is not None and wanted else None
        self._input_record = records.inputs if records is not None else input_record
        self._estimate_record = records.estimate if records is not None else estimate_record

    def _init_bus_safety(self, cfg: ServiceConfig) -> None:
        """Bus health (data time) and bus safety: foreign frames on our IDs hold transmission."""
        self.bus = BusMonitor()
        self.stop_on_foreign = cfg.output.stop_on_foreign
        self.foreign_resume_us = int(cfg.output.foreign_resume_ms * 1000) or FOREVER_US
        # no output frames while the tick's data time is before this
        self.tx_hold_until = -FOREVER_US
        self.last_foreign_us = -FOREVER_US
        self.foreign_ids: dict[int, int] = {}  # CAN ID -> foreign frames seen

    def _init_episodes(self) -> None:
        """The faults that come and go: each logged (and recorded) as it starts and ends."""
        # events before the first frame have no data time yet: recorded with that frame
        self._early_events: list[dict] = []
        # live: behind the bus by SHED_LAG_US: the per-tick records are not recorded
        self.shedding = False
        self.shed_episode = Episode(
            "overload",
            "behind the bus: per-tick input and estimate records shed (frames, "
            "estimates and outputs go on)",
            sink=self._event,
        )
        self.foreign = Episode(
            "foreign_tx", "another node sends on brakesense's output IDs", sink=self._event
        )
        self.bus_episode = Episode("bus_error", "CAN bus error state", sink=self._event)
        # inputs no car produces (signal_checks): logged once per episode, checked every status
        # cycle
        self.inputs_episode = Episode(
            "implausible_inputs", "inputs no car produces, estimates invalid", sink=self._event
        )

    # --- what the live loop reports (the transport's state; offline these stay as they start)
    def set_listen_only(self) -> None:
        """No estimate frames from here on (``serve --listen-only``, or outputs off)."""
        self.outputs_enabled = False

    def use_data_time_only(self) -> None:
        """The frames' stamps are no wall clock (a bus that does not stamp them): no late-tick
        accounting against one."""
        self.clock_us = None

    def report_send_failed(
        self, errors: int, link_gone: bool = False, blocked: bool = True
    ) -> None:
        """A frame could not be sent (``errors`` so far); blocked until the next success."""
        self.tx_errors = errors
        if blocked:
            self.tx_blocked = True
            if self.state != ServiceState.STOPPING:
                # at once, not at the next tick: STATUS= and the health say FAULT with the failure
                self.state = ServiceState.FAULT
        if link_gone:
            self.link_down = True

    def report_send_ok(self) -> bool:
        """A frame was sent; True if that ends a blocked episode."""
        was, self.tx_blocked = self.tx_blocked, False
        return was

    def set_tick_sink(self, sink) -> None:
        """``sink(t_us, sample, estimate)`` after every tick from here on (a live viewer)."""
        self.tick_sink = sink

    def report_link(self, down: bool) -> None:
        self.link_down = down

    def report_kernel_drops(self, n: int) -> None:
        """Frames the kernel dropped since the last report (its receive-queue counter)."""
        self.kernel_drops += n

    def _event(self, d: dict) -> None:
        if self.recorder is not None:
            # before the first frame there is no data time: recorded with it
            if self.next_tick is None:
                self._early_events.append(d)
                return
            self.recorder.put(("event", (self.next_tick - 1) * self.tick_us, d))

    def _first_frame(self, slot: int) -> None:
        self.next_tick = slot
        for d in self._early_events:
            self.recorder.put(("event", slot * self.tick_us, d))
        self._early_events.clear()

    @property
    def bus_state(self) -> BusState:
        return BusState.DOWN if self.link_down else self.bus.state

    @property
    def tx_held(self) -> bool:
        """Transmission is held at the current data time (another node sent on our IDs)."""
        nt = self.next_tick
        return nt is not None and (nt - 1) * self.tick_us < self.tx_hold_until

    # --- feeding -------------------------------------------------------------------------------
    def process(self, item, out: list) -> None:
        """One frame (or Advance) in; due output frames appended to ``out``."""
        if item.__class__ is not Frame:
            item = as_frame(item)
            if item.__class__ is Advance:
                self.advance(item.t_us, out)
                return
        self.on_frame(item, out)

    def on_frame(self, f: Frame, out: list) -> None:
        tick = self.tick_us
        slot = -(-f.t_us // tick)
        nt = self.next_tick
        st = self.stats
        st.frames += 1
        if self._rec_raw:
            self.recorder.put(("rx", f))
        if nt is None:
            self._first_frame(slot)
        elif slot > nt:
            if slot - nt > self.max_gap_ticks:
                self._jump(slot)
            else:
                self._run_until(slot, out)
                clock = self.clock_us
                if clock is not None:
                    lag = clock() - f.t_us
                    if lag > st.lag_max_us:
                        st.lag_max_us = lag
                    self._shed(lag)
                    h = st.lag_hist
                    for b, edge in enumerate(_LAG_EDGES_US):
                        if lag < edge:
                            h[b] += 1
                            break
                    else:
                        h[7] += 1
                    if lag > self.late_us:
                        st.late_ticks += slot - nt
        elif slot < nt:
            # the clock stepped back: restart the grid, keep the state
            if nt - slot > self.max_back_ticks:
                st.time_jumps += 1
                self.next_tick = slot
                self.agg.reset_gaps()
            else:
                st.late_frames += 1
        if f.is_error:
            self.agg.apply(f)  # counted
            if self.bus.on_error_frame(f.t_us, f.can_id, f.data):
                self._bus_changed()
            return
        key = f.can_id | EXT_FLAG if f.is_extended else f.can_id
        if key in self.out_keys:
            self._on_foreign(f)
            return
        self.agg.apply_keyed(f, key)
        if self.bus.state:
            if self.bus.on_frame(f.t_us):
                self._bus_changed()

    def _bus_changed(self) -> None:
        b = self.bus
        if b.state == BusState.ERROR_ACTIVE:
            self.bus_episode.clear()
        elif not self.bus_episode.hit(b.state.name):
            # a change within the episode (e.g. to bus-off)
            log.warning("CAN bus state now %s", b.state.name)

    def _on_foreign(self, f: Frame) -> None:
        """A frame on one of our output IDs that we did not send: an ID conflict on the bus."""
        self.stats.foreign_frames += 1
        self.foreign_ids[f.can_id] = self.foreign_ids.get(f.can_id, 0) + 1
        self.last_foreign_us = f.t_us
        if self.stop_on_foreign:
            self.tx_hold_until = (
                f.t_us + self.foreign_resume_us
                if self.foreign_resume_us < FOREVER_US
                else FOREVER_US
            )
        self.foreign.hit(
            f"ID {f.can_id:#x}"
            + (
                "; brakesense stops transmitting until they stop"
                if self.stop_on_foreign
                else "; brakesense keeps transmitting ([output] stop_on_foreign = false)"
            )
        )

    def advance(self, t_us: int, out: list) -> None:
        """Data time is ``t_us`` and no frame stamped earlier is still to come: run the ticks up to
        it.

        An Advance is time that really passed (the live loop emits it while the bus is silent or the
        link is down), so beyond ``MAX_GAP_S`` the ticks are skipped, not run, and the estimator
        keeps its state (mass and friction age by that time); a frame-driven jump that far is a log
        concatenation or a clock step and resets it instead."""
        if self.next_tick is None:
            return
        if self._rec_raw:
            self.recorder.put(("adv", t_us))
        self.stats.advances += 1
        # a silent bus or a closed link: the loop is as far behind as this says
        if self.clock_us is not None:
            self._shed(self.clock_us() - t_us)
        end = t_us // self.tick_us + 1  # ticks n with n * tick <= t_us
        if end - self.next_tick > self.max_gap_ticks:
            self._skip(end)
        elif end > self.next_tick:
            self._run_until(end, out)

    def _skip(self, slot: int) -> None:
        n = slot - self.next_tick
        self.stats.ticks_skipped += n
        skip = getattr(self.est, "skip", None)
        if skip is not None:
            skip(n)
        else:
            self.est.reset()
        self.next_tick = slot
        self.agg.reset_gaps()  # the outage is reported as such, not as frames missing from the bus

    def _jump(self, slot: int) -> None:
        self.stats.time_jumps += 1
        self.est.reset()
        self.next_tick = slot
        self.agg.reset_gaps()

    # --- ticks ---------------------------------------------------------------------------------
    def _run_until(self, end: int, out: list) -> None:
        n = self.next_tick
        tick_us = self.tick_us
        fill = self.agg.held.fill
        est = self.est
        s = self.sample
        cyc = self.cycle_ticks
        stc = self.status_ticks
        enc = self.enc
        rec = self.recorder
        shed = self.shedding
        rec_in = self._rec_inputs and not shed
        rec_est = self._rec_est and not shed
        in_record = self._input_record
        est_record = self._estimate_record
        if shed and (self._rec_inputs or self._rec_est):
            self.stats.shed_ticks += end - n
        st = self.stats
        plaus = self._plaus
        sink = self.tick_sink
        while n < end:
            t = n * tick_us
            mask = fill(t, s, est.implausible_wheels if plaus else 0)
            e = est.step(s, t * 1e-6)
            self.stale_mask = mask
            if sink is not None:
                sink(t, s, e)
            if rec_in:
                rec.put(in_record(t, s, mask))
            if rec_est:
                rec.put(est_record(t, e))
            if self.outputs_enabled and n % cyc == 0:
                if t >= self.tx_hold_until:
                    k = len(out)
                    enc.estimate_frames(e, t, out)
                    st.outputs += len(out) - k
                else:
                    st.outputs_held += 4
            if n % stc == 0:
                self._status_cycle(t, out)
            n += 1
        st.ticks += end - self.next_tick
        self.next_tick = end
        self.last_estimate = est.estimate

    def _status_cycle(self, t: int, out: list) -> None:
        """Status tick: BS_Status + BS_Diag (unless transmission is held), the health record."""
        faults = getattr(self.est, "input_faults", 0)
        if faults:
            self.inputs_episode.hit(", ".join(fault_names(faults)))
        elif self.inputs_episode.active:
            self.inputs_episode.clear()
        if self.foreign.active and t - self.last_foreign_us > max(
            CONFLICT_REPORT_US, self.foreign_resume_us if self.stop_on_foreign else 0
        ):
            self.foreign.clear()
        if not self.outputs_enabled:
            if self.recorder is not None:
                self._update_state(t)
                self.recorder.put(("health", t, self.health(t)))
            return
        if t >= self.tx_hold_until:
            out.append(self._status(t))
            d = self._diag(t)
            n = 1
            if d is not None:
                out.append(d)
                n = 2
            self.stats.outputs += n
        else:
            self._update_state(t)
            self.stats.outputs_held += 2
        if self.recorder is not None:
            self.recorder.put(("health", t, self.health(t)))

    def _shed(self, lag_us: int) -> None:
        """Overload sheds before it lags: recording detail first (issue #17), never frames or
        estimates."""
        if self.shedding:
            if lag_us < RESUME_LAG_US:
                self.shedding = False
                self.shed_episode.clear()
        elif lag_us > SHED_LAG_US and (self._rec_inputs or self._rec_est):
            self.shedding = True
            self.shed_episode.hit(f"{lag_us / 1000:.0f} ms behind")

    def _recorder_state(self) -> int:
        rec = self.recorder
        if rec is None:
            return RecorderState.OFF
        return (
            RecorderState.DROPPING
            if self.shedding and rec.state == RecorderState.RECORDING
            else rec.state
        )

    def _update_state(self, t: int) -> int:
        """ServiceState at data time ``t``: FAULT (bus-off, interface down, sending fails; also
        before the first inputs), INIT (no input fresh yet), DEGRADED (stale inputs, implausible
        sensors or inputs, bus warnings, recorder error, transmission held), else RUNNING."""
        if self.state != ServiceState.STOPPING:
            bad = (
                (self.est.implausible_wheels | self.est.implausible_deflections)
                if self._plaus
                else 0
            )
            bad |= getattr(self.est, "input_faults", 0)
            bus = self.bus_state
            # also before the first inputs: it cannot send
            if bus >= BusState.BUS_OFF or self.tx_blocked:
                self.state = ServiceState.FAULT
            elif not self.agg.ever_fresh:
                self.state = ServiceState.INIT
            elif (
                self.stale_mask
                or bad
                or bus != BusState.ERROR_ACTIVE
                or t < self.tx_hold_until
                or self._recorder_state() == RecorderState.ERROR
            ):
                self.state = ServiceState.DEGRADED
            else:
                self.state = ServiceState.RUNNING
        return self.state

    def _status(self, t: int):
        self._update_state(t)
        errs = self.agg.errors
        dropped = (
            errs["dlc"]
            + errs["fd"]
            + errs["range"]
            + errs["nan"]
            + errs["remote_frame"]
            + errs["e2e"]
        )
        return self.enc.status_frame(
            t,
            self.state,
            self.stats.late_ticks,
            dropped,
            errs["error_frame"],
            self._recorder_state(),
            self.stale_mask,
        )

    @property
    def missed_frames(self) -> int:
        """Input frames that never arrived (gaps in the cyclic input messages), wherever they were
        lost: on the bus, in the controller or in the kernel. The kernel's and the controller's own
        drop counters (which also cover other frames) are reported beside it (``kernel_drops``,
        ``controller_rx_overflows``)."""
        return self.agg.missed

    def _diag(self, t: int):
        # IdConflict: within 1 s of the last foreign frame, or of the end of the transmit hold it
        # caused
        window = CONFLICT_REPORT_US
        if self.stop_on_foreign and self.foreign_resume_us < FOREVER_US:
            window += self.foreign_resume_us
        return self.enc.diag_frame(
            t,
            self.bus_state,
            t - self.last_foreign_us <= window,
            self.agg.errors,
            self.missed_frames,
            self.tx_errors,
        )

    def health(self, t: int | None = None) -> dict:
        """Every health counter in full (the recording's ``/brakesense/health`` channel,
        diagnostics)."""
        est = self.est
        return {
            "state": ServiceState(self.state).name,
            "frame_errors": dict(self.agg.errors),
            "frames_ignored": self.agg.decoder.ignored,
            "frames_decoded": self.agg.decoder.decoded,
            "missed_frames": self.agg.missed,
            "kernel_drops": self.kernel_drops,
            "controller_rx_overflows": self.bus.rx_overflows,
            "stale_mask": self.stale_mask,
            "implausible_wheel_speeds": est.implausible_wheels if self._plaus else 0,
            "implausible_deflections": est.implausible_deflections if self._plaus else 0,
            "implausible_inputs": fault_names(getattr(est, "input_faults", 0)),
            "e2e_failures": {chk.spec.message: chk.failures for chk, _ in self.agg.e2e.values()},
            "bus_state": self.bus_state.name,
            "error_classes": dict(self.bus.classes),
            "foreign_frames": self.stats.foreign_frames,
            "foreign_ids": {f"{k:#x}": v for k, v in self.foreign_ids.items()},
            "tx_held": t is not None and t < self.tx_hold_until,
            "outputs_held": self.stats.outputs_held,
            "tx_errors": self.tx_errors,
            "tx_blocked": self.tx_blocked,
            "link_down": self.link_down,
            "late_ticks": self.stats.late_ticks,
            "time_jumps": self.stats.time_jumps,
            "shed_ticks": self.stats.shed_ticks,
            "shedding": self.shedding,
        }

    def stopping_frame(self) -> Frame | None:
        """A last status frame (ServiceState STOPPING) at the current data time, for a clean
        shutdown."""
        if self.next_tick is None or not self.outputs_enabled or self.tx_held:
            return None
        self.state = ServiceState.STOPPING
        return self._status((self.next_tick - 1) * self.tick_us)

    @property
    def input_ids(self) -> list[tuple[int, bool]]:
        return self.agg.frame_ids

    def diagnostics(self) -> dict:
        d = self.stats.as_dict()
        d["frame_errors"] = dict(self.agg.errors)
        d["frames_ignored"] = self.agg.decoder.ignored
        d["frames_decoded"] = self.agg.decoder.decoded
        d["stale_mask"] = self.stale_mask
        d["state"] = ServiceState(self.state).name
        d["missed_frames"] = self.agg.missed
        d["kernel_drops"] = self.kernel_drops
        d["bus"] = self.bus.as_dict()
        d["bus_state"] = self.bus_state.name
        d["tx_errors"] = self.tx_errors
        d["tx_held"] = self.tx_held
        return d


def run_frames(
    frames, config: ServiceConfig, *, estimator=None, ann=None, recorder=None
) -> list[Frame]:
    """Offline: feed ``frames`` (Frames, Advances, python-can Messages or ``(t_s, id, data)``)
    through a fresh :class:`ServiceCore`; returns every output frame in order. The live loop gives
    the same frames."""
    core = ServiceCore(config, estimator=estimator, ann=ann, recorder=recorder)
    out: list[Frame] = []
    for item in frames:
        core.process(item, out)
    return out
