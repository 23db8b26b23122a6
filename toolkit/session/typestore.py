"""Message type stores for decoding and writing sessions (rosbags typesys).

rosbags ships its ROS1 Noetic store without ``tf2_msgs/msg/TFMessage``; :func:`ros1_store` adds it
(and ``tf/msg/tfMessage``, the same layout under its old name) so ROS1 bags with TF can be written.
"""

from __future__ import annotations

from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

__all__ = ["parse_definition", "ros1_store", "ros2_store"]

_TF_MSG = "geometry_msgs/TransformStamped[] transforms\n"


def ros1_store() -> Typestore:
    """ROS1 Noetic message types plus ``tf2_msgs/msg/TFMessage`` and ``tf/msg/tfMessage``."""
    store = get_typestore(Stores.ROS1_NOETIC)
    extra = {}
    for name in ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage"):
        if name not in store.fielddefs:
            extra.update(get_types_from_msg(_TF_MSG, name))
    if extra:
        store.register(extra)
    return store


def ros2_store() -> Typestore:
    """ROS2 Humble message types (the default for bags that embed no definitions)."""
    return get_typestore(Stores.ROS2_HUMBLE)


def parse_definition(text: str, msgtype: str, encoding: str) -> dict[str, object]:
    """Parse an embedded message definition into rosbags type definitions.

    Args:
        text: the definition as stored (msg text with ``MSG:`` sections, or IDL).
        msgtype: the type it defines, e.g. ``sensor_msgs/msg/Image``.
        encoding: ``msg`` (ros1msg/ros2msg) or ``idl`` (ros2idl).

    Raises:
        Exception: whatever the parser raises on a definition it cannot read (callers catch it and
            mark the topic undecodable).
    """
    if encoding == "idl":
        sep = "=" * 80 + "\n"
        if text.startswith(f"{sep}IDL: "):
            out: dict[str, object] = {}
            for part in text.split(sep)[1:]:
                _, idl = part.split("\n", 1)
                out.update(get_types_from_idl(idl))
            return out
        return dict(get_types_from_idl(text))
    return dict(get_types_from_msg(text, msgtype))
