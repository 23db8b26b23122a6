"""Opening logged robot sessions: ROS1 bags, ROS2 bag folders (sqlite3 or mcap storage) and bare MCAP.

One :class:`Session` object serves every format. Storage files are read by *sources*, one per file,
behind the :class:`StorageSource` protocol and the :data:`SOURCE_KINDS` registry: ROS1 ``.bag`` and
ROS2 ``.db3`` through rosbags' readers, ``.mcap`` through the ``mcap`` library (which also reads the
ROS1 profile, files without a summary section and files whose summary is damaged). Messages are
decoded with a rosbags type store built from the definitions the files embed, falling back to the
ROS1 Noetic / ROS2 Humble stores for types a file does not define.

Every failure a user can cause becomes a :class:`~toolkit.errors.SessionError` that names the file and
the cause; anomalies that were worked around are listed in :attr:`Session.notes`.

Example:
    >>> with open_session("run.bag") as session:                       # doctest: +SKIP
    ...     for msg in session.messages(["/scan"]):
    ...         scan = session.decode(msg)
"""

from __future__ import annotations

import contextlib
import heapq
import struct
import tempfile
from collections.abc import Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from rosbags.interfaces import MessageDefinitionFormat
from rosbags.rosbag1 import Reader as Ros1Reader
from rosbags.rosbag1.reader import IndexData
from rosbags.rosbag2 import Reader as Ros2Reader
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from toolkit.errors import DecodeError, SessionError
from toolkit.session.typestore import parse_definition, ros1_store, ros2_store

__all__ = [
    "SOURCE_KINDS",
    "RawMessage",
    "Session",
    "StorageSource",
    "TopicInfo",
    "detect_format",
    "open_session",
]

ROS1_MAGIC = b"#ROSBAG V2.0\n"
ROS1_LEGACY_MAGIC = b"#ROSRECORD V1.2"
MCAP_MAGIC = b"\x89MCAP0\r\n"
SQLITE_MAGIC = b"SQLite format 3\x00"


@dataclass(frozen=True)
class TopicInfo:
    """What a session holds on one topic.

    Attributes:
        name: topic name.
        msgtype: ROS2-style type name, e.g. ``sensor_msgs/msg/Image``.
        count: number of messages (from the file's index or summary, or a full scan without one).
        serialization: ``ros1``, ``cdr``, or what the file declares.
        decodable: whether :meth:`Session.decode` can turn its messages into objects.
        problem: why it is not decodable, or ``None``.
    """

    name: str
    msgtype: str
    count: int
    serialization: str
    decodable: bool = True
    problem: str | None = None


@dataclass(frozen=True)
class RawMessage:
    """One serialized message: topic, type, receive (log) time in ns, and its bytes."""

    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes | memoryview


@dataclass
class _SourceTopic:
    msgtype: str
    count: int
    serialization: str
    definition: tuple[str, str] | None  # (text, "msg" | "idl")


class StorageSource(Protocol):
    """One storage file of a session."""

    path: Path
    notes: list[str]

    def topics(self) -> dict[str, _SourceTopic]:
        """Topics in this file."""
        ...

    def raw_messages(self, topics: Collection[str] | None) -> Iterator[tuple[str, str, int, bytes | memoryview]]:
        """Yield ``(topic, msgtype, log_time_ns, data)`` in time order."""
        ...

    def close(self) -> None:
        """Release the file."""
        ...


def _normalise_type(name: str) -> str:
    """``sensor_msgs/Image`` -> ``sensor_msgs/msg/Image`` (types keep their interface folder)."""
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


# ------------------------------------------------------------------------------------------- ROS1


class _TolerantRos1Reader(Ros1Reader):  # type: ignore[misc]
    """rosbags' ROS1 reader that also reads index records whose declared data length is wrong.

    Some bags (seen in a 2010 recording) carry an IndexData record whose ``data_len`` field disagrees
    with ``count * 12``; the entries really are ``count`` long, so this reader walks by ``count`` as
    the original ROS reader does, and records what it repaired.
    """

    repairs: list[str]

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


class _RosbagsSource:
    """What the ROS1 and sqlite3 sources share: message iteration and closing through a rosbags reader."""

    path: Path
    notes: list[str]
    _reader: Any

    def raw_messages(self, topics: Collection[str] | None) -> Iterator[tuple[str, str, int, bytes | memoryview]]:
        conns = [c for c in self._reader.connections if topics is None or c.topic in topics]
        if not conns:
            return
        for conn, t, data in self._reader.messages(connections=conns):
            yield conn.topic, _normalise_type(conn.msgtype), t, data

    def close(self) -> None:
        self._reader.close()


