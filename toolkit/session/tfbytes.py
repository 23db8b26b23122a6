"""TF messages parsed straight from their bytes.

A session's TF is read in full before its frames (:func:`toolkit.session.sync.load_tf`): thousands
of ``tf2_msgs/TFMessage`` messages, each made into a rosbags message object and then into
:class:`~toolkit.records.StampedTransform`\\ s. Their layout is fixed, so :func:`parse_tf` reads the
transforms with :mod:`struct` instead, in the ROS1 serialization and in little-endian CDR (ROS 2).
It only takes a message it reads exactly (every byte accounted for, every transform valid); for any
other (a damaged message, a big-endian one, an impossible transform) it answers ``None`` and the
caller takes the general path, which words the error. :func:`standard_tf_layout` says whether a
session's definition of a TF type is the standard one, which the parser assumes.
"""

from __future__ import annotations

import functools
import struct
from typing import Any

import numpy as np

from toolkit.errors import RecordError
from toolkit.records import StampedTransform

__all__ = ["TF_TYPES", "parse_tf", "standard_tf_layout"]

#: The TF message types (``tf/tfMessage`` is ROS1's old name for the same layout).
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")
_PARTS = (
    "geometry_msgs/msg/TransformStamped",
    "std_msgs/msg/Header",
    "builtin_interfaces/msg/Time",
    "geometry_msgs/msg/Transform",
    "geometry_msgs/msg/Vector3",
    "geometry_msgs/msg/Quaternion",
)
_U32 = struct.Struct("<I")
_ROS1_HEAD = struct.Struct("<IIII")  # header seq, stamp sec, stamp nsec, frame_id length
_CDR_HEAD = struct.Struct("<iII")  # stamp sec, stamp nanosec, frame_id length (with its NUL)
_SEVEN = struct.Struct("<7d")  # translation x y z, rotation x y z w


@functools.cache
def _reference(serialization: str) -> dict[str, Any]:
    from toolkit.session.typestore import ros1_store, ros2_store

    return dict((ros1_store() if serialization == "ros1" else ros2_store()).fielddefs)


def standard_tf_layout(fielddefs: dict[str, Any], msgtype: str, serialization: str) -> bool:
    """Whether ``msgtype`` and the types it is made of are defined in ``fielddefs`` (a session's type
    store) exactly as in the standard store of ``serialization`` (``ros1`` or ``cdr``)."""
    if msgtype not in TF_TYPES or serialization not in ("ros1", "cdr"):
        return False
    ref = _reference(serialization)
    return all(fielddefs.get(n) is not None and fielddefs.get(n) == ref.get(n) for n in (msgtype, *_PARTS))


def _name(raw: bytes) -> str:
    return raw.decode("utf-8").lstrip("/")


def _edge(stamp_ns: int, parent: bytes, child: bytes, seven: tuple[float, ...]) -> StampedTransform:
    return StampedTransform(
        stamp_ns=stamp_ns,
        parent=_name(parent),
        child=_name(child),
        translation=np.array(seven[:3], dtype=np.float64),
        rotation_xyzw=np.array(seven[3:], dtype=np.float64),
    )


def _ros1(b: bytes) -> list[StampedTransform]:
    (n,) = _U32.unpack_from(b, 0)
    off, out = 4, []
    for _ in range(n):
        _seq, sec, nsec, flen = _ROS1_HEAD.unpack_from(b, off)
        off += 16
        parent = b[off : off + flen]
        off += flen
        (clen,) = _U32.unpack_from(b, off)
        off += 4
        child = b[off : off + clen]
        off += clen
        seven = _SEVEN.unpack_from(b, off)
        off += 56
        if len(parent) != flen or len(child) != clen:
            raise ValueError("short string")
        out.append(_edge(sec * 1_000_000_000 + nsec, parent, child, seven))
    if off != len(b):
        raise ValueError("bytes left over")
    return out


def _cdr(b: bytes) -> list[StampedTransform]:
    if b[:2] != b"\x00\x01":  # CDR, little-endian (big-endian is left to the general path)
        raise ValueError("not little-endian CDR")
    d = memoryview(b)[4:]  # alignment counts from the end of the encapsulation header
    (n,) = _U32.unpack_from(d, 0)
    off, out = 4, []
    for _ in range(n):
        off = (off + 3) & ~3
        sec, nsec, flen = _CDR_HEAD.unpack_from(d, off)
        off += 12
        parent = bytes(d[off : off + flen])
        off += flen
        off = (off + 3) & ~3
        (clen,) = _U32.unpack_from(d, off)
        off += 4
        child = bytes(d[off : off + clen])
        off += clen
        off = (off + 7) & ~7
        seven = _SEVEN.unpack_from(d, off)
        off += 56
        if flen < 1 or clen < 1 or len(parent) != flen or len(child) != clen or parent[-1] or child[-1]:
            raise ValueError("bad string")
        out.append(_edge(sec * 1_000_000_000 + nsec, parent[:-1], child[:-1], seven))
    if not len(d) - 3 <= off <= len(d):  # CDR may pad the end to a multiple of 4
        raise ValueError("bytes left over")
    return out


def parse_tf(data: bytes | memoryview, serialization: str) -> list[StampedTransform] | None:
    """The transforms of one TF message in ``serialization`` (``ros1`` or ``cdr``), or ``None`` when
    the bytes do not read exactly or a transform is impossible (the caller then decodes it the
    general way, which reports why)."""
    b = bytes(data)
    try:
        if serialization == "ros1":
            return _ros1(b)
        if serialization == "cdr":
            return _cdr(b)
    except (struct.error, ValueError, UnicodeDecodeError, RecordError):
        return None
    return None
