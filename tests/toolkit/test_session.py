from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from toolkit.config import config_from_dict
from toolkit.errors import SessionError, SyncError
from toolkit.records import CameraIntrinsics
from toolkit.session import FrameIterator, SessionWriter, inspect_session, open_session
from toolkit.session.inspect import pair_stamps
from toolkit.session.intrinsics import load_camera_yaml, write_camera_yaml
from toolkit.session.register import register_depth, register_depth_pair
from toolkit.session.sample import WALL_X_M, camera_pose_in_map

FORMATS = ["ros1", "ros2-sqlite3", "ros2-mcap", "mcap"]


@pytest.mark.parametrize("fmt", FORMATS)
def test_every_format_reads_back_with_roles_sync_and_pose(make_session: Callable[..., Path], fmt: str) -> None:
    path = make_session(fmt, frames=6)
    report = inspect_session(path).as_dict()
    assert report["format"] == fmt
    roles = report["roles"]
    assert roles["color"] == "/camera/color/image_raw" and roles["depth"] == "/camera/depth/image_rect_raw"
    assert roles["color_info"] == "/camera/color/camera_info" and roles["depth_info"] == "/camera/depth/camera_info"
    assert (roles["scan"], roles["map"], roles["odom"]) == ("/scan", "/map", "/odom")
    assert report["tf"]["camera_chain"] == ["map", "odom", "base_link", "camera_color_optical_frame"]
    assert report["tf"]["connected"]
    assert report["sync"]["pairs"] == 6 and report["sync"]["pairs_with_pose"] == 6
    assert [p for p in report["problems"] if p["severity"] == "error"] == []
    counts = {t["name"]: t["count"] for t in report["topics"]}
    assert counts["/camera/color/image_raw"] == 6 and counts["/tf_static"] == 1
    assert report["topics"][1]["header_offset_ms"] == pytest.approx(5.0)  # receive = header + 5 ms
    with open_session(path) as s:
        assert sum(1 for _ in s.messages()) == report["message_count"]
        frames = list(FrameIterator(s))
    assert len(frames) == 6
    f = frames[2]
    assert f.color.shape == (48, 64, 3) and f.depth_m.shape == (48, 64)
    assert np.allclose(f.T_map_cam, camera_pose_in_map((f.stamp_ns - frames[0].stamp_ns) / 1e9), atol=1e-9)
    assert f.grid is not None and f.grid.data.max() == 100


@pytest.mark.parametrize("fmt", ["ros1", "mcap"])
def test_the_type_store_holds_the_topics_types_and_what_they_are_built_of(make_session: Callable[..., Path], fmt: str) -> None:
    """Opening a session registers the types of its topics and every type their fields use (through
    arrays and sequences too), not the whole default store; every message still decodes."""
    path = make_session(fmt, frames=3)
    with open_session(path) as s:
        assert s._store is not None
        have = set(s._store.fielddefs)
        used = {t.msgtype for t in s.topics.values()}
        assert used <= have and all(t.decodable for t in s.topics.values())
        built_of = {"std_msgs/msg/Header", "geometry_msgs/msg/TransformStamped", "geometry_msgs/msg/Quaternion"}
        assert built_of <= have  # Header via Image; the TF types through TFMessage's sequence
        assert "nav_msgs/msg/MapMetaData" in have and "geometry_msgs/msg/Pose" in have  # via OccupancyGrid
        assert "sensor_msgs/msg/Joy" not in have and len(have) < 40
        for msg in s.messages():
            s.decode(msg)


def test_a_topic_carrying_two_types_decodes_both(tmp_path: Path) -> None:
    """A ROS1 bag with two connections of different types on one topic: the store holds the
    topic's listed type, and the other connection's type is registered when its message comes."""
    from rosbags.rosbag1 import Writer

    from toolkit.session.typestore import ros1_store

    st = ros1_store()
    path = tmp_path / "two.bag"
    with Writer(path) as w:
        a = w.add_connection("/x", "std_msgs/msg/String", typestore=st)
        b = w.add_connection("/x", "geometry_msgs/msg/PointStamped", typestore=st)
        w.write(a, 1, st.serialize_ros1(st.types["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String"))
        point = st.types["geometry_msgs/msg/PointStamped"](
            header=st.types["std_msgs/msg/Header"](
                seq=0, stamp=st.types["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="map"
            ),
            point=st.types["geometry_msgs/msg/Point"](x=1.0, y=2.0, z=3.0),
        )
        w.write(b, 2, st.serialize_ros1(point, "geometry_msgs/msg/PointStamped"))
    with open_session(path) as s:
        got = [s.decode(m) for m in s.messages()]
    assert got[0].data == "hi" and (got[1].point.x, got[1].header.frame_id) == (1.0, "map")


def _wall_error(frame) -> float:
    """Largest error of the registered depth against the analytic wall, over valid pixels."""
    K, T = frame.K, frame.T_map_cam
    v, u = np.nonzero(frame.depth_m > 0)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], 1)
    dx = rays @ T[:3, :3].T[:, 0]
    z_true = (WALL_X_M - T[0, 3]) / dx
    return float(np.max(np.abs(frame.depth_m[v, u] - z_true)))


