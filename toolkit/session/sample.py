"""A small, fully specified test session: the foundation's embedded sample and the tests' fixture.

A robot drives a straight line with a slow turn through a 6 m x 4 m walled room, facing the far wall.
Everything is analytic, so tests know the truth: the color camera (``camera_color_optical_frame``,
``color_size``) and a depth camera (``camera_depth_optical_frame``, ``depth_size``, a few centimetres
beside it, so depth needs registration unless ``registered=True``) see the far wall at ``x = 5 m`` of
the map; the depth has a black border and a square hole. TF carries ``map -> odom -> base_link``
(dynamic) and the two camera mounts (static); a LaserScan, an Odometry and a 1 Hz OccupancyGrid of
the room complete it. This is a test pattern, not a simulator: ``semmap simulate`` renders real scenes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from toolkit.geometry import matrix_from_quat, quat_from_yaw
from toolkit.records import CameraIntrinsics, OccupancyGrid, StampedTransform
from toolkit.session.writer import SessionWriter

__all__ = ["OPTICAL_IN_BASE", "SampleSpec", "write_sample_session"]

OPTICAL_IN_BASE = np.array([-0.5, 0.5, -0.5, 0.5])
"""Rotation base_link -> optical frame (z forward, x right, y down) of a level, forward-looking camera."""

WALL_X_M = 5.0


@dataclass(frozen=True)
class SampleSpec:
    """Parameters of the sample session."""

    frames: int = 10
    rate_hz: float = 30.0
    color_size: tuple[int, int] = (64, 48)
    depth_size: tuple[int, int] = (64, 53)
    registered: bool = False
    compressed: bool = False
    depth_encoding: str = "16UC1"  # or 32FC1 or compressedDepth
    with_camera_info: bool = True
    with_camera_tf: bool = True
    start_ns: int = 1_700_000_000_000_000_000
    header_lag_ns: int = 5_000_000  # receive time = header stamp + lag
    map_from_frame: int = 0  # the first /map comes with this frame (earlier frames have none)


def _K(size: tuple[int, int], hfov_deg: float) -> np.ndarray:
    w, h = size
    f = w / 2 / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])


def robot_pose(t_s: float) -> tuple[float, float, float]:
    """True ``(x, y, yaw)`` of base_link in the map at ``t_s`` seconds."""
    return 0.5 + 0.3 * t_s, 0.1 * t_s, 0.05 * t_s


def _wall_depth(size: tuple[int, int], K: np.ndarray, cam_xy: tuple[float, float], cam_yaw: float) -> np.ndarray:
    """Depth (m along the optical axis) of the wall x = WALL_X_M seen by a level camera."""
    w, h = size
    u = np.arange(w)
    ray_x = (u - K[0, 2]) / K[0, 0]  # optical x (right) per unit depth
    # A ray in the map: forward (cos, sin) + right (sin, -cos) * ray_x, per unit optical depth.
    dx = np.cos(cam_yaw) + np.sin(cam_yaw) * ray_x
    z = (WALL_X_M - cam_xy[0]) / dx
    return np.tile(z.astype(np.float32), (h, 1))


def room_grid(stamp_ns: int, resolution_m: float = 0.05) -> OccupancyGrid:
    """The room as an occupancy grid: walls 100, inside 0, outside -1; origin at (-0.5, -2.5)."""
    w, h = int(6.5 / resolution_m), int(5.0 / resolution_m)
    data = np.full((h, w), -1, np.int8)
    x0, y0 = 10, 10
    x1, y1 = x0 + int(5.5 / resolution_m), y0 + int(4.0 / resolution_m)
    data[y0 : y1 + 1, x0 : x1 + 1] = 100
    data[y0 + 1 : y1, x0 + 1 : x1] = 0
    return OccupancyGrid(data=data, resolution_m=resolution_m, origin_xy_yaw=(-1.0, -2.5, 0.0), frame_id="map", stamp_ns=stamp_ns)


def write_sample_session(path: str | Path, fmt: str, spec: SampleSpec | None = None, *, overwrite: bool = False) -> Path:
    """Write the sample session in ``fmt`` (see :data:`~toolkit.session.writer.SESSION_FORMATS`)."""
    spec = spec or SampleSpec()
    cam_c = CameraIntrinsics(*spec.color_size, _K(spec.color_size, 70.0), np.zeros(5), "plumb_bob", "camera_color_optical_frame")
    dsize = spec.color_size if spec.registered else spec.depth_size
    cam_d = (
        cam_c
        if spec.registered
        else CameraIntrinsics(*dsize, _K(dsize, 70.6), np.zeros(5), "plumb_bob", "camera_depth_optical_frame")
    )
    cam_in_base = np.array([0.1, 0.0, 0.45])
    depth_offset = np.array([0.0, -0.025, 0.0]) if not spec.registered else np.zeros(3)  # depth camera 2.5 cm to the right
    dt = int(1e9 / spec.rate_hz)
    lag = spec.header_lag_ns
    odom_drift = (0.02, -0.01, 0.01)
    with SessionWriter(path, fmt, overwrite=overwrite) as w:
        t0 = spec.start_ns
        statics = [StampedTransform(t0, "base_link", cam_c.frame_id, cam_in_base, OPTICAL_IN_BASE)]
        if not spec.registered:
            statics.append(StampedTransform(t0, "base_link", cam_d.frame_id, cam_in_base + depth_offset, OPTICAL_IN_BASE))
        if spec.with_camera_tf:
            w.write("/tf_static", t0, w.tf(statics))
        n_tf = spec.frames + 4
        for i in range(n_tf):  # TF at the camera rate, starting one period before the first image
            t = t0 + (i - 1) * dt
            ts = (t - t0) / 1e9
            x, y, yaw = robot_pose(ts)
            ox, oy, oyaw = (d * ts for d in odom_drift)  # odometry drifts; map->odom corrects it
            base_in_odom = np.array([*_rot2(-oyaw, (x - ox, y - oy)), 0.0])
            yaw_in_odom = quat_from_yaw(yaw - oyaw)
            w.write(
                "/tf",
                t + lag,
                w.tf(
                    [
                        StampedTransform(t, "map", "odom", np.array([ox, oy, 0.0]), quat_from_yaw(oyaw)),
                        StampedTransform(t, "odom", "base_link", base_in_odom, yaw_in_odom),
                    ]
                ),
            )
            w.write(
                "/odom",
                t + lag,
                w.odometry(t, "odom", "base_link", base_in_odom, yaw_in_odom),
            )
        for i in range(spec.frames):
            t = t0 + i * dt
            ts = (t - t0) / 1e9
            x, y, yaw = robot_pose(ts)
            R = matrix_from_quat(quat_from_yaw(yaw))
            d_xy = (np.array([x, y, 0]) + R @ (cam_in_base + depth_offset))[:2]
            if i >= spec.map_from_frame and (i - spec.map_from_frame) % int(spec.rate_hz) == 0:
                w.write("/map", t + lag, w.occupancy_grid(room_grid(t)))
            # Color: a horizontal gradient with a vertical stripe pattern, RGB.
            cw, ch = spec.color_size
            u = np.arange(cw)
            rgb = np.zeros((ch, cw, 3), np.uint8)
            rgb[..., 0] = (u * 255 // max(cw - 1, 1))[None, :]
            rgb[..., 1] = ((u // 4) % 2 * 200)[None, :]
            rgb[..., 2] = (np.arange(ch) * 255 // max(ch - 1, 1))[:, None]
            if spec.compressed:
                w.write("/camera/color/image_raw/compressed", t + lag, w.compressed_image(t, cam_c.frame_id, rgb, "png"))
            else:
                w.write("/camera/color/image_raw", t + lag, w.image(t, cam_c.frame_id, rgb, "rgb8"))
            depth = _wall_depth(dsize, cam_d.K, tuple(d_xy), yaw)
            dw, dh = dsize
            depth[:2, :] = 0
            depth[:, :2] = 0  # black border
            depth[dh // 3 : dh // 3 + 5, dw // 3 : dw // 3 + 5] = 0  # a hole
            depth_mm = np.rint(depth * 1000).astype(np.uint16)
            dframe = cam_d.frame_id
            td = t + 2_000_000  # depth 2 ms after color
            if spec.depth_encoding == "32FC1":
                w.write(
                    "/camera/depth/image_rect_raw", td + lag, w.image(td, dframe, depth_mm.astype(np.float32) / 1000, "32FC1")
                )
            elif spec.depth_encoding == "compressedDepth":
                w.write("/camera/depth/image_rect_raw/compressedDepth", td + lag, w.compressed_depth(td, dframe, depth_mm))
            else:
                w.write("/camera/depth/image_rect_raw", td + lag, w.image(td, dframe, depth_mm, "16UC1"))
            if spec.with_camera_info:
                w.write("/camera/color/camera_info", t + lag, w.camera_info(t, cam_c))
                w.write("/camera/depth/camera_info", td + lag, w.camera_info(td, cam_d))
            n = 241
            angles = np.linspace(-np.radians(120), np.radians(120), n)
            ranges = np.full(n, np.inf, np.float32)
            fwd = np.cos(yaw + angles)
            ok = fwd > 1e-3
            ranges[ok] = ((WALL_X_M - x) / fwd[ok]).astype(np.float32)
            ranges[ranges > 5.6] = np.inf
            w.write("/scan", t + lag, w.laser_scan(t, "laser", float(angles[0]), float(angles[1] - angles[0]), 0.02, 5.6, ranges))
    return Path(path)


def _rot2(theta: float, xy: tuple[float, float]) -> tuple[float, float]:
    c, s = np.cos(theta), np.sin(theta)
    return c * xy[0] - s * xy[1], s * xy[0] + c * xy[1]


def camera_pose_in_map(t_s: float) -> np.ndarray:
    """True ``T_map_cam`` (color optical frame) at ``t_s`` seconds, for tests."""
    from toolkit.geometry import transform_from_tq

    x, y, yaw = robot_pose(t_s)
    T_map_base = transform_from_tq([x, y, 0.0], quat_from_yaw(yaw))
    return T_map_base @ transform_from_tq([0.1, 0.0, 0.45], OPTICAL_IN_BASE)
