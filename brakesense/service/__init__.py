"""The service core: CAN frames in, 1 ms ticks of data time, estimate frames out; no I/O.

``codec`` (DBC -> generated decoders/encoders, E2E CRC), ``config`` (vehicle + signal mapping TOML),
``frames`` (the frame record), ``core`` (input aggregation, 1 ms data-time ticks, estimate frames;
also :func:`~brakesense.service.core.run_frames` for offline replay), ``outputs`` (estimate/status
frame encoding and decoding), ``health`` (bus state from error frames, fault episodes logged once,
kernel drop counters). The bus, the recorder and systemd are :mod:`brakesense.io`; the live loop,
the monitor and the demo :mod:`brakesense.live`. What the service does in each failure mode:
``docs/failure-modes.md``.
"""
