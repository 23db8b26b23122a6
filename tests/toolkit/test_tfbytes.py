"""TF messages read straight from their bytes give what the general decoder gives, and leave every
message they cannot read exactly to it."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from toolkit.session import decode as dec
from toolkit.session import detect_roles, open_session
from toolkit.session.sync import SyncStats, load_tf
from toolkit.session.tfbytes import parse_tf, standard_tf_layout
from toolkit.session.typestore import ros1_store, ros2_store


def _same(a: list[Any], b: list[Any]) -> bool:
    return len(a) == len(b) and all(
        (x.stamp_ns, x.parent, x.child) == (y.stamp_ns, y.parent, y.child)
        and np.array_equal(x.translation, y.translation)
        and np.array_equal(x.rotation_xyzw, y.rotation_xyzw)
        for x, y in zip(a, b, strict=True)
    )


@pytest.mark.parametrize("fmt", ["ros1", "ros2-sqlite3", "ros2-mcap", "mcap"])
def test_every_tf_message_of_a_session_parses_as_it_decodes(make_session: Callable[..., Path], fmt: str) -> None:
    path = make_session(fmt, frames=4)
    with open_session(path) as s:
        roles = detect_roles(s.topics)
        fields, n = s.fielddefs(), 0
        for m in s.messages(list(roles.tf) + list(roles.tf_static)):
            ser = s.topics[m.topic].serialization
            assert standard_tf_layout(fields, m.msgtype, ser)
            got = parse_tf(m.data, ser)
            assert got is not None and _same(got, dec.decode_tf(s.decode(m)))
            n += len(got)
        assert n > 0


def _message(store: Any, transforms: list[tuple[int, str, str, list[float]]]) -> Any:
    T = store.types
    out = []
    for stamp, parent, child, v in transforms:
        out.append(
            T["geometry_msgs/msg/TransformStamped"](
                header=T["std_msgs/msg/Header"](
                    **({"seq": 7} if "seq" in store.fielddefs["std_msgs/msg/Header"][1][0] else {}),
                    stamp=T["builtin_interfaces/msg/Time"](sec=stamp // 10**9, nanosec=stamp % 10**9),
                    frame_id=parent,
                ),
                child_frame_id=child,
                transform=T["geometry_msgs/msg/Transform"](
                    translation=T["geometry_msgs/msg/Vector3"](x=v[0], y=v[1], z=v[2]),
                    rotation=T["geometry_msgs/msg/Quaternion"](x=v[3], y=v[4], z=v[5], w=v[6]),
                ),
            )
        )
    return T["tf2_msgs/msg/TFMessage"](transforms=out)


TRANSFORMS = [
    (1_765_000_000_123_456_789, "/map", "odom", [1.0, -2.0, 0.5, 0.0, 0.0, 0.6, 0.8]),
    (1_765_000_001_000_000_001, "odom", "base_link_ä", [0.25, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
    (5, "a", "bc", [0.0, 0.0, 0.0, 0.5, 0.5, 0.5, 0.5]),  # odd string lengths move the CDR alignment
]


@pytest.mark.parametrize("ser", ["ros1", "cdr"])
def test_hand_made_messages_and_what_is_left_to_the_general_path(ser: str) -> None:
    store = ros1_store() if ser == "ros1" else ros2_store()
    serialize = store.serialize_ros1 if ser == "ros1" else store.serialize_cdr
    deserialize = store.deserialize_ros1 if ser == "ros1" else store.deserialize_cdr
    name = "tf2_msgs/msg/TFMessage"
    raw = bytes(serialize(_message(store, TRANSFORMS), name))
    got = parse_tf(raw, ser)
    assert got is not None and _same(got, dec.decode_tf(deserialize(raw, name)))
    assert [(e.parent, e.child) for e in got] == [("map", "odom"), ("odom", "base_link_ä"), ("a", "bc")]
    assert parse_tf(bytes(serialize(_message(store, []), name)), ser) == []
    # Bytes that do not read exactly go to the general path: cut short, one byte too many (CDR may
    # pad its end to four bytes, so five there), another serialization.
    assert parse_tf(raw[:-1], ser) is None and parse_tf(raw[: len(raw) // 2], ser) is None
    assert parse_tf(raw + b"\0" * (1 if ser == "ros1" else 5), ser) is None
    assert parse_tf(raw, "json") is None
    if ser == "cdr":
        big = bytes(store.serialize_cdr(_message(store, TRANSFORMS), name, little_endian=False))
        assert parse_tf(big, "cdr") is None and _same(dec.decode_tf(store.deserialize_cdr(big, name)), got)
    # So does an impossible transform: the general path says why.
    nan = bytes(serialize(_message(store, [(5, "a", "b", [float("nan"), 0, 0, 0, 0, 0, 1])]), name))
    assert parse_tf(nan, ser) is None
    bad: list[Any] = []
    assert dec.decode_tf(deserialize(nan, name), "x", bad) == [] and len(bad) == 1


def test_a_session_whose_tf_type_is_defined_otherwise_is_not_read_from_bytes() -> None:
    store = ros1_store()
    fields = dict(store.fielddefs)
    assert standard_tf_layout(fields, "tf2_msgs/msg/TFMessage", "ros1")
    assert standard_tf_layout(fields, "tf/msg/tfMessage", "ros1")
    assert not standard_tf_layout(fields, "tf2_msgs/msg/TFMessage", "cdr")  # ROS 2's Header has no seq
    assert not standard_tf_layout(fields, "std_msgs/msg/String", "ros1")
    changed = dict(fields)
    changed["geometry_msgs/msg/Vector3"] = ([], [("x", (1, ("float32", 0)))])
    assert not standard_tf_layout(changed, "tf2_msgs/msg/TFMessage", "ros1")


def test_load_tf_keeps_the_valid_messages_and_counts_the_impossible_one(tmp_path: Path) -> None:
    from rosbags.rosbag1 import Writer

    store = ros1_store()
    path = tmp_path / "tf.bag"
    name = "tf2_msgs/msg/TFMessage"
    with Writer(path) as w:
        c = w.add_connection("/tf", name, typestore=store)
        w.write(c, 1, bytes(store.serialize_ros1(_message(store, TRANSFORMS[:1]), name)))
        w.write(c, 2, bytes(store.serialize_ros1(_message(store, [(6, "map", "odom", [0, float("inf"), 0, 0, 0, 0, 1])]), name)))
        w.write(c, 3, bytes(store.serialize_ros1(_message(store, TRANSFORMS[1:2]), name)))
    stats = SyncStats()
    with open_session(path) as s:
        buf, n = load_tf(s, detect_roles(s.topics), 10**9, stats)
    assert n == 3 and sum(stats.skipped.values()) == 1
    assert buf.lookup("map", "base_link_ä", 1_765_000_000_500_000_000) is not None
