"""One reader and one writer per log format (brakesense.io.logs), as python-can's
``test/logformats_test.py`` does: every format written is read back frame for frame."""

import gzip

import pytest

from brakesense.errors import ConfigError
from brakesense.io.logs import GZIPPED, WRITABLE, read_frames, write_frames
from brakesense.io.read_report import ReadReport
from brakesense.service.frames import Advance, Frame

FRAMES = [
    Frame(t_us=1_000_000, can_id=0x123, data=bytes([1, 2, 3, 4, 5, 6, 7, 8])),
    Frame(t_us=1_010_000, can_id=0x1ABCDEF0, data=b"\x00\xff", is_extended=True),
    Frame(t_us=1_020_000, can_id=0x7FF, data=b""),
    Frame(t_us=1_030_500, can_id=0x3A0, data=bytes(range(8))),
    Frame(t_us=2_000_000, can_id=0x001, data=b"\x10"),
]
# what a log may also hold; a format that cannot say a flag loses it (python-can's readers)
ODD = [
    Frame(t_us=2_100_000, can_id=0x2A1, data=b"", is_remote=True),
    Frame(t_us=2_200_000, can_id=0x321, data=bytes(range(12)), is_fd=True),
    Frame(t_us=2_300_000, can_id=0, data=bytes(8), is_error=True),
]
TIME_TOL_US = {".trc": 100}  # TRC keeps 0.1 ms
# ASC stores time relative to the first frame; BLF an absolute start as a calendar date, which
# python-can reads as 0 for a data-time log that starts near the epoch (1970), so the same here
RELATIVE = {".asc", ".blf"}


def _suffixes():
    return [*WRITABLE, *(f"{s}.gz" for s in GZIPPED)]


@pytest.mark.parametrize("suffix", _suffixes())
def test_every_format_written_is_read_back_frame_for_frame(tmp_path, suffix):
    if suffix == ".mf4":
        pytest.importorskip("asammdf")
    path = tmp_path / f"log{suffix}"
    assert write_frames(path, FRAMES) == len(FRAMES)
    report = ReadReport(path)
    got = [f for f in read_frames(path, report) if not isinstance(f, Advance)]
    assert not report.damaged and not report.skipped, report.problems
    key = lambda f: (f.can_id, f.data, f.is_extended)  # noqa: E731
    assert [key(f) for f in got] == [key(f) for f in FRAMES]
    base = suffix.split(".")[1]
    t0 = FRAMES[0].t_us if f".{base}" in RELATIVE else 0
    tol = TIME_TOL_US.get(f".{base}", 1)
    for f, want in zip(got, FRAMES, strict=True):
        assert abs(f.t_us - (want.t_us - t0)) <= tol, (suffix, f.t_us, want.t_us)


def test_gzipped_text_logs_are_gzip_files(tmp_path):
    path = tmp_path / "log.log.gz"
    write_frames(path, FRAMES)
    assert gzip.decompress(path.read_bytes()).decode().startswith("(1.000000) can0 123#")


def test_an_unknown_suffix_or_a_missing_folder_is_one_line(tmp_path):
    with pytest.raises(ConfigError, match="unknown output format '.xyz'; use one of .log"):
        write_frames(tmp_path / "log.xyz", FRAMES)
    with pytest.raises(ConfigError, match="does not exist; create it first"):
        write_frames(tmp_path / "nowhere" / "log.log", FRAMES)
    with pytest.raises(ConfigError, match="unknown output format"):
        write_frames(tmp_path / "log.blf.gz", FRAMES)  # binary formats are not gzipped


@pytest.mark.parametrize("suffix", _suffixes())
def test_remote_fd_and_error_frames_survive_where_the_format_has_them(tmp_path, suffix):
    if suffix == ".mf4":
        pytest.importorskip("asammdf")
    path = tmp_path / f"odd{suffix}"
    write_frames(path, FRAMES + ODD)
    got = [f for f in read_frames(path) if not isinstance(f, Advance)]
    if suffix.startswith(".trc"):  # python-can's TRC writer drops these three kinds (and warns)
        assert len(got) == len(FRAMES)
        return
    odd = got[len(FRAMES) :]
    fd = not suffix.startswith(".csv")  # python-can's CSV has no FD column: the 12 bytes, classic
    assert [(f.is_remote, f.is_fd, f.is_error) for f in odd] == [
        (True, False, False),
        (False, fd, False),
        (False, False, True),
    ], suffix
    assert odd[1].data == ODD[1].data  # 12 bytes of CAN FD


def test_a_candump_log_marks_what_brakesense_sent(tmp_path):
    import can

    from brakesense.io.logs import open_writer

    path = tmp_path / "dir.log"
    w = open_writer(path)
    w.write(FRAMES[0])
    w.write(FRAMES[3], rx=False)
    w.close()
    lines = path.read_text().splitlines()
    assert lines[0] == "(1.000000) can0 123#0102030405060708"  # as candump writes it
    assert lines[1].endswith(" T")
    assert [m.is_rx for m in can.LogReader(path)] == [True, False]
