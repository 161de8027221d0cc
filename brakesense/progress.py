"""Progress of long jobs: a tqdm bar on a terminal, plain log lines anywhere else (a redirected log,
systemd, CI), never bar redraws in a file."""

from __future__ import annotations

import logging
import sys
import time

log = logging.getLogger("brakesense.progress")
LINE_EVERY_S = 10.0  # a plain progress line at most this often


class _Lines:
    """tqdm's update/close/iteration subset, reporting as a log line every LINE_EVERY_S and at the
    end."""

    def __init__(
        self, iterable=None, total: int | None = None, desc: str = "", unit: str = "it"
    ) -> None:
        self.iterable = iterable
        self.total = (
            total
            if total is not None
            else (len(iterable) if hasattr(iterable, "__len__") else None)
        )
        self.desc, self.unit = desc, unit
        self.n = 0
        self.t0 = self.last = time.monotonic()
        self.closed = False

    def __iter__(self):
        for x in self.iterable:
            yield x
            self.update(1)
        self.close()

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if now - self.last >= LINE_EVERY_S:
            self.last = now
            self._line(now)

    def _line(self, now: float) -> None:
        rate = self.n / max(now - self.t0, 1e-9)
        if self.total:
            left = (self.total - self.n) / rate if rate > 0 else float("nan")
            log.info(
                "%s: %d/%d %s (%.0f %%), %.0f s, about %.0f s left",
                self.desc,
                self.n,
                self.total,
                self.unit,
                100.0 * self.n / self.total,
                now - self.t0,
                left,
            )
        else:
            log.info("%s: %d %s, %.0f s", self.desc, self.n, self.unit, now - self.t0)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            if time.monotonic() - self.t0 >= LINE_EVERY_S:  # a short job needs no closing line
                log.info(
                    "%s: done, %d %s in %.0f s",
                    self.desc,
                    self.n,
                    self.unit,
                    time.monotonic() - self.t0,
                )


def bar(
    iterable=None, total: int | None = None, desc: str = "", unit: str = "it", enabled: bool = True
):
    """tqdm on a terminal (stderr), plain lines otherwise; with ``enabled`` False, silent."""
    if not enabled:

        class _Null(_Lines):
            def _line(self, now: float) -> None: ...

            def close(self) -> None:
                self.closed = True

        return _Null(iterable, total, desc, unit)
    if sys.stderr.isatty():
        from tqdm import tqdm

        return tqdm(iterable, total=total, desc=desc, unit=unit, mininterval=0.5)
    return _Lines(iterable, total, desc, unit)
