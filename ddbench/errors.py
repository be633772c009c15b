"""User-facing errors: the CLI prints ``str(err)`` as one line and exits with code 2 (no traceback)."""

from __future__ import annotations


class UserError(Exception):
    """Bad input from the user: unknown name, missing file, malformed config, out-of-range value.

    The message must name the file / field / value and what was expected, on one line.
    """

    exit_code = 2

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


class ConfigError(UserError):
    """A config file failed validation (names the file and the key path)."""


class DataError(UserError):
    """A data file (flight log, ULog, CSV, checkpoint) is malformed."""
