"""Opening the bus as python-can users expect: -i/-c/-b/--fd/--data-bitrate/--bus-kwargs, the [can]
keys, python-can's own configuration sources, and errors that name the fix."""

import argparse
import errno
import tomllib

import can
import pytest

from brakesense.commands.serve import build_service
from brakesense.errors import ConfigError
from brakesense.io.bus import (
    add_bus_arguments,
    choose_bus,
    cli_bus_kwargs,
    open_bus,
    parse_bus_kwargs,
)
from brakesense.service.config import (
    DEFAULT_CONFIG,
    config_from_dict,
    load_config,
    resolve_config_path,
)


@pytest.fixture
def no_python_can_config(monkeypatch, tmp_path):
    """No CAN_* variables and a home without ~/.canrc (the machine's /etc/can.conf is not there
    either)."""
    for k in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setattr(
        can.util, "CONFIG_FILES", [str(tmp_path / "etc-can.conf"), "~/.canrc"], raising=False
    )


def _cfg(can_table: dict | None = None):
    path = resolve_config_path(DEFAULT_CONFIG)
    data = tomllib.loads(path.read_text())
    data["can"].update(can_table or {})
    return config_from_dict(data, str(path), path.parent)


def test_precedence_command_line_then_configuration_then_python_can_then_default(
    no_python_can_config, monkeypatch
):
    assert choose_bus(None, None, None, None).interface == "socketcan"  # nothing anywhere
    assert choose_bus(None, None, None, None).channel == "can0"
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "envch")
    monkeypatch.setenv("CAN_BITRATE", "250000")
    c = choose_bus(None, None, None, None)
    assert (c.interface, c.channel, dict(c.kwargs), c.source) == (
        "virtual",
        "envch",
        {"bitrate": 250000},
        "python-can configuration",
    )
    c = choose_bus(None, None, "udp_multicast", "239.0.0.1")
    assert (c.interface, c.channel, c.source) == (
        "udp_multicast",
        "239.0.0.1",
        "configuration [can]",
    )
    c = choose_bus("socketcan", "vcan0", "udp_multicast", "239.0.0.1")
    assert (c.interface, c.channel, c.source) == ("socketcan", "vcan0", "command line")


def test_canrc_file_is_read_like_python_can_does(no_python_can_config, tmp_path):
    (tmp_path / ".canrc").write_text("[default]\ninterface = virtual\nchannel = fromrc\n")
    c = choose_bus(None, None, None, None)
    assert (c.interface, c.channel) == ("virtual", "fromrc")


def test_serve_takes_python_can_configuration_when_nothing_else_names_the_bus(
    no_python_can_config, monkeypatch
):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "from-env")
    p = argparse.ArgumentParser()
    add_bus_arguments(p)
    args = p.parse_args([])
    for k, v in dict(
        config="c_class_can",
        record=None,
        realtime=False,
        rt_priority=50,
        friction_model=None,
        listen_only=False,
        duration=None,
        wait=False,
        foxglove=None,
    ).items():
        setattr(args, k, v)
    from brakesense.estimation import ConstantFriction

    svc = build_service(args, ann=ConstantFriction(0.8))
    try:
        assert (svc.cfg.interface, svc.cfg.channel) == ("virtual", "from-env")
    finally:
        svc.bus.shutdown()


def test_python_can_flags_parse_and_go_to_the_bus():
    p = argparse.ArgumentParser()
    add_bus_arguments(p)
    args = p.parse_args(
        [
            "-i",
            "virtual",
            "-c",
            "x",
            "-b",
            "500000",
            "--fd",
            "--data-bitrate",
            "2000000",
            "--bus-kwargs",
            "receive_own_messages=False",
            "app_name=brakesense",
            "sjw=4",
        ]
    )
    assert (args.interface, args.channel) == ("virtual", "x")
    assert cli_bus_kwargs(args) == {
        "bitrate": 500000,
        "fd": True,
        "data_bitrate": 2000000,
        "receive_own_messages": False,
        "app_name": "brakesense",
        "sjw": 4,
    }
    with pytest.raises(ConfigError, match="give KEY=VALUE"):
        parse_bus_kwargs(["bitrate"])


def test_can_table_keys_for_the_bus(no_python_can_config):
    cfg = _cfg({"bitrate": 500000, "fd": True, "data_bitrate": 2000000, "bus_kwargs": {"sjw": 2}})
    assert dict(cfg.bus_kwargs) == {
        "bitrate": 500000,
        "fd": True,
        "data_bitrate": 2000000,
        "sjw": 2,
    }
    # the shipped configuration leaves the bus to python-can
    assert not cfg.interface_named and not cfg.channel_named
    c = _cfg({"channel": "vcan3"})
    # python-can's CAN_INTERFACE may still name the interface
    assert c.channel_named and not c.interface_named
    with pytest.raises(ConfigError, match=r"\[can\] fd must be true or false"):
        _cfg({"fd": "yes"})
    with pytest.raises(ConfigError, match=r"\[can\] bus_kwargs must be a table"):
        _cfg({"bus_kwargs": 3})


def test_an_unknown_interface_lists_the_ones_python_can_has():
    with pytest.raises(
        ConfigError, match=r"python-can has no interface 'nosuchbus'; it has: .*socketcan.*virtual"
    ):
        open_bus("nosuchbus", "x")


def test_a_kernel_without_socketcan_is_said_in_words(monkeypatch):
    def no_af_can(**kw):
        raise OSError(errno.EAFNOSUPPORT, "Address family not supported by protocol")

    monkeypatch.setattr(can, "Bus", no_af_can)
    with pytest.raises(
        ConfigError, match=r"this kernel has no SocketCAN .* --interface virtual or udp_multicast"
    ):
        open_bus("socketcan", "can0")


def test_the_shipped_configuration_still_loads_with_its_defaults(no_python_can_config):
    cfg = load_config()
    assert (cfg.interface, cfg.channel) == ("socketcan", "can0")


def test_a_broken_python_can_configuration_is_one_line(no_python_can_config, tmp_path):
    (tmp_path / ".canrc").write_text("interface = virtual\n")  # no [default] section header
    with pytest.raises(
        ConfigError, match=r"python-can's configuration .* is not usable: MissingSectionHeaderError"
    ):
        choose_bus(None, None, None, None)


def test_the_rate_checks_frame_period_comes_from_the_dbc(no_python_can_config):
    from brakesense.service.core import estimator_config

    # ACU, SAS: 10 ms
    assert estimator_config(load_config()).signal_checks.frame_period_s == pytest.approx(0.01)
    with pytest.raises(ConfigError, match="unknown key 'frame_period_s'"):
        _cfg_with_checks({"frame_period_s": 0.05})


def _cfg_with_checks(checks):
    path = resolve_config_path(DEFAULT_CONFIG)
    data = tomllib.loads(path.read_text())
    data.setdefault("estimator", {})["checks"] = checks
    return config_from_dict(data, str(path), path.parent)
