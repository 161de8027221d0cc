"""Opening the CAN bus as python-can users expect (the I/O boundary: everything above sees a
``can.BusABC``).

Interface and channel, first match wins: the command line (``-i/--interface``, ``-c/--channel``),
the service configuration's ``[can]`` table, python-can's own configuration (``CAN_INTERFACE`` /
``CAN_CHANNEL`` / ``CAN_BITRATE`` in the environment, ``~/.canrc``, ``~/.can``, ``/etc/can.conf``,
read by ``can.util.load_config``), then ``socketcan`` on ``can0``. Bus options: ``-b/--bitrate``,
``--fd``, ``--data-bitrate`` and ``--bus-kwargs KEY=VALUE ...`` (python-can's keyword arguments of
that interface, values read as Python literals), each also a ``[can]`` key (``bitrate``, ``fd``,
``data_bitrate``, ``[can.bus_kwargs]``).

A bus that does not open is one line naming the fix: an unknown interface lists python-can's
interfaces; a kernel without SocketCAN (``EAFNOSUPPORT``, errno 97) says so and what to use instead.
"""

from __future__ import annotations

import argparse
import ast
import errno
import logging
import time
from dataclasses import dataclass

from brakesense.errors import ConfigError
from brakesense.service.frames import frame_to_message

log = logging.getLogger(__name__)

DEFAULT_INTERFACE = "socketcan"
DEFAULT_CHANNEL = "can0"


@dataclass(frozen=True)
class BusChoice:
    """Where the bus comes from: interface, channel, the options for ``can.Bus`` and which source
    said so."""

    interface: str
    channel: str
    kwargs: tuple[tuple[str, object], ...] = ()
    source: str = "default"


def python_can_defaults() -> dict:
    """Interface, channel and bitrate from python-can's own configuration sources (empty when none
    names an interface)."""
    import can

    try:
        # load_config raises when no source names an interface: ask the sources first
        named = can.util.load_environment_config().get(
            "interface"
        ) or can.util.load_file_config().get("interface")
        if not named:
            return {}
        found = {k: v for k, v in can.util.load_config().items() if v is not None}
        if "bitrate" in found:
            found["bitrate"] = int(found["bitrate"])
    # python-can's errors for a bad file or entry (configparser's, ValueError)
    except Exception as exc:
        raise ConfigError(
            f"python-can's configuration (CAN_INTERFACE, ~/.canrc, /etc/can.conf) is not usable: "
            f"{type(exc).__name__}: {exc}; fix it or give --interface"
        ) from None
    return found


def choose_bus(
    cli_interface: str | None,
    cli_channel: str | None,
    toml_interface: str | None,
    toml_channel: str | None,
    kwargs: dict | None = None,
) -> BusChoice:
    """The interface and channel by the precedence of the module doc."""
    kw = dict(kwargs or {})
    if cli_interface or cli_channel:
        iface = cli_interface or toml_interface
        chan = cli_channel or toml_channel
        source = "command line"
    elif toml_interface or toml_channel:
        iface, chan, source = toml_interface, toml_channel, "configuration [can]"
    else:
        iface = chan = None
        source = "default"
    if iface is None:
        pc = python_can_defaults()
        if pc:
            iface = pc["interface"]
            chan = chan or pc.get("channel")
            if "bitrate" in pc and "bitrate" not in kw:
                kw["bitrate"] = pc["bitrate"]
            source = "python-can configuration"
    return BusChoice(
        iface or DEFAULT_INTERFACE, str(chan or DEFAULT_CHANNEL), tuple(sorted(kw.items())), source
    )


def parse_bus_kwargs(items: list[str] | None) -> dict:
    """``KEY=VALUE`` strings -> dict, values as Python literals where they are one (1, 0.5, True,
    'x')."""
    out: dict = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep or not key.isidentifier():
            raise ConfigError(
                f"--bus-kwargs {item!r}: give KEY=VALUE, e.g. receive_own_messages=False"
            )
        try:
            out[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key] = value
    return out


def add_bus_arguments(p: argparse.ArgumentParser) -> None:
    """python-can's usual flags (``can.logger``, ``can.player``)."""
    p.add_argument(
        "-i",
        "--interface",
        help="python-can interface, e.g. socketcan, virtual, udp_multicast, pcan "
        "(default: the configuration's [can], then python-can's own "
        "configuration, then socketcan)",
    )
    p.add_argument(
        "-c", "--channel", help="CAN channel, e.g. can0, vcan0 (default: as --interface; then can0)"
    )
    p.add_argument(
        "-b", "--bitrate", type=int, help="bit rate in bit/s, e.g. 500000 (interfaces that set it)"
    )
    p.add_argument(
        "--fd", action="store_true", default=None, help="CAN FD (interfaces that support it)"
    )
    p.add_argument("--data-bitrate", type=int, help="CAN FD data-phase bit rate in bit/s")
    p.add_argument(
        "--bus-kwargs",
        nargs="+",
        metavar="KEY=VALUE",
        help="more keyword arguments for python-can's Bus, e.g. receive_own_messages=False",
    )


