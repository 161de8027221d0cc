"""I/O: the CAN bus (python-can), log readers and writers by suffix, the MCAP recorder, systemd and
Foxglove. Above the service core, below the applications."""
