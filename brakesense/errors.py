"""The errors a user can fix: each message names the file or key and the fix.

The command line prints these as one line and exits 2 (:func:`brakesense.cli.main`); anything else
is a bug and keeps its traceback.
"""


class ConfigError(ValueError):
    """A configuration value that cannot be used; the message names the key and the fix."""


class TireFileError(ValueError):
    """A .tir file that cannot be used."""


class TireMapError(ValueError):
    """A tire-map file that is missing, unreadable or malformed; the message says what and how to
    fix it."""


class FrictionModelError(ValueError):
    """A friction model file that cannot be used; the message says what is wrong and how to fix
    it."""


class FrictionModelNotFound(FrictionModelError, FileNotFoundError):
    """No friction model at the given path."""


USER_ERRORS = (ConfigError, TireFileError, TireMapError, FrictionModelError)
