"""MCAP files (ROS1 or ROS2 profile), bare or inside a ROS2 bag folder, read with the ``mcap`` library."""

from __future__ import annotations

from collections.abc import Collection, Iterator
from pathlib import Path
from typing import Any

from toolkit.errors import SessionError
from toolkit.session.sources.base import SourceTopic, normalise_type

__all__ = ["McapSource"]


class McapSource:
    """One MCAP file (ros1 or ros2 profile), read with the ``mcap`` library.

    With an intact summary section, messages come through its index in log-time order. Without one
    (or when it cannot be read: zeroed, bit-flipped), the data section is scanned record by record up
    to its end; messages then come in file order, and messages on channels the file never defines
    are counted and reported, not decoded. Chunk CRCs are checked: a damaged chunk ends the read
    with an error naming the file.
    """

    def __init__(self, path: Path) -> None:
        from mcap.reader import make_reader

        self.path = path
        self.notes: list[str] = []
        self._fh = path.open("rb")
        self._summary = None
        self._topics: dict[str, SourceTopic] = {}
        try:
            reader = make_reader(self._fh, validate_crcs=True)
            self.profile = reader.get_header().profile
            try:
                summary = reader.get_summary()
            except Exception as err:  # a damaged summary still leaves the data section readable
                self.notes.append(f"summary section unreadable ({err}); scanned the data section")
                summary = None
            if (
                summary is not None
                and summary.statistics is not None
                and (summary.chunk_indexes or summary.statistics.message_count == 0)
            ):
                self._summary = summary
                self._reader = reader
                counts = summary.statistics.channel_message_counts
                for cid, ch in summary.channels.items():
                    self._add_channel(ch, summary.schemas.get(ch.schema_id), counts.get(cid, 0))
            else:
                if summary is None and not self.notes:
                    self.notes.append("no summary section; scanned the data section in file order")
                self._scan()
        except SessionError:
            self._fh.close()
            raise
        except Exception as err:
            self._fh.close()
            cause = f"{type(err).__name__}: {err}"
            if type(err).__name__ == "EndOfFile":
                cause = "truncated: the file ends in the middle of a record"
            raise SessionError(f"{path}: not a readable MCAP file: {cause}") from err

    def _add_channel(self, ch: Any, schema: Any, count: int) -> None:
        name = normalise_type(schema.name) if schema is not None and schema.name else "<no schema>"
        d = None
        if schema is not None and schema.data:
            enc = "idl" if schema.encoding == "ros2idl" else "msg"
            d = (schema.data.decode("utf-8", "replace"), enc)
        ser = {"ros1": "ros1", "cdr": "cdr"}.get(ch.message_encoding, ch.message_encoding or "<none>")
        prev = self._topics.get(ch.topic)
        total = count + (prev.count if prev else 0)
        self._topics[ch.topic] = SourceTopic(name, total, ser, d)

    def _stream(self) -> Iterator[Any]:
        """The data section's records in file order (chunk CRCs checked), up to its DataEnd record: the
        summary after it is not read, so a damaged one does not stop the scan."""
        from mcap import records
        from mcap.stream_reader import StreamReader

        self._fh.seek(0)
        for rec in StreamReader(self._fh, skip_magic=False, emit_chunks=False, validate_crcs=True).records:
            if isinstance(rec, records.DataEnd):
                return
            yield rec

    def _scan(self) -> None:
        from mcap import records

        schemas: dict[int, Any] = {}
        channels: dict[int, Any] = {}
        counts: dict[int, int] = {}
        orphans: dict[int, int] = {}
        for rec in self._stream():
            if isinstance(rec, records.Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, records.Channel):
                channels[rec.id] = rec
            elif isinstance(rec, records.Message):
                if rec.channel_id in channels:
                    counts[rec.channel_id] = counts.get(rec.channel_id, 0) + 1
                else:
                    orphans[rec.channel_id] = orphans.get(rec.channel_id, 0) + 1
        self._channels = channels
        self._schemas = schemas
        for cid, ch in channels.items():
            self._add_channel(ch, schemas.get(ch.schema_id), counts.get(cid, 0))
        for cid, n in orphans.items():
            self.notes.append(f"{n} messages reference channel id {cid}, which the file never defines")

    def topics(self) -> dict[str, SourceTopic]:
        return dict(self._topics)

    def raw_messages(self, topics: Collection[str] | None) -> Iterator[tuple[str, str, int, bytes | memoryview]]:
        wanted = None if topics is None else set(topics)
        if self._summary is not None:
            it = self._reader.iter_messages(topics=list(wanted) if wanted is not None else None, log_time_order=True)
            for _schema, ch, msg in it:
                yield ch.topic, self._topics[ch.topic].msgtype, msg.log_time, msg.data
            return
        from mcap import records

        for rec in self._stream():
            if isinstance(rec, records.Message):
                chan: Any = self._channels.get(rec.channel_id)
                if chan is None or (wanted is not None and chan.topic not in wanted):
                    continue
                yield chan.topic, self._topics[chan.topic].msgtype, rec.log_time, rec.data

    def close(self) -> None:
        self._fh.close()
