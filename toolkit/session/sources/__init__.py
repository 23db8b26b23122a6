"""Storage sources: one module per storage format, behind one protocol and one registry.

A session (:func:`toolkit.session.reader.open_session`) reads each of its storage files through a
source: ``.bag`` (:mod:`~toolkit.session.sources.ros1`), ``.db3``
(:mod:`~toolkit.session.sources.sqlite3`) or ``.mcap`` (:mod:`~toolkit.session.sources.mcap`). A new
format is a new module with a class following :class:`StorageSource`, added to :data:`SOURCE_KINDS`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from toolkit.errors import SessionError
from toolkit.session.sources.base import SourceTopic, StorageSource, normalise_type
from toolkit.session.sources.mcap import McapSource
from toolkit.session.sources.ros1 import Ros1Source
from toolkit.session.sources.sqlite3 import Sqlite3Source

__all__ = [
    "SOURCE_KINDS",
    "McapSource",
    "Ros1Source",
    "SourceTopic",
    "Sqlite3Source",
    "StorageSource",
    "normalise_type",
    "open_source",
]

SOURCE_KINDS: dict[str, Callable[[Path], StorageSource]] = {".bag": Ros1Source, ".db3": Sqlite3Source, ".mcap": McapSource}
"""Storage readers by file suffix."""


def open_source(path: Path) -> StorageSource:
    """The source that reads storage file ``path`` (by its suffix); a :class:`SessionError` naming the
    file when it is of no known kind or cannot be opened."""
    kind = SOURCE_KINDS.get(path.suffix)
    if kind is None:
        raise SessionError(f"{path}: unknown storage file type {path.suffix!r}")
    try:
        return kind(path)
    except SessionError as err:
        msg = str(err)
        raise SessionError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from err
    except Exception as err:
        cause = str(err) or type(err).__name__
        raise SessionError(f"{path}: cannot open ({type(err).__name__}): {cause}") from err
