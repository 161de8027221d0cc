"""brakesense serve on real SocketCAN (vcan), with can-utils as independent peers.

These run inside tools/vcan-vm.sh's guest (about 20x slower than the host): they check function, not timing,
and wait generously for processes to start.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from brakesense.replay.job import ReplayOptions, replay_file
from brakesense.replay.readers import read_frames
from brakesense.service.config import load_config
from brakesense.service.outputs import OutputDecoder
from brakesense.service.recorder import iter_messages
from brakesense.sim.engine import simulate
from brakesense.sim.scenario import scenario_runs
from brakesense.sim.traffic import write_candump

pytestmark = pytest.mark.vcan

CLI = [sys.executable, "-m", "brakesense.cli"]
OUTPUT_IDS = set(OutputDecoder(load_config()).ids)  # every frame brakesense sends, from its configuration
# parked (mass), then a short braking from 50 km/h on mu 0.8
RUN = {"duration_s": 4.0, "stop_after_halt_s": 0.5, "mass_kg": 1900.0, "initial_speed_kph": 0.0,
       "driver": [{"t_s": 0.0, "action": "coast"}, {"t_s": 0.6, "action": "speed", "target_kph": 40.0},
                  {"t_s": 2.6, "action": "brake", "pressure_bar": 150.0, "ramp_s": 0.15}],
       "road": {"mu": 0.8}, "sensors": {"noise": True, "seed": 9}}
START_S = 25.0  # the emulated guest imports numpy/cantools/onnxruntime slowly


@pytest.fixture(scope="module")
def traffic_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("traffic") / "run.log"
    write_candump(simulate(scenario_runs(RUN)), path)
    return path


def start_serve(tmp_path, *extra, channel="vcan0"):
    log = (tmp_path / "serve.log").open("w")
    proc = subprocess.Popen([*CLI, "serve", "--interface", "socketcan", "--channel", channel,
                             "--record", str(tmp_path / "rec"), *extra], stdout=log, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + START_S * 2
    while time.monotonic() < deadline:
        if "receiving" in (tmp_path / "serve.log").read_text():
            return proc
        if proc.poll() is not None:
            break
        time.sleep(0.5)
    proc.kill()
    pytest.fail("serve did not start:\n" + (tmp_path / "serve.log").read_text())


def stop(proc, timeout=60):
    proc.send_signal(signal.SIGTERM)
    return proc.wait(timeout)


def start_candump(path, spec="vcan0,3A0:7F0"):
    fh = path.open("w")
    proc = subprocess.Popen(["candump", "-L", spec], stdout=fh)
    time.sleep(1.0)
    return proc


def decoded(frames):
    dec = OutputDecoder(load_config())
    return [d for d in (dec.decode(f) for f in frames) if d is not None]


def test_canplayer_in_serve_estimates_candump_out(traffic_log, tmp_path):
    serve = start_serve(tmp_path)
    dump = start_candump(tmp_path / "out.log")
    subprocess.run(["canplayer", "-I", str(traffic_log), "vcan0=can0"], check=True, timeout=120)
    time.sleep(2.0)
    assert stop(serve) == 0, (tmp_path / "serve.log").read_text()
    dump.send_signal(signal.SIGINT)
    dump.wait(10)
    captured = [f for f in read_frames(tmp_path / "out.log")]
    assert captured and {f.can_id for f in captured} <= OUTPUT_IDS
    rows = decoded(captured)
    assert all(r.crc_ok for r in rows)
    # what candump saw is exactly what the service recorded as sent (SocketCAN delivered every frame)
    recording = sorted((tmp_path / "rec").glob("*.mcap"))[0]
    sent = [(d["id"], d["data"]) for _, _, d in iter_messages(recording, {"/can/tx"})]
    assert [(f.can_id, f.data.hex()) for f in captured] == sent[: len(captured)]
    # ... and the estimates agree with an offline replay of the same log (the live data time is the kernel's
    # receive time, so ticks fall slightly differently: compare values, not bits)
    live_mass = [r.values["Mass"] for r in rows if r.name == "BS_Mass" and r.values["MassValid"] == 1]
    off = replay_file(str(traffic_log), ReplayOptions(out_dir=str(tmp_path / "replay")))
    assert live_mass and off.estimates["mass_kg"] == pytest.approx(live_mass[-1], rel=0.005)
    assert live_mass[-1] == pytest.approx(1900.0, rel=0.01)
    # replaying the service's own recording gives exactly what it sent
    again = replay_file(str(recording), ReplayOptions(out_dir=str(tmp_path / "replay2")))
    replayed = [(d["id"], d["data"]) for _, _, d in
                iter_messages(tmp_path / "replay2" / f"{recording.stem}.replay.mcap", {"/can/tx"})]
    est = lambda rows: [r for r in rows if r[0] not in (0x3AE, 0x3AF)]  # noqa: E731 (live loop/bus health)
    assert est(replayed)[: len(est(sent))] == est(sent)


def test_simulate_to_vcan_and_monitor(tmp_path):
    serve = start_serve(tmp_path)
    scen = tmp_path / "s.toml"
    scen.write_text(json_to_toml(RUN))
    mon = subprocess.Popen([*CLI, "monitor", "--interface", "socketcan", "--channel", "vcan0", "--json",
                            "--duration", "120"], stdout=subprocess.PIPE, text=True)
    time.sleep(START_S / 2)
    subprocess.run([*CLI, "simulate", str(scen), "--to", "socketcan:vcan0", "--quiet"], check=True, timeout=300)
    time.sleep(2.0)
    mon.send_signal(signal.SIGINT)
    out, _ = mon.communicate(timeout=60)
    stop(serve)
    lines = [json.loads(l) for l in out.splitlines() if l.startswith("{")]
    names = {l.get("name") for l in lines}
    assert {"BS_Mass", "BS_Mu", "BS_BrakeForce"} <= names
    masses = [l["signals"]["Mass"] for l in lines if l.get("name") == "BS_Mass" and l["signals"].get("MassValid") == 1]
    assert masses and masses[-1] == pytest.approx(1900.0, rel=0.01)


def test_kernel_filters_keep_foreign_ids_out_and_outputs_use_configured_ids(traffic_log, tmp_path):
    serve = start_serve(tmp_path)
    dump = start_candump(tmp_path / "all.log", "vcan0")
    # foreign traffic the service must never see: the kernel filters it out
    subprocess.run(["cangen", "vcan0", "-I", "555", "-L", "8", "-g", "1", "-n", "300"], check=True, timeout=120)
    subprocess.run(["canplayer", "-I", str(traffic_log), "vcan0=can0"], check=True, timeout=120)
    time.sleep(2.0)
    stop(serve)
    dump.send_signal(signal.SIGINT)
    dump.wait(10)
    recording = sorted((tmp_path / "rec").glob("*.mcap"))[0]
    rx_ids = {d["id"] for _, _, d in iter_messages(recording, {"/can/rx"})}
    assert rx_ids and 0x555 not in rx_ids
    on_bus = [f for f in read_frames(tmp_path / "all.log")]
    sent_ids = {f.can_id for f in on_bus} - {0x555} - rx_ids
    assert sent_ids == OUTPUT_IDS  # brakesense transmits only its configured IDs
    # the configured 10 ms cycle, on the data timeline the frames are sent on (the emulated guest is too slow
    # for wall-clock timing: these tests check function, benchmarks/ measure timing)
    mass_t = [d["t_us"] for _, _, d in iter_messages(recording, {"/can/tx"}) if d["id"] == 0x3A0]
    gaps = {b - a for a, b in zip(mass_t, mass_t[1:])}
    assert gaps == {10_000}


def test_interface_down_and_up_the_service_stays_and_resumes(traffic_log, tmp_path):
    serve = start_serve(tmp_path, "--wait")
    subprocess.run(["ip", "link", "set", "vcan0", "down"], check=True)
    time.sleep(3.0)
    assert serve.poll() is None, "serve exited when the interface went down"
    subprocess.run(["ip", "link", "set", "vcan0", "up"], check=True)
    time.sleep(5.0)
    dump = start_candump(tmp_path / "after.log")
    subprocess.run(["canplayer", "-I", str(traffic_log), "vcan0=can0"], check=True, timeout=120)
    time.sleep(2.0)
    assert serve.poll() is None
    stop(serve)
    dump.send_signal(signal.SIGINT)
    dump.wait(10)
    assert any(f.can_id == 0x3A0 for f in read_frames(tmp_path / "after.log")), (tmp_path / "serve.log").read_text()


def test_cangen_flood_service_keeps_working(traffic_log, tmp_path):
    serve = start_serve(tmp_path)
    flood = subprocess.Popen(["cangen", "vcan0", "-I", "0D0", "-L", "8", "-g", "0", "-n", "20000"])
    flood.wait(300)
    assert serve.poll() is None, (tmp_path / "serve.log").read_text()
    dump = start_candump(tmp_path / "after.log")
    subprocess.run(["canplayer", "-I", str(traffic_log), "vcan0=can0"], check=True, timeout=120)
    time.sleep(2.0)
    stop(serve)
    dump.send_signal(signal.SIGINT)
    dump.wait(10)
    assert any(f.can_id == 0x3A0 for f in read_frames(tmp_path / "after.log"))
    text = (tmp_path / "serve.log").read_text()
    assert "stopped" in text


def json_to_toml(d: dict) -> str:
    """The RUN dict as a scenario file (the CLI reads TOML)."""
    lines = []
    for k, v in d.items():
        if isinstance(v, (int, float)):
            lines.append(f"{k} = {v}")
    for seg in d["driver"]:
        lines.append("[[driver]]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in seg.items()]
    lines.append("[road]")
    lines.append(f"mu = {d['road']['mu']}")
    lines.append("[sensors]")
    lines.append("noise = true")
    lines.append(f"seed = {d['sensors']['seed']}")
    return "\n".join(lines) + "\n"
