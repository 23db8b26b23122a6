from __future__ import annotations

import numpy as np
import pytest

from toolkit.errors import TFError
from toolkit.geometry import (
    invert_transform,
    matrix_from_quat,
    quat_from_matrix,
    quat_from_yaw,
    slerp,
    transform_from_tq,
    yaw_from_quat,
)
from toolkit.records import OccupancyGrid, StampedTransform
from toolkit.session.tf import TFBuffer


def test_quaternion_matrix_round_trip() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[3] >= 0 else -q
        assert np.allclose(quat_from_matrix(matrix_from_quat(q)), q, atol=1e-9)


def test_slerp_halfway_is_half_the_angle() -> None:
    q = slerp(quat_from_yaw(0.0), quat_from_yaw(1.0), 0.5)
    assert yaw_from_quat(q) == pytest.approx(0.5)
    assert yaw_from_quat(slerp(quat_from_yaw(0.2), quat_from_yaw(0.2 + 1e-6), 0.5)) == pytest.approx(0.2 + 5e-7)


def test_invert_transform() -> None:
    T = transform_from_tq([1, 2, 3], quat_from_yaw(0.7))
    assert np.allclose(invert_transform(T) @ T, np.eye(4))


def _tf(t: int, parent: str, child: str, xyz: list[float], yaw: float) -> StampedTransform:
    return StampedTransform(t, parent, child, np.array(xyz, float), quat_from_yaw(yaw))


def test_chain_lookup_interpolates_and_composes() -> None:
    buf = TFBuffer(max_extrapolation_ns=50_000_000)
    buf.add(_tf(0, "base_link", "cam", [0.1, 0, 0.4], 0.0), static=True)
    buf.add(_tf(0, "map", "odom", [1, 0, 0], 0.0))
    buf.add(_tf(1_000_000_000, "map", "odom", [1, 0, 0], 0.0))
    buf.add(_tf(1_000_000_000, "odom", "base_link", [2, 0, 0], np.pi / 2))  # out of order on purpose
    buf.add(_tf(0, "odom", "base_link", [0, 0, 0], 0.0))
    T = buf.lookup("map", "cam", 500_000_000)
    # base at odom (1, 0) yaw pi/4; camera 0.1 m ahead of it; odom 1 m along map x.
    expect = transform_from_tq([2.0, 0, 0], quat_from_yaw(np.pi / 4)) @ transform_from_tq([0.1, 0, 0.4], [0, 0, 0, 1])
    assert np.allclose(T, expect, atol=1e-9)
    # The reverse lookup is the inverse.
    assert np.allclose(buf.lookup("cam", "map", 500_000_000) @ T, np.eye(4), atol=1e-9)


def test_extrapolation_limit_names_frames_and_gap() -> None:
    buf = TFBuffer(max_extrapolation_ns=100_000_000)
    buf.add(_tf(0, "map", "base_link", [0, 0, 0], 0))
    buf.add(_tf(10**9, "map", "base_link", [1, 0, 0], 0))
    assert buf.lookup("map", "base_link", 10**9 + 50_000_000)[0, 3] == pytest.approx(1.0)  # held within the window
    with pytest.raises(TFError, match=r"base_link -> map at .*: 300\.0 ms after the last transform map -> base_link"):
        buf.lookup("map", "base_link", 10**9 + 300_000_000)


def test_unconnected_frames() -> None:
    buf = TFBuffer()
    buf.add(_tf(0, "map", "odom", [0, 0, 0], 0), static=True)
    buf.add(_tf(0, "base_link", "camera", [0, 0, 0], 0), static=True)
    assert not buf.can_transform("map", "camera")
    with pytest.raises(TFError, match="camera -> map: the frames are not connected"):
        buf.lookup("map", "camera", 0)


def test_grid_world_cell_round_trip_with_rotated_origin() -> None:
    g = OccupancyGrid(np.zeros((40, 60), np.int8), 0.05, origin_xy_yaw=(-1.0, 2.0, 0.3))
    cells = np.array([[0, 0], [10, 5], [59, 39]])
    world = g.cell_to_world(cells)
    assert np.array_equal(g.world_to_cell(world), cells)
    # Cell (0, 0)'s centre lies half a cell from the origin along the rotated axes.
    c, s = np.cos(0.3), np.sin(0.3)
    assert np.allclose(world[0], [-1.0 + 0.025 * (c - s), 2.0 + 0.025 * (s + c)])
    assert g.contains(np.array([[60, 0], [0, -1], [59, 39]])).tolist() == [False, False, True]


def test_nms_suppresses_within_a_class_only_and_keeps_by_score() -> None:
    from toolkit.geometry import nms

    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [0, 0, 10, 10], [20, 20, 30, 30]], np.float32)
    scores = np.array([0.5, 0.9, 0.7, 0.9], np.float32)
    # without labels the 0.9 box suppresses both boxes it overlaps at IoU 0.68 and 1.0; ties keep input order
    assert nms(boxes, scores, 0.5).tolist() == [1, 3]
    # box 2 is of another class than box 1 and survives it; box 0 is of box 1's class and goes
    assert nms(boxes, scores, 0.5, np.array([0, 0, 1, 0])).tolist() == [1, 3, 2]
    # at a threshold above their IoU nothing is suppressed except the exact duplicate of a better box
    assert nms(boxes, scores, 0.7).tolist() == [1, 3, 2]
    assert nms(np.zeros((0, 4)), np.zeros(0), 0.5).tolist() == []


@pytest.mark.parametrize(
    ("translation", "rotation", "message"),
    [
        ([0.0, np.nan, 0.0], [0, 0, 0, 1.0], "non-finite"),
        ([0.0, 0.0, np.inf], [0, 0, 0, 1.0], "non-finite"),
        ([2e6, 0.0, 0.0], [0, 0, 0, 1.0], "beyond any map"),
        ([0.0, 0.0, 0.0], [0, 0, 0, 0.0], "zero quaternion"),
        ([0.0, 0.0, 0.0], [np.nan, 0, 0, 1.0], "non-finite"),
        ([0.0, 0.0], [0, 0, 0, 1.0], "translation"),
        ([0.0, 0.0, 0.0], [0, 0, 1.0], "rotation"),
    ],
)
def test_a_damaged_transform_is_refused_with_its_cause(translation: list, rotation: list, message: str) -> None:
    """Float arrays take a plain-float fast path; anything it does not plainly accept gets the full
    check, which names the cause."""
    from toolkit.errors import RecordError

    with pytest.raises(RecordError, match=message):
        StampedTransform(0, "map", "base_link", np.array(translation, float), np.array(rotation, float))


def test_a_valid_transform_is_accepted_in_any_numeric_form() -> None:
    StampedTransform(0, "map", "base_link", np.array([1.0, -2.0, 0.5]), np.array([0.0, 0.0, 0.38, 0.92]))
    StampedTransform(0, "map", "base_link", np.array([1, 2, 0]), np.array([0, 0, 0, 1]))  # integers: the full check
    StampedTransform(0, "map", "base_link", [1.0, 2.0, 0.0], (0.0, 0.0, 0.0, 1.0))  # type: ignore[arg-type]