def cli_bus_kwargs(args: argparse.Namespace) -> dict:
    kw = parse_bus_kwargs(getattr(args, "bus_kwargs", None))
    for name in ("bitrate", "fd", "data_bitrate"):
        v = getattr(args, name, None)
        if v is not None:
            kw[name] = v
    return kw


def open_bus(interface: str, channel: str, **kwargs):
    """python-can bus; ConfigError (one line naming the fix) when it cannot be opened."""
    import can

    if interface == "virtual":
        kwargs.setdefault("preserve_timestamps", True)
    try:
        return can.Bus(interface=interface, channel=channel, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError, TypeError) as exc:
        raise ConfigError(_open_error(interface, channel, exc)) from exc


def _open_error(interface: str, channel: str, exc: BaseException) -> str:
    import can

    where = f"cannot open CAN interface {interface}:{channel}"
    if interface not in can.VALID_INTERFACES:
        return (
            f"{where}: python-can has no interface '{interface}'; it has: "
            f"{', '.join(sorted(can.VALID_INTERFACES))}"
        )
    code = getattr(exc, "errno", None) or getattr(exc, "error_code", None)
    if interface == "socketcan" and code == errno.EAFNOSUPPORT:
        return (
            f"{where}: this kernel has no SocketCAN (socket(AF_CAN) fails with errno 97, "
            "EAFNOSUPPORT); run on a Linux with the can and vcan modules (tools/vcan-vm.sh boots "
            "one), or use --interface virtual or udp_multicast"
        )
    if interface == "socketcan" and code in (errno.ENODEV, errno.ENXIO):
        return (
            f"{where}: no such device; check `ip link show {channel}` "
            f"(a vcan: ip link add dev {channel} type vcan)"
        )
    return f"{where} ({exc}); check the interface name and that the device exists"


def parse_bus_spec(spec: str) -> tuple[str, str]:
    """``"interface:channel"`` -> (interface, channel); the channel may itself contain ':'."""
    interface, sep, channel = spec.partition(":")
    if not sep or not interface or not channel:
        raise ConfigError(
            f"bus '{spec}': use INTERFACE:CHANNEL, e.g. socketcan:can0, virtual:ch0 or "
            f"udp_multicast:239.74.163.2"
        )
    return interface, channel


def play_frames(
    frames,
    spec: str = "virtual:ch0",
    *,
    realtime: bool = True,
    speed: float = 1.0,
    bus=None,
    stop=None,
) -> int:
    """Send frames on a bus (``spec`` opened here unless ``bus`` is given). ``realtime``: paced by
    the wall clock (``speed`` x), stamped with the send time; otherwise as fast as possible, stamped
    with data time (kept by the ``virtual`` bus). ``stop``: optional ``threading.Event``. Returns
    the number of frames sent."""
    own = bus is None
    if own:
        bus = open_bus(*parse_bus_spec(spec))
    sent = errors = 0
    try:
        if frames:
            sent, errors = _send_paced(bus, frames, realtime, speed, stop)
    finally:
        if own:
            bus.shutdown()
    if errors:
        log.warning("%d send attempts failed (bus busy)", errors)
    log.info("sent %d frames%s", sent, f" to {spec}" if own else "")
    return sent


def _send_paced(bus, frames, realtime: bool, speed: float, stop) -> tuple[int, int]:
    """(frames sent, failed send attempts); Ctrl-C ends it with the counts so far."""
    import can  # not at module level: python-can loads asammdf (and pandas) when it is installed

    sent = errors = 0
    t_first = frames[0].t_us
    wall0 = last_log = time.time()
    try:
        for f in frames:
            if stop is not None and stop.is_set():
                break
            msg = frame_to_message(f)
            if realtime:
                delay = wall0 + (f.t_us - t_first) * 1e-6 / speed - time.time()
                if delay > 0:
                    time.sleep(delay)
                msg.timestamp = time.time()
            for _attempt in range(50):
                try:
                    bus.send(msg)
                    sent += 1
                    break
                except can.CanError:  # e.g. ENOBUFS: the TX queue is full; wait a little
                    errors += 1
                    time.sleep(0.001)
            if realtime and time.time() - last_log > 5.0:
                last_log = time.time()
                log.info("sent %d frames, data time %.1f s", sent, (f.t_us - t_first) * 1e-6)
    except KeyboardInterrupt:
        log.info("interrupted after %d frames", sent)
    return sent, errors
