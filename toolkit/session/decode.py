"""Turning decoded ROS messages into numpy arrays and typed records.

Works on the message objects rosbags returns for ROS1 and ROS2 alike (ROS1 ``CameraInfo.K`` and ROS2
``k``; ROS1 ``tf/tfMessage`` and ``tf2_msgs/TFMessage``). Depth always comes out as ``float32`` metres
with 0 = invalid; color always as ``uint8`` RGB.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from toolkit.errors import DecodeError, RecordError
from toolkit.geometry import yaw_from_quat
from toolkit.records import CameraIntrinsics, LaserScan, OccupancyGrid, Odometry, StampedTransform

__all__ = [
    "COLOR_ENCODINGS",
    "DEPTH_ENCODINGS",
    "MIN_IMAGE_SIDE",
    "check_image_layout",
    "check_image_size",
    "decode_camera_info",
    "decode_color",
    "decode_compressed_color",
    "decode_compressed_depth",
    "decode_depth",
    "decode_image_array",
    "decode_laser_scan",
    "decode_occupancy_grid",
    "decode_odometry",
    "decode_tf",
    "header_stamp_ns",
    "is_compressed_depth",
]

# encoding -> (numpy dtype, channels)
_IMAGE_LAYOUT: dict[str, tuple[str, int]] = {
    "16UC1": ("u2", 1),
    "mono16": ("u2", 1),
    "32FC1": ("f4", 1),
    "mono8": ("u1", 1),
    "8UC1": ("u1", 1),
    "rgb8": ("u1", 3),
    "bgr8": ("u1", 3),
    "8UC3": ("u1", 3),
    "rgba8": ("u1", 4),
    "bgra8": ("u1", 4),
    "8UC4": ("u1", 4),
}
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
COLOR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "8UC3", "8UC4", "8UC1")


#: the smallest image side the frame iterator takes for a camera image; narrower ones are damaged
MIN_IMAGE_SIDE = 8


@contextlib.contextmanager
def _about(where: str) -> Iterator[None]:
    """Prefix a :class:`RecordError` raised while a record is made with the message it came from."""
    try:
        yield
    except RecordError as err:
        raise RecordError(f"{where}: {err}", err.reason) from None


def _field(msg: Any, *names: str) -> Any:
    for n in names:
        if hasattr(msg, n):
            return getattr(msg, n)
    raise DecodeError(f"message {type(msg).__name__} has none of the fields {', '.join(names)}")


def header_stamp_ns(msg: Any) -> int:
    """Header stamp of ``msg`` in integer nanoseconds (ROS1 ``secs/nsecs`` or ROS2 ``sec/nanosec``)."""
    stamp = msg.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def check_image_layout(msg: Any, where: str = "image") -> tuple[str, int]:
    """Check a ``sensor_msgs/Image``'s encoding, size, step and data length without touching its
    pixels; returns the numpy kind and channel count of its encoding.

    Raises:
        DecodeError: unsupported encoding, an impossible size, a step shorter than a row, or fewer
            data bytes than ``height`` rows of ``step``.
    """
    enc = msg.encoding
    if enc not in _IMAGE_LAYOUT:
        raise DecodeError(
            f"{where}: unsupported image encoding {enc!r}; supported: {', '.join(_IMAGE_LAYOUT)}", "unsupported encoding"
        )
    kind, ch = _IMAGE_LAYOUT[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    check_image_size(w, h, where)
    row_bytes = w * ch * np.dtype(kind).itemsize
    if step < row_bytes:
        raise DecodeError(f"{where}: step {step} is smaller than width*channels*bytes = {row_bytes}", "step too small")
    if len(msg.data) < h * step - (step - row_bytes):
        raise DecodeError(f"{where}: {len(msg.data)} data bytes, expected {h} rows of step {step}", "data too short")
    return kind, ch


def decode_image_array(msg: Any, where: str = "image") -> NDArray[Any]:
    """Pixels of a ``sensor_msgs/Image`` as ``(H, W)`` or ``(H, W, C)``, honouring ``step`` and endianness.

    Raises:
        DecodeError: see :func:`check_image_layout`.
    """
    kind, ch = check_image_layout(msg, where)
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row_bytes = w * ch * np.dtype(kind).itemsize
    buf = np.asarray(msg.data, dtype=np.uint8)
    if buf.size < h * step:  # last row may omit its padding
        buf = np.concatenate([buf, np.zeros(h * step - buf.size, np.uint8)])
    rows = buf[: h * step].reshape(h, step)[:, :row_bytes]
    dtype = np.dtype(kind).newbyteorder(">" if msg.is_bigendian else "<")
    arr = np.ascontiguousarray(rows).view(dtype).reshape((h, w, ch) if ch > 1 else (h, w))
    if dtype.byteorder == ">" or (dtype.byteorder == "=" and not np.little_endian):
        arr = arr.astype(dtype.newbyteorder("="))
    return arr


def check_image_size(width: int, height: int, where: str = "image") -> None:
    """Refuse an image size no image has (0x0, a negative or astronomical side).

    Raises:
        DecodeError: either side is below 1 pixel or above 100,000.
    """
    if not (1 <= width <= 100_000 and 1 <= height <= 100_000):
        raise DecodeError(
            f"{where}: image declares {width}x{height} pixels; an image has 1 to 100000 on each side", "impossible image size"
        )


def decode_depth(msg: Any, depth_unit_m: float = 0.001, where: str = "depth") -> NDArray[np.float32]:
    """Depth ``(H, W) float32`` metres, 0 = invalid, from a ``sensor_msgs/Image``.

    Integer encodings are scaled by ``depth_unit_m`` (0.001 for millimetres); NaN, inf and negative
    values become 0.
    """
    if msg.encoding not in DEPTH_ENCODINGS:
        raise DecodeError(f"{where}: encoding {msg.encoding!r} is not a depth encoding ({', '.join(DEPTH_ENCODINGS)})")
    return _depth_to_metres(decode_image_array(msg, where), depth_unit_m)


def _depth_to_metres(arr: NDArray[Any], depth_unit_m: float) -> NDArray[np.float32]:
    if arr.dtype.kind == "f":
        out = arr.astype(np.float32, copy=True)
        out[~np.isfinite(out) | (out < 0)] = 0.0
        return out
    return np.multiply(arr, np.float32(depth_unit_m), dtype=np.float32)  # one pass, no temporaries


def decode_color(msg: Any, where: str = "color") -> NDArray[np.uint8]:
    """Color ``(H, W, 3) uint8`` RGB from a ``sensor_msgs/Image`` of any 8-bit encoding."""
    arr = decode_image_array(msg, where)
    if arr.dtype != np.uint8:
        raise DecodeError(f"{where}: encoding {msg.encoding!r} is not an 8-bit color encoding")
    enc = msg.encoding
    if arr.ndim == 2:
        return np.asarray(cv2.cvtColor(arr, cv2.COLOR_GRAY2RGB), dtype=np.uint8)
    if enc in ("bgr8", "8UC3"):
        return np.asarray(cv2.cvtColor(arr, cv2.COLOR_BGR2RGB), dtype=np.uint8)
    if enc in ("bgra8", "8UC4"):
        return np.asarray(cv2.cvtColor(arr, cv2.COLOR_BGRA2RGB), dtype=np.uint8)
    if enc == "rgba8":
        return np.ascontiguousarray(arr[:, :, :3], dtype=np.uint8)
    return np.asarray(arr, dtype=np.uint8)


def decode_compressed_color(msg: Any, where: str = "color") -> NDArray[np.uint8]:
    """Color ``(H, W, 3) uint8`` RGB from a ``sensor_msgs/CompressedImage`` (jpeg or png)."""
    buf = np.asarray(msg.data, dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR_RGB)  # decoded straight to RGB: no second pass to swap channels
    if img is None:
        raise DecodeError(
            f"{where}: compressed image (format {msg.format!r}) does not decode", "compressed image does not decode"
        )
    check_image_size(img.shape[1], img.shape[0], where)
    return np.asarray(img, dtype=np.uint8)


def is_compressed_depth(msg: Any) -> bool:
    """Whether a CompressedImage holds ``compressedDepth`` (image_transport's depth codec)."""
    return "compressedDepth" in str(msg.format)


def decode_compressed_depth(msg: Any, depth_unit_m: float = 0.001, where: str = "depth") -> NDArray[np.float32]:
    """Depth ``(H, W) float32`` metres from ``compressedDepth`` or a 16-bit PNG CompressedImage.

    ``compressedDepth`` prefixes the PNG with a 12-byte header (format enum and two float
    quantisation parameters); 16UC1 payloads are millimetres, 32FC1 payloads are inverse-depth
    quantised as ``depth = a / (v - b)``.
    """
    data = bytes(np.asarray(msg.data, dtype=np.uint8))
    fmt = str(msg.format)
    a = b = None
    if "compressedDepth" in fmt:
        if len(data) < 12:
            raise DecodeError(
                f"{where}: compressedDepth message shorter than its 12-byte header", "compressed depth does not decode"
            )
        a, b = np.frombuffer(data[4:12], dtype="<f4")
        data = data[12:]
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DecodeError(
            f"{where}: compressed depth (format {fmt!r}) does not decode as PNG", "compressed depth does not decode"
        )
    if img.ndim != 2 or img.dtype != np.uint16:
        raise DecodeError(
            f"{where}: compressed depth decodes to {img.dtype} with shape {img.shape}, expected 16-bit mono", "not 16-bit mono"
        )
    check_image_size(img.shape[1], img.shape[0], where)
    if "32FC1" in fmt and a is not None and b is not None:
        v = img.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.where(v > 0, float(a) / (v - float(b)), 0.0).astype(np.float32)
        depth[~np.isfinite(depth) | (depth < 0)] = 0.0
        return depth
    return _depth_to_metres(img, depth_unit_m)


def decode_camera_info(msg: Any, where: str = "CameraInfo") -> CameraIntrinsics:
    """Intrinsics from ``sensor_msgs/CameraInfo`` (ROS1 ``K/D`` or ROS2 ``k/d``).

    Raises:
        RecordError: a size, focal length or matrix no camera has, or a principal point far from the
            centre of the declared image (the matrix belongs to another size).
    """
    with _about(where):
        K: NDArray[np.float64] = np.asarray(_field(msg, "k", "K"), dtype=np.float64).reshape(3, 3)
        D = np.asarray(_field(msg, "d", "D"), dtype=np.float64).ravel()
        if not (K[0, 0] > 0 and K[1, 1] > 0) and np.isfinite(K).all():
            P = np.asarray(_field(msg, "p", "P"), dtype=np.float64).reshape(3, 4)
            if not P[0, 0] > 0:
                raise RecordError("zero focal length in both K and P", "focal length not positive")
            K = P[:, :3].copy()
        w, h = int(msg.width), int(msg.height)
        cam = CameraIntrinsics(
            width=w, height=h, K=K, D=D, distortion_model=str(msg.distortion_model), frame_id=str(msg.header.frame_id).lstrip("/")
        )
        if abs(cam.cx / w - 0.5) > 0.25 or abs(cam.cy / h - 0.5) > 0.25:
            raise RecordError(
                f"principal point ({cam.cx:.1f}, {cam.cy:.1f}) is far from the centre of the declared {w}x{h} image: "
                "the matrix is not for that size",
                "size does not fit K",
            )
        return cam


def decode_laser_scan(msg: Any) -> LaserScan:
    """A :class:`LaserScan` from ``sensor_msgs/LaserScan``."""
    return LaserScan(
        stamp_ns=header_stamp_ns(msg),
        frame_id=str(msg.header.frame_id).lstrip("/"),
        angle_min=float(msg.angle_min),
        angle_increment=float(msg.angle_increment),
        range_min_m=float(msg.range_min),
        range_max_m=float(msg.range_max),
        ranges_m=np.asarray(msg.ranges, dtype=np.float32).copy(),
    )


def decode_occupancy_grid(msg: Any, where: str = "OccupancyGrid") -> OccupancyGrid:
    """An :class:`OccupancyGrid` from ``nav_msgs/OccupancyGrid`` (row-major, origin at cell (0, 0)).

    Raises:
        DecodeError: the cell count is not width x height, or (a :class:`RecordError`) the resolution,
            origin or size is impossible.
    """
    info = msg.info
    w, h = int(info.width), int(info.height)
    data = np.asarray(msg.data, dtype=np.int8)
    if data.size != w * h:
        raise DecodeError(f"{where}: {data.size} cells, expected width*height = {w}*{h}", "cell count is not width*height")
    o = info.origin
    q = [o.orientation.x, o.orientation.y, o.orientation.z, o.orientation.w]
    with _about(where):
        if not np.isfinite(q).all():
            raise RecordError(f"map origin orientation {q} is not finite", "non-finite value")
        yaw = yaw_from_quat(q) if any(q) else 0.0
        return OccupancyGrid(
            data=data.reshape(h, w).copy(),
            resolution_m=float(info.resolution),
            origin_xy_yaw=(float(o.position.x), float(o.position.y), yaw),
            frame_id=str(msg.header.frame_id).lstrip("/") or "map",
            stamp_ns=header_stamp_ns(msg),
        )


def decode_odometry(msg: Any, where: str = "Odometry") -> Odometry:
    """An :class:`Odometry` pose from ``nav_msgs/Odometry``."""
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    with _about(where):
        return Odometry(
            stamp_ns=header_stamp_ns(msg),
            frame_id=str(msg.header.frame_id).lstrip("/"),
            child_frame=str(msg.child_frame_id).lstrip("/"),
            translation=np.array([p.x, p.y, p.z], dtype=np.float64),
            rotation_xyzw=np.array([q.x, q.y, q.z, q.w], dtype=np.float64),
        )


def decode_tf(msg: Any, where: str = "TFMessage", bad: list[DecodeError] | None = None) -> list[StampedTransform]:
    """Edges of a ``tf2_msgs/TFMessage`` (or ROS1 ``tf/tfMessage``); frame names lose a leading '/'.

    Args:
        bad: where to put the transforms that hold a non-finite value or a zero quaternion, which are
            then left out; without it the first one raises.

    Raises:
        RecordError: an impossible transform, when ``bad`` is not given.
    """
    out = []
    for tr in msg.transforms:
        t, r = tr.transform.translation, tr.transform.rotation
        try:
            with _about(where):
                out.append(
                    StampedTransform(
                        stamp_ns=header_stamp_ns(tr),
                        parent=str(tr.header.frame_id).lstrip("/"),
                        child=str(tr.child_frame_id).lstrip("/"),
                        translation=np.array([t.x, t.y, t.z], dtype=np.float64),
                        rotation_xyzw=np.array([r.x, r.y, r.z, r.w], dtype=np.float64),
                    )
                )
        except RecordError as err:
            if bad is None:
                raise
            bad.append(err)
    return out
