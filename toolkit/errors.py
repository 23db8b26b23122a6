"""The one exception hierarchy of semmap.

Every failure a user can cause ends in a subclass of :class:`SemmapError` whose message names the
file, topic or key and the cause, and says what to try. The CLI turns these into a one-line message and
an exit code: :class:`UsageError` subclasses exit 2 (the command line or config was wrong), everything
else exits 1 (the data was wrong or unreadable).
"""

from __future__ import annotations

__all__ = [
    "ConfigError",
    "DecodeError",
    "InputError",
    "RecordError",
    "SemmapError",
    "SessionError",
    "SyncError",
    "TFError",
    "UsageError",
]


class SemmapError(Exception):
    """Root of every error semmap raises on purpose.

    Attributes:
        exit_code: process exit status the CLI uses (1 = bad data, 2 = bad usage).
    """

    exit_code: int = 1


class UsageError(SemmapError):
    """The command line or a config asked for something impossible (exit code 2)."""

    exit_code = 2


class ConfigError(UsageError):
    """A config file or value is malformed, unknown or out of range."""


class InputError(SemmapError):
    """A file semmap reads (an export, a run's files, a checkpoint, a truth file, a report's inputs)
    holds values it cannot use; the message names the file, the key or index, and the value."""


class SessionError(SemmapError):
    """A session file cannot be opened or read: missing, unknown format, truncated, corrupt."""


class DecodeError(SessionError):
    """A message cannot be decoded: unknown type, unsupported encoding, inconsistent sizes.

    Attributes:
        reason: a few words that say why, the same for every message with this fault (readers count
            dropped messages by it); the message itself names the topic and the values.
    """

    def __init__(self, message: str, reason: str = "does not decode") -> None:
        super().__init__(message)
        self.reason = reason


class RecordError(DecodeError):
    """A record would hold an impossible value: a non-finite number, a zero quaternion, a non-positive
    size or resolution, arrays of the wrong shape. Raised where the record is made; the reader that
    made it adds the file, topic and message index."""

    def __init__(self, message: str, reason: str = "impossible value") -> None:
        super().__init__(message, reason)


class TFError(SemmapError):
    """A transform lookup failed: frames not connected, or the time lies outside the data."""


class SyncError(SemmapError):
    """Frames cannot be assembled from a session: a required role or topic is missing."""
