"""CAN frame codec prepared once from a DBC: generated fast paths, bad frames counted and dropped.

cantools parses the DBC (once, at start-up); for every message the codec then *generates* a small
Python function from the signal definitions (start bit, length, byte order, sign, scale, offset,
range) and compiles it, so decoding a frame is one ``int.from_bytes`` and a shift/mask/multiply per
signal instead of cantools' generic machinery (about 4-6x faster than ``Database.decode_message``;
``tests/test_codec.py`` checks equality with cantools on random frames of this project's DBC and of
a real Toyota DBC).

Bit positions: a little-endian (Intel) signal with DBC start bit ``s`` is bits ``s .. s+len-1`` of
the payload read as one little-endian integer. A big-endian (Motorola) signal's DBC start bit is its
most significant bit in "sawtooth" numbering (byte ``s // 8``, bit ``s % 8``); in the payload read
as one big-endian integer of ``n`` bytes that bit is at ``(n - 1 - s // 8) * 8 + s % 8``, and the
signal's least significant bit ``len - 1`` below it.

Values come out exactly as cantools computes them (``raw * scale + offset`` with the same Python
numbers, ints where cantools gives ints; choices are not applied). Messages with multiplexed signals
fall back to cantools for decoding (correct, not fast).

Bad frames never raise: :meth:`FrameDecoder.decode` returns ``None`` and counts the reason in
:attr:`FrameDecoder.errors` (``dlc``: payload length differs from the DBC; ``fd``: a CAN FD frame on
a message the DBC defines as classic CAN; ``range``: a signal's raw value outside the DBC's
``[min|max]`` (this includes the SNA raw values); ``nan``: an IEEE float signal is NaN or infinite;
``error_frame``, ``remote_frame``; frames of IDs the decoder was not asked for are counted in
``ignored``, which is not an error: other nodes' traffic).

E2E (output frames): CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF, no reflection,
check("123456789")
= 0x4B) over the 16-bit data ID (low byte, high byte) and every payload byte except the CRC byte; an
alive counter 0..14. See :func:`crc8_sae_j1850`, :class:`E2EProtector` and the comment of
``dbc/brakesense.dbc``.
"""

from __future__ import annotations

import functools
import math
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from brakesense.errors import ConfigError

DBC_DIR = Path(__file__).resolve().parent.parent / "data" / "dbc"
DEFAULT_DBC = DBC_DIR / "brakesense.dbc"
EXT_FLAG = 0x8000_0000  # key bit for 29-bit IDs in the decoder's table

# decode_checked() error codes (ints, so the hot path can test ``type(r) is int``)
E_DLC = 1
E_RANGE = 2
E_NAN = 3
ERROR_KINDS = ("dlc", "fd", "range", "nan", "error_frame", "remote_frame", "e2e")
_CODE_KIND = {E_DLC: "dlc", E_RANGE: "range", E_NAN: "nan"}


# --- CRC-8/SAE-J1850
# --------------------------------------------------------------------------------
def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for b in range(256):
        c = b
        for _ in range(8):
            c = ((c << 1) ^ poly) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        table.append(c)
    return tuple(table)


CRC8_POLY = 0x1D
CRC8_INIT = 0xFF
CRC8_XOROUT = 0xFF
_CRC8 = _crc8_table(CRC8_POLY)


def crc8_sae_j1850(
    data: bytes | bytearray | Iterable[int], init: int = CRC8_INIT, xorout: int = CRC8_XOROUT
) -> int:
    """CRC-8/SAE-J1850: polynomial 0x1D, init 0xFF, no reflection, final XOR 0xFF (check value
    0x4B)."""
    c = init
    t = _CRC8
    for b in data:
        c = t[c ^ b]
    return c ^ xorout


