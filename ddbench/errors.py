"""User-facing errors: the CLI prints ``error: str(err)`` as one line (no traceback; ``--debug`` shows it)
and exits with the error's ``exit_code``.

Exit codes of ``ddbench`` (``ddbench.cli.main``):

* 0 — done; 1 — a check found a difference or a failure (``report readme --check``, ``check model``);
* 2 — bad input (:class:`UserError`: an unknown name, a missing file, a malformed config, a value out of
  range; also a second run into an ``--out`` another live run holds, :mod:`ddbench.lock`);
* 3 — the run finished but every flight in it failed (:class:`RunFailedError`; the records are kept);
* 4 — out of disk space (:class:`DiskFullError`: the path and the bytes needed; nothing stored is lost —
  every file is written to a temporary name and renamed, :mod:`ddbench.io`);
* 130 — interrupted (Ctrl-C / SIGINT): one line saying what was kept and how to resume.
"""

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


class RunFailedError(UserError):
    """Every flight of a run failed: the first failure's message, and where the records are kept."""

    exit_code = 3


class DiskFullError(UserError):
    """A write ran out of disk space (ENOSPC / EDQUOT): names the path and the bytes it needed."""

    exit_code = 4
