"""Opening logged robot sessions: ROS1 bags, ROS2 bag folders (sqlite3 or mcap storage) and bare MCAP.

One :class:`Session` object serves every format. Storage files are read by *sources*, one per file,
behind the :class:`StorageSource` protocol and the :data:`SOURCE_KINDS` registry of
:mod:`toolkit.session.sources` (one module per format): ROS1 ``.bag`` and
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
import tempfile
import threading
from collections.abc import Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rosbags.interfaces import Nodetype
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from toolkit.errors import DecodeError, SessionError
from toolkit.session.sources import SOURCE_KINDS, SourceTopic, StorageSource, open_source
from toolkit.session.typestore import parse_definition, ros1_store, ros2_store

__all__ = [
    "SOURCE_KINDS",
    "RawMessage",
    "Session",
    "SourceTopic",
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
    sources: list[StorageSource]
    topics: dict[str, TopicInfo] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    _store: Typestore | None = None
    _defs: dict[str, Any] = field(default_factory=dict)  # every definition known (the file's, then the default store's)
    _register_lock: threading.Lock = field(default_factory=threading.Lock)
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

    def fielddefs(self) -> dict[str, Any]:
        """The field definitions of the message types this session decodes (rosbags' form)."""
        return dict(self._store.fielddefs) if self._store is not None else {}

    def decode(self, msg: RawMessage) -> Any:
        """Deserialize ``msg`` into a rosbags message object.

        Raises:
            DecodeError: the topic's type is unknown or its bytes do not match the definition.
        """
        info = self.topics[msg.topic]
        if not info.decodable:
            raise DecodeError(f"{self.path}: topic {msg.topic!r} ({info.msgtype}) cannot be decoded: {info.problem}")
        assert self._store is not None
        if msg.msgtype not in self._store.fielddefs and msg.msgtype in self._defs:
            # A connection of another type than its topic's first (two types on one topic, or a
            # topic that changes type between the files of a bag): its types are registered now.
            with self._register_lock:
                if msg.msgtype not in self._store.fielddefs:
                    need = _closure({msg.msgtype}, self._defs)
                    self._store.register({k: v for k, v in need.items() if k not in self._store.fielddefs})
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


def _closure(names: set[str], defs: dict[str, Any]) -> dict[str, Any]:
    """The definitions of ``names`` and of every type their fields use, from ``defs`` (rosbags'
    ``{name: (constants, [(field, (nodetype, description)), ...])}``); names ``defs`` lacks are left out."""
    out: dict[str, Any] = {}
    todo = [n for n in names if n in defs]
    while todo:
        name = todo.pop()
        if name in out:
            continue
        out[name] = defs[name]
        for _field, (kind, desc) in defs[name][1]:
            if kind == Nodetype.ARRAY or kind == Nodetype.SEQUENCE:
                kind, desc = desc[0]
            if kind == Nodetype.NAME and desc in defs and desc not in out:
                todo.append(desc)
    return out


def _build_store(session: Session, merged: dict[str, SourceTopic]) -> None:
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
    # Only the topics' types and what they are built of: registering a type generates its Python
    # class, and the whole default store (164 ROS1 types) took most of a session's opening.
    store.register(_closure({t.msgtype for t in merged.values()}, merged_defs))
    session._store = store
    session._defs = merged_defs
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
            sources.append(open_source(f))
    except BaseException:
        for s in sources:
            s.close()
        if tmp is not None:
            tmp.cleanup()
        raise
    session = Session(path=p, format=fmt, sources=sources, notes=notes, _tmp=tmp, _message_compression=mode == "message")
    merged: dict[str, SourceTopic] = {}
    for src in sources:
        session.notes.extend(f"{src.path.name}: {n}" for n in src.notes)
        for name, t in src.topics().items():
            if name in merged:
                prev = merged[name]
                if prev.msgtype != t.msgtype:
                    session.notes.append(f"topic {name} changes type between files ({prev.msgtype}, {t.msgtype})")
                merged[name] = SourceTopic(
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