class E2EProtector:
    """AUTOSAR-E2E-profile-1-like protection of one message: CRC byte + 4-bit alive counter 0..14.

    The CRC covers ``data_id & 0xFF, data_id >> 8`` and then the payload bytes except ``crc_byte``.
    """

    __slots__ = ("data_id", "crc_byte", "length", "_seed")

    def __init__(self, data_id: int, crc_byte: int, length: int) -> None:
        self.data_id = int(data_id)
        self.crc_byte = int(crc_byte)
        self.length = int(length)
        c = CRC8_INIT
        for b in (self.data_id & 0xFF, (self.data_id >> 8) & 0xFF):
            c = _CRC8[c ^ b]
        self._seed = c  # CRC state after the data ID (precomputed)

    def crc(self, payload: bytes | bytearray) -> int:
        c = self._seed
        t = _CRC8
        k = self.crc_byte
        # the bytes before and after the CRC byte (two slices: no per-byte index test on this 100 Hz
        # path)
        for b in payload[:k]:
            c = t[c ^ b]
        for b in payload[k + 1 :]:
            c = t[c ^ b]
        return c ^ CRC8_XOROUT

    def protect(self, payload: bytearray) -> bytes:
        payload[self.crc_byte] = self.crc(payload)
        return bytes(payload)

    def check(self, payload: bytes | bytearray) -> bool:
        return len(payload) == self.length and payload[self.crc_byte] == self.crc(payload)


# --- signal layout
# ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class SignalLayout:
    """Where a signal sits and how it scales, derived from a cantools signal."""

    name: str
    pos: int  # least significant bit in the LE (Intel) or BE (Motorola) payload integer
    length: int
    big_endian: bool
    signed: bool
    is_float: bool
    scale: float | int
    offset: float | int
    kind: str  # "identity", "int", "linear": the cantools conversion the value follows
    raw_lo: int | None  # raw range from the DBC [min|max] (None: unbounded)
    raw_hi: int | None
    minimum: float | None
    maximum: float | None
    unit: str
    sna_raw: int | None  # raw value named "SNA"/"invalid"/... in the DBC's value table, if any

    @property
    def mask(self) -> int:
        return (1 << self.length) - 1


_SNA_NAMES = ("sna", "invalid", "not available", "notavailable", "n/a", "signal not available")


def signal_layout(
    sig,
    msg_length: int,
    range_override: tuple[float | None, float | None] | None = None,
    check_range: bool = True,
) -> SignalLayout:
    """Layout of one cantools signal in a message of ``msg_length`` bytes."""
    big = sig.byte_order == "big_endian"
    pos = _lsb_pos(sig, msg_length)
    kind, scale, offset = _conversion(sig)
    lo, hi = (sig.minimum, sig.maximum) if range_override is None else range_override
    if not check_range:
        lo = hi = None
    raw_lo, raw_hi = _raw_range(sig, scale, offset, lo, hi)
    return SignalLayout(
        sig.name,
        pos,
        sig.length,
        big,
        bool(sig.is_signed),
        bool(sig.is_float),
        scale,
        offset,
        kind,
        raw_lo,
        raw_hi,
        lo,
        hi,
        sig.unit or "",
        _sna_raw(sig),
    )


