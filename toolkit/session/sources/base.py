"""What every storage source shares: the topic record it reports, the protocol it follows, the
ROS2-style type names it uses, and rosbags-based message iteration (ROS1 and sqlite3)."""

from __future__ import annotations

from collections.abc import Collection, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

__all__ = ["RosbagsSource", "SourceTopic", "StorageSource", "normalise_type"]


@dataclass
class SourceTopic:
    """What one storage file holds on one topic: type, message count, serialization and the message
    definition the file embeds (``(text, "msg" | "idl")``), if any."""

    msgtype: str
    count: int
    serialization: str
    definition: tuple[str, str] | None


class StorageSource(Protocol):
    """One storage file of a session."""

    path: Path
    notes: list[str]

    def topics(self) -> dict[str, SourceTopic]:
        """Topics in this file."""
        ...

    def raw_messages(self, topics: Collection[str] | None) -> Iterator[tuple[str, str, int, bytes | memoryview]]:
        """Yield ``(topic, msgtype, log_time_ns, data)`` in time order."""
        ...

    def close(self) -> None:
        """Release the file."""
        ...


def normalise_type(name: str) -> str:
    """``sensor_msgs/Image`` -> ``sensor_msgs/msg/Image`` (types keep their interface folder)."""
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


class RosbagsSource:
    """What the ROS1 and sqlite3 sources share: message iteration and closing through a rosbags reader."""

    path: Path
    notes: list[str]
    _reader: Any

    def __init__(self, path: Path) -> None:
        self.path = path
        self.notes = []
        self._reader = self._open_reader(path)
        self._reader.open()

    def _open_reader(self, path: Path) -> Any:
        """The (unopened) rosbags reader of ``path``."""
        raise NotImplementedError

    def raw_messages(self, topics: Collection[str] | None) -> Iterator[tuple[str, str, int, bytes | memoryview]]:
        conns = [c for c in self._reader.connections if topics is None or c.topic in topics]
        if not conns:
            return
        for conn, t, data in self._reader.messages(connections=conns):
            yield conn.topic, normalise_type(conn.msgtype), t, data

    def close(self) -> None:
        self._reader.close()
