"""Recordings open in Foxglove: every channel's JSON Schema is one Foxglove's parser accepts, every
message decodes against it, the timeline starts at the first data (no message at log time 0), and
the DBC that decodes the frames is attached. Read with the mcap package's own reader, not
brakesense's."""

import argparse
import json
import threading
import time
from pathlib import Path

import can
import pytest
from mcap.reader import make_reader
from simcache import simulated, straight_brake

from brakesense.commands.serve import build_service
from brakesense.estimation import ConstantFriction
from brakesense.replay.job import ReplayOptions, replay_file
from brakesense.service.codec import DBC_DIR
from brakesense.service.config import load_config
from brakesense.service.frames import frame_to_message
from brakesense.sim.io import write_mcap
from brakesense.sim.traffic import sensor_frames, write_traffic

RUN = straight_brake(mu=0.8, speed_kph=60.0, noise=True, seed=2)
_JSON_TYPES = {
    "object": dict,
    "array": list,
    "string": str,
    "boolean": bool,
    "integer": int,
    "number": (int, float),
}


def foxglove_schema_problems(schema: dict, where: str = "") -> list[str]:
    """What Foxglove's JSON Schema parser refuses (it derives a message definition from the schema):
    a type that is not one name (a list such as ["number", "null"]), an object without properties,
    an array without items."""
    problems = []
    t = schema.get("type")
    if not isinstance(t, str) or t not in _JSON_TYPES:
        return [f"{where or 'root'}: type {t!r} is not one JSON type name"]
    if t == "object":
        props = schema.get("properties")
        if not isinstance(props, dict) or not props:
            problems.append(f"{where or 'root'}: object without properties")
        else:
            for k, sub in props.items():
                problems += foxglove_schema_problems(sub, f"{where}.{k}")
    elif t == "array":
        if not isinstance(schema.get("items"), dict):
            problems.append(f"{where}: array without items")
        else:
            problems += foxglove_schema_problems(schema["items"], f"{where}[]")
    return problems


def value_problems(schema: dict, value, where: str) -> list[str]:
    """A message value against its schema; null stands for a value not available (NaN), anywhere."""
    if value is None:
        return []
    t = schema["type"]
    if not isinstance(value, _JSON_TYPES[t]) or (
        t in ("integer", "number") and isinstance(value, bool)
    ):
        return [f"{where}: {value!r} is not {t}"]
    if t == "object":
        out = []
        for k, sub in schema["properties"].items():
            if k in value:
                out += value_problems(sub, value[k], f"{where}.{k}")
        return out
    if t == "array":
        out = []
        for i, v in enumerate(value):
            out += value_problems(schema["items"], v, f"{where}[{i}]")
        return out
    return []


def _protobuf_class(schema):
    """The message class of a protobuf channel's schema, by google.protobuf from the
    FileDescriptorSet alone (what Foxglove does with it)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def check_recording(path: Path, first_data_ns: int | None = None) -> dict:
    """Every Foxglove requirement above on one file; returns its attachments by name. Protobuf
    channels: the schema's FileDescriptorSet has the message it names, and every message parses with
    google.protobuf."""
    with path.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        classes = {}
        for sch in summary.schemas.values():
            if sch.encoding == "protobuf":
                classes[sch.id] = _protobuf_class(sch)
                continue
            assert sch.encoding == "jsonschema"
            assert not foxglove_schema_problems(json.loads(sch.data)), (
                sch.name,
                foxglove_schema_problems(json.loads(sch.data)),
            )
        problems = []
        n = 0
        for schema, channel, msg in reader.iter_messages():
            if schema.id in classes:
                assert channel.message_encoding == "protobuf"
                m = classes[schema.id].FromString(msg.data)
                assert m.t_us * 1000 == msg.log_time or channel.topic.startswith("/can/"), (
                    channel.topic
                )
                n += 1
                if first_data_ns is not None:
                    assert msg.log_time >= first_data_ns, (
                        channel.topic,
                        msg.log_time,
                        first_data_ns,
                    )
                continue
            doc = json.loads(msg.data)  # strict JSON: no NaN or Infinity tokens
            problems += value_problems(json.loads(schema.data), doc, channel.topic)[:3]
            # nothing stamped before the data (a diagnostic at 0 spans 1970 to now)
            if first_data_ns is not None:
                assert msg.log_time >= first_data_ns, (channel.topic, msg.log_time, first_data_ns)
            n += 1
        assert n and not problems, problems[:10]
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    return attachments


SHIPPED_DBC = (DBC_DIR / "brakesense.dbc").read_bytes()


def test_a_simulated_mcap_opens_in_foxglove_with_its_dbc(tmp_path):
    p = tmp_path / "sim.mcap"
    write_mcap([simulated(RUN)], p)
    assert check_recording(p)["brakesense.dbc"] == SHIPPED_DBC


def test_a_replay_mcap_opens_in_foxglove_with_its_dbc(tmp_path):
    log = tmp_path / "run.log"
    write_traffic([simulated(RUN)], log)
    s = replay_file(str(log), ReplayOptions(out_dir=str(tmp_path / "o")))
    rec = Path(next(o for o in s.outputs if o.endswith(".mcap")))
    assert check_recording(rec)["brakesense.dbc"] == SHIPPED_DBC


def test_a_live_serve_recording_opens_in_foxglove_with_its_timeline_at_the_first_frame(tmp_path):
    """What `brakesense serve --record` writes, fed wall-clock stamped frames on a virtual bus: the
    timeline starts at the first frame (diagnostics and events before it are not stamped 1970)."""
    cfg = load_config()
    frames = [f for f in sensor_frames(simulated(RUN), cfg) if f.t_us < 1_500_000]
    args = argparse.Namespace(
        config="c_class_can",
        interface="virtual",
        channel="fox-live",
        record=tmp_path / "rec",
        realtime=False,
        rt_priority=50,
        friction_model=None,
        listen_only=False,
        duration=None,
        wait=False,
    )
    svc = build_service(args, ann=ConstantFriction(0.8))
    svc.recorder.start()
    th = threading.Thread(target=svc.run, daemon=True)
    th.start()
    bus = can.Bus(interface="virtual", channel="fox-live", preserve_timestamps=True)
    time.sleep(1.3)  # at least one housekeeping second before the first frame
    t0, f0 = time.time(), frames[0].t_us
    first_ns = None
    try:
        for f in frames:
            while (f.t_us - f0) * 1e-6 > time.time() - t0:
                time.sleep(0.0005)
            m = frame_to_message(f)
            m.timestamp = time.time()
            first_ns = first_ns or int(round(m.timestamp * 1e6)) * 1000
            bus.send(m)
        deadline = time.monotonic() + 60
        while svc.received < len(frames) and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        svc.stop()
        th.join(10)
        svc.recorder.stop()
        bus.shutdown()
    rec = svc.recorder.files[0]
    assert check_recording(rec, first_data_ns=first_ns)["brakesense.dbc"] == SHIPPED_DBC


@pytest.mark.parametrize(
    "bad", [{"type": ["number", "null"]}, {"type": "object"}, {"type": "array"}]
)
def test_the_schema_check_refuses_what_foxglove_refuses(bad):
    assert foxglove_schema_problems({"type": "object", "properties": {"x": bad}})
