"""Localisation: the centroid of the box's valid 3-D points, the background-rejecting variant, and the
camera -> map -> cell chain."""

from __future__ import annotations

import numpy as np
import pytest

from toolkit.errors import UsageError
from toolkit.geometry import quat_from_yaw, transform_from_tq
from toolkit.localise import bearing_points, box_points, localise, stands_out, to_cell, to_map
from toolkit.records import OccupancyGrid

K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])


def _scene() -> np.ndarray:
    d = np.full((480, 640), 4.0, np.float32)  # a wall at 4 m
    d[200:300, 250:400] = 2.0  # an object at 2 m
    d[200:210, 250:260] = 0.0  # a hole: ignored
    return d


def test_centroid_of_a_fronto_parallel_patch() -> None:
    d = _scene()
    p = localise(d, K, np.array([250, 200, 400, 300]), "centroid")
    assert p is not None
    assert p[2] == pytest.approx(2.0)
    u = (250 + 399) / 2
    assert p[0] == pytest.approx((u - K[0, 2]) / K[0, 0] * 2.0, abs=0.01)
    assert len(box_points(d, K, np.array([250, 200, 400, 300]))) == 100 * 150 - 100


def test_cluster_rejects_the_wall_behind_a_loose_box() -> None:
    d = _scene()
    loose = np.array([220, 170, 430, 330])  # the box also covers the wall around the object
    c = localise(d, K, loose, "centroid")
    r = localise(d, K, loose, "cluster")
    assert c is not None and r is not None
    assert 2.2 < c[2] < 3.5  # the plain centroid is pulled towards the wall
    assert r[2] == pytest.approx(2.0, abs=0.01)


def test_too_few_points_and_bad_method() -> None:
    d = np.zeros((480, 640), np.float32)
    assert localise(d, K, np.array([0, 0, 100, 100])) is None
    with pytest.raises(UsageError, match="unknown localiser"):
        localise(_scene(), K, np.array([0, 0, 10, 10]), "magic")


def test_camera_to_map_to_cell() -> None:
    optical = [-0.5, 0.5, -0.5, 0.5]
    T_map_cam = transform_from_tq([1.0, 2.0, 0.0], quat_from_yaw(np.pi / 2)) @ transform_from_tq([0.1, 0.0, 0.45], optical)
    p = to_map(np.array([0.0, 0.0, 2.0]), T_map_cam)  # 2 m straight ahead of a robot facing +y
    assert p == pytest.approx([1.0, 2.0 + 0.1 + 2.0, 0.45])
    grid = OccupancyGrid(np.zeros((200, 100), np.int8), 0.05, (-1.0, 0.0, 0.0), "map", 0)
    assert to_cell(p, grid) == (int(4.1 / 0.05), int(2.0 / 0.05))
    assert to_cell(np.array([50.0, 50.0, 0.0]), grid) is None


def _level_camera(x: float, y: float, heading: float, z: float = 0.5) -> np.ndarray:
    optical = [-0.5, 0.5, -0.5, 0.5]  # x forward, z up in the body frame
    return transform_from_tq([x, y, z], quat_from_yaw(heading)) @ transform_from_tq([0.0, 0.0, 0.0], optical)


@pytest.mark.parametrize("yaw", [0.0, 0.5])
def test_bearing_points_stand_on_the_first_occupied_cells_the_rays_meet(yaw: float) -> None:
    """A camera at (1, 2) looking along +x at a wall x = 3.5 .. 3.6 (and a second one behind it): the
    points of a box in the image centre lie on the first wall's near face, at the heights the box spans,
    in a grid whose origin is turned."""
    grid = OccupancyGrid(np.zeros((200, 200), np.int8), 0.05, (-2.0, -3.0, yaw) if yaw else (0.0, 0.0, 0.0), "map", 0)
    wall = np.array([[x, y] for x in (3.52, 3.57) for y in np.arange(0.5, 3.5, 0.02)])
    far = np.array([[5.02, y] for y in np.arange(0.5, 3.5, 0.02)])
    cr = grid.world_to_cell(np.concatenate([wall, far]))
    cr = cr[grid.contains(cr)]
    grid.data[cr[:, 1], cr[:, 0]] = 100
    T = _level_camera(1.0, 2.0, 0.0)
    box = np.array([270.0, 140.0, 370.0, 340.0])  # rows 140..340 around the horizon row 239.5
    pts = bearing_points(box, K, T, grid, 4.5)
    assert pts.shape == (25, 3)
    assert np.all(np.abs(pts[:, 0] - 3.5) <= 0.05 + 1e-9)  # the first wall, within a cell
    # Each column's points share one bearing; the heights follow the box's central rows.
    v = np.linspace(190.0, 290.0, 5) - 0.5  # pixel edges to the centres K maps
    dist = pts[:5, 0] - 1.0
    assert pts[:5, 2] == pytest.approx(0.5 - (v - K[1, 2]) / K[1, 1] * dist, abs=1e-6)
    assert np.ptp(pts[:, 1]) > 0.1  # the five columns fan out along the wall
    assert bearing_points(box, K, T, grid, 2.0).shape == (0, 3)  # the wall lies beyond the range


