"""Errors of the labelling layer (subclasses of :class:`toolkit.errors.SemmapError`).

Each message names the server URL, the project or the file, the cause and what to try, on one line.
The API key never appears in a message.
"""

from __future__ import annotations

from toolkit.errors import SemmapError, UsageError

__all__ = ["LabelStudioAuthError", "LabelStudioError", "LabelStudioUnreachableError", "ProjectNotFoundError"]


class LabelStudioError(SemmapError):
    """The Label Studio server answered with an error, or its answer makes no sense (exit code 1)."""


class LabelStudioUnreachableError(LabelStudioError):
    """No answer from the server: refused, timed out, DNS failure (exit code 1)."""


class LabelStudioAuthError(UsageError):
    """The API key is missing, malformed or refused (exit code 2: the command line or env was wrong)."""


class ProjectNotFoundError(UsageError):
    """``--project`` names no project on the server, or several (exit code 2)."""
