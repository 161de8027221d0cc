"""brakesense replay: same pipeline as the service, every input format, damaged files, many files,
playback."""

import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest
from simcache import simulated

from brakesense.commands.replay import expand_inputs, replay_many
from brakesense.io.mcap_log import iter_records, read_truth
from brakesense.io.read_report import ReadReport
from brakesense.io.recorder import McapRecorder, iter_messages
from brakesense.replay.job import ReplayOptions, replay_file
from brakesense.replay.recover import recover
from brakesense.service.config import load_config
from brakesense.sim.io import write_mcap
from brakesense.sim.traffic import sensor_frames, write_traffic

RUN = {
    "duration_s": 6.0,
    "stop_after_halt_s": 1.5,  # the mass is read at rest after the stop
    "initial_speed_kph": 60.0,
    "mass_kg": 1850.0,
    "driver": [
        {"t_s": 0.0, "action": "speed", "target_kph": 60.0},
        {"t_s": 0.5, "action": "brake", "pressure_bar": 150.0, "ramp_s": 0.15},
    ],
    "road": {"mu": 0.7},
    "sensors": {"noise": True, "seed": 4},
}


@pytest.fixture(scope="module")
def run():
    return simulated(RUN)


@pytest.fixture(scope="module")
def logs(run, tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")
    write_traffic([run], d / "run.log")
    write_mcap([run], d / "run.mcap")
    return d


def tx_frames(path: Path):
    return [(d["t_us"], d["id"], d["data"]) for _, _, d in iter_messages(path, {"/can/tx"})]


def csv_rows(path: Path):
    return path.read_text().splitlines()


def test_candump_and_simulate_mcap_give_identical_estimates(logs, tmp_path):
    a = replay_file(str(logs / "run.log"), ReplayOptions(out_dir=str(tmp_path / "a")))
    b = replay_file(str(logs / "run.mcap"), ReplayOptions(out_dir=str(tmp_path / "b")))
    assert a.frames_in == b.frames_in > 1000 and not a.damaged and not b.damaged
    assert csv_rows(tmp_path / "a" / "run.estimates.csv") == csv_rows(
        tmp_path / "b" / "run.estimates.csv"
    )
    assert tx_frames(tmp_path / "a" / "run.replay.mcap") == tx_frames(
        tmp_path / "b" / "run.replay.mcap"
    )
    # the replay MCAP has every channel the service records
    topics = {
        t for t, _, _ in iter_records(tmp_path / "a" / "run.replay.mcap", ReadReport(Path("x")))
    }
    assert {"/can/rx", "/can/tx", "/brakesense/inputs", "/brakesense/estimate"} <= topics


def test_replaying_a_service_recording_gives_exactly_what_the_service_sent(run, tmp_path):
    from brakesense.live.loop import LiveService
    from brakesense.service.frames import frame_to_message

    cfg = load_config()
    channel = "replay-equivalence"
    svc_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    tx_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    rec = McapRecorder(tmp_path / "rec", cfg.record).start()
    svc = LiveService(
        cfg.with_(interface="virtual", channel=channel),
        bus=svc_bus,
        recorder=rec,
        wall_clock_stamps=False,
    )
    th = threading.Thread(target=svc.run, daemon=True)
    th.start()
    frames = sensor_frames(run, cfg)
    try:
        for f in frames:
            tx_bus.send(frame_to_message(f))
        t0 = time.monotonic()
        # a bound for a loaded machine
        while svc.received < len(frames) and time.monotonic() - t0 < 300:
            time.sleep(0.01)
        time.sleep(0.05)
    finally:
        svc.stop()
        th.join(10)
        rec.stop()
        svc_bus.shutdown()
        tx_bus.shutdown()
    recording = rec.files[0]
    replay_file(str(recording), ReplayOptions(out_dir=str(tmp_path / "replay")))
    replayed = tx_frames(tmp_path / "replay" / f"{recording.stem}.replay.mcap")
    original = tx_frames(recording)
    # status and diagnostics frames carry live-only loop/bus health; the estimate frames must match
    # bit for bit
    est = lambda rows: [r for r in rows if r[1] not in (0x3AE, 0x3AF)]  # noqa: E731
    assert len(est(original)) > 100
    assert est(replayed) == est(original)


def test_ground_truth_in_the_file_gives_the_accuracy_table_and_report(logs, tmp_path):
    truth = read_truth(logs / "run.mcap")
    assert truth is not None and truth.truth["fx_N"].shape[1] == 4
    s = replay_file(
        str(logs / "run.mcap"),
        ReplayOptions(out_dir=str(tmp_path / "o"), report_dir=str(tmp_path / "r")),
    )
    acc = s.accuracy
    assert abs(acc["mass_error_pct"]) < 1.0
    assert set(acc["wheels"]) == {"FL", "FR", "RL", "RR"}
    # Plumbing check (truth aligned with the decoded frames): a misaligned or mis-scaled truth gives
    # ~0 or negative. Accuracy itself is what `brakesense evaluate` measures on the paper's
    # scenarios.
    assert all(m["fx_corr"] > 0.6 and m["mu_mae"] < 0.1 for m in acc["wheels"].values())
    assert (tmp_path / "r" / "overview.png").stat().st_size > 20_000
    md = (tmp_path / "r" / "summary.md").read_text()
    assert "Fx correlation" in md and "mass error" in md
    assert json.loads((tmp_path / "r" / "summary.json").read_text())["frames_in"] == s.frames_in


def test_truncated_mcap_replays_up_to_the_damage_and_recovers(logs, tmp_path):
    data = (logs / "run.mcap").read_bytes()
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(data[: int(len(data) * 0.5)])  # a writer killed half way
    s = replay_file(str(cut), ReplayOptions(out_dir=str(tmp_path / "o")))
    assert s.damaged and 0 < s.frames_in
    fixed = tmp_path / "fixed.mcap"
    counts = recover(cut, fixed)
    assert counts["damaged"] and counts["messages"] > 0
    from mcap.reader import make_reader

    with fixed.open(
        "rb"
    ) as fh:  # the seeking reader needs the summary the killed writer never wrote
        summary = make_reader(fh).get_summary()
    assert sum(summary.statistics.channel_message_counts.values()) == counts["messages"]
    again = replay_file(str(fixed), ReplayOptions(out_dir=str(tmp_path / "o2")))
    assert not again.damaged and again.frames_in == s.frames_in


def test_recover_command_rejects_what_is_not_mcap(tmp_path):
    bogus = tmp_path / "x.mcap"
    bogus.write_bytes(b"hello world")
    proc = subprocess.run(
        [sys.executable, "-m", "brakesense.cli", "recover", str(bogus)],
        capture_output=True,
        text=True,
    )
    assert (
        proc.returncode == 2
        and "not an MCAP file" in proc.stderr
        and "Traceback" not in proc.stderr
    )


def test_a_folder_of_logs_runs_in_a_process_pool_with_the_same_results(logs, tmp_path):
    folder = tmp_path / "many"
    folder.mkdir()
    for i in range(3):
        shutil.copy(logs / "run.log", folder / f"drive{i}.log")
    files = expand_inputs([folder])
    assert [f.name for f in files] == ["drive0.log", "drive1.log", "drive2.log"]
    pooled = replay_many(files, ReplayOptions(out_dir=str(tmp_path / "p"), mcap=False), jobs=2)
    single = replay_file(str(files[0]), ReplayOptions(out_dir=str(tmp_path / "s"), mcap=False))
    assert [r.frames_out for r in pooled] == [single.frames_out] * 3
    for i in range(3):
        assert csv_rows(tmp_path / "p" / f"drive{i}_log" / f"drive{i}.estimates.csv") == csv_rows(
            tmp_path / "s" / "drive0.estimates.csv"
        )


def test_replay_json_summary_through_the_cli(logs, tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "brakesense.cli",
            "replay",
            str(logs / "run.log"),
            "--json",
            "--out",
            str(tmp_path / "o"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["files"][0]["frames_in"] == doc["frames_in"] > 1000
    assert doc["files"][0]["estimates"]["mass_kg"] == pytest.approx(1850.0, rel=0.01)


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["nope.log"], "no such file"),
        (["pyproject.toml"], "unknown log format"),
    ],
)
def test_replay_input_errors_are_one_line(args, fragment, tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "brakesense.cli", "replay", *args, "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        cwd=Path(__file__).parent.parent,
    )
    assert proc.returncode == 2 and fragment in proc.stderr and "Traceback" not in proc.stderr


