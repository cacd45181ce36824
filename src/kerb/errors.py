"""The errors a user can cause, and only those.

The command line catches :class:`KerbError` and prints its message on one line (exit 2); any
other exception is a bug in kerb and keeps its traceback.
"""

from __future__ import annotations


class KerbError(Exception):
    """A user error: bad input, a missing file or program, a run directory that cannot be used.
    The message names the problem and, where there is one, the fix."""


class ConfigError(KerbError, ValueError):
    """A malformed, unknown, duplicated or invalid configuration key or value."""


class RunDirError(KerbError, FileNotFoundError):
    """A path that is not (or no longer) a usable kerb run directory or checkpoint."""


class EnvironmentMissingError(KerbError):
    """A program or data set kerb needs is not installed (TORCS, its tracks, its headers)."""
