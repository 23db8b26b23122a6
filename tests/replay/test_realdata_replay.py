"""A replay of real RGB-D data: the 5 frames of slambook's joinMap (a dining/living room), written as a
ROS1 bag with semmap's own session writer and run through ``replay.run.replay`` with the bundled
Light_L detector.

The recording is five RGB-D frames, their camera poses and nothing else: there is no laser and no
SLAM, so the session's ``/map`` occupancy grid is derived here from the same five depth images
(points on the floor make free cells, points at obstacle height occupied ones). The model was trained
on simulated images, so the test does not ask for particular objects; it checks that every frame is
used, that every box ends up placed or skipped with a reason, and that the map is consistent with the
grid. The second replay lowers the emission thresholds to show what a single view would produce.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from replay.run import ReplayResult, replay
from toolkit.config import PipelineConfig
from toolkit.detector import BUNDLED_WEIGHTS, Detector
from toolkit.geometry import quat_from_matrix, transform_from_tq
from toolkit.records import CameraIntrinsics, OccupancyGrid, StampedTransform
from toolkit.semantic_map import SemanticMap
from toolkit.session.writer import SessionWriter

pytestmark = pytest.mark.realdata

# ch5/joinMap of gaoxiang12/slambook (see $SEMMAP_REALDATA/SOURCES.md): intrinsics from joinMap.cpp,
# depth in millimetres, pose.txt "tx ty tz qx qy qz qw" camera -> world per frame.
FX, FY, CX, CY = 518.0, 519.0, 325.5, 253.5
WIDTH, HEIGHT = 640, 480
FRAMES = 5
OPTICAL = "camera_color_optical_frame"
START_NS = 1_700_000_000_000_000_000
PERIOD_NS = 1_000_000_000
LAG_NS = 3_000_000  # receive time = header stamp + 3 ms
RESOLUTION_M = 0.05
GRID_RANGE_M = 6.0  # depth beyond this (Kinect-v1 noise of a decimetre and more) stays out of the grid
FLOOR_BAND_M = 0.05  # |height| below this: a floor point
OBSTACLE_BAND_M = (0.1, 1.8)  # heights of the points that make a cell occupied
MIN_OBSTACLE_POINTS = 3  # points at obstacle height a cell needs to be occupied


def _load_frames(root: Path) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """BGR images, depth (uint16 mm) and ``T_world_cam`` of the 5 frames."""
    poses = np.loadtxt(root / "pose.txt", ndmin=2)
    assert poses.shape == (FRAMES, 7), f"{root / 'pose.txt'}: expected {FRAMES} lines of 7 numbers, got {poses.shape}"
    colors, depths, T_world_cam = [], [], []
    for i in range(FRAMES):
        bgr = cv2.imread(str(root / "color" / f"{i + 1}.png"), cv2.IMREAD_COLOR)
        depth = cv2.imread(str(root / "depth" / f"{i + 1}.pgm"), cv2.IMREAD_UNCHANGED)
        assert bgr is not None, f"cannot read {root}/color/{i + 1}.png"
        assert depth is not None, f"cannot read {root}/depth/{i + 1}.pgm"
        assert bgr.shape == (HEIGHT, WIDTH, 3)
        assert depth.shape == (HEIGHT, WIDTH)
        assert depth.dtype == np.uint16
        colors.append(bgr)
        depths.append(depth)
        T_world_cam.append(transform_from_tq(poses[i, :3], poses[i, 3:]))
    return colors, depths, T_world_cam


def _points_cam(depth_mm: np.ndarray, max_m: float | None = None) -> np.ndarray:
    """``(N, 3)`` points of the valid pixels in the optical frame (pixel centres at integer u, v, as in joinMap.cpp)."""
    v, u = np.nonzero(depth_mm)
    z = depth_mm[v, u].astype(np.float64) / 1000.0
    if max_m is not None:
        keep = z <= max_m
        u, v, z = u[keep], v[keep], z[keep]
    return np.stack([(u - CX) * z / FX, (v - CY) * z / FY, z], axis=1)


def _map_from_world(points_world: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
    """``T_map_world``: a z-up map frame whose plane z = 0 is the floor.

    The world frame of pose.txt is the first camera's optical frame (y down, z forward). Were that
    camera level, the map would simply be x_map = z_world, y_map = -x_world, z_map = floor - y_world,
    with the floor height a high percentile of the points' world y. It is not level: the camera looks
    down by about 18 degrees, so the floor is a tilted plane in the world frame and one height would
    leave the floor seen 2 to 5 m ahead about a metre out of z = 0 from one end to the other. So the floor plane is fitted instead: a seeded
    RANSAC over the lowest points (those within 0.3 m of the 99th percentile of world y, as the
    percentile estimate would take), with normals allowed within 45 degrees of -y_world, refined by
    least squares on its inliers. Its normal is z_map, x_map is z_world projected onto the floor, and
    y_map = z_map x x_map. For a level camera this is exactly the formula above.
    """
    y = points_world[:, 1]
    low = points_world[y > np.percentile(y, 99) - 0.3]
    rng = np.random.default_rng(0)
    up_hint = np.array([0.0, -1.0, 0.0])
    best_n, best_d, best_count = None, 0.0, -1
    sample = points_world[:: max(1, len(points_world) // 50_000)]
    for _ in range(200):
        a, b, c = low[rng.choice(len(low), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n /= norm
        if n @ up_hint < 0:
            n = -n
        if n @ up_hint < np.cos(np.radians(45)):
            continue
        d = -float(n @ a)
        count = int(np.count_nonzero(np.abs(sample @ n + d) < 0.03))
        if count > best_count:
            best_n, best_d, best_count = n, d, count
    assert best_n is not None, "no floor plane found in the depth points"
    # Least squares on the inliers: centroid and the direction of least spread.
    inl = points_world[np.abs(points_world @ best_n + best_d) < 0.03]
    centre = inl.mean(0)
    n = np.linalg.svd(inl - centre, full_matrices=False)[2][-1]
    n = n if n @ up_hint > 0 else -n
    d = -float(n @ centre)
    fwd = np.array([0.0, 0.0, 1.0]) - n[2] * n
    fwd /= np.linalg.norm(fwd)
    left = np.cross(n, fwd)
    T = np.eye(4)
    T[0, :3], T[1, :3], T[2, :3] = fwd, left, n
    T[2, 3] = d
    tilt = float(np.degrees(np.arccos(np.clip(n @ up_hint, -1, 1))))
    percentile_floor = float(np.percentile(y, 99))
    return T, {"tilt_deg": tilt, "floor_inliers": len(inl), "percentile_floor_y_m": percentile_floor}


def _grid_from_depth(points_map: np.ndarray, cam_xy: np.ndarray, stamp_ns: int) -> OccupancyGrid:
    """The occupancy grid the session lacks, from its own depth: a cell with at least
    MIN_OBSTACLE_POINTS points 0.1-1.8 m above the floor is occupied (100), else a cell holding a
    floor point is free (0), every other cell unknown (-1)."""
    xy = np.concatenate([points_map[:, :2], cam_xy])
    lo = np.floor((xy.min(0) - 0.5) / RESOLUTION_M) * RESOLUTION_M
    hi = xy.max(0) + 0.5
    w, h = (int(v) for v in np.ceil((hi - lo) / RESOLUTION_M))
    col = np.floor((points_map[:, 0] - lo[0]) / RESOLUTION_M).astype(np.int64)
    row = np.floor((points_map[:, 1] - lo[1]) / RESOLUTION_M).astype(np.int64)
    z = points_map[:, 2]
    cell = row * w + col
    obstacle = np.bincount(cell[(z >= OBSTACLE_BAND_M[0]) & (z <= OBSTACLE_BAND_M[1])], minlength=w * h)
    floor = np.bincount(cell[np.abs(z) < FLOOR_BAND_M], minlength=w * h)
    data = np.full(w * h, -1, np.int8)
    data[floor > 0] = 0
    data[obstacle >= MIN_OBSTACLE_POINTS] = 100
    return OccupancyGrid(data.reshape(h, w), RESOLUTION_M, (float(lo[0]), float(lo[1]), 0.0), "map", stamp_ns)


def write_joinmap_session(root: Path, out: Path) -> tuple[Path, OccupancyGrid, dict[str, Any]]:
    """The 5 frames as a ROS1 bag: color (bgr8) and registered depth (16UC1 mm) on one optical frame,
    a CameraInfo for each, TF map -> optical frame per frame, and the derived ``/map`` before them."""
    colors, depths, T_world_cam = _load_frames(root)
    world = np.concatenate([_points_cam(d) @ T[:3, :3].T + T[:3, 3] for d, T in zip(depths, T_world_cam, strict=True)])
    T_map_world, info = _map_from_world(world)
    T_map_cam = [T_map_world @ T for T in T_world_cam]
    near = [_points_cam(d, GRID_RANGE_M) @ T[:3, :3].T + T[:3, 3] for d, T in zip(depths, T_map_cam, strict=True)]
    points_map = np.concatenate(near)
    cam_xyz = np.array([T[:3, 3] for T in T_map_cam])
    grid = _grid_from_depth(points_map, cam_xyz[:, :2], START_NS - PERIOD_NS // 2)
    heights = np.concatenate([p[:, 2] for p in near])
    info.update(
        camera_heights_m=[round(float(v), 3) for v in cam_xyz[:, 2]],
        below_floor_share=float(np.mean(heights < -0.1)),
        grid_size=(grid.width, grid.height),
        grid_origin=grid.origin_xy_yaw,
        occupied=int(np.count_nonzero(grid.data == 100)),
        free=int(np.count_nonzero(grid.data == 0)),
    )
    K = np.array([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]])
    cam = CameraIntrinsics(WIDTH, HEIGHT, K, np.zeros(5), "plumb_bob", OPTICAL)
    with SessionWriter(out, "ros1") as w:
        w.write("/map", grid.stamp_ns + LAG_NS, w.occupancy_grid(grid))
        for i in range(FRAMES):
            t = START_NS + i * PERIOD_NS
            R, p = T_map_cam[i][:3, :3], T_map_cam[i][:3, 3]
            w.write("/tf", t + LAG_NS, w.tf([StampedTransform(t, "map", OPTICAL, p.copy(), quat_from_matrix(R))]))
            w.write("/camera/color/image_raw", t + LAG_NS, w.image(t, OPTICAL, colors[i], "bgr8"))
            w.write("/camera/color/camera_info", t + LAG_NS, w.camera_info(t, cam))
            w.write("/camera/aligned_depth_to_color/image_raw", t + LAG_NS, w.image(t, OPTICAL, depths[i], "16UC1"))
            w.write("/camera/aligned_depth_to_color/camera_info", t + LAG_NS, w.camera_info(t, cam))
    return out, grid, info


def _summary(res: ReplayResult) -> dict[str, Any]:
    """Per frame: the detector's boxes, what reached the map, placed and skipped (with reasons); the objects."""
    frames = []
    for line in (res.out / "detections.jsonl").read_text().splitlines():
        rec = json.loads(line)
        frames.append(
            {
                "index": rec["index"],
                "fresh": [(b["label"], b["score"]) for b in rec["fresh"]],
                "boxes": len(rec["boxes"]),
                "propagated": sum(b["propagated"] for b in rec["boxes"]),
                "placed": [(b["label"], b["footprint_cells"]) for b in rec["boxes"] if "skipped" not in b],
                "skipped": [(b["label"], b["skipped"]) for b in rec["boxes"] if "skipped" in b],
            }
        )
    objects = [(o.label, tuple(round(v, 2) for v in o.world_rect)) for o in res.semantic_map.objects]
    return {"frames": frames, "objects": objects}


