"""`brakesense serve --foxglove`: a real WebSocket client speaking Foxglove's protocol (the
websockets package, not the SDK) connects, reads the channel advertisements, subscribes and decodes
the estimates; the shipped layout's paths all exist in the channels' schemas."""

import argparse
import asyncio
import json
import re
import struct
import threading
import time
from pathlib import Path

import can
import pytest

pytest.importorskip("foxglove")
websockets = pytest.importorskip("websockets")

from simcache import simulated, straight_brake

from brakesense.commands.serve import build_service
from brakesense.errors import ConfigError
from brakesense.estimation import ConstantFriction
from brakesense.io.foxglove_live import parse_address
from brakesense.io.recorder import CHANNELS
from brakesense.service.config import load_config
from brakesense.service.frames import frame_to_message
from brakesense.sim.traffic import sensor_frames

LAYOUT = Path(__file__).resolve().parent.parent / "foxglove" / "brakesense.json"
# what foxglove-sdk's server speaks (the foxglove.websocket.v1 wire format)
SUBPROTOCOL = "foxglove.sdk.v1"
OP_MESSAGE_DATA = 1


async def _subscribe_and_read(
    port: int, topics: list[str], want: int, timeout: float = 60.0
) -> dict:
    """Connect, wait for the topics' advertisements, subscribe, collect ``want`` messages per
    topic."""
    got: dict[str, list] = {t: [] for t in topics}
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL]) as ws:
        channels: dict[str, dict] = {}
        end = time.monotonic() + timeout
        while not all(t in channels for t in topics):
            msg = json.loads(await asyncio.wait_for(ws.recv(), max(0.1, end - time.monotonic())))
            if msg["op"] == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
        subs = {i + 1: topic for i, topic in enumerate(topics)}
        await ws.send(
            json.dumps(
                {
                    "op": "subscribe",
                    "subscriptions": [
                        {"id": sid, "channelId": channels[t]["id"]} for sid, t in subs.items()
                    ],
                }
            )
        )
        while any(len(v) < want for v in got.values()):
            data = await asyncio.wait_for(ws.recv(), max(0.1, end - time.monotonic()))
            if isinstance(data, bytes) and data[0] == OP_MESSAGE_DATA:
                sid, log_time = struct.unpack_from("<IQ", data, 1)
                got[subs[sid]].append((log_time, json.loads(data[13:])))
    return {"channels": channels, "messages": got}


def test_serve_streams_estimates_inputs_and_health_to_a_foxglove_websocket_client():
    cfg = load_config()
    frames = [
        f
        for f in sensor_frames(simulated(straight_brake(speed_kph=60.0)), cfg)
        if f.t_us < 2_500_000
    ]
    args = argparse.Namespace(
        config="c_class_can",
        interface="virtual",
        channel="fox-ws",
        record=None,
        realtime=False,
        rt_priority=50,
        friction_model=None,
        listen_only=False,
        duration=None,
        wait=False,
        foxglove="127.0.0.1:0",
    )
    svc = build_service(args, ann=ConstantFriction(0.8))
    th = threading.Thread(target=svc.run, daemon=True)
    th.start()
    bus = can.Bus(interface="virtual", channel="fox-ws", preserve_timestamps=True)
    result: dict = {}
    topics = ["/brakesense/estimate", "/brakesense/inputs", "/brakesense/health"]
    client = threading.Thread(
        target=lambda: result.update(
            asyncio.run(_subscribe_and_read(svc.foxglove.port, topics, want=2))
        ),
        daemon=True,
    )
    client.start()
    try:
        time.sleep(0.5)  # the client subscribes before the traffic
        t0, f0 = time.time(), frames[0].t_us
        for f in frames:
            while (f.t_us - f0) * 1e-6 > time.time() - t0:
                time.sleep(0.0005)
            m = frame_to_message(f)
            m.timestamp = time.time()
            bus.send(m)
        client.join(60)
    finally:
        svc.stop()
        th.join(10)
        svc.foxglove.stop()
        bus.shutdown()
    assert result, "the client received nothing"
    for topic in topics:
        ch = result["channels"][topic]
        kind = next(k for k, (t, _) in CHANNELS.items() if t == topic)
        assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
        # the recording's schema, as advertised
        assert json.loads(ch["schema"]) == CHANNELS[kind][1]
    est = [d for _, d in result["messages"]["/brakesense/estimate"]]
    assert all(
        set(d) >= {"state_name", "mass_kg", "fx_N", "mu", "fz_N", "input_faults"} for d in est
    )
    log_times = [t for t, _ in result["messages"]["/brakesense/estimate"]]
    # data time: the frames' wall-clock stamps
    assert all(abs(t * 1e-9 - time.time()) < 120 for t in log_times)
    assert result["messages"]["/brakesense/health"][0][1]["state"] in (
        "INIT",
        "RUNNING",
        "DEGRADED",
    )
    assert svc.foxglove.sent > 0 and svc.foxglove.dropped == 0