def test_bearing_points_need_enough_rays_to_stop() -> None:
    grid = OccupancyGrid(np.zeros((100, 100), np.int8), 0.05, (0.0, 0.0, 0.0), "map", 0)
    T = _level_camera(1.0, 2.0, 0.0)
    box = np.array([220.0, 140.0, 420.0, 340.0])
    assert bearing_points(box, K, T, grid, 4.5).shape == (0, 3)  # free space all the way
    # A post on the middle bearing (the optical axis, y = 2: the cells on both sides of it) stops
    # that ray only; its neighbours pass 0.1 m to either side.
    cr = grid.world_to_cell(np.array([[3.0, 1.975], [3.0, 2.025]]))
    grid.data[cr[:, 1], cr[:, 0]] = 100
    assert bearing_points(box, K, T, grid, 4.5).shape == (0, 3)
    one = bearing_points(box, K, T, grid, 4.5, min_rays=1)
    assert one.shape == (5, 3) and np.all(np.abs(one[:, 0] - 3.0) <= 0.05)


def test_what_a_box_frames_stands_out_from_a_background_behind_it_and_not_from_a_wall() -> None:
    d = _scene()  # an object at 2 m in front of a wall at 4 m
    assert stands_out(d, np.array([250, 200, 400, 300]), 0.25) is True
    assert stands_out(d, np.array([250, 200, 400, 300]), 2.5) is False  # the wall is only 2 m behind
    assert stands_out(d, np.array([450, 200, 600, 300]), 0.25) is False  # a patch of the wall
    # A wall seen at a slant (1 cm deeper per column) steps little from one side band to the next;
    # across the top side's width it does (the documented limit: the test errs towards an object).
    slant = np.tile(np.linspace(1.0, 7.4, 640, dtype=np.float32), (480, 1))
    slant[:200] = 0.0  # nothing measured above the box
    assert stands_out(slant, np.array([250, 200, 400, 300]), 0.25) is False
    # Only the floor below the object is farther: the bottom side is not asked.
    floor = np.full((480, 640), 2.0, np.float32)
    floor[300:] = 3.0
    assert stands_out(floor, np.array([250, 200, 400, 300]), 0.25) is False
    floor[150:200, 250:400] = 3.0  # something farther above it is
    assert stands_out(floor, np.array([250, 200, 400, 300]), 0.25) is True
    # A side stands out by most of its lines: a small farther patch above a fifth of the top does not.
    patch = np.full((480, 640), 2.0, np.float32)
    patch[150:200, 250:280] = 3.0
    assert stands_out(patch, np.array([250, 200, 400, 300]), 0.25) is False
    # A loose box: its left side reaches 12 pixels past the object onto the wall, and the object
    # runs on beyond its right side and top; the object's near pixels inside still decide the left.
    loose = np.full((480, 640), 4.0, np.float32)
    loose[100:400, 262:] = 2.0
    assert stands_out(loose, np.array([250, 200, 400, 300]), 0.25) is True
    assert stands_out(loose, np.array([300, 200, 400, 300]), 0.25) is False  # inside the object only
    # Nothing measured around the box (beyond the sensor's range, or the image's edges): no verdict.
    bare = np.zeros_like(d)
    bare[200:300, 250:400] = 2.0
    assert stands_out(bare, np.array([250, 200, 400, 300]), 0.25) is None
    assert stands_out(d, np.array([0, 0, 640, 480]), 0.25) is None
