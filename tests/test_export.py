"""`brakesense export`: a recording's frames through brakesense.io.logs' writers, and back through
its readers (python-can's `can/io` habit: every format written, then read)."""

import subprocess
import sys
from pathlib import Path

import pytest
from simcache import simulated, straight_brake

from brakesense.errors import ConfigError
from brakesense.io.logs import WRITABLE, is_log, read_frames
from brakesense.io.read_report import ReadReport
from brakesense.replay.export import _attached_dbcs, export, export_signals, recorded_frames
from brakesense.replay.job import ReplayOptions, replay_file
from brakesense.service.config import CONFIG_DIR
from brakesense.sim.traffic import write_traffic

RUN = straight_brake(speed_kph=50.0, noise=True, seed=5)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    write_traffic([simulated(RUN)], d / "run.log")
    return _replayed_mcap(d / "run.log", d / "o")


def _key(f):
    return f.can_id, f.data, f.is_extended


@pytest.mark.parametrize("suffix", [*WRITABLE, ".log.gz", ".asc.gz", ".csv.gz", ".trc.gz"])
def test_every_format_written_reads_back_frame_for_frame(recording, tmp_path, suffix):
    if suffix.startswith(".mf4"):
        pytest.importorskip("asammdf")
    out = tmp_path / f"drive{suffix}"
    n = export(recording, out, ("rx", "tx"))
    # an MCAP log's reader yields what the service received (/can/rx); what it sent stays on /can/tx
    want = [f for f, rx in recorded_frames(recording) if rx or suffix != ".mcap"]
    assert n == len(list(recorded_frames(recording))) > 1000 and len(want) > 1000 and is_log(out)
    report = ReadReport(out)
    got = list(read_frames(out, report))
    assert not report.damaged and not report.skipped
    assert [_key(f) for f in got] == [_key(f) for f in want]
    t0 = want[0].t_us
    for f, m in zip(got[::97], want[::97], strict=True):
        if suffix.startswith(".asc"):  # ASC stores time relative to the first frame
            assert f.t_us == pytest.approx(m.t_us - t0, abs=2)
        else:
            assert f.t_us == pytest.approx(m.t_us, abs=100 if suffix.startswith(".trc") else 2)


def test_directions_and_channel_are_kept_where_the_format_has_them(recording, tmp_path):
    import can

    out = tmp_path / "d.asc"
    export(recording, out)
    msgs = list(can.LogReader(out))
    rx = sum(1 for m in msgs if m.is_rx)
    tx = sum(1 for m in msgs if not m.is_rx)
    assert rx > 500 and tx > 100  # received sensor frames and brakesense's own estimate frames
    tx_ids = {m.arbitration_id for m in msgs if not m.is_rx}
    assert tx_ids <= set(range(0x3A0, 0x3B0))
    assert n_only(recording, tmp_path, "tx") == tx


def n_only(recording, tmp_path, kind):
    return export(recording, tmp_path / f"only-{kind}.blf", (kind,))


def test_export_errors_are_one_line(recording, tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "brakesense.cli",
            "export",
            str(recording),
            "--to",
            str(tmp_path / "x.pcap"),
        ],
        capture_output=True,
        text=True,
    )
    assert (
        r.returncode == 2
        and "unknown output format '.pcap'" in r.stderr
        and "Traceback" not in r.stderr
    )
    with pytest.raises(ConfigError, match="does not exist; create it first"):
        export(recording, tmp_path / "nope" / "x.blf")
    not_mcap = tmp_path / "x.log"
    not_mcap.write_text("(1.0) can0 123#00\n")
    with pytest.raises(ConfigError, match="not an MCAP recording"):
        export(not_mcap, tmp_path / "y.blf")
    with pytest.raises(ConfigError, match=r"unknown output format '.gz'"):
        export(recording, tmp_path / "y.blf.gz")


