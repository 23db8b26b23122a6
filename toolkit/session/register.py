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

import cv2
import numpy as np
from numpy.typing import NDArray

from toolkit.records import CameraIntrinsics

__all__ = ["needs_registration", "register_depth"]


def needs_registration(
    depth_cam: CameraIntrinsics, color_cam: CameraIntrinsics, T_color_depth: NDArray[np.float64] | None
) -> bool:
    """False when depth is already in the color camera: same size, same K, identity extrinsic."""
    same_size = (depth_cam.width, depth_cam.height) == (color_cam.width, color_cam.height)
    same_k = np.allclose(depth_cam.K, color_cam.K, rtol=1e-4, atol=1e-3)
    same_pose = T_color_depth is None or np.allclose(T_color_depth, np.eye(4), atol=1e-6)
    return not (same_size and same_k and same_pose)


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
    h_d, w_d = depth_m.shape
    if (depth_cam.width, depth_cam.height) != (w_d, h_d):
        depth_cam = depth_cam.scaled(w_d, h_d)
    if not needs_registration(depth_cam, color_cam, T_color_depth):
        return depth_m.astype(np.float32, copy=True)
    # Target grid: as dense as the depth camera at most, so that no upsampling gaps appear.
    density = min(1.0, depth_cam.fx / color_cam.fx, depth_cam.fy / color_cam.fy)
    if density > 0.8:
        density = 1.0
    grid_w = max(1, round(color_cam.width * density))
    grid_h = max(1, round(color_cam.height * density))
    target = color_cam if density == 1.0 else color_cam.scaled(grid_w, grid_h)

    v, u = np.nonzero(depth_m > 0)
    z = depth_m[v, u]
    x = ((u - depth_cam.cx) / depth_cam.fx).astype(np.float32) * z
    y = ((v - depth_cam.cy) / depth_cam.fy).astype(np.float32) * z
    R = T_color_depth[:3, :3].astype(np.float32)
    t = T_color_depth[:3, 3].astype(np.float32)
    xc = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + t[0]
    yc = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + t[1]
    zc = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + t[2]
    front = zc > 1e-6
    xc, yc, zc = xc[front], yc[front], zc[front]
    uc = np.rint(xc / zc * target.fx + target.cx).astype(np.int64)
    vc = np.rint(yc / zc * target.fy + target.cy).astype(np.int64)
    inside = (uc >= 0) & (uc < grid_w) & (vc >= 0) & (vc < grid_h)
    # z-buffer: the nearest point wins where several land on one pixel.
    flat = np.full(grid_h * grid_w, np.inf, dtype=np.float32)
    np.minimum.at(flat, vc[inside] * grid_w + uc[inside], zc[inside])
    flat[np.isinf(flat)] = 0.0
    out: NDArray[np.float32] = flat.reshape(grid_h, grid_w)
    if (grid_w, grid_h) != (color_cam.width, color_cam.height):
        out = np.asarray(cv2.resize(out, (color_cam.width, color_cam.height), interpolation=cv2.INTER_NEAREST), dtype=np.float32)
    return out