def test_unregistered_depth_is_registered_into_color(make_session: Callable[..., Path]) -> None:
    path = make_session("ros1", frames=3)
    with open_session(path) as s:
        frame = list(FrameIterator(s))[1]
    valid = frame.depth_m > 0
    assert valid.mean() > 0.8
    # Registered depth follows the wall as the color camera sees it; the error is the 1 mm
    # quantisation plus the nearest-pixel step of the 2.5 cm baseline.
    assert _wall_error(frame) < 0.03


@pytest.mark.parametrize(
    "spec",
    [
        {"registered": True, "compressed": True, "depth_encoding": "compressedDepth"},
        {"depth_encoding": "32FC1"},
    ],
)
def test_variants_of_encoding(make_session: Callable[..., Path], spec: dict) -> None:
    path = make_session("ros2-mcap", frames=3, **spec)
    with open_session(path) as s:
        frames = list(FrameIterator(s))
    assert len(frames) == 3
    assert _wall_error(frames[0]) < 0.03


def test_missing_camera_info_asks_for_intrinsics_file(make_session: Callable[..., Path], tmp_path: Path) -> None:
    path = make_session("ros1", frames=3, with_camera_info=False, registered=True)
    with (
        open_session(path) as s,
        pytest.raises(SyncError, match=r"no CameraInfo for /camera/color/image_raw: pass --intrinsics FILE"),
    ):
        list(FrameIterator(s))
    report = inspect_session(path).as_dict()
    assert any("pass --intrinsics FILE" in p["fix"] for p in report["problems"])
    cam = CameraIntrinsics(64, 48, np.array([[45.7, 0, 31.5], [0, 45.7, 23.5], [0, 0, 1]]))
    write_camera_yaml(tmp_path / "cam.yaml", cam)
    assert np.allclose(load_camera_yaml(tmp_path / "cam.yaml").K, cam.K)
    cfg = config_from_dict({"session": {"intrinsics_file": str(tmp_path / "cam.yaml")}})
    with open_session(path) as s:
        assert len(list(FrameIterator(s, cfg))) == 3


def test_camera_extrinsic_from_config_when_tf_lacks_it(make_session: Callable[..., Path]) -> None:
    path = make_session("ros1", frames=3, with_camera_tf=False, registered=True)
    with open_session(path) as s:
        it = FrameIterator(s)
        frames = list(it)
    assert len(frames) == 3
    assert any("configured camera extrinsic" in n for n in it.stats.notes)
    # The default extrinsic equals the sample's mount, so the pose is still the true one.
    assert np.allclose(frames[1].T_map_cam, camera_pose_in_map((frames[1].stamp_ns - frames[0].stamp_ns) / 1e9), atol=1e-9)


def test_tolerance_drops_pairs_and_counts_why(make_session: Callable[..., Path]) -> None:
    path = make_session("ros1", frames=4)
    cfg = config_from_dict({"session": {"time_tolerance_ms": 1.0}})  # depth is 2 ms after color
    with open_session(path) as s:
        it = FrameIterator(s, cfg)
        assert list(it) == []
    assert it.stats.dropped["no depth within tolerance"] == 4
    assert it.stats.dropped["depth without color"] == 4


def test_pair_stamps_uses_each_depth_once() -> None:
    pairs = pair_stamps([0, 10, 20], [1, 2, 19], 5)
    assert pairs == [(0, 0), (2, 2)]
    assert pair_stamps([0, 1], [0], 5) == [(0, 0)]


def test_registration_keeps_the_nearest_point() -> None:
    cam = CameraIntrinsics(4, 4, np.array([[2.0, 0, 1.5], [0, 2.0, 1.5], [0, 0, 1]]))
    depth = np.zeros((4, 4), np.float32)
    depth[1, 1], depth[1, 2] = 2.0, 1.0
    T = np.eye(4)
    T[0, 3] = -1.0  # a baseline that puts both points on one color pixel
    out = register_depth(depth, cam, cam, T)
    # u' = (x - 1) / z * 2 + 1.5 with x = (u - 1.5) / 2 * z: both points land on u' = 0.
    assert out[1, 0] == pytest.approx(1.0)
    assert np.count_nonzero(out) == 1


