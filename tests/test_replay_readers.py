"""Log readers: every format python-can writes, odd but legal candump lines, and damaged files."""

import logging
from pathlib import Path

import can
import pytest

from brakesense.errors import ConfigError
from brakesense.io.logs import (
    read_frames as read_service_frames,
)
from brakesense.io.logs import (
    read_messages as read_frames,
)
from brakesense.io.read_report import ReadReport

DATA = Path(__file__).parent / "data"
RAV4 = Path(__file__).parent / "data" / "real" / "toyota_rav4_2018_highway_60s.log"


def _messages(n=200):
    out = []
    for i in range(n):
        ext = i % 7 == 0
        out.append(
            can.Message(
                timestamp=100.0 + i * 0.001,
                arbitration_id=(0x1ABCDE0 + i) if ext else 0x100 + i % 50,
                is_extended_id=ext,
                data=bytes((i + j) % 256 for j in range(i % 9)),
                channel=0,
            )
        )
    return out


def test_hand_written_candump_with_odd_lines():
    report = ReadReport(DATA / "odd_but_legal.log")
    frames = list(read_frames(DATA / "odd_but_legal.log", report))
    assert report.skipped == 0 and not report.damaged and report.comments == 2
    assert len(frames) == 10
    ext = frames[1]
    assert (
        ext.is_extended_id
        and ext.arbitration_id == 0x1ABCDEF0
        and ext.data == bytes.fromhex("DEADBEEF")
    )
    assert frames[2].dlc == 0
    assert frames[3].is_remote_frame and frames[4].is_remote_frame and frames[4].dlc == 4
    fd = frames[5]
    assert fd.is_fd and fd.bitrate_switch and len(fd.data) == 20
    assert frames[6].is_fd and frames[6].error_state_indicator
    assert frames[7].is_error_frame
    assert frames[8].channel == "vcan1"
    assert [f.timestamp for f in frames] == sorted(f.timestamp for f in frames)


def test_candump_cut_in_half_keeps_everything_before_and_warns(tmp_path, caplog):
    good = [f"({1.0 + i / 1000:.6f}) can0 123#{i % 256:02X}11" for i in range(100)]
    path = tmp_path / "cut.log"
    path.write_text("\n".join(good) + "\n(1.100000) can0 12")  # writer killed mid-line
    report = ReadReport(path)
    with caplog.at_level(logging.WARNING):
        frames = list(read_frames(path, report))
    assert len(frames) == 100 and report.damaged and report.skipped == 1
    assert "cut off" in report.problems[0]
    assert "damaged" in caplog.text


def test_garbage_lines_in_the_middle_are_skipped_not_fatal(tmp_path):
    path = tmp_path / "mixed.log"
    path.write_text(
        "(1.000000) can0 123#11\nthis is not a frame\n(1.001000) can0 123#112\n(1.002000) can0 "
        "124#22\n"
    )
    report = ReadReport(path)
    frames = list(read_frames(path, report))
    assert [f.arbitration_id for f in frames] == [0x123, 0x124]
    # prose and an odd number of hex digits (python-can alone would mis-read it)
    assert report.skipped == 2


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".trc", ".csv", ".log"])
def test_every_python_can_format_round_trips(tmp_path, suffix):
    msgs = _messages()
    path = tmp_path / f"msgs{suffix}"
    with can.Logger(path) as writer:
        for m in msgs:
            writer(m)
    frames = list(read_frames(path))
    assert len(frames) == len(msgs)
    for a, b in zip(msgs, frames):
        assert (a.arbitration_id, a.is_extended_id, bytes(a.data)) == (
            b.arbitration_id,
            b.is_extended_id,
            bytes(b.data),
        )
        # ASC and BLF store times relative to the file's start: the timeline is what must survive.
        assert b.timestamp - frames[0].timestamp == pytest.approx(
            a.timestamp - msgs[0].timestamp, abs=1e-5
        )


def test_truncated_blf_reads_up_to_the_damage(tmp_path):
    path = tmp_path / "t.blf"
    with can.Logger(path) as writer:
        for m in _messages(5000):
            writer(m)
    data = path.read_bytes()
    cut = tmp_path / "cut.blf"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    report = ReadReport(cut)
    frames = list(read_frames(cut, report))
    assert 0 < len(frames) < 5000
    assert [f.arbitration_id for f in frames] == [
        m.arbitration_id for m in _messages(5000)[: len(frames)]
    ]