@pytest.fixture(scope="module")
def replays(realdata: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    root = realdata / "depth" / "slambook_joinmap"
    if not root.is_dir():
        pytest.fail(f"{root} is missing from the real-data folder (see its SOURCES.md)")
    if not BUNDLED_WEIGHTS.exists():
        pytest.fail(f"the bundled Light_L weights {BUNDLED_WEIGHTS} are missing from this checkout")
    tmp = tmp_path_factory.mktemp("joinmap")
    bag, grid, info = write_joinmap_session(root, tmp / "joinmap.bag")
    cfg = PipelineConfig()
    detector = Detector.from_config(cfg.detector)
    default = replay(bag, tmp / "run_default", cfg, detector, truth=None)
    relaxed_cfg = dataclasses.replace(
        cfg, mapping=dataclasses.replace(cfg.mapping, min_frames=1, min_viewpoint_spread_m=0.0, min_detected=1)
    )
    relaxed = replay(bag, tmp / "run_relaxed", relaxed_cfg, detector, truth=None)
    out = {"grid": grid, "info": info, "default": default, "relaxed": relaxed, "classes": tuple(detector.classes)}
    print(json.dumps({"session": info, "default": _summary(default), "relaxed": _summary(relaxed)}, indent=1, default=str))
    return out


def test_the_derived_floor_and_grid_are_plausible(replays: dict[str, Any]) -> None:
    info, grid = replays["info"], replays["grid"]
    assert info["below_floor_share"] < 0.02  # the fitted plane is the lowest surface, not the table top
    assert all(0.8 < h < 2.0 for h in info["camera_heights_m"])  # a hand-held camera above the floor
    assert grid.resolution_m == RESOLUTION_M
    assert info["occupied"] > 100
    assert info["free"] > 100


@pytest.mark.parametrize("run", ["default", "relaxed"])
def test_replay_of_the_real_frames(replays: dict[str, Any], run: str) -> None:
    res: ReplayResult = replays[run]
    grid: OccupancyGrid = replays["grid"]
    assert res.frames == FRAMES
    assert res.used == FRAMES
    for name in ("run.json", "semantic_map.json", "detections.jsonl"):
        assert (res.out / name).is_file(), name
    run_json = json.loads((res.out / "run.json").read_text())
    assert run_json["frames_used"] == FRAMES
    assert run_json["dropped"] == {}
    lines = (res.out / "detections.jsonl").read_text().splitlines()
    assert len(lines) == FRAMES
    records = [json.loads(line) for line in lines]
    assert [r["index"] for r in records] == list(range(FRAMES))
    assert [r["stamp_ns"] for r in records] == [START_NS + i * PERIOD_NS for i in range(FRAMES)]
    for r in records:
        for box in r["boxes"]:
            assert box["label"] in replays["classes"]
            assert ("footprint_cells" in box) != ("skipped" in box), box
            if "skipped" in box:
                assert isinstance(box["skipped"], str)
                assert box["skipped"]
            else:
                assert box["footprint_cells"] > 0
    smap = SemanticMap.from_json(json.loads((res.out / "semantic_map.json").read_text()))
    assert (smap.width, smap.height) == (grid.width, grid.height)
    assert smap.resolution_m == pytest.approx(grid.resolution_m)
    assert smap.origin_xy_yaw == pytest.approx(grid.origin_xy_yaw)
    ox, oy, _ = grid.origin_xy_yaw
    x_max, y_max = ox + grid.width * grid.resolution_m, oy + grid.height * grid.resolution_m
    eps = 1e-6
    for o in smap.objects:
        assert o.label in replays["classes"]
        assert o.x >= 0
        assert o.x + o.w <= grid.width
        assert o.y >= 0
        assert o.y + o.h <= grid.height
        x0, y0, x1, y1 = o.world_rect
        assert ox - eps <= x0 < x1 <= x_max + eps
        assert oy - eps <= y0 < y1 <= y_max + eps


def test_relaxed_emission_changes_only_which_objects_are_emitted(replays: dict[str, Any]) -> None:
    default, relaxed = replays["default"], replays["relaxed"]
    # min_frames, min_viewpoint_spread_m and min_detected gate only the emission of objects: every box
    # fares the same.
    a = [json.loads(line)["boxes"] for line in (default.out / "detections.jsonl").read_text().splitlines()]
    b = [json.loads(line)["boxes"] for line in (relaxed.out / "detections.jsonl").read_text().splitlines()]
    assert a == b
    # ... and the relaxed map keeps every object of the default one.
    rects = {(o.label, o.x, o.y, o.w, o.h) for o in relaxed.semantic_map.objects}
    assert {(o.label, o.x, o.y, o.w, o.h) for o in default.semantic_map.objects} <= rects
    # The placed boxes of the five frames (each its own instance, seen once) become objects only here.
    placed = {b["instance"] for boxes in a for b in boxes if "instance" in b}
    assert placed and len(relaxed.semantic_map.objects) >= 1
    for o in relaxed.semantic_map.objects:
        assert o.support is not None
        assert o.support.frames >= 1