def _zbuffer_numpy(depth, dc, tc, T, size):
    """The registration written plainly in numpy, float32 like the kernel: the reference it must equal."""
    v, u = np.nonzero(depth > 0)
    z = depth[v, u]
    x = ((u - dc.cx) / dc.fx).astype(np.float32) * z
    y = ((v - dc.cy) / dc.fy).astype(np.float32) * z
    R, t = T[:3, :3].astype(np.float32), T[:3, 3].astype(np.float32)
    with np.errstate(invalid="ignore"):  # the inf pixel: inf * 0
        p = [R[i, 0] * x + R[i, 1] * y + R[i, 2] * z + t[i] for i in range(3)]
    keep = p[2] > 1e-6
    xc, yc, zc = (q[keep] for q in p)
    uc = np.rint(xc / zc * np.float32(tc.fx) + np.float32(tc.cx)).astype(np.int64)
    vc = np.rint(yc / zc * np.float32(tc.fy) + np.float32(tc.cy)).astype(np.int64)
    ok = (uc >= 0) & (uc < size[0]) & (vc >= 0) & (vc < size[1])
    flat = np.full(size[0] * size[1], np.inf, np.float32)
    np.minimum.at(flat, vc[ok] * size[0] + uc[ok], zc[ok])
    flat[np.isinf(flat)] = 0
    return flat.reshape(size[1], size[0])


def test_registration_equals_the_plain_numpy_z_buffer_and_registers_a_repaired_copy_alongside() -> None:
    import cv2

    rng = np.random.default_rng(3)
    dc = CameraIntrinsics(128, 106, np.array([[91.0, 0, 64.2], [0, 91.5, 53.1], [0, 0, 1]]))
    cc = CameraIntrinsics(96, 80, np.array([[80.0, 0, 47.6], [0, 80.0, 40.3], [0, 0, 1]]))
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.02, -0.03, 0.01]))[0]
    T[:3, 3] = [-0.052, 0.004, 0.01]
    yy, xx = np.mgrid[0:106, 0:128]
    depth = (1.2 + 0.01 * xx + 0.005 * yy + rng.normal(0, 0.02, (106, 128))).astype(np.float32)
    depth[rng.random(depth.shape) < 0.25] = 0
    depth[5, 5], depth[6, 6] = np.nan, np.inf  # never valid
    ours = register_depth(depth, dc, cc, T)
    ref = _zbuffer_numpy(depth, dc, cc, T, (96, 80))
    assert ours.shape == (80, 96) and np.count_nonzero(ours) > 3000
    assert np.array_equal(ours, ref)
    repaired = np.where(depth > 0, depth, np.float32(2.5))
    raw, rep = register_depth_pair(depth, repaired, dc, cc, T)
    assert np.array_equal(raw, ours)
    assert np.array_equal(rep, register_depth(repaired, dc, cc, T))
    assert np.count_nonzero(rep) > np.count_nonzero(raw)
    with pytest.raises(ValueError, match="differ in shape"):
        register_depth_pair(depth, repaired[:10], dc, cc, T)
    # A denser color camera: the depth goes into a grid of the depth camera's density, then is enlarged
    # (nearest neighbour) to the color size, as OpenCV's INTER_NEAREST resize does it.
    dense = CameraIntrinsics(190, 158, np.array([[160.0, 0, 95.3], [0, 160.0, 79.1], [0, 0, 1]]))
    big = register_depth(depth, dc, dense, T)
    gw, gh = round(190 * 91 / 160), round(158 * 91 / 160)
    small = _zbuffer_numpy(depth, dc, dense.scaled(gw, gh), T, (gw, gh))
    assert big.shape == (158, 190) and np.count_nonzero(big) > 15000
    assert np.array_equal(big, cv2.resize(small, (190, 158), interpolation=cv2.INTER_NEAREST))


