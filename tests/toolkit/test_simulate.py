"""The simulator: sessions in every format read back with all roles, ground truth that agrees with the
rendering, a map whose walls are occupied, Kinect-like depth defects, determinism, the dataset."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from toolkit.cli.main import cli
from toolkit.config import PipelineConfig
from toolkit.errors import UsageError
from toolkit.session.decode import decode_depth, decode_laser_scan, decode_occupancy_grid
from toolkit.session.inspect import inspect_session
from toolkit.session.reader import open_session
from toolkit.session.sync import FrameIterator
from toolkit.sim.dataset import DatasetSpec, simulate_dataset
from toolkit.sim.render import Renderer
from toolkit.sim.robot import MotionLimits, drive_route, free_space
from toolkit.sim.scene import DOOR_WIDTH
from toolkit.sim.session import KinectRig, SimSpec, simulate_session, truth_path
from toolkit.sim.truth import amodal_box
from toolkit.sim.world import CLASSES, WORLD_NAMES, make_world

SMALL = SimSpec(frames=12, rig=KinectRig(color_size=(320, 180)))
NAMES = {"ros1": "s.bag", "ros2-sqlite3": "s_db3", "ros2-mcap": "s_mcap", "mcap": "s.mcap"}


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("sim")
    out = {}
    for fmt, name in NAMES.items():
        out[fmt] = simulate_session(root / name, fmt, SMALL).session
    return out


@pytest.fixture(scope="module")
def long_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four seconds of the apartment, registered depth included."""
    root = tmp_path_factory.mktemp("simlong")
    spec = dataclasses.replace(SMALL, frames=120, registered_depth=True)
    return simulate_session(root / "long.bag", "ros1", spec).session


def _truth(session: Path) -> dict:
    return json.loads(truth_path(session).read_text())


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for f in files:
        h.update(str(f.relative_to(path)).encode() if path.is_dir() else b"")
        h.update(f.read_bytes())
    return h.hexdigest()


# --------------------------------------------------------------------------------------------- worlds
@pytest.mark.parametrize(("name", "seed"), [("apartment", 0), ("lab", 0), ("random", 1), ("random", 2)])
def test_worlds_are_furnished_without_overlaps(name: str, seed: int) -> None:
    world = make_world(name, seed)
    labels = {o.label for o in world.objects if o.label}
    assert len(labels) >= 4, labels
    floor = [o for o in world.objects if o.z0 == 0]
    for i, a in enumerate(floor):
        room = world.rooms[a.room]
        for x, y in a.footprint():
            assert room.x0 <= x <= room.x1
            assert room.y0 <= y <= room.y1
        for b in floor[i + 1 :]:
            if a.label == "chair" or b.label == "chair":
                continue  # chairs tuck under desks
            from toolkit.sim.world import _polys_overlap

            assert not _polys_overlap(a.footprint(), b.footprint()), (a.label, b.label)
    assert make_world(name, seed) == world  # deterministic


def test_named_worlds_cover_all_classes_and_random_worlds_differ() -> None:
    labels = set()
    for name in WORLD_NAMES:
        labels |= {o.label for o in make_world(name).objects if o.label}
    assert labels == set(CLASSES)
    assert make_world("random", 1).objects != make_world("random", 2).objects
    assert make_world("lab", 5) == make_world("lab", 0)  # named worlds ignore the seed


def test_every_named_world_has_a_floor_plan_and_every_plan_a_name() -> None:
    from toolkit.sim.world import _floor_plans

    assert set(_floor_plans()) == set(WORLD_NAMES)
    flat = make_world("apartment")
    # the apartment's kitchen door is the one widened by 0.3 m in the plan file
    assert sorted(round(d.width - DOOR_WIDTH, 3) for d in flat.doorways) == [0.0, 0.0, 0.0, 0.3]


def test_unknown_world_is_a_usage_error() -> None:
    r = CliRunner().invoke(cli, ["simulate", "session", "x.bag", "--format", "ros1", "--world", "castle"])
    assert r.exit_code == 2
    assert "unknown world 'castle'" in r.output


