"""ROS1 ``.bag`` files (v2.0; uncompressed, bz2 or lz4 chunks), read with rosbags' reader."""

from __future__ import annotations

import heapq
import struct
from collections.abc import Collection, Generator
from pathlib import Path
from typing import Any

from rosbags.interfaces import MessageDefinitionFormat
from rosbags.rosbag1 import Reader as Ros1Reader
from rosbags.rosbag1.reader import Header, IndexData, ReaderError, RecordType, decompressors, read_bytes, read_uint32

from toolkit.errors import SessionError
from toolkit.session.sources.base import RosbagsSource, SourceTopic, normalise_type

__all__ = ["Ros1Source"]


class _TolerantRos1Reader(Ros1Reader):  # type: ignore[misc]
    """rosbags' ROS1 reader that also reads index records whose declared data length is wrong.

    Some bags (seen in a 2010 recording) carry an IndexData record whose ``data_len`` field disagrees
    with ``count * 12``; the entries really are ``count`` long, so this reader walks by ``count`` as
    the original ROS reader does, and records what it repaired.
    """

    repairs: list[str]

    def messages(
        self, connections: Collection[Any] = (), start: int | None = None, stop: int | None = None
    ) -> Generator[tuple[Any, int, bytes], None, None]:
        """rosbags' message loop, except that in a bag of uncompressed chunks a message is read where it lies.

        rosbags reads (and copies) the whole chunk a message is in before slicing it out. For the TF
        messages of a session, read before its frames, that meant reading the whole bag: about 0.2 s
        for a 475 MB one, against a few milliseconds for the messages themselves. A bag with
        any compressed chunk still goes through rosbags' own path.
        """
        self._check_open()
        assert self.bio
        none = decompressors["none"]
        if not connections:
            connections = self.connections
        if not all(chunk.decompressor is none for chunk in self.chunks.values()):
            yield from super().messages(connections, start, stop)
            return
        connmap = {x.id: x for x in self.connections}
        for entry in heapq.merge(*(self.indexes[x.id] for x in connections)):
            if start is not None and entry.time < start:
                continue
            if stop is not None and entry.time >= stop:
                return
            chunk = self.chunks[entry.chunk_pos]
            if not 0 <= entry.offset < chunk.datasize:
                raise ReaderError("Expected to find message data.")
            self.bio.seek(chunk.datapos + entry.offset)
            while True:
                header = Header.read(self.bio)
                have = header.get_uint8("op")
                if have != RecordType.CONNECTION:
                    break
                self.bio.seek(read_uint32(self.bio), 1)
            if have != RecordType.MSGDATA:
                raise ReaderError("Expected to find message data.")
            data = read_bytes(self.bio, read_uint32(self.bio))
            if self.bio.tell() > chunk.datapos + chunk.datasize:
                raise ReaderError("Expected to find message data.")
            connection = connmap[header.get_uint32("conn")]
            if entry.time != header.get_time("time"):
                raise ReaderError("Expected to find message data.")
            yield connection, entry.time, data

    def read_index_data(self, pos: int, indexes: dict[int, list[IndexData]]) -> None:
        assert self.bio
        start = self.bio.tell()
        try:
            super().read_index_data(pos, indexes)
            return
        except AssertionError:
            if not self.index_data_header_offsets:
                raise
        self.bio.seek(start)
        head = self.bio.read(55)
        connpos, countpos = self.index_data_header_offsets
        (conn,) = struct.unpack_from("<I", head, connpos)
        (count,) = struct.unpack_from("<I", head, countpos)
        (size,) = struct.unpack_from("<I", head, 51)
        body = self.bio.read(count * 12)
        if len(body) != count * 12:
            raise SessionError(f"index record at byte {start} is truncated")
        index = indexes[conn]
        for sec, nsec, offset in struct.iter_unpack("<III", body):
            index.append(IndexData(sec * 10**9 + nsec, pos, offset))
        if not hasattr(self, "repairs"):
            self.repairs = []
        self.repairs.append(
            f"index record at byte {start} declares data_len {size} but holds {count} entries ({count * 12} bytes); read by count"
        )


class Ros1Source(RosbagsSource):
    """A ROS1 bag v2.0 (uncompressed, bz2 or lz4 chunks) read with rosbags."""

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self.notes.extend(getattr(self._reader, "repairs", []))

    def _open_reader(self, path: Path) -> _TolerantRos1Reader:
        return _TolerantRos1Reader(path)

    def topics(self) -> dict[str, SourceTopic]:
        out: dict[str, SourceTopic] = {}
        for conn in self._reader.connections:
            d = (conn.msgdef.data, "msg") if conn.msgdef.format == MessageDefinitionFormat.MSG else None
            prev = out.get(conn.topic)
            count = conn.msgcount + (prev.count if prev else 0)
            out[conn.topic] = SourceTopic(normalise_type(conn.msgtype), count, "ros1", d)
        return out