def test_real_time_playback_keeps_order_and_timing(logs, tmp_path, player_clock):
    """`replay --to` at --speed 4: every frame goes out in order, stamped and sent at its instant in
    the log divided by 4 (a fake clock: exact, whatever the machine's load)."""
    short = tmp_path / "short.log"
    lines = [l for l in (logs / "run.log").read_text().splitlines()][:400]
    short.write_text("\n".join(lines) + "\n")
    rx = can.Bus(interface="virtual", channel="replay-play", preserve_timestamps=True)
    from brakesense.cli import main

    t0 = player_clock.now
    assert main(["replay", str(short), "--to", "virtual:replay-play", "--speed", "4"]) == 0
    got = []
    while (m := rx.recv(0.5)) is not None:
        got.append(m)
    rx.shutdown()
    stamps = [float(l.split(")")[0][1:]) for l in lines]
    assert [m.arbitration_id for m in got] == [int(l.split()[2].split("#")[0], 16) for l in lines]
    sent_at = np.array([m.timestamp for m in got]) - t0
    np.testing.assert_allclose(sent_at, (np.array(stamps) - stamps[0]) / 4, atol=1e-6)


# --- replay tells the truth (issue #18)
# ------------------------------------------------------------------
REAL = Path(__file__).resolve().parent / "data" / "real"
RAV4_LOG = REAL / "toyota_rav4_2018_highway_60s.log"