# --------------------------------------------------------------------------------------------- robot
def test_robot_obeys_limits_and_stays_in_free_space() -> None:
    world = make_world("apartment")
    lim = MotionLimits()
    traj = drive_route(world, 40.0, seed=3, limits=lim)
    assert np.abs(traj.v).max() <= lim.v_max + 1e-9
    assert np.abs(traj.w).max() <= lim.w_max + 1e-9
    assert np.abs(np.diff(traj.v)).max() * 100 <= lim.a_max + 1e-6
    assert traj.path_length > 3.0
    clear, (ox, oy) = free_space(world, 0.1)
    r = np.rint((traj.y - oy) / 0.1).astype(int)
    c = np.rint((traj.x - ox) / 0.1).astype(int)
    assert clear[r, c].min() >= lim.radius - 0.1
    # Odometry drifts away from the truth; the SLAM estimate stays within a few centimetres.
    slam_err = np.hypot(traj.slam[:, 0] - traj.x, traj.slam[:, 1] - traj.y)
    assert slam_err.max() < 0.05


# --------------------------------------------------------------------------------------------- sessions
@pytest.mark.parametrize("fmt", list(NAMES))
def test_session_reads_back_with_all_roles_and_a_complete_tf_chain(sessions: dict[str, Path], fmt: str) -> None:
    rep = inspect_session(sessions[fmt], PipelineConfig()).as_dict()
    roles = rep["roles"]
    assert roles["color"] == "/kinect2/qhd/image_color_rect"
    assert roles["depth"] == "/kinect2/sd/image_depth_rect"
    assert roles["color_info"] == "/kinect2/qhd/camera_info"
    assert roles["depth_info"] == "/kinect2/sd/camera_info"
    assert (roles["scan"], roles["map"], roles["odom"]) == ("/scan", "/map", "/odom")
    assert rep["problems"] == [], rep["problems"]
    assert rep["sync"]["pairs"] == SMALL.frames
    assert rep["sync"]["pairs_with_pose"] == SMALL.frames
    chain = rep["tf"]["camera_chain"]
    assert chain[0] == "map" and chain[-1] == "kinect2_rgb_optical_frame", chain


def test_tf_pose_matches_truth_within_slam_error(sessions: dict[str, Path]) -> None:
    truth = _truth(sessions["ros1"])
    by_stamp = {f["stamp_ns"]: np.array(f["T_map_cam"]) for f in truth["frames"]}
    with open_session(sessions["ros1"]) as s:
        frames = list(FrameIterator(s, PipelineConfig()))
    assert len(frames) == SMALL.frames
    for f in frames:
        T_true = by_stamp[f.stamp_ns]
        assert f.T_map_cam is not None
        assert np.linalg.norm(f.T_map_cam[:3, 3] - T_true[:3, 3]) < 0.05
        cosang = (np.trace(f.T_map_cam[:3, :3].T @ T_true[:3, :3]) - 1) / 2
        assert math.degrees(math.acos(min(1.0, cosang))) < 1.5


def test_ground_truth_boxes_agree_with_the_rendered_id_image(long_session: Path) -> None:
    truth = _truth(long_session)
    world = make_world(truth["world"]["name"])
    renderer = Renderer(world)
    cam = SMALL.rig.color_camera()
    K = np.array(truth["cameras"]["color"]["K"])
    assert np.allclose(K, cam.K)
    checked_full = checked = 0
    for fr in truth["frames"][::10]:
        T = np.array(fr["T_map_cam"])
        view = renderer.view(cam, T)
        for o in fr["objects"]:
            mask = view.object_id == o["id"]
            assert mask.sum() == o["pixels"]
            rows, cols = np.nonzero(mask.any(1))[0], np.nonzero(mask.any(0))[0]
            assert o["box"] == [cols[0], rows[0], cols[-1] + 1, rows[-1] + 1]
            ax0, ay0, ax1, ay1 = o["amodal_box"]
            x0, y0, x1, y1 = o["box"]
            assert ax0 - 1 <= x0 and ay0 - 1 <= y0 and x1 <= ax1 + 1 and y1 <= ay1 + 1  # visible inside amodal
            if o["visible_fraction"] > 0.995 and o["pixels"] > 200:
                assert np.allclose(o["box"], o["amodal_box"], atol=1.5), o
                checked_full += 1
            # The object's centre, projected with the truth's K and pose, falls in its amodal box
            # when the whole object is in view.
            obj = next(w for w in truth["world"]["objects"] if w["id"] == o["id"])
            p = np.linalg.inv(T) @ np.array([*obj["centre"], 1.0])
            if p[2] > 0 and o["visible_fraction"] > 0.9:
                u, v = K[0, 0] * p[0] / p[2] + K[0, 2] + 0.5, K[1, 1] * p[1] / p[2] + K[1, 2] + 0.5
                assert ax0 - 2 <= u <= ax1 + 2 and ay0 - 2 <= v <= ay1 + 2
            checked += 1
    assert checked >= 10
    assert checked_full >= 1