def test_replay_reads_gzipped_logs_and_folders_of_them(recording, tmp_path):
    out = tmp_path / "drive.log.gz"
    export(recording, out, ("rx",))
    s = replay_file(str(out), ReplayOptions(out_dir=str(tmp_path / "o"), mcap=False))
    assert not s.error and s.frames_in > 1000


def test_decoded_signals_come_out_with_the_dbc_attached_to_the_recording(recording, tmp_path):
    import csv

    from brakesense.replay.export import export_signals

    out = tmp_path / "sig.csv"
    n = export_signals(recording, out)
    rows = list(csv.DictReader(out.open()))
    assert n == len(rows) > 1000
    wheel = [r for r in rows if r["message"] == "ESC_WheelSpeeds" and r["signal"] == "WhlSpd_FL"]
    assert (
        wheel
        and all(r["dir"] == "rx" for r in wheel)
        and 30.0 < max(float(r["value"]) for r in wheel) < 60.0
    )
    # brakesense's own frames
    assert any(r["message"] == "BS_BrakeForce" and r["dir"] == "tx" for r in rows)
    r = subprocess.run(
        [sys.executable, "-m", "brakesense.cli", "export", str(recording)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "needs --to OUT" in r.stderr


def test_decoded_signals_as_parquet_equal_the_csv_rows(recording, tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    import csv

    from brakesense.replay.export import export_signals

    n_csv = export_signals(recording, tmp_path / "sig.csv")
    n_pq = export_signals(recording, tmp_path / "sig.parquet")
    table = pq.read_table(tmp_path / "sig.parquet").to_pylist()
    rows = list(csv.DictReader((tmp_path / "sig.csv").open()))
    assert n_pq == n_csv == len(table) == len(rows) > 1000
    for a, b in zip(rows, table, strict=True):
        assert (a["dir"], int(a["id"], 16), a["message"], a["signal"]) == (
            b["dir"],
            b["id"],
            b["message"],
            b["signal"],
        )
        assert float(a["t_s"]) == pytest.approx(b["t_s"], abs=1e-6) and float(
            a["value"]
        ) == pytest.approx(b["value"])
    with pytest.raises(ConfigError, match="unknown format '.xlsx'"):
        export_signals(recording, tmp_path / "sig.xlsx")


def test_an_exported_mcap_carries_the_recordings_dbcs_and_decodes_without_dbc(recording, tmp_path):
    out = tmp_path / "d.mcap"
    export(recording, out)
    dbcs = _attached_dbcs(recording)
    assert dbcs and _attached_dbcs(out) == dbcs
    rows = export_signals(out, tmp_path / "signals.csv")  # no --dbc: the attached one decodes
    assert rows == export_signals(recording, tmp_path / "signals_rec.csv") > 1000


def _replayed_mcap(log, out_dir, config: str = "c_class_can"):
    s = replay_file(str(log), ReplayOptions(config=config, out_dir=str(out_dir)))
    return next(p for p in map(Path, s.outputs) if p.suffix == ".mcap")


def test_a_compact_recording_replays_to_the_same_estimate_frames(recording, tmp_path):
    """``[record] indexes = false, estimates = false, compression_level = 9`` (README: the compact
    recording): smaller, and replaying it gives the estimate frames replaying the full one gives."""
    compact = tmp_path / "compact.toml"
    compact.write_text(
        (CONFIG_DIR / "c_class_can.toml")
        .read_text()
        .replace(
            "[record]\n", "[record]\nindexes = false\nestimates = false\ncompression_level = 9\n"
        )
    )
    full_rec = _replayed_mcap(recording, tmp_path / "full")
    compact_rec = _replayed_mcap(recording, tmp_path / "compact", str(compact))
    assert compact_rec.stat().st_size < 0.6 * full_rec.stat().st_size

    def estimate_frames(rec, name):
        again = _replayed_mcap(rec, tmp_path / name)
        return [(f.t_us, f.can_id, f.data) for f, _rx in recorded_frames(again, ("tx",))]

    frames = estimate_frames(full_rec, "full2")
    assert estimate_frames(compact_rec, "compact2") == frames and len(frames) > 100