def test_unknown_suffix_and_missing_file_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="unknown log format"):
        list(read_frames(Path(__file__)))
    with pytest.raises(ConfigError, match="no such file"):
        list(read_frames(tmp_path / "absent.log"))


@pytest.mark.skipif(not RAV4.is_file(), reason="shared RAV4 log not beside the checkout")
def test_real_rav4_log_reads_completely():
    report = ReadReport(RAV4)
    frames = list(read_frames(RAV4, report))
    assert len(frames) == 53800 and report.skipped == 0


def test_the_mcap_frame_pattern_follows_the_recorder_template(monkeypatch):
    """The fast MCAP frame reader's pattern is built from recorder.FRAME_TEXT; a template whose keys
    are in another order (the reader unpacks by position) is refused instead of read wrong."""
    from brakesense.io import mcap_log as mcap_frames
    from brakesense.io.recorder import frame_text
    from brakesense.service.frames import Frame

    f = Frame(123456, 0x1ABCDE0, bytes(range(8)), True, False, False, False)
    m = mcap_frames._FRAME_DOC.fullmatch(frame_text(f).encode())
    assert m is not None and m.groups()[:2] == (b"123456", str(0x1ABCDE0).encode())
    monkeypatch.setattr(
        mcap_frames, "FRAME_KEYS", ("id", "t_us", "ext", "rtr", "err", "fd", "dlc", "data")
    )
    with pytest.raises(RuntimeError, match="disagree"):
        mcap_frames._frame_pattern()


@pytest.mark.parametrize("fast_path", [True, False])
def test_a_gz_log_that_is_not_gzip_or_is_cut_off_is_damage_not_a_crash(tmp_path, fast_path):
    """A .log.gz that is random bytes reads no frames and says why; one cut off mid-stream keeps
    every line before the cut (both the service's frame reader and the python-can message
    reader)."""
    import gzip

    from brakesense.io.logs import read_frames as read_service_frames

    reader = read_service_frames if fast_path else read_frames
    text = RAV4.read_text()
    whole = gzip.compress(text.encode())
    (tmp_path / "cut.log.gz").write_bytes(whole[: len(whole) // 2])
    (tmp_path / "noise.log.gz").write_bytes(bytes(range(256)) * 40)
    cut = ReadReport(tmp_path / "cut.log.gz")
    n_cut = sum(1 for _ in reader(tmp_path / "cut.log.gz", cut))
    noise = ReadReport(tmp_path / "noise.log.gz")
    n_noise = sum(1 for _ in reader(tmp_path / "noise.log.gz", noise))
    assert (
        cut.damaged
        and 1000 < n_cut < text.count("\n")
        and "compressed stream is damaged" in cut.problems[-1]
    )
    assert noise.damaged and n_noise == 0 and "BadGzipFile" in noise.problems[-1]


@pytest.mark.parametrize(
    "suffix, exact",
    [
        (".blf", True),
        (".db", True),
        (".mcap", True),
        (".log", False),
        (".log.gz", False),
        (".asc", False),
        (".trc", False),
        (".csv", False),
    ],
)
def test_a_replay_knows_about_how_many_frames_are_coming(tmp_path, suffix, exact):
    """The progress total of a single-file replay (and so its ETA): exact where the format records a
    count, within 10 % from the file size for text logs; None for what is not a log of that
    format."""
    from brakesense.io.logs import expected_items, write_frames
    from brakesense.service.frames import frame_from_message

    msgs = _messages(3000)
    path = tmp_path / f"msgs{suffix}"
    if suffix == ".mcap":
        write_frames(path, [frame_from_message(m) for m in msgs])
    else:
        with can.Logger(path) as writer:
            for m in msgs:
                writer(m)
    n = sum(1 for _ in read_service_frames(path))
    # python-can's SqliteWriter returns from stop() before its thread wrote everything (see
    # replay/export.py)
    assert n == len(msgs) or (suffix == ".db" and n > 100)
    got = expected_items(path)
    assert got == n if exact else abs(got - n) <= 0.1 * n, (got, n)
    (tmp_path / f"noise{suffix}").write_bytes(b"\x00\xff" * 100)
    # nothing to count: no claim
    assert expected_items(tmp_path / f"noise{suffix}") in (
        None,
        0,
        1,
        2,
    )
