"""The running service's estimates, inputs and health, live in Foxglove (``serve --foxglove
[HOST:]PORT``).

Foxglove's WebSocket protocol through the maintained implementation, the ``foxglove-sdk`` package
(optional extra ``foxglove``; ``tools/setup.sh`` installs it). Open Foxglove, "Open connection",
Foxglove WebSocket, ``ws://HOST:PORT``, and the shipped layout ``foxglove/brakesense.json`` (Fx, mu
and Fz per wheel, mass, mode, input faults, bus health). The channels are the recording's, with the
same JSON Schemas and JSON documents (``brakesense.io.recorder``), stamped with data time:

* ``/brakesense/estimate`` and ``/brakesense/inputs``: every ``every_ms`` of data time (default the
  output cycle, 10 ms; a 1 kHz stream of JSON would load a viewer for nothing);
* ``/brakesense/health``: once a second.

The loop thread only copies a tick's values into a bounded queue (dropped and counted when full: the
loop never waits for a viewer); a thread of its own encodes and hands them to the server, which
sends them to the clients that subscribed.
"""

from __future__ import annotations

import logging
import threading
from collections import deque

from brakesense.errors import ConfigError
from brakesense.io.recorder import CHANNELS, record_text
from brakesense.service.core import estimate_record, input_record

log = logging.getLogger(__name__)

LIVE_KINDS = ("est", "in", "health")
DEFAULT_PORT = 8765  # Foxglove's own default


def parse_address(spec: str) -> tuple[str, int]:
    """``[HOST:]PORT`` -> (host, port); HOST defaults to 127.0.0.1 (0.0.0.0: every interface)."""
    host, _, port = spec.rpartition(":")
    try:
        p = int(port)
    except ValueError:
        raise ConfigError(
            f"--foxglove {spec!r}: give [HOST:]PORT, e.g. 8765 or 0.0.0.0:8765"
        ) from None
    if not 0 <= p <= 65535:
        raise ConfigError(f"--foxglove {spec!r}: port must be 0..65535")
    return host or "127.0.0.1", p


class FoxgloveLive:
    """A Foxglove WebSocket server with the service's channels; :meth:`tick` is the core's tick
    sink."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        every_ms: float = 10.0,
        tick_us: int = 1000,
        queue_size: int = 20_000,
    ) -> None:
        try:
            import foxglove
        except ImportError:
            raise ConfigError(
                "--foxglove needs the foxglove-sdk package: pip install 'brakesense[foxglove]' "
                "(tools/setup.sh installs it)"
            ) from None
        # its own: nothing else in the process logs to these channels
        self._ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(
                name="brakesense", host=host, port=port, context=self._ctx
            )
        except Exception as exc:  # the SDK's own error type for a busy port
            raise ConfigError(
                f"--foxglove {host}:{port}: cannot listen ({exc}); choose another port"
            ) from None
        self.port = self.server.port
        self.host = host
        self._channels = {
            kind: foxglove.Channel(
                CHANNELS[kind][0],
                schema=CHANNELS[kind][1],
                message_encoding="json",
                context=self._ctx,
            )
            for kind in LIVE_KINDS
        }
        self._every = max(1, int(round(every_ms * 1000 / tick_us)))
        self._n = 0
        self._core = None
        self._q: deque = deque(maxlen=queue_size)
        self.sent = 0
        self.dropped = 0
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="foxglove-live", daemon=True)
        self._thread.start()
        log.info(
            "Foxglove: ws://%s:%d (Open connection > Foxglove WebSocket; layout "
            "foxglove/brakesense.json)",
            host,
            self.port,
        )

    # --- loop side
    # ----------------------------------------------------------------------------------
    def attach(self, core) -> None:
        """Publish ``core``'s ticks (its tick sink) and read its stale mask."""
        self._core = core
        core.set_tick_sink(self.tick)

    def tick(self, t_us: int, s, e) -> None:
        n = self._n = self._n + 1
        if n % self._every:
            return
        self._put(estimate_record(t_us, e))
        self._put(input_record(t_us, s, self._core.stale_mask if self._core is not None else 0))

    def health(self, t_us: int, d: dict) -> None:
        self._put(("health", t_us, d))

    def _put(self, rec: tuple) -> None:
        if len(self._q) == self._q.maxlen:
            self.dropped += 1  # the oldest goes: a viewer wants the present
        self._q.append(rec)
        self._wake.set()

    # --- its own thread
    # -----------------------------------------------------------------------------
    def _run(self) -> None:
        q = self._q
        while not self._stop.is_set():
            self._wake.wait(0.2)
            self._wake.clear()
            while q:
                rec = q.popleft()
                kind, t_us, text = record_text(rec)
                try:
                    self._channels[kind].log(text.encode(), log_time=max(0, t_us) * 1000)
                    self.sent += 1
                # a viewer's trouble never stops the service
                except Exception as exc:
                    log.debug("foxglove: %s", exc)

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(5)
        self.server.stop()
