"""ROS2 sqlite3 storage files (``.db3``), read with rosbags' reader."""

from __future__ import annotations

from pathlib import Path

from rosbags.interfaces import MessageDefinitionFormat
from rosbags.rosbag2 import Reader as Ros2Reader

from toolkit.session.sources.base import RosbagsSource, SourceTopic, normalise_type

__all__ = ["Sqlite3Source"]


class Sqlite3Source(RosbagsSource):
    """One ROS2 sqlite3 storage file, read directly (topic ids come from the file itself)."""

    def _open_reader(self, path: Path) -> Ros2Reader:
        return Ros2Reader(path)

    def topics(self) -> dict[str, SourceTopic]:
        out: dict[str, SourceTopic] = {}
        for conn in self._reader.connections:
            fmt = conn.msgdef.format
            d = None
            if fmt == MessageDefinitionFormat.MSG and conn.msgdef.data:
                d = (conn.msgdef.data, "msg")
            elif fmt == MessageDefinitionFormat.IDL and conn.msgdef.data:
                d = (conn.msgdef.data, "idl")
            ser = getattr(conn.ext, "serialization_format", "cdr")
            prev = out.get(conn.topic)
            count = conn.msgcount + (prev.count if prev else 0)
            out[conn.topic] = SourceTopic(normalise_type(conn.msgtype), count, ser, d)
        return out