class Ros1Source(_RosbagsSource):
    """A ROS1 bag v2.0 (uncompressed, bz2 or lz4 chunks) read with rosbags."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.notes: list[str] = []
        self._reader = _TolerantRos1Reader(path)
        self._reader.open()
        self.notes.extend(getattr(self._reader, "repairs", []))

    def topics(self) -> dict[str, _SourceTopic]:
        out: dict[str, _SourceTopic] = {}
        for conn in self._reader.connections:
            d = (conn.msgdef.data, "msg") if conn.msgdef.format == MessageDefinitionFormat.MSG else None
            prev = out.get(conn.topic)
            count = conn.msgcount + (prev.count if prev else 0)
            out[conn.topic] = _SourceTopic(_normalise_type(conn.msgtype), count, "ros1", d)
        return out


# ------------------------------------------------------------------------------------------- sqlite3


class Sqlite3Source(_RosbagsSource):
    """One ROS2 sqlite3 storage file, read directly (topic ids come from the file itself)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.notes: list[str] = []
        self._reader = Ros2Reader(path)
        self._reader.open()

    def topics(self) -> dict[str, _SourceTopic]:
        out: dict[str, _SourceTopic] = {}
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
            out[conn.topic] = _SourceTopic(_normalise_type(conn.msgtype), count, ser, d)
        return out


# ------------------------------------------------------------------------------------------- MCAP


class McapSource:
    """One MCAP file (ros1 or ros2 profile), read with the ``mcap`` library.

    With an intact summary section, messages come through its index in log-time order. Without one
    (or when it cannot be read), the file is scanned record by record; messages then come in file
    order, and messages on channels the file never defines are counted and reported, not decoded.
    """

    def __init__(self, path: Path) -> None:
        from mcap.reader import make_reader

        self.path = path
        self.notes: list[str] = []
        self._fh = path.open("rb")
        self._summary = None
        self._topics: dict[str, _SourceTopic] = {}
        try:
            reader = make_reader(self._fh)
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
        name = _normalise_type(schema.name) if schema is not None and schema.name else "<no schema>"
        d = None
        if schema is not None and schema.data:
            enc = "idl" if schema.encoding == "ros2idl" else "msg"
            d = (schema.data.decode("utf-8", "replace"), enc)
        ser = {"ros1": "ros1", "cdr": "cdr"}.get(ch.message_encoding, ch.message_encoding or "<none>")
        prev = self._topics.get(ch.topic)
        total = count + (prev.count if prev else 0)
        self._topics[ch.topic] = _SourceTopic(name, total, ser, d)

    def _stream(self) -> Iterator[Any]:
        from mcap.stream_reader import StreamReader

        self._fh.seek(0)
        yield from StreamReader(self._fh, skip_magic=False, emit_chunks=False).records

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

    def topics(self) -> dict[str, _SourceTopic]:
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


SOURCE_KINDS: dict[str, type] = {".bag": Ros1Source, ".db3": Sqlite3Source, ".mcap": McapSource}
"""Storage readers by file suffix."""


# ------------------------------------------------------------------------------------------- detection


def _magic(path: Path, n: int = 16) -> bytes:
    with path.open("rb") as fh:
        return fh.read(n)


def detect_format(path: Path) -> str:
    """Name the session format of ``path``: ``ros1``, ``ros2-sqlite3``, ``ros2-mcap`` or ``mcap``.

    Raises:
        SessionError: missing, empty, legacy or unknown.
    """
    if not path.exists():
        raise SessionError(f"{path}: no such file or folder")
    if path.is_dir():
        meta = path / "metadata.yaml"
        storage = None
        if meta.exists():
            storage = _read_metadata(path).get("storage_identifier")
        files = sorted(path.glob("*.db3")) + sorted(path.glob("*.mcap"))
        if storage in ("sqlite3", "mcap"):
            return f"ros2-{storage}"
        if files:
            return "ros2-sqlite3" if files[0].suffix == ".db3" else "ros2-mcap"
        if any(path.glob("*.zstd")):
            return "ros2-sqlite3" if any(path.glob("*.db3.zstd")) else "ros2-mcap"
        raise SessionError(f"{path}: folder holds no metadata.yaml, .db3 or .mcap file; not a ROS2 bag")
    try:
        head = _magic(path)
    except OSError as err:
        raise SessionError(f"{path}: cannot read: {err.strerror}") from err
    if not head:
        raise SessionError(f"{path}: file is empty (0 bytes)")
    if head.startswith(ROS1_MAGIC[:13]):
        return "ros1"
    if head.startswith(ROS1_LEGACY_MAGIC):
        raise SessionError(
            f"{path}: legacy ROS bag format V1.2 is not supported; convert it with 'rosbag fix' "
            "in a ROS1 install, which rewrites it as V2.0"
        )
    if head.startswith(MCAP_MAGIC[:6]):
        return "mcap"
    if head.startswith(SQLITE_MAGIC):
        return "ros2-sqlite3"
    raise SessionError(
        f"{path}: unknown session format (starts with {head[:8]!r}); expected a ROS1 .bag, a ROS2 bag "
        "folder, a .db3 or an .mcap file"
    )