def test_the_iterator_repairs_unregistered_depth_before_registering_it(make_session: Callable[..., Path]) -> None:
    from toolkit.repair import repair_depth

    path = make_session("ros1", frames=3)
    with open_session(path) as s:
        plain = list(FrameIterator(s))
        it = FrameIterator(s, repair=True)
        fixed = list(it)
        later = list(FrameIterator(s, config_from_dict({"repair": {"at": "registered"}}), repair=True))
    assert all(f.depth_repaired_m is None for f in plain + later)
    for a, b in zip(plain, fixed, strict=True):
        assert np.array_equal(a.depth_m, b.depth_m)  # the raw registered depth is unchanged
        rep = b.depth_repaired_m
        assert rep is not None and rep.shape == b.depth_m.shape
        assert np.count_nonzero(rep) >= np.count_nonzero(b.depth_m)
        valid = b.depth_m > 0
        assert np.array_equal(rep[valid], b.depth_m[valid])
    assert it.repair_s > 0
    # The registered copy of the repaired sensor image, not a repair of the registered image.
    assert not np.array_equal(fixed[1].depth_repaired_m, repair_depth(fixed[1].depth_m).depth)


def test_registering_ahead_in_a_thread_gives_the_same_frames_in_the_same_order(make_session: Callable[..., Path]) -> None:
    path = make_session("ros1", frames=8)
    with open_session(path) as s:
        inline = list(FrameIterator(s, repair=True))
        threads: list[str] = []
        ahead_it = FrameIterator(
            s, repair=True, register_ahead=3, thread_setup=lambda: threads.append(threading.current_thread().name)
        )
        ahead = list(ahead_it)
        limited = list(FrameIterator(s, repair=True, register_ahead=3, limit=5))
    assert len(inline) == 8 and threads and threads[0].startswith("semmap-register")
    assert ahead_it.repair_s > 0 and ahead_it.stats.frames == 8
    for a, b in zip(inline, ahead, strict=True):
        assert (a.index, a.stamp_ns, a.depth_stamp_ns) == (b.index, b.stamp_ns, b.depth_stamp_ns)
        assert np.array_equal(a.depth_m, b.depth_m) and np.array_equal(a.depth_repaired_m, b.depth_repaired_m)
        assert np.array_equal(a.color, b.color) and np.array_equal(a.T_map_cam, b.T_map_cam)
    assert [f.index for f in limited] == [0, 1, 2, 3, 4]