def _replay_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "brakesense.cli", "replay", *map(str, args)],
        capture_output=True,
        text=True,
    )


def _printable(text: str) -> bool:
    return text.isascii() and all(c.isprintable() or c in "\n\t" for c in text)


@pytest.mark.skipif(not RAV4_LOG.is_file(), reason="real RAV4 log not present")
def test_the_real_rav4_log_on_the_default_configuration_exits_1_in_one_line(tmp_path):
    proc = _replay_cli(RAV4_LOG, "--out", tmp_path / "o")
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 1, proc.stderr
    assert len(lines) == 1, proc.stderr
    assert "none of its 53800 frames match the inputs of configuration" in lines[0]
    assert "ESC_WheelSpeeds 0xd0" in lines[0] and "--config FILE" in lines[0]
    assert not list((tmp_path / "o").iterdir())  # no output file that looks like a result


@pytest.mark.parametrize(
    "name, content",
    [
        ("empty.log", b""),
        ("random.log", np.random.default_rng(1).bytes(100_000)),
        ("random.mcap", np.random.default_rng(2).bytes(100_000)),
    ],
)
def test_a_file_with_nothing_to_estimate_from_exits_1_in_printable_text(tmp_path, name, content):
    p = tmp_path / name
    p.write_bytes(content)
    proc = _replay_cli(p, "--out", tmp_path / "o")
    assert proc.returncode == 1 and f"{name}: no CAN frames" in proc.stderr, proc.stderr
    assert _printable(proc.stderr), proc.stderr[:300]
    assert "Traceback" not in proc.stderr