def _schema_has(schema: dict, path: str) -> bool:
    node = schema
    for part in re.findall(r"\.?([A-Za-z_]\w*)(\[\d+\])?", path):
        name, index = part
        props = node.get("properties", {})
        if name not in props:
            return False
        node = props[name]
        if index:
            if node.get("type") != "array":
                return False
            node = node["items"]
    return True


def _layout_paths(node) -> list[str]:
    if isinstance(node, dict):
        out = (
            [node["value"]]
            if isinstance(node.get("value"), str) and node["value"].startswith("/")
            else []
        )
        return out + [p for v in node.values() for p in _layout_paths(v)]
    if isinstance(node, list):
        return [p for v in node for p in _layout_paths(v)]
    return []


def test_the_shipped_layout_plots_fields_the_channels_have():
    """In both encodings: the JSON Schemas (live, JSON recordings) and the protobuf messages
    (recordings)."""
    from brakesense.io.recorder import PB_MESSAGES
    from brakesense.io.records_pb import MESSAGES

    paths = _layout_paths(json.loads(LAYOUT.read_text()))
    schemas = {topic: schema for topic, schema in CHANNELS.values()}
    pb_fields = {
        CHANNELS[k][0]: {name for name, _ in MESSAGES[m.rpartition(".")[2]]}
        for k, m in PB_MESSAGES.items()
    }
    assert len(paths) >= 15
    for p in paths:
        topic, _, field = p.partition(".")
        assert topic in schemas and _schema_has(schemas[topic], field), p
        if topic in pb_fields:
            assert re.match(r"[A-Za-z_]\w*", field)[0] in pb_fields[topic], p


def test_the_shipped_layout_is_what_the_tool_writes():
    import importlib.util

    tool = LAYOUT.parent.parent / "tools" / "foxglove_layout.py"
    spec = importlib.util.spec_from_file_location("foxglove_layout", tool)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.layout().to_json() + "\n" == LAYOUT.read_text()


@pytest.mark.parametrize(
    "spec, expect", [("8765", ("127.0.0.1", 8765)), ("0.0.0.0:9000", ("0.0.0.0", 9000))]
)
def test_foxglove_address(spec, expect):
    assert parse_address(spec) == expect


def test_a_bad_foxglove_address_is_one_line():
    with pytest.raises(ConfigError, match=r"give \[HOST:\]PORT"):
        parse_address("localhost")


def test_replay_streams_a_log_to_a_foxglove_client_at_its_speed(tmp_path):
    from brakesense.commands.replay import add_arguments, run
    from brakesense.sim.traffic import write_traffic

    log = tmp_path / "run.log"
    write_traffic([simulated(straight_brake(speed_kph=50.0))], log)
    p = argparse.ArgumentParser()
    add_arguments(p)
    args = p.parse_args(
        [str(log), "--out", str(tmp_path / "o"), "--foxglove", "127.0.0.1:0", "--speed", "4"]
    )
    result: dict = {}
    from brakesense.io import foxglove_live

    started = threading.Event()
    real_init = foxglove_live.FoxgloveLive.__init__

    def spy_init(self, *a, **kw):
        real_init(self, *a, **kw)
        result["port"] = self.port
        started.set()

    foxglove_live.FoxgloveLive.__init__ = spy_init
    try:
        th = threading.Thread(target=lambda: result.update(rc=run(args)), daemon=True)
        t0 = time.monotonic()
        th.start()
        assert started.wait(30)
        got = asyncio.run(_subscribe_and_read(result["port"], ["/brakesense/estimate"], want=20))
        th.join(120)
    finally:
        foxglove_live.FoxgloveLive.__init__ = real_init
    assert result["rc"] == 0
    est = [d for _, d in got["messages"]["/brakesense/estimate"]]
    assert len(est) >= 20 and all("fx_N" in d for d in est)
    from brakesense.io.logs import read_frames

    ts = [f.t_us for f in read_frames(log)]
    data_s = (ts[-1] - ts[0]) * 1e-6
    took = time.monotonic() - t0
    # paced at 4x: not as fast as it can
    assert data_s / 4 * 0.9 <= took < data_s / 4 + 30, (
        took,
        data_s,
    )