def test_an_error_in_the_registering_thread_reaches_the_iterating_one(
    make_session: Callable[..., Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    path = make_session("ros1", frames=6)
    calls = []
    real = FrameIterator._register

    def failing(self: FrameIterator, *args: Any) -> Any:
        calls.append(threading.current_thread().name)
        if len(calls) == 4:
            raise RuntimeError("registration failed")
        return real(self, *args)

    monkeypatch.setattr(FrameIterator, "_register", failing)
    got: list[int] = []

    def read_all() -> None:
        with open_session(path) as s:
            got.extend(frame.index for frame in FrameIterator(s, repair=True, register_ahead=2))

    with pytest.raises(RuntimeError, match="registration failed"):
        read_all()
    assert got == [0, 1, 2] and all(name.startswith("semmap-register") for name in calls)


@pytest.mark.parametrize("ahead", [0, 2])
def test_a_resumed_iterator_skips_the_earlier_pairs_undecoded_and_counts_what_they_dropped(
    make_session: Callable[..., Path], monkeypatch: pytest.MonkeyPatch, ahead: int
) -> None:
    from toolkit.errors import DecodeError
    from toolkit.session import decode as dec
    from toolkit.session.sync import ResumePoint

    path = make_session("ros1", frames=10)
    with open_session(path) as s:
        stamps = [f.stamp_ns for f in FrameIterator(s)]
    broken = {stamps[2]}  # the third color image does not decode: no frame, a drop and its note
    real = FrameIterator._color
    decoded: list[FrameIterator] = []

    def flaky(self: FrameIterator, msg: Any, obj: Any) -> Any:
        decoded.append(self)
        if dec.header_stamp_ns(obj) in broken:
            raise DecodeError(f"{msg.topic}: not a JPEG", "broken")
        return real(self, msg, obj)

    monkeypatch.setattr(FrameIterator, "_color", flaky)
    with open_session(path) as s:
        full_it = FrameIterator(s, repair=True, register_ahead=ahead)
        full = list(full_it)
        first = FrameIterator(s, repair=True, register_ahead=ahead)
        head = [f for _, f in zip(range(5), first, strict=False)]
        at = first.resume_point(5)
        assert at is not None and first.resume_point(0) is None
        with pytest.raises(ValueError, match="not been read"):
            first.resume_point(9)
        at = ResumePoint.from_json(at.to_json())  # as saved in a replay's state
        second = FrameIterator(s, repair=True, register_ahead=ahead, resume=at)
        rest = list(second)
        third = FrameIterator(s, repair=True, register_ahead=ahead, resume=second.resume_point(7))
        last = list(third)
    assert len(full) == 9 and full_it.stats.dropped["color broken"] == 1
    assert [f.index for f in head] == [0, 1, 2, 3, 4] and [f.index for f in rest] == [5, 6, 7, 8]
    assert [f.index for f in last] == [7, 8]
    # Pairs 0-5 made frames 0-4 and the drop: the resumed iterator decodes only pairs 6-9.
    assert at.index == 5 and at.pairs == 6
    assert sum(d is second for d in decoded) == 4 and sum(d is third for d in decoded) == 2
    for a, b in zip(full[5:], rest, strict=True):
        assert (a.index, a.stamp_ns, a.depth_stamp_ns) == (b.index, b.stamp_ns, b.depth_stamp_ns)
        assert np.array_equal(a.depth_m, b.depth_m) and np.array_equal(a.depth_repaired_m, b.depth_repaired_m)
        assert np.array_equal(a.color, b.color) and np.array_equal(a.T_map_cam, b.T_map_cam)
    for it in (second, third):
        assert it.stats.frames == full_it.stats.frames == 9
        assert it.stats.dropped == full_it.stats.dropped
        assert it.stats.notes == full_it.stats.notes and any("not a JPEG" in n for n in it.stats.notes)
    with pytest.raises(ValueError):
        ResumePoint.from_json('{"index": 5, "pairs": 2, "late": [], "sizes": {}, "registration": {}}')
    bad = '{"checked_pair": 0, "T_color_depth": [[1.0]], "depth_from_color": false}'
    with pytest.raises(ValueError, match="4x4"):
        ResumePoint.from_json('{"index": 5, "pairs": 6, "late": [], "sizes": {}, "registration": ' + bad + "}")


def test_bad_files_are_refused_with_the_cause(tmp_path: Path, make_session: Callable[..., Path]) -> None:
    with pytest.raises(SessionError, match=r"no such file or folder"):
        open_session(tmp_path / "missing.bag")
    (tmp_path / "empty.bag").write_bytes(b"")
    with pytest.raises(SessionError, match=r"empty\.bag: file is empty"):
        open_session(tmp_path / "empty.bag")
    (tmp_path / "junk.bag").write_bytes(b"hello world, not a bag")
    with pytest.raises(SessionError, match=r"junk\.bag: unknown session format"):
        open_session(tmp_path / "junk.bag")
    good = make_session("ros1", frames=3)
    cut = tmp_path / "cut.bag"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(SessionError, match=r"cut\.bag: cannot open"):
        open_session(cut)
    mgood = make_session("mcap", frames=3)
    mcut = tmp_path / "cut.mcap"
    mcut.write_bytes(mgood.read_bytes()[: mgood.stat().st_size // 2])
    with pytest.raises(SessionError, match=r"cut\.mcap: not a readable MCAP file: truncated"):
        open_session(mcut)


def test_unknown_topic_is_named(make_session: Callable[..., Path]) -> None:
    with (
        open_session(make_session("ros1", frames=2)) as s,
        pytest.raises(SessionError, match=r"topic '/nope' is not in this session"),
    ):
        list(s.messages(["/nope"]))


def test_writer_leaves_nothing_on_error(tmp_path: Path) -> None:
    out = tmp_path / "x"
    w = SessionWriter(out, "ros2-sqlite3")
    w.write("/a", 1, w.build("std_msgs/msg/String", data="hi"))
    with pytest.raises(RuntimeError), w:
        raise RuntimeError("boom")
    assert not out.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("mode", ["FILE", "MESSAGE"])
@pytest.mark.parametrize("storage", ["SQLITE3", "MCAP"])
def test_zstd_compressed_ros2_bags(tmp_path: Path, mode: str, storage: str) -> None:
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    from toolkit.session.typestore import ros2_store

    store = ros2_store()
    out = tmp_path / "zbag"
    writer = Writer(out, version=9, storage_plugin=getattr(StoragePlugin, storage))
    writer.set_compression(getattr(CompressionMode, mode), CompressionFormat.ZSTD)
    with writer:
        conn = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
        for i in range(5):
            msg = store.types["std_msgs/msg/String"](data=f"hello {i}")
            writer.write(conn, 1000 + i, store.serialize_cdr(msg, "std_msgs/msg/String"))
    with open_session(out) as s:
        assert s.topics["/chatter"].count == 5
        texts = [s.decode(m).data for m in s.messages()]
    assert texts == [f"hello {i}" for i in range(5)]
