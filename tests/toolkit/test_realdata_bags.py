"""Every file in $SEMMAP_REALDATA/bags is read through or refused with a SessionError naming the cause."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from toolkit.errors import DecodeError, SessionError
from toolkit.session import decode as dec
from toolkit.session import inspect_session, open_session

pytestmark = pytest.mark.realdata

# Files that must be refused, and the cause their message must name.
REFUSED = {
    "ccny_scan_tools/laser_scan_splitter_demo_v1.2.bag": r"legacy ROS bag format V1\.2 is not supported",
    "mcap_rust_crate_fixtures/chunk_not_closed.mcap": r"not a readable MCAP file: .*CHUNK record has length 18446744073709551615",
    "rosbag_js_fixtures/empty-file.bag": r"file is empty \(0 bytes\)",
}


def _sessions(root: Path) -> list[Path]:
    bags = root / "bags"
    out = []
    for p in sorted(bags.rglob("*")):
        if (p.is_dir() and (p / "metadata.yaml").exists()) or (
            p.is_file() and p.suffix in (".bag", ".mcap", ".db3") and not (p.parent / "metadata.yaml").exists()
        ):
            out.append(p)
    return out


def _root() -> Path:
    import os

    return Path(os.environ.get("SEMMAP_REALDATA", Path(__file__).resolve().parents[3] / "shared" / "realdata"))


SESSIONS = [p.relative_to(_root() / "bags").as_posix() for p in _sessions(_root())] if (_root() / "bags").is_dir() else []


def test_the_folder_holds_the_expected_files(realdata: Path) -> None:
    assert len(_sessions(realdata)) >= 45
    assert set(REFUSED) <= {p.relative_to(realdata / "bags").as_posix() for p in _sessions(realdata)}


@pytest.mark.parametrize("rel", SESSIONS)
def test_read_through_or_refused(realdata: Path, rel: str) -> None:
    path = realdata / "bags" / rel
    if rel in REFUSED:
        with pytest.raises(SessionError, match=REFUSED[rel]) as info:
            inspect_session(path)
        assert str(path) in str(info.value)
        return
    report = inspect_session(path).as_dict()
    counts = {t["name"]: t["count"] for t in report["topics"]}
    seen: dict[str, int] = {}
    decoded = 0
    with open_session(path) as s:
        for msg in s.messages():
            seen[msg.topic] = seen.get(msg.topic, 0) + 1
            if s.topics[msg.topic].decodable:
                try:
                    s.decode(msg)
                    decoded += 1
                except DecodeError:
                    pass  # reported by inspect as a problem of that topic
    assert seen == {k: v for k, v in counts.items() if v}
    assert sum(seen.values()) == report["message_count"]
    undecodable = [t["name"] for t in report["topics"] if not t["decodable"]]
    for name in undecodable:
        assert any(t["problem"] for t in report["topics"] if t["name"] == name)


def _scans(path: Path) -> list:
    with open_session(path) as s:
        return [dec.decode_laser_scan(s.decode(m)) for m in s.messages(["/scan"])]


def test_laser_bags_decode_as_documented(realdata: Path) -> None:
    fixed = _scans(realdata / "bags/ccny_scan_tools/laser_scan_matcher_demo_2022_fixed.bag")
    assert len(fixed) == 360
    assert {len(s.ranges_m) for s in fixed} == {681}
    assert fixed[0].frame_id == "laser" and fixed[0].angle_min == pytest.approx(-2.086, abs=1e-3)
    assert (fixed[-1].stamp_ns - fixed[0].stamp_ns) / 1e9 == pytest.approx(35.8, abs=0.2)
    # The 2010 original has a faulty index; read by count it gives the same scans.
    original = realdata / "bags/ccny_scan_tools/laser_scan_matcher_demo_2010_original.bag"
    with open_session(original) as s:
        assert any("declares data_len 5560 but holds 278 entries" in n for n in s.notes)
    orig = _scans(original)
    assert len(orig) == 360
    assert np.array_equal(orig[100].ranges_m, fixed[100].ranges_m)


def test_ros1_fixtures_counts_and_tf(realdata: Path) -> None:
    for name in ("example.bag", "example-bz2.bag", "example-lz4.bag"):
        report = inspect_session(realdata / "bags/rosbag_js_fixtures" / name).as_dict()
        assert report["message_count"] == 8647
        assert report["tf"]["edges"], name
    gps = inspect_session(realdata / "bags/ros_navigation_robot_pose_ekf/gps_data.bag").as_dict()
    assert gps["message_count"] == 12303 and len(gps["topics"]) == 24
    assert gps["roles"]["odom"] in ("/encoder", "/gps")
    assert inspect_session(realdata / "bags/rosbag_js_fixtures/example-unsorted-chunks.bag").as_dict()["message_count"] == 3
    assert inspect_session(realdata / "bags/rosbag_js_fixtures/no-messages.bag").as_dict()["message_count"] == 0


ROS1_READABLE = [
    "ccny_scan_tools/laser_scan_matcher_demo_2022_fixed.bag",
    "ccny_scan_tools/laser_scan_matcher_demo_2010_original.bag",
    "ros_navigation_robot_pose_ekf/gps_data.bag",
    "rosbag_js_fixtures/example.bag",
    "rosbag_js_fixtures/example-bz2.bag",
    "rosbag_js_fixtures/example-lz4.bag",
    "rosbag_js_fixtures/example-unsorted-chunks.bag",
]


@pytest.mark.parametrize("rel", ROS1_READABLE)
def test_ros1_messages_read_in_place_equal_rosbags_reading_whole_chunks(realdata: Path, rel: str) -> None:
    """Messages of uncompressed chunks are read where they lie, not through a copy of their chunk:
    every message, and every one of a topic subset, in the same order with the same bytes as
    rosbags' own loop (compressed bags still take that loop)."""
    from rosbags.rosbag1 import Reader

    from toolkit.session.sources.ros1 import _TolerantRos1Reader

    path = realdata / "bags" / rel
    with _TolerantRos1Reader(path) as ours, _TolerantRos1Reader(path) as theirs:

        def plain(conns: list) -> list:
            return [(c.id, t, bytes(d)) for c, t, d in Reader.messages(theirs, conns)]

        got = [(c.id, t, bytes(d)) for c, t, d in ours.messages()]
        assert got == plain([]) and len(got) > 0
        conns = ours.connections[::2]
        assert [(c.id, t, bytes(d)) for c, t, d in ours.messages(conns)] == plain(conns)
        mid = got[len(got) // 2][1]
        assert [t for _, t, _ in ours.messages(start=mid)] == [t for _, t, _ in Reader.messages(theirs, start=mid)]


def test_mcap_ros1_profile_and_damaged_files(realdata: Path) -> None:
    for name in ("compressed.mcap", "uncompressed.mcap"):
        report = inspect_session(realdata / "bags/mcap_rust_crate_fixtures" / name).as_dict()
        counts = {t["name"]: t["count"] for t in report["topics"]}
        assert counts == {"/diagnostics": 52, "/tf": 774}
        assert all(t["decodable"] for t in report["topics"])
        assert len(report["tf"]["edges"]) > 0
    pad = inspect_session(realdata / "bags/mcap_rust_crate_fixtures/zstd_chunk_with_padding.mcap").as_dict()
    assert any("12 messages reference channel id 0" in p["message"] for p in pad["problems"])


def test_rosbag2_metadata_quirks(realdata: Path) -> None:
    base = realdata / "bags/rosbag2_fixtures"
    v1 = inspect_session(base / "historical/v1_test_at_fd39d6e").as_dict()
    assert v1["message_count"] == 7
    assert any("lacks topic_metadata" in n for n in v1["notes"])
    # Topic ids in the database differ from the order in metadata.yaml; every message is still found.
    talker = inspect_session(base / "rosbag2_py/test/resources/sqlite3/talker").as_dict()
    assert {t["name"]: t["count"] for t in talker["topics"] if t["count"]} == {"/topic": 10, "/rosout": 10}
    wrong = inspect_session(base / "rosbag2_tests/resources/mcap/wrong_rmw_test").as_dict()
    assert any("'wrong_format' is not supported" in (t["problem"] or "") for t in wrong["topics"])
    split = inspect_session(base / "rosbag2_py/test/resources/sqlite3/wbag").as_dict()
    assert split["message_count"] == 6074
