"""The live CAN service (``brakesense serve``, ``monitor``, ``demo``).

``codec`` (DBC -> generated decoders/encoders, E2E CRC), ``config`` (vehicle + signal mapping TOML),
``frames`` (the frame record), ``core`` (input aggregation, 1 ms data-time ticks, estimate frames;
also
:func:`~brakesense.service.core.run_frames` for offline replay), ``outputs`` (estimate/status frame
encoding and decoding), ``recorder`` (MCAP in a background thread), ``live`` (the receive/send
loop), ``health`` (bus state from error frames, fault episodes logged once, kernel drop counters),
``systemd`` (sd_notify, watchdog, SCHED_FIFO), ``cli`` / ``monitor`` / ``demo`` (the commands). What
the service does in each failure mode: ``docs/failure-modes.md``.
"""
