"""One module per ``brakesense`` command (as cantools' ``subparsers/``).

Each has ``add_arguments(parser)`` and ``run(args) -> int``; :mod:`brakesense.cli` imports only the
chosen one."""
