"""Registering a depth image into the color camera.

Each valid depth pixel is back-projected with the depth intrinsics, moved into the color optical frame
with ``T_color_depth`` and projected with the color intrinsics; where several land on one pixel the
nearest depth is kept (z-buffer). When the color camera samples the scene more densely than the depth
camera (Kinect v2: 1920x1080 color vs 512x424 depth), projecting straight into the color image would
leave a regular pattern of empty pixels; the depth is then projected into a color grid of about the
depth camera's density and enlarged to the color size with nearest-neighbour sampling. Lens
distortion is not modelled (registered Kinect streams are rectified).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from toolkit.records import CameraIntrinsics

__all__ = ["needs_registration", "register_depth", "register_depth_pair"]

_EYE4 = np.eye(4)


def needs_registration(
    depth_cam: CameraIntrinsics, color_cam: CameraIntrinsics, T_color_depth: NDArray[np.float64] | None
) -> bool:
    """False when depth is already in the color camera: same size, same K, identity extrinsic."""
    # np.allclose's test (|a - b| <= atol + rtol |b|) without its overhead: it runs every frame, and
    # K and the extrinsic are finite (checked when they are read), where the two agree.
    same_size = (depth_cam.width, depth_cam.height) == (color_cam.width, color_cam.height)
    if not same_size:
        return True
    same_k = bool((np.abs(depth_cam.K - color_cam.K) <= 1e-3 + 1e-4 * np.abs(color_cam.K)).all())
    same_pose = T_color_depth is None or bool((np.abs(T_color_depth - _EYE4) <= 1e-6 + 1e-5 * _EYE4).all())
    return not (same_k and same_pose)


def register_depth(
    depth_m: NDArray[np.float32],
    depth_cam: CameraIntrinsics,
    color_cam: CameraIntrinsics,
    T_color_depth: NDArray[np.float64],
) -> NDArray[np.float32]:
    """Depth ``(H_c, W_c) float32`` metres as seen by the color camera; 0 = no depth.

    Args:
        depth_m: ``(H_d, W_d) float32`` metres, 0 = invalid, in the depth optical frame.
        depth_cam: intrinsics of ``depth_m`` (scaled to its size if they differ).
        color_cam: intrinsics of the target image.
        T_color_depth: ``(4, 4)`` depth optical frame -> color optical frame.
    """
    return _register(depth_m, None, depth_cam, color_cam, T_color_depth)[0]


def register_depth_pair(
    depth_m: NDArray[np.float32],
    repaired_m: NDArray[np.float32],
    depth_cam: CameraIntrinsics,
    color_cam: CameraIntrinsics,
    T_color_depth: NDArray[np.float64],
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """:func:`register_depth` of the sensor's depth and of its repaired copy (same shape, its valid
    pixels unchanged) in one pass: the depth repaired before registration, as the paper repairs it,
    beside the raw depth that localisation's checks read."""
    if repaired_m.shape != depth_m.shape:
        raise ValueError(f"repaired depth {repaired_m.shape} and depth {depth_m.shape} differ in shape")
    raw, rep = _register(depth_m, repaired_m, depth_cam, color_cam, T_color_depth)
    assert rep is not None
    return raw, rep


def _register(
    depth_m: NDArray[np.float32],
    repaired_m: NDArray[np.float32] | None,
    depth_cam: CameraIntrinsics,
    color_cam: CameraIntrinsics,
    T_color_depth: NDArray[np.float64],
) -> tuple[NDArray[np.float32], NDArray[np.float32] | None]:
    h_d, w_d = depth_m.shape
    if (depth_cam.width, depth_cam.height) != (w_d, h_d):
        depth_cam = depth_cam.scaled(w_d, h_d)
    if not needs_registration(depth_cam, color_cam, T_color_depth):
        return depth_m.astype(np.float32, copy=True), None if repaired_m is None else repaired_m.astype(np.float32, copy=True)
    # Target grid: as dense as the depth camera at most, so that no upsampling gaps appear.
    density = min(1.0, depth_cam.fx / color_cam.fx, depth_cam.fy / color_cam.fy)
    if density > 0.8:
        density = 1.0
    grid_w = max(1, round(color_cam.width * density))
    grid_h = max(1, round(color_cam.height * density))
    target = color_cam if density == 1.0 else color_cam.scaled(grid_w, grid_h)

    from toolkit._register_kernel import expand, project

    R = np.ascontiguousarray(T_color_depth[:3, :3], dtype=np.float32)
    t = np.ascontiguousarray(T_color_depth[:3, 3], dtype=np.float32)
    grids = [np.full((grid_h, grid_w), np.inf, dtype=np.float32) for _ in range(1 if repaired_m is None else 2)]
    f32 = np.float32
    project(
        np.ascontiguousarray(depth_m, dtype=np.float32),
        np.zeros((0, 0), np.float32) if repaired_m is None else np.ascontiguousarray(repaired_m, dtype=np.float32),
        float(depth_cam.fx), float(depth_cam.fy), float(depth_cam.cx), float(depth_cam.cy),
        R, t, f32(target.fx), f32(target.fy), f32(target.cx), f32(target.cy),
        grids[0], grids[-1] if repaired_m is not None else np.zeros((0, 0), np.float32),
    )  # fmt: skip
    out: list[NDArray[np.float32]] = []
    for g in grids:
        if (grid_w, grid_h) != (color_cam.width, color_cam.height):  # nearest-neighbour enlargement, inf -> 0
            big = np.empty((color_cam.height, color_cam.width), np.float32)
            expand(g, big)
            out.append(big)
        else:
            g[np.isinf(g)] = 0.0
            out.append(g)
    return out[0], out[1] if repaired_m is not None else None