def _read_metadata(folder: Path) -> dict[str, Any]:
    import yaml

    meta = folder / "metadata.yaml"
    try:
        data = yaml.safe_load(meta.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as err:
        raise SessionError(f"{meta}: cannot read bag metadata: {err}") from err
    info = data.get("rosbag2_bagfile_information") if isinstance(data, dict) else None
    if not isinstance(info, dict):
        raise SessionError(f"{meta}: no 'rosbag2_bagfile_information' section; not rosbag2 metadata")
    return info


# ------------------------------------------------------------------------------------------- session


@dataclass
class Session:
    """An open session: its topics, its messages, and the decoder for them.

    Use :func:`open_session`; close with :meth:`close` or a ``with`` block.

    Attributes:
        path: what was opened (file or folder).
        format: ``ros1``, ``ros2-sqlite3``, ``ros2-mcap`` or ``mcap``.
        topics: per topic name, its :class:`TopicInfo`.
        notes: anomalies found and worked around while opening (empty for a clean file).
    """

    path: Path
    format: str
    sources: list[Any]
    topics: dict[str, TopicInfo] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    _store: Typestore | None = None
    _tmp: Any = None
    _message_compression: bool = False

    @property
    def message_count(self) -> int:
        """Messages on all topics."""
        return sum(t.count for t in self.topics.values())

    def messages(self, topics: Collection[str] | None = None) -> Iterator[RawMessage]:
        """Yield raw messages of ``topics`` (all when ``None``), merged across files in log-time order.

        Raises:
            SessionError: a topic is not in the session, or a file turns out truncated or corrupt.
        """
        if topics is not None:
            missing = [t for t in topics if t not in self.topics]
            if missing:
                raise SessionError(
                    f"{self.path}: topic {missing[0]!r} is not in this session; it has: {', '.join(sorted(self.topics))}"
                )
        gens = [self._wrap(src, topics) for src in self.sources]
        it = gens[0] if len(gens) == 1 else heapq.merge(*gens, key=lambda m: m.log_time_ns)
        yield from it

    def _wrap(self, src: Any, topics: Collection[str] | None) -> Iterator[RawMessage]:
        n = 0
        try:
            for topic, msgtype, t, data in src.raw_messages(topics):
                if self._message_compression:
                    data = _zstd_decompress(bytes(data))
                n += 1
                yield RawMessage(topic, msgtype, t, data)
        except SessionError:
            raise
        except Exception as err:
            raise SessionError(
                f"{src.path}: unreadable after {n} messages (truncated or corrupt): {type(err).__name__}: {err}"
            ) from err

    def decode(self, msg: RawMessage) -> Any:
        """Deserialize ``msg`` into a rosbags message object.

        Raises:
            DecodeError: the topic's type is unknown or its bytes do not match the definition.
        """
        info = self.topics[msg.topic]
        if not info.decodable:
            raise DecodeError(f"{self.path}: topic {msg.topic!r} ({info.msgtype}) cannot be decoded: {info.problem}")
        assert self._store is not None
        data = bytes(msg.data) if isinstance(msg.data, memoryview) else msg.data
        deserialize = self._store.deserialize_ros1 if info.serialization == "ros1" else self._store.deserialize_cdr
        try:
            return deserialize(data, msg.msgtype)
        except Exception as err:
            raise DecodeError(
                f"{self.path}: topic {msg.topic!r}: message at {msg.log_time_ns} ns does not decode as "
                f"{msg.msgtype}: {type(err).__name__}: {err}"
            ) from err

    def close(self) -> None:
        """Close every file (idempotent)."""
        for src in self.sources:
            with contextlib.suppress(Exception):  # closing must not mask the error that got us here
                src.close()
        self.sources = []
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _zstd_decompress(data: bytes) -> bytes:
    import zstandard

    return zstandard.ZstdDecompressor().decompressobj().decompress(data)


def _open_source(path: Path) -> Any:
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


def _ros2_files(folder: Path, notes: list[str]) -> tuple[list[Path], str | None, Any]:
    """Storage files of a ROS2 bag folder, its compression mode and a temp dir holding decompressed files."""
    files: list[Path] = []
    mode = None
    fmt = None
    if (folder / "metadata.yaml").exists():
        info = _read_metadata(folder)
        version = info.get("version")
        if "topics_with_message_count" in info and any(
            "topic_metadata" not in t for t in info.get("topics_with_message_count") or []
        ):
            notes.append(f"metadata.yaml version {version} lacks topic_metadata; topics read from the storage files")
        mode = (info.get("compression_mode") or "").lower() or None
        fmt = (info.get("compression_format") or "").lower() or None
        rel = info.get("relative_file_paths") or []
        for r in rel:
            p = folder / r
            if not p.exists() and (folder / Path(r).name).exists():  # version <4 stored paths with the folder
                p = folder / Path(r).name
            if not p.exists():
                raise SessionError(f"{folder}: metadata.yaml lists {r!r}, which is missing from the folder")
            files.append(p)
    if not files:
        files = sorted(folder.glob("*.db3")) + sorted(folder.glob("*.mcap"))
        if files and (folder / "metadata.yaml").exists():
            notes.append("metadata.yaml lists no files; read every storage file in the folder")
        elif files:
            notes.append("no metadata.yaml; read every storage file in the folder")
    if mode is not None and fmt not in (None, "zstd"):
        raise SessionError(f"{folder}: compression format {fmt!r} is not supported (only zstd)")
    tmp = None
    if mode == "file":
        import zstandard

        tmp = tempfile.TemporaryDirectory(prefix="semmap-bag-")
        plain = []
        for p in files:
            if p.suffix == ".zstd":
                out = Path(tmp.name) / p.stem
                with p.open("rb") as src, out.open("wb") as dst:
                    zstandard.ZstdDecompressor().copy_stream(src, dst)
                plain.append(out)
            else:
                plain.append(p)
        files = plain
    return files, mode, tmp


def _build_store(session: Session, merged: dict[str, _SourceTopic]) -> None:
    """Give every topic a decoder: embedded definitions first, the default store for the rest."""
    ros1 = any(t.serialization == "ros1" for t in merged.values())
    base = ros1_store() if ros1 else ros2_store()
    typs: dict[str, Any] = {}
    problems: dict[str, str] = {}
    for name, t in merged.items():
        if t.definition is None or t.msgtype in typs:
            continue
        try:
            typs.update(parse_definition(t.definition[0], t.msgtype, t.definition[1]))
        except Exception as err:
            problems[name] = f"embedded definition of {t.msgtype} does not parse ({type(err).__name__})"
    store = get_typestore(Stores.EMPTY)
    merged_defs = {k: v for k, v in base.fielddefs.items() if k not in typs}
    merged_defs.update(typs)
    store.register(merged_defs)
    session._store = store
    for name, t in sorted(merged.items()):
        problem = None
        if t.serialization not in ("ros1", "cdr"):
            problem = f"serialization format {t.serialization!r} is not supported (expected cdr or ros1)"
        elif t.msgtype not in store.fielddefs:
            problem = problems.get(name) or f"no definition of {t.msgtype} in the file or the default type store"
        session.topics[name] = TopicInfo(name, t.msgtype, t.count, t.serialization, problem is None, problem)


def open_session(path: str | Path) -> Session:
    """Open a session file or folder of any supported format.

    Args:
        path: a ROS1 ``.bag``, a ROS2 bag folder, a ``.db3`` or an ``.mcap`` file.

    Raises:
        SessionError: missing, empty, legacy, unknown, truncated or corrupt; the message names the file.
    """
    p = Path(path)
    fmt = detect_format(p)
    notes: list[str] = []
    tmp = None
    mode = None
    if p.is_dir():
        files, mode, tmp = _ros2_files(p, notes)
        if not files:
            raise SessionError(f"{p}: ROS2 bag folder holds no storage file")
    else:
        files = [p]
        if fmt == "ros2-sqlite3" and p.suffix != ".db3":
            raise SessionError(f"{p}: an sqlite3 database, but not named .db3; rename it to read it as a ROS2 bag")
    sources: list[Any] = []
    try:
        for f in files:
            sources.append(_open_source(f))
    except BaseException:
        for s in sources:
            s.close()
        if tmp is not None:
            tmp.cleanup()
        raise
    session = Session(path=p, format=fmt, sources=sources, notes=notes, _tmp=tmp, _message_compression=mode == "message")
    merged: dict[str, _SourceTopic] = {}
    for src in sources:
        session.notes.extend(f"{src.path.name}: {n}" for n in src.notes)
        for name, t in src.topics().items():
            if name in merged:
                prev = merged[name]
                if prev.msgtype != t.msgtype:
                    session.notes.append(f"topic {name} changes type between files ({prev.msgtype}, {t.msgtype})")
                merged[name] = _SourceTopic(
                    prev.msgtype, prev.count + t.count, prev.serialization, prev.definition or t.definition
                )
            else:
                merged[name] = t
    try:
        _build_store(session, merged)
    except Exception as err:
        session.close()
        raise SessionError(f"{p}: cannot build message types: {type(err).__name__}: {err}") from err
    return session