def test_a_folder_with_one_bad_file_exits_1_and_still_replays_the_good_one(logs, tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    shutil.copy(logs / "run.log", folder / "good.log")
    (folder / "bad.log").write_bytes(b"")
    proc = _replay_cli(folder, "--out", tmp_path / "o", "--no-mcap")
    assert proc.returncode == 1
    assert (
        "bad.log: no CAN frames" in proc.stderr
        and "1 of 2 files gave nothing to estimate from" in proc.stderr
    )
    assert (tmp_path / "o" / "good_log" / "good.estimates.csv").is_file()


def test_inputs_that_never_arrive_and_frames_dropped_as_bad_are_named(logs, tmp_path):
    no_vx = tmp_path / "no_vx.log"
    no_vx.write_text(
        "".join(
            line for line in (logs / "run.log").read_text().splitlines(True) if " 0D2#" not in line
        )
    )
    s = replay_file(str(no_vx), ReplayOptions(out_dir=str(tmp_path / "a")))
    assert not s.error and any(
        "inputs never received: vx (ESC_VehicleSpeed)" in w for w in s.warnings
    ), s.warnings
    # a range that no wheel speed fits: nearly every wheel-speed frame is dropped, and the replay
    # says so
    shipped = Path(load_config().source)
    text = shipped.read_text().replace(
        'wheel_speed_FL = { message = "ESC_WheelSpeeds", signal = "WhlSpd_FL", unit = "km/h" }',
        'wheel_speed_FL = { message = "ESC_WheelSpeeds", signal = "WhlSpd_FL", unit = "km/h", '
        "range = [0, 1] }",
    )
    cfg_path = tmp_path / "narrow.toml"
    cfg_path.write_text(text)
    s = replay_file(
        str(logs / "run.log"), ReplayOptions(config=str(cfg_path), out_dir=str(tmp_path / "b"))
    )
    assert any(
        "input frames dropped as bad (range" in w and "check_range" in w for w in s.warnings
    ), s.warnings


def test_truth_covering_part_of_a_run_is_said_and_only_that_part_is_scored(logs, tmp_path):
    from mcap.reader import make_reader
    from mcap.writer import Writer

    src, cut = logs / "run.mcap", tmp_path / "short_truth.mcap"
    t_end_ns = 3_000_000_000  # truth and sensors end at 3 s of the 6 s run; the frames go on
    with src.open("rb") as fh, cut.open("wb") as out:
        w = Writer(out)
        w.start()
        schemas, channels = {}, {}
        for schema, channel, msg in make_reader(fh).iter_messages():
            if channel.topic.startswith("/sim/") and msg.log_time > t_end_ns:
                continue
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id], channel.metadata
                )
            w.add_message(channels[channel.id], msg.log_time, msg.data, msg.publish_time)
        w.finish()
    full = replay_file(str(src), ReplayOptions(out_dir=str(tmp_path / "f")))
    short = replay_file(str(cut), ReplayOptions(out_dir=str(tmp_path / "s")))
    assert not any("ground truth covers" in w for w in full.warnings)
    assert short.accuracy["truth_coverage"] < 0.9 and full.accuracy["truth_coverage"] >= 0.99
    assert any(
        "the ground truth covers" in w and "scored on the covered part only" in w
        for w in short.warnings
    )
    assert short.accuracy["truth_s"] == pytest.approx(3.0, abs=0.2)


def test_a_report_without_truth_has_no_truth_labels_and_no_none_cells(logs, tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    titles = []
    real_savefig = plt.Figure.savefig

    def keep_titles(fig, *a, **kw):
        titles.extend(ax.get_title() for ax in fig.axes)
        titles.extend(
            t.get_text()
            for ax in fig.axes
            for t in (ax.get_legend().get_texts() if ax.get_legend() else ())
        )
        return real_savefig(fig, *a, **kw)

    monkeypatch.setattr(plt.Figure, "savefig", keep_titles)
    s = replay_file(
        str(logs / "run.log"),
        ReplayOptions(out_dir=str(tmp_path / "o"), report_dir=str(tmp_path / "r")),
    )
    md = (tmp_path / "r" / "summary.md").read_text()
    assert "None" not in md and not s.error
    assert titles and not any("truth" in t for t in titles), titles
    assert any("vehicle speed (log)" in t for t in titles)  # the log's own speed, without truth