def _lsb_pos(sig, msg_length: int) -> int:
    """The signal's least significant bit in the LE or BE payload integer (see the module doc)."""
    if sig.byte_order == "big_endian":
        msb = (msg_length - 1 - sig.start // 8) * 8 + sig.start % 8
        pos = msb - (sig.length - 1)
    else:
        pos = sig.start
    if pos < 0 or pos + sig.length > 8 * msg_length:
        raise ConfigError(
            f"DBC signal '{sig.name}' (start {sig.start}, length {sig.length}) does not fit in "
            f"{msg_length} bytes; fix the DBC"
        )
    return pos


def _conversion(sig) -> tuple[str, float | int, float | int]:
    """``(kind, scale, offset)`` of the conversion cantools itself applies to the signal."""
    from cantools.database.conversion import (
        BaseConversion,
        IdentityConversion,
        LinearIntegerConversion,
    )

    conv = BaseConversion.factory(
        scale=sig.scale, offset=sig.offset, choices=None, is_float=sig.is_float
    )
    kind = (
        "identity"
        if isinstance(conv, IdentityConversion)
        else "int"
        if isinstance(conv, LinearIntegerConversion)
        else "linear"
    )
    # an integral scale and offset as cantools' ints: decoded values are ints where cantools' are
    scale = conv.scale if kind == "int" else sig.scale
    offset = conv.offset if kind == "int" else sig.offset
    return kind, scale, offset


def _raw_range(
    sig, scale: float | int, offset: float | int, lo: float | None, hi: float | None
) -> tuple[int | None, int | None]:
    """The raw-value bounds of the physical range ``[lo, hi]`` (None: no check needed)."""
    raw_lo = raw_hi = None
    if not sig.is_float and scale:
        if lo is not None:
            r = (lo - offset) / scale
            if scale > 0:
                raw_lo = math.ceil(r - 1e-6)
            else:
                raw_hi = math.floor(r + 1e-6)
        if hi is not None:
            r = (hi - offset) / scale
            if scale > 0:
                raw_hi = math.floor(r + 1e-6)
            else:
                raw_lo = math.ceil(r - 1e-6)
        full_lo = -(1 << (sig.length - 1)) if sig.is_signed else 0
        full_hi = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
        if raw_lo is not None and raw_lo <= full_lo:
            raw_lo = None  # the check could never fail
        if raw_hi is not None and raw_hi >= full_hi:
            raw_hi = None
    return raw_lo, raw_hi


def _sna_raw(sig) -> int | None:
    """The raw value the DBC's value table names "SNA" (or a synonym), if any."""
    for value, name in (sig.choices or {}).items():
        if str(name).strip().lower() in _SNA_NAMES:
            return int(value)
    return None


def _raw_expr(s: SignalLayout) -> str:
    var = "y" if s.big_endian else "x"
    e = f"({var} >> {s.pos})" if s.pos else var
    e = f"({e} & {s.mask:#x})"
    if s.signed and not s.is_float:
        sb = 1 << (s.length - 1)
        e = f"(({e} ^ {sb:#x}) - {sb:#x})"
    return e


def _phys_expr(s: SignalLayout, raw: str) -> str:
    if s.is_float:
        raw = f"_f32({raw})" if s.length == 32 else f"_f64({raw})"
    if s.kind == "identity":
        return raw
    return f"{raw} * {s.scale!r} + {s.offset!r}"


def _payload_ints(lay: tuple[SignalLayout, ...]) -> list[str]:
    """Generated lines reading the payload as the integers the signals need (x: LE, y: BE)."""
    head = []
    if any(not s.big_endian for s in lay):
        head.append("    x = _from(data, 'little')")
    if any(s.big_endian for s in lay):
        head.append("    y = _from(data, 'big')")
    return head


def _return_values(count: int) -> str:
    """The generated ``return`` of the value tuple ``(v0, v1, ...)``."""
    return f"    return ({', '.join(f'v{i}' for i in range(count))}{',' if count == 1 else ''})"


def _checked_source(tag: str, lay: tuple[SignalLayout, ...], length: int, head: list[str]) -> str:
    """Source of the checked decoder ``chk_<tag>``: length, raw range and NaN checks."""
    cl = [f"def chk_{tag}(data):", f"    if len(data) != {length}:", "        return E_DLC", *head]
    for i, s in enumerate(lay):
        cl += _checked_signal(i, s)
    cl.append(_return_values(len(lay)))
    return "\n".join(cl) + "\n"


def _checked_signal(i: int, s: SignalLayout) -> list[str]:
    """The checked decoder's lines for signal ``i``: its value ``v<i>`` or an early error return."""
    cl = [f"    r{i} = {_raw_expr(s)}"]
    conds = []
    if s.raw_lo is not None:
        conds.append(f"r{i} < {s.raw_lo}")
    if s.raw_hi is not None:
        conds.append(f"r{i} > {s.raw_hi}")
    if conds:
        cl.append(f"    if {' or '.join(conds)}:")
        cl.append("        return E_RANGE")
    cl.append(f"    v{i} = {_phys_expr(s, f'r{i}')}")
    if s.is_float:
        cl.append(f"    if v{i} - v{i} != 0.0:")  # NaN or +-inf (inf - inf is NaN)
        cl.append("        return E_NAN")
        fc = []
        if s.minimum is not None:
            fc.append(f"v{i} < {float(s.minimum)!r}")
        if s.maximum is not None:
            fc.append(f"v{i} > {float(s.maximum)!r}")
        if fc:
            cl.append(f"    if {' or '.join(fc)}:")
            cl.append("        return E_RANGE")
    return cl


def _f32(bits: int) -> float:
    return struct.unpack("<f", bits.to_bytes(4, "little"))[0]


def _f64(bits: int) -> float:
    return struct.unpack("<d", bits.to_bytes(8, "little"))[0]


def _f32_bits(v: float) -> int:
    return int.from_bytes(struct.pack("<f", v), "little")


def _f64_bits(v: float) -> int:
    return int.from_bytes(struct.pack("<d", v), "little")


_GLOBALS = {
    "_f32": _f32,
    "_f64": _f64,
    "_f32_bits": _f32_bits,
    "_f64_bits": _f64_bits,
    "_from": int.from_bytes,
    "_nan": math.nan,
    "_inf": math.inf,
    "_round": round,
    "E_DLC": E_DLC,
    "E_RANGE": E_RANGE,
    "E_NAN": E_NAN,
    "__builtins__": {"len": len, "bytes": bytes, "dict": dict, "zip": zip},
}


def _compile(src: str, name: str, extra: dict | None = None):
    ns = dict(_GLOBALS)
    if extra:
        ns.update(extra)
    exec(compile(src, f"<brakesense.codec:{name}>", "exec"), ns)
    return ns[name]


class MessageCodec:
    """Generated decoder/encoder for one DBC message (all signals, or a chosen subset, in a fixed
    order).

    * ``decode_tuple(data)``: values in :attr:`signal_names` order; no length or range checks
      (fastest).
    * ``decode(data)``: dict name -> value (like ``cantools decode_message(...,
      decode_choices=False)``).
    * ``decode_checked(data)``: the value tuple, or an int error code (E_DLC, E_RANGE, E_NAN).
    * ``encode(values)``: bytes from a dict (missing signals physical 0); for integer signals NaN or
      infinite -> the signal's SNA raw value (0 if it has none), finite values saturate at the DBC
      range.
    """

    def __init__(
        self,
        message,
        signals: Iterable[str] | None = None,
        ranges: Mapping[str, tuple[float | None, float | None]] | None = None,
        unchecked: Iterable[str] = (),
    ) -> None:
        self.message = message
        self.name: str = message.name
        self.frame_id: int = message.frame_id
        self.is_extended: bool = bool(message.is_extended_frame)
        self.length: int = message.length
        self.cycle_time_ms: float | None = message.cycle_time
        self.is_fd: bool = bool(getattr(message, "is_fd", False))
        all_names = [s.name for s in message.signals]
        names = list(all_names if signals is None else signals)
        for n in names:
            if n not in all_names:
                raise ConfigError(
                    f"DBC message '{message.name}' has no signal '{n}'; its signals: "
                    f"{', '.join(all_names)}"
                )
        self.signal_names: tuple[str, ...] = tuple(names)
        ranges = dict(ranges or {})
        unchecked = set(unchecked)
        self.layouts: tuple[SignalLayout, ...] = tuple(
            signal_layout(
                message.get_signal_by_name(n), self.length, ranges.get(n), n not in unchecked
            )
            for n in names
        )
        self.multiplexed = bool(message.is_multiplexed())
        self._build()

    # --- generation ---------------------------------------------------------------------------
    def _build(self) -> None:
        """Generate and compile this message's decoders and its encoder."""
        tag = f"{self.name}_{self.frame_id:x}".replace("-", "_")
        if self.multiplexed:
            self._build_cantools_fallback()
        else:
            self._build_decoders(tag)
        self._build_encoder(tag)

    def _build_cantools_fallback(self) -> None:
        """Decoders that call cantools: the generated code has no multiplexer switch."""
        msg = self.message
        names = self.signal_names
        n = self.length

        def decode_tuple(data, _m=msg, _names=names):
            d = _m.decode(bytes(data), decode_choices=False)
            return tuple(d.get(k, math.nan) for k in _names)

        def decode_checked(data, _m=msg, _names=names, _n=n):
            if len(data) != _n:
                return E_DLC
            try:
                d = _m.decode(bytes(data), decode_choices=False)
            except Exception:  # a multiplexer id the DBC lacks
                return E_RANGE
            return tuple(d.get(k, math.nan) for k in _names)

        self.decode_tuple = decode_tuple
        self.decode_checked = decode_checked
        self.decode = lambda data: dict(zip(names, decode_tuple(data)))
        self.source = "# multiplexed: cantools fallback"

    def _build_decoders(self, tag: str) -> None:
        """Generated decoders: ``dec_`` (value tuple), ``dic_`` (dict), ``chk_`` (checked)."""
        lay = self.layouts
        head = _payload_ints(lay)
        body = [f"    v{i} = {_phys_expr(s, _raw_expr(s))}" for i, s in enumerate(lay)]
        src = "\n".join([f"def dec_{tag}(data):", *head, *body, _return_values(len(lay))]) + "\n"
        as_dict = "    return {" + ", ".join(f"{s.name!r}: v{i}" for i, s in enumerate(lay)) + "}"
        dsrc = "\n".join([f"def dic_{tag}(data):", *head, *body, as_dict]) + "\n"
        csrc = _checked_source(tag, lay, self.length, head)
        self.source = src + "\n" + csrc
        self.decode_tuple = _compile(src, f"dec_{tag}")
        self.decode = _compile(dsrc, f"dic_{tag}")
        self.decode_checked = _compile(csrc, f"chk_{tag}")

    def _build_encoder(self, tag: str) -> None:
        lay = self.layouts
        n = self.length
        args = ", ".join(f"v{i}" for i in range(len(lay)))
        lines = [f"def enc_{tag}({args}):", "    x = 0", "    y = 0"]
        for i, s in enumerate(lay):
            lo = s.raw_lo if s.raw_lo is not None else (-(1 << (s.length - 1)) if s.signed else 0)
            hi = (
                s.raw_hi
                if s.raw_hi is not None
                else ((1 << (s.length - 1)) - 1 if s.signed else s.mask)
            )
            sna = s.sna_raw if s.sna_raw is not None else 0
            var = "y" if s.big_endian else "x"
            if s.is_float:
                conv = "_f32_bits" if s.length == 32 else "_f64_bits"
                expr = f"v{i}" if s.kind == "identity" else f"(v{i} - {s.offset!r}) / {s.scale!r}"
                lines.append(f"    r = {conv}({expr})")
            else:
                # "+ 0": a numpy bool has no __round__, its sum with 0 (a numpy int) has; a Python
                # value is unchanged
                expr = (
                    f"v{i} + 0" if s.kind == "identity" else f"(v{i} - {s.offset!r}) / {s.scale!r}"
                )
                lines += [
                    # NaN or +-inf: SNA (no raw value); bools pass
                    f"    if not -_inf < v{i} < _inf:",
                    f"        r = {sna}",
                    "    else:",
                    f"        r = _round({expr})",
                    f"        if r < {lo}:",
                    f"            r = {lo}",
                    f"        elif r > {hi}:",
                    f"            r = {hi}",
                ]
            lines.append(f"    {var} |= (r & {s.mask:#x}) << {s.pos}")
        # Motorola bits were placed in a big-endian integer: merge
        if any(s.big_endian for s in lay):
            lines.append(f"    x |= _from(y.to_bytes({n}, 'big'), 'little')")
        lines.append(f"    return x.to_bytes({n}, 'little')")
        src = "\n".join(lines) + "\n"
        self._encode_positional = _compile(src, f"enc_{tag}")
        self.source += "\n" + src

    # --- API ----------------------------------------------------------------------------------
    def encode(self, values: Mapping[str, float]) -> bytes:
        return self._encode_positional(*[values.get(n, 0) for n in self.signal_names])

    def encode_tuple(self, *values) -> bytes:
        return self._encode_positional(*values)


def load_dbc(path: str | Path | None = None):
    """A cantools database from a path or a shipped DBC's name (``brakesense``); ConfigError if
    unusable. The same unchanged file gives the same (shared: read it, never modify it) database:
    one replay asked for it seven times (configuration, outputs, service core, decoder), ~20 ms a
    parse, which a fleet run of short logs pays per file."""
    p = Path(path) if path is not None else DEFAULT_DBC
    # a name (a folder of that name, e.g. the source tree, is not a DBC)
    if not p.suffix and not p.is_file():
        p = DBC_DIR / f"{p}.dbc"
    if not p.is_file():
        shipped = ", ".join(sorted(q.stem for q in DBC_DIR.glob("*.dbc")))
        raise ConfigError(
            f"DBC '{path}' not found; give a path to a .dbc file or a shipped name ({shipped})"
        )
    st = p.stat()
    try:
        return _parse_dbc(str(p.resolve()), st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
    except Exception as exc:  # cantools raises several parse error types
        why = str(exc).splitlines()[0] if str(exc) else repr(exc)
        raise ConfigError(f"{p}: cantools cannot parse it ({why}); fix the DBC syntax") from exc


# A memo of a pure function of the file's content, keyed by what changes when the file does: the
# one process-wide state brakesense keeps, and only parsed DBCs nobody modifies.
@functools.lru_cache(maxsize=8)
def _parse_dbc(path: str, inode: int, size: int, mtime_ns: int, ctime_ns: int):
    import cantools

    return cantools.database.load_file(path, strict=False)


class FrameDecoder:
    """Dispatch table CAN ID -> :class:`MessageCodec` for the messages (and signals) a user needs.

    ``wanted``: message name -> signal names (None: every message with all its signals). ``ranges``
    / ``unchecked``: per message, range overrides / signals whose DBC range is not enforced.
    :meth:`decode` never raises; see the module doc for the error kinds counted in :attr:`errors`.
    """

    def __init__(
        self,
        db,
        wanted: Mapping[str, Iterable[str] | None] | None = None,
        ranges: Mapping[str, Mapping[str, tuple]] | None = None,
        unchecked: Mapping[str, Iterable[str]] | None = None,
    ) -> None:
        self.db = db
        self.by_key: dict[int, MessageCodec] = {}
        self.by_name: dict[str, MessageCodec] = {}
        names = {m.name: m for m in db.messages}
        items = [(m.name, None) for m in db.messages] if wanted is None else list(wanted.items())
        for mname, sigs in items:
            if mname not in names:
                raise ConfigError(
                    f"DBC has no message '{mname}'; messages: {', '.join(sorted(names))}"
                )
            mc = MessageCodec(
                names[mname], sigs, (ranges or {}).get(mname), (unchecked or {}).get(mname, ())
            )
            self.by_key[mc.frame_id | (EXT_FLAG if mc.is_extended else 0)] = mc
            self.by_name[mname] = mc
        self.errors: dict[str, int] = {k: 0 for k in ERROR_KINDS}
        self.ignored = 0
        self.decoded = 0

    @property
    def frame_ids(self) -> list[tuple[int, bool]]:
        return [(mc.frame_id, mc.is_extended) for mc in self.by_key.values()]

    def decode(
        self,
        can_id: int,
        data: bytes,
        is_extended: bool = False,
        is_remote: bool = False,
        is_error: bool = False,
        is_fd: bool = False,
    ):
        """``(MessageCodec, values tuple)`` or ``None`` (counted)."""
        if is_error:
            self.errors["error_frame"] += 1
            return None
        mc = self.by_key.get(can_id | EXT_FLAG if is_extended else can_id)
        if mc is None:
            self.ignored += 1
            return None
        if is_remote:
            self.errors["remote_frame"] += 1
            return None
        if is_fd and not mc.is_fd:
            self.errors["fd"] += 1
            return None
        r = mc.decode_checked(data)
        if type(r) is int:
            self.errors[_CODE_KIND[r]] += 1
            return None
        self.decoded += 1
        return mc, r
