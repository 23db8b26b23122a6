"""Localisation: the centroid of the box's valid 3-D points, the background-rejecting variant, and the
camera -> map -> cell chain."""

from __future__ import annotations

import numpy as np
import pytest

from toolkit.errors import UsageError
from toolkit.geometry import quat_from_yaw, transform_from_tq
from toolkit.localise import box_points, localise, to_cell, to_map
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
