"""Rigid transforms and quaternions; box overlap (IoU) and non-maximum suppression.

Conventions: quaternions are ``(x, y, z, w)`` as in ROS messages, unit norm; a transform ``T_a_b`` is a
``(4, 4) float64`` homogeneous matrix that maps points expressed in frame ``b`` into frame ``a``
(``p_a = T_a_b @ p_b``), so ``T_map_cam = T_map_base @ T_base_cam``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "invert_transform",
    "iou_matrix",
    "matrix_from_quat",
    "nms",
    "quat_from_matrix",
    "quat_from_yaw",
    "quat_multiply",
    "slerp",
    "tq_from_transform",
    "transform_from_tq",
    "transform_points",
    "yaw_from_quat",
]

Array = NDArray[np.float64]


def matrix_from_quat(q_xyzw: Array | Sequence[float]) -> Array:
    """Rotation matrix ``(3, 3)`` of a quaternion ``(x, y, z, w)`` (normalised first)."""
    x, y, z, w = np.asarray(q_xyzw, dtype=np.float64) / np.linalg.norm(q_xyzw)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_from_matrix(R: Array) -> Array:
    """Unit quaternion ``(x, y, z, w)`` with ``w >= 0`` of a rotation matrix ``(3, 3)``."""
    m = np.asarray(R, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array([0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s])
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array([(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array([(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s])
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def quat_multiply(a: Array, b: Array) -> Array:
    """Hamilton product ``a * b`` of two ``(x, y, z, w)`` quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def quat_from_yaw(yaw_rad: float) -> Array:
    """Quaternion of a rotation by ``yaw_rad`` about +z."""
    return np.array([0.0, 0.0, np.sin(yaw_rad / 2), np.cos(yaw_rad / 2)])


def yaw_from_quat(q_xyzw: Array | list[float]) -> float:
    """Heading (rotation about +z, radians) of a quaternion."""
    x, y, z, w = q_xyzw
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def slerp(q0: Array, q1: Array, t: float) -> Array:
    """Spherical linear interpolation between unit quaternions, ``t`` in [0, 1]."""
    a = np.asarray(q0, dtype=np.float64) / np.linalg.norm(q0)
    b = np.asarray(q1, dtype=np.float64) / np.linalg.norm(q1)
    dot = float(np.dot(a, b))
    if dot < 0.0:  # take the short way round
        b, dot = -b, -dot
    if dot > 0.9995:  # nearly parallel: linear blend is exact to float precision
        q = a + t * (b - a)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - t) * theta) * a + np.sin(t * theta) * b) / np.sin(theta)


def transform_from_tq(t_xyz: Array | Sequence[float], q_xyzw: Array | Sequence[float]) -> Array:
    """Homogeneous ``(4, 4)`` matrix from a translation and a quaternion."""
    T = np.eye(4)
    T[:3, :3] = matrix_from_quat(q_xyzw)
    T[:3, 3] = np.asarray(t_xyz, dtype=np.float64)
    return T


def tq_from_transform(T: Array) -> tuple[Array, Array]:
    """Translation ``(3,)`` and quaternion ``(4,)`` of a homogeneous matrix."""
    return np.asarray(T[:3, 3], dtype=np.float64).copy(), quat_from_matrix(T[:3, :3])


def invert_transform(T: Array) -> Array:
    """Inverse of a rigid transform, without a general matrix inverse."""
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def transform_points(T_a_b: Array, points_b: NDArray[np.floating]) -> NDArray[np.float64]:
    """Map points ``(N, 3)`` from frame ``b`` into frame ``a``."""
    pts = np.asarray(points_b, dtype=np.float64)
    return pts @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def iou_matrix(a: NDArray[np.floating], b: NDArray[np.floating], over_a: bool = False) -> NDArray[np.float64]:
    """IoU ``(len(a), len(b))`` of XYXY boxes; with ``over_a``, the intersection over the area of the
    ``a`` box instead (COCO's rule for matching a detection to an ignore region)."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    ix0 = np.maximum(a[:, None, 0], b[None, :, 0])
    iy0 = np.maximum(a[:, None, 1], b[None, :, 1])
    ix1 = np.minimum(a[:, None, 2], b[None, :, 2])
    iy1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(ix1 - ix0, 0, None) * np.clip(iy1 - iy0, 0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    if over_a:
        return np.where(area_a[:, None] > 0, inter / np.maximum(area_a[:, None], 1e-12), 0.0)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def nms(
    boxes: NDArray[np.floating], scores: NDArray[np.floating], iou: float, labels: NDArray[np.integer] | None = None
) -> NDArray[np.int64]:
    """Greedy non-maximum suppression of XYXY boxes: the indices kept, by decreasing score (ties in
    input order). A box goes when a higher-scored kept box overlaps it with IoU above ``iou``; with
    ``labels``, only a box of its own class can suppress it (torchvision's ``batched_nms``)."""
    if len(boxes) == 0:
        return np.zeros(0, np.int64)
    order = np.argsort(-np.asarray(scores), kind="stable")
    b = np.asarray(boxes, np.float64)
    groups = [order] if labels is None else [order[np.asarray(labels)[order] == c] for c in np.unique(labels)]
    kept = np.zeros(len(b), bool)
    for idx in groups:  # one IoU matrix per class, then the greedy pass over it in score order
        over = iou_matrix(b[idx], b[idx]) > iou
        alive = np.ones(len(idx), bool)
        for i in range(len(idx)):
            if alive[i]:
                alive[i + 1 :] &= ~over[i, i + 1 :]
        kept[idx[alive]] = True
    return order[kept[order]]