def test_amodal_box_clips_at_the_near_plane() -> None:
    world = make_world("apartment")
    renderer = Renderer(world)
    cam = SMALL.rig.color_camera()
    obj = world.objects[0]
    v, t = renderer.object_meshes[obj.id]
    # A camera standing inside the object's footprint, looking along +x: part of it is behind.
    T = np.eye(4)
    T[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    T[:3, 3] = (obj.xy[0], obj.xy[1], 0.4)
    box = amodal_box(v, t, cam, T)
    assert box is not None
    assert box[0] >= 0 and box[2] <= cam.width


def test_occupancy_grid_marks_walls_occupied_and_grows(long_session: Path) -> None:
    truth = _truth(long_session)
    grids = []
    with open_session(long_session) as s:
        for msg in s.messages(["/map"]):
            grids.append(decode_occupancy_grid(s.decode(msg)))
    assert len(grids) >= 3
    assert grids[-1].width * grids[-1].height >= grids[0].width * grids[0].height
    g = grids[-1]
    known = g.data >= 0
    assert set(np.unique(g.data)) <= {-1, 0, 100}
    occ_hits = occ_known = free_in_wall = 0
    for w in truth["world"]["walls"]:
        (cx, cy), (sx, sy) = w["centre"], w["size"]
        n = int(max(sx, sy) / 0.05)
        ts = np.linspace(-0.5, 0.5, n)
        pts = np.stack([cx + ts * (sx if sx > sy else 0), cy + ts * (sy if sy >= sx else 0)], 1)
        cells = g.world_to_cell(pts)  # (col, row)
        ok = (cells[:, 0] >= 1) & (cells[:, 0] < g.width - 1) & (cells[:, 1] >= 1) & (cells[:, 1] < g.height - 1)
        for c, r in cells[ok]:
            win = g.data[r - 1 : r + 2, c - 1 : c + 2]
            if known[r, c]:
                occ_known += 1
                occ_hits += bool((win == 100).any())
                free_in_wall += g.data[r, c] == 0
    assert occ_known > 50
    assert occ_hits / occ_known > 0.9
    assert free_in_wall / occ_known < 0.05
    # Where the laser went is free (the laser sits 15 cm ahead of base_link).
    rows = np.array(truth["robot_poses"]["rows"])
    lx = truth["laser"]["T_base_laser"][0][3]
    laser_xy = rows[:, 1:3] + lx * np.stack([np.cos(rows[:, 3]), np.sin(rows[:, 3])], 1)
    cells = g.world_to_cell(laser_xy)
    assert (g.data[cells[:, 1], cells[:, 0]] == 0).mean() > 0.95


def test_a_padded_map_keeps_the_explored_cells_where_they_are() -> None:
    """``SimSpec.map_min_cells`` (``--map-cells``): a big canvas of unknown cells around the same map."""
    from toolkit.sim.mapping import GridMapper

    world = make_world("apartment", 0)
    mapper = GridMapper(world.bounds, 0.05)
    angles = np.linspace(-2.0, 2.0, 200)
    pose = np.eye(4)
    pose[:2, 3] = world.bounds[0] + 1.0, world.bounds[1] + 1.0
    mapper.integrate(pose, angles, np.full(200, 2.0), 10.0)
    plain, big = mapper.grid(0), mapper.grid(0, min_cells=1000)
    assert plain is not None and big is not None
    assert (big.height, big.width) == (1000, 1000) and plain.width < 1000
    known = np.argwhere(plain.data >= 0)[:50]  # (row, col)
    where = plain.cell_to_world(known[:, ::-1])
    c, r = big.world_to_cell(where).T
    assert np.array_equal(big.data[r, c], plain.data[known[:, 0], known[:, 1]])
    assert (big.data >= 0).sum() == (plain.data >= 0).sum()


def test_depth_has_kinect_defects_and_is_accurate_where_valid(long_session: Path) -> None:
    truth = _truth(long_session)
    world = make_world(truth["world"]["name"])
    renderer = Renderer(world)
    rig = SMALL.rig
    cam_d = rig.depth_camera()
    T_base_ir = np.array(truth["cameras"]["depth"]["T_base_cam"])
    rows = {r[0]: r for r in truth["robot_poses"]["rows"]}
    fr_by_depth = {f["depth_stamp_ns"]: f for f in truth["frames"]}
    seen = 0
    with open_session(long_session) as s:
        for msg in s.messages(["/kinect2/sd/image_depth_rect"]):
            obj = s.decode(msg)
            d = decode_depth(obj)
            stamp = obj.header.stamp.sec * 1_000_000_000 + obj.header.stamp.nanosec
            fr = fr_by_depth[stamp]
            assert d.shape == (424, 512)
            invalid = d == 0
            assert 0.03 < invalid.mean() < 0.5
            assert abs(invalid.mean() - fr["invalid_depth_fraction"]) < 1e-3
            assert invalid[0, 0] and invalid[-1, -1] and invalid[0, -1] and invalid[-1, 0]  # rectification corners
            valid = d[~invalid]
            assert valid.min() >= 0.49 and valid.max() <= 4.51
            if seen % 40 == 0:  # against an exact render at the true depth-camera pose (robot pose at the color stamp)
                _, x, y, yaw = rows[fr["stamp_ns"]]
                c, s_ = math.cos(yaw), math.sin(yaw)
                T_map_base = np.array([[c, -s_, 0, x], [s_, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1]])
                exact = renderer.view(cam_d, T_map_base @ T_base_ir).depth
                err = np.abs(d - exact)[~invalid]
                assert np.median(err) < 0.02  # the robot moves a little between the color and depth stamps
            seen += 1
    assert seen == 120


def test_registered_depth_is_at_color_resolution(long_session: Path) -> None:
    with open_session(long_session) as s:
        msg = next(iter(s.messages(["/kinect2/qhd/image_depth_rect"])))
        d = decode_depth(s.decode(msg))
    assert d.shape == (180, 320)
    assert 0.2 < (d > 0).mean() < 0.98


def test_laser_scan_is_hokuyo_like(sessions: dict[str, Path]) -> None:
    with open_session(sessions["mcap"]) as s:
        scan = decode_laser_scan(s.decode(next(iter(s.messages(["/scan"])))))
    assert len(scan.ranges_m) == 683
    assert math.isclose(scan.angle_increment * 682, math.radians(240), rel_tol=1e-6)
    finite = scan.ranges_m[np.isfinite(scan.ranges_m)]
    assert finite.size > 300 and finite.max() <= 5.6


def test_same_seed_gives_identical_bytes_and_another_seed_does_not(tmp_path: Path) -> None:
    spec = dataclasses.replace(SMALL, frames=4, world="random", seed=5)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    for fmt, name in NAMES.items():
        a = simulate_session(tmp_path / "a" / name, fmt, spec).session
        b = simulate_session(tmp_path / "b" / name, fmt, spec).session
        assert _digest(a) == _digest(b), fmt
        assert truth_path(a).read_bytes() == truth_path(b).read_bytes()
    c = simulate_session(tmp_path / "c.bag", "ros1", dataclasses.replace(spec, seed=6)).session
    assert _digest(c) != _digest(tmp_path / "a" / "s.bag")


def test_existing_output_is_refused_and_left_alone(tmp_path: Path) -> None:
    out = tmp_path / "x.bag"
    out.write_bytes(b"keep me")
    r = CliRunner().invoke(cli, ["simulate", "session", str(out), "--format", "ros1", "--frames", "2"])
    assert r.exit_code == 2
    assert f"{out}: already exists" in r.output
    assert out.read_bytes() == b"keep me"
    assert not truth_path(out).exists()


def test_cli_session_with_preview_and_jpeg(tmp_path: Path) -> None:
    out = tmp_path / "cli.mcap"
    options = ["--format", "mcap", "--frames", "6", "--color-size", "320x180", "--jpeg", "--preview", "--json"]
    r = CliRunner().invoke(cli, ["simulate", "session", str(out), *options])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.output[r.output.index("{") :])
    assert summary["messages"]["/kinect2/qhd/image_color_rect/compressed"] == 6
    assert Path(summary["preview"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rep = inspect_session(out, PipelineConfig()).as_dict()
    assert rep["roles"]["color"] == "/kinect2/qhd/image_color_rect/compressed"
    bad = CliRunner().invoke(cli, ["simulate", "session", str(tmp_path / "y.bag"), "--format", "ros1", "--color-size", "big"])
    assert bad.exit_code == 2
    assert "WIDTHxHEIGHT" in bad.output


# --------------------------------------------------------------------------------------------- dataset
def test_dataset_layouts_agree_and_splits_are_by_world(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    spec = DatasetSpec(images=24, per_world=6, size=(320, 180))
    res = simulate_dataset(root, spec)
    assert sum(res.images.values()) == 24
    assert all(res.images[s] > 0 for s in ("train", "val", "test"))
    worlds = [set(res.worlds[s]) for s in ("train", "val", "test")]
    assert not (worlds[0] & worlds[1]) and not (worlds[0] & worlds[2]) and not (worlds[1] & worlds[2])
    total_objects = 0
    for split in ("train", "val", "test"):
        coco = json.loads((root / "coco" / f"instances_{split}.json").read_text())
        names = (root / "ImageSets" / "Main" / f"{split}.txt").read_text().split()
        assert [im["file_name"] for im in coco["images"]] == [f"{n}.jpg" for n in names]
        assert [c["name"] for c in coco["categories"]] == list(CLASSES)
        by_img: dict[int, list] = {}
        for a in coco["annotations"]:
            by_img.setdefault(a["image_id"], []).append(a)
        for im in coco["images"]:
            assert (root / "JPEGImages" / im["file_name"]).exists()
            xml = ET.parse(root / "Annotations" / im["file_name"].replace(".jpg", ".xml")).getroot()
            voc = xml.findall("object")
            anns = by_img.get(im["id"], [])
            assert len(voc) == len(anns)
            for o, a in zip(voc, anns, strict=True):
                assert o.findtext("name") == CLASSES[a["category_id"] - 1]
                bb = o.find("bndbox")
                x, y, w, h = a["bbox"]
                assert int(bb.findtext("xmin")) == int(x) + 1 and int(bb.findtext("xmax")) == int(x + w)
                assert x >= 0 and x + w <= 320 and y >= 0 and y + h <= 180
                assert int(o.findtext("difficult")) == a["ignore"]
            total_objects += len(anns)
    assert total_objects >= 24


def test_dataset_resumes_and_refuses_a_foreign_folder(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    spec = DatasetSpec(images=6, per_world=2, size=(160, 90))
    simulate_dataset(root, spec)
    before = (root / "coco" / "instances_train.json").read_bytes()
    jpg = sorted((root / "JPEGImages").iterdir())[1]
    jpg_bytes = jpg.read_bytes()
    jpg.unlink()  # as if the run was killed before this image
    res = simulate_dataset(root, spec)
    assert res.resumed == 5
    assert jpg.read_bytes() == jpg_bytes
    assert (root / "coco" / "instances_train.json").read_bytes() == before
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    r = CliRunner().invoke(cli, ["simulate", "dataset", str(other), "--images", "3"])
    assert r.exit_code == 2
    assert "not empty" in r.output
    assert (other / "notes.txt").read_text() == "mine"


def _views_of(spread: float, min_distance: float) -> tuple[np.ndarray, np.ndarray]:
    """Bearing off the object's front (rad) and distance from its face of 400 views of one chair."""
    from toolkit.sim.dataset import _facing

    world = make_world("random", 5)
    o = next(o for o in world.objects if o.label is not None)
    bearings, dists = [], []
    for i in range(400):
        x, y, _ = _facing(np.random.default_rng([5, i]), o, spread, min_distance)
        ang = math.atan2(y - o.xy[1], x - o.xy[0]) - (o.yaw + math.pi / 2)
        bearings.append(abs(math.remainder(ang, 2 * math.pi)))
        dists.append(math.hypot(x - o.xy[0], y - o.xy[1]) - o.size[1] / 2)
    return np.array(bearings), np.array(dists)


def test_dataset_views_come_from_every_side_and_closer_when_asked() -> None:
    front, d_front = _views_of(1.3, 0.8)
    around, d_around = _views_of(math.pi, 0.3)
    # the default views stand in front of the object they look at; views from every side also stand behind
    assert front.max() <= 1.3 + 1e-9 and d_front.min() >= 0.8 - 1e-9
    assert np.mean(around > 2.0) > 0.25 and around.max() > 3.0
    assert d_around.min() < 0.5 and d_around.min() >= 0.3 - 1e-9
    with pytest.raises(UsageError, match="--view-spread"):
        DatasetSpec(view_spread=4.0)
    with pytest.raises(UsageError, match="--min-distance"):
        DatasetSpec(min_distance=0.0)
