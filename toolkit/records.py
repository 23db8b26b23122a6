"""Typed records passed between the stages (frozen dataclasses, numpy inside).

Units and conventions live in the field names and docstrings: ``*_ns`` integer nanoseconds, ``*_m``
metres, ``T_a_b`` maps points of frame ``b`` into frame ``a`` (see :mod:`toolkit.geometry`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from toolkit.errors import RecordError

__all__ = [
    "CameraIntrinsics",
    "Detections",
    "Frame",
    "LaserScan",
    "OccupancyGrid",
    "Odometry",
    "StampedTransform",
    "check_rotation",
]


#: no robot drives further than this from its map's origin (a translation beyond it is damage)
MAX_DISTANCE_M = 1e6


def _finite(name: str, value: object) -> NDArray[np.float64]:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise RecordError(f"{name} is not numeric ({err})", "not numeric") from None
    if not np.isfinite(arr).all():
        raise RecordError(
            f"{name} holds a non-finite value ({np.array2string(arr.ravel()[:9], precision=4)})", "non-finite value"
        )
    return arr


def _shape(name: str, arr: NDArray[np.float64], shape: tuple[int, ...]) -> None:
    if arr.shape != shape:
        raise RecordError(f"{name} has shape {arr.shape}, expected {shape}", "wrong shape")


def check_rotation(name: str, q_xyzw: object) -> NDArray[np.float64]:
    """``q_xyzw`` as a finite quaternion of non-zero norm (it is normalised where it is used).

    Raises:
        RecordError: non-finite, not 4 numbers, or of zero norm (no rotation at all).
    """
    q = _finite(name, q_xyzw)
    _shape(name, q, (4,))
    if float(np.linalg.norm(q)) < 1e-6:
        raise RecordError(f"{name} is a zero quaternion (x, y, z, w all 0), which is no rotation", "zero quaternion")
    return q


def _check_K(name: str, K: object, width: int, height: int) -> None:
    k = _finite(name, K)
    _shape(name, k, (3, 3))
    if not (k[0, 0] > 0 and k[1, 1] > 0):
        raise RecordError(
            f"{name} has focal lengths fx={k[0, 0]:g}, fy={k[1, 1]:g}; both must be positive", "focal length not positive"
        )
    if max(k[0, 0], k[1, 1]) > 1000 * max(width, height, 1):
        raise RecordError(
            f"{name} has focal lengths fx={k[0, 0]:g}, fy={k[1, 1]:g}, far beyond any camera of {width}x{height}",
            "focal length impossible",
        )


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole camera model of one image stream.

    Attributes:
        width: image width, pixels.
        height: image height, pixels.
        K: ``(3, 3) float64`` camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.
        D: distortion coefficients (plumb_bob order ``k1 k2 t1 t2 k3``); may be empty.
        distortion_model: ROS name of the model, e.g. ``plumb_bob``.
        frame_id: optical frame the image is expressed in.
    """

    width: int
    height: int
    K: NDArray[np.float64]
    D: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    distortion_model: str = "plumb_bob"
    frame_id: str = ""

    def __post_init__(self) -> None:
        if not (isinstance(self.width, int | np.integer) and isinstance(self.height, int | np.integer)):
            raise RecordError(f"camera size {self.width!r}x{self.height!r} is not two integers", "size not integer")
        if self.width <= 0 or self.height <= 0:
            raise RecordError(f"camera size {self.width}x{self.height}: width and height must be positive", "size not positive")
        _check_K("camera matrix K", self.K, int(self.width), int(self.height))
        _finite("distortion D", self.D)

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    def scaled(self, width: int, height: int) -> CameraIntrinsics:
        """The same camera seen at another resolution (pixel-centre convention)."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, 0] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return CameraIntrinsics(width, height, K, self.D.copy(), self.distortion_model, self.frame_id)


@dataclass(frozen=True)
class StampedTransform:
    """One edge of the TF tree: ``T_parent_child`` at ``stamp_ns``."""

    stamp_ns: int
    parent: str
    child: str
    translation: NDArray[np.float64]
    rotation_xyzw: NDArray[np.float64]

    def __post_init__(self) -> None:
        _check_pose(f"transform {self.parent} -> {self.child}", self.translation, self.rotation_xyzw)


def _plainly_valid_pose(translation: object, rotation_xyzw: object) -> bool:
    """The common case checked in plain floats (a TF message makes a pose, several every frame):
    float arrays of 3 and 4 finite values, well inside the distance limit and well away from a zero
    quaternion. Anything else goes to the full check, which also words the error."""
    if not (isinstance(translation, np.ndarray) and isinstance(rotation_xyzw, np.ndarray)):
        return False
    if (
        translation.shape != (3,)
        or rotation_xyzw.shape != (4,)
        or translation.dtype.kind != "f"
        or rotation_xyzw.dtype.kind != "f"
    ):
        return False
    t, q = translation.tolist(), rotation_xyzw.tolist()
    return all(abs(v) < MAX_DISTANCE_M for v in t) and all(math.isfinite(v) for v in q) and math.hypot(*q) > 2e-6


def _check_pose(name: str, translation: object, rotation_xyzw: object) -> None:
    if _plainly_valid_pose(translation, rotation_xyzw):
        return
    t = _finite(f"{name}: translation", translation)
    _shape(f"{name}: translation", t, (3,))
    if np.abs(t).max() > MAX_DISTANCE_M:
        raise RecordError(f"{name}: translation {np.array2string(t, precision=4)} m is beyond any map", "translation impossible")
    check_rotation(f"{name}: rotation", rotation_xyzw)


@dataclass(frozen=True)
class LaserScan:
    """A planar laser scan.

    Attributes:
        ranges_m: ``(N,) float32`` metres; NaN/inf or values outside the limits are no return.
    """

    stamp_ns: int
    frame_id: str
    angle_min: float
    angle_increment: float
    range_min_m: float
    range_max_m: float
    ranges_m: NDArray[np.float32]

    @property
    def angles(self) -> NDArray[np.float64]:
        """Beam angles, radians, ``(N,)``."""
        return np.asarray(self.angle_min + self.angle_increment * np.arange(len(self.ranges_m)), dtype=np.float64)

    def valid(self) -> NDArray[np.bool_]:
        """Mask of beams with a return inside ``[range_min_m, range_max_m]``."""
        r = self.ranges_m
        return np.isfinite(r) & (r >= self.range_min_m) & (r <= self.range_max_m)


@dataclass(frozen=True)
class Odometry:
    """Pose of ``child_frame`` in ``frame_id`` (nav_msgs/Odometry without the covariances)."""

    stamp_ns: int
    frame_id: str
    child_frame: str
    translation: NDArray[np.float64]
    rotation_xyzw: NDArray[np.float64]

    def __post_init__(self) -> None:
        _check_pose(f"odometry {self.frame_id} -> {self.child_frame}", self.translation, self.rotation_xyzw)


@dataclass(frozen=True)
class OccupancyGrid:
    """A 2-D occupancy grid as ROS publishes it.

    Attributes:
        data: ``(H, W) int8``, row ``r`` = cell y index, column ``c`` = cell x index; ``-1`` unknown,
            ``0..100`` occupancy probability in percent.
        resolution_m: cell side, metres.
        origin_xy_yaw: pose of cell (0, 0)'s outer corner in ``frame_id``: x, y (m) and yaw (rad).
        frame_id: frame of the origin (``map``).
        stamp_ns: time of the map message.
    """

    data: NDArray[np.int8]
    resolution_m: float
    origin_xy_yaw: tuple[float, float, float] = (0.0, 0.0, 0.0)
    frame_id: str = "map"
    stamp_ns: int = 0

    def __post_init__(self) -> None:
        r = self.resolution_m
        if not (isinstance(r, float | int | np.floating | np.integer) and math.isfinite(r) and r > 0):
            raise RecordError(f"map resolution {r!r} is not a positive number of metres", "resolution not positive")
        if r > 1000:
            raise RecordError(f"map resolution {r:g} m per cell is beyond any map", "resolution impossible")
        o = _finite("map origin (x, y, yaw)", self.origin_xy_yaw)
        _shape("map origin (x, y, yaw)", o, (3,))
        if np.abs(o[:2]).max() > MAX_DISTANCE_M:
            raise RecordError(f"map origin ({o[0]:g}, {o[1]:g}) m lies beyond any map", "origin impossible")
        d = self.data
        if not isinstance(d, np.ndarray) or d.ndim != 2 or d.dtype != np.int8:
            raise RecordError(
                f"map cells are {getattr(d, 'dtype', type(d))} of shape {getattr(d, 'shape', '?')}, expected 2-D int8"
            )
        if d.size == 0:
            raise RecordError(f"map has no cells ({d.shape[1]}x{d.shape[0]})", "no cells")

    @property
    def height(self) -> int:
        return int(self.data.shape[0])

    @property
    def width(self) -> int:
        return int(self.data.shape[1])

    def world_to_cell(self, xy_m: NDArray[np.floating]) -> NDArray[np.int64]:
        """Cells ``(N, 2)`` as ``(col, row)`` holding world points ``(N, 2)`` (x, y in ``frame_id``).

        Points outside the grid get indices outside ``[0, W) x [0, H)``; see :meth:`contains`.
        """
        ox, oy, yaw = self.origin_xy_yaw
        p = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2) - (ox, oy)
        c, s = np.cos(yaw), np.sin(yaw)
        local = np.stack([c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1]], axis=1)
        # far points (a wild depth, a distant pose) stay far outside the grid instead of overflowing
        return np.floor(np.clip(local / self.resolution_m, -(2.0**62), 2.0**62)).astype(np.int64)

    def cell_to_world(self, cells_cr: NDArray[np.integer] | NDArray[np.floating]) -> NDArray[np.float64]:
        """World points ``(N, 2)`` at the centres of cells ``(N, 2)`` given as ``(col, row)`` (fractional
        cell coordinates are allowed: ``c - 0.5`` is a cell's lower edge)."""
        ox, oy, yaw = self.origin_xy_yaw
        local = (np.asarray(cells_cr, dtype=np.float64).reshape(-1, 2) + 0.5) * self.resolution_m
        c, s = np.cos(yaw), np.sin(yaw)
        return np.stack([ox + c * local[:, 0] - s * local[:, 1], oy + s * local[:, 0] + c * local[:, 1]], axis=1)

    def contains(self, cells_cr: NDArray[np.integer]) -> NDArray[np.bool_]:
        """Mask of cells ``(N, 2)`` ``(col, row)`` that lie inside the grid."""
        cr = np.asarray(cells_cr).reshape(-1, 2)
        return (cr[:, 0] >= 0) & (cr[:, 0] < self.width) & (cr[:, 1] >= 0) & (cr[:, 1] < self.height)

    def crop(self, r0: int, c0: int, r1: int, c1: int) -> OccupancyGrid:
        """Rows ``r0:r1`` and columns ``c0:c1`` as a grid of their own (a view of ``data``, the origin
        moved to the window's corner along the grid's yaw; stamp and frame kept).

        Raises:
            ValueError: the window is empty or leaves the grid.
        """
        if not (0 <= r0 < r1 <= self.height and 0 <= c0 < c1 <= self.width):
            raise ValueError(f"crop rows {r0}:{r1}, columns {c0}:{c1} of a {self.height}x{self.width} grid")
        x, y = self.cell_to_world(np.array([[c0 - 0.5, r0 - 0.5]], np.float64))[0]
        return OccupancyGrid(
            self.data[r0:r1, c0:c1], self.resolution_m, (float(x), float(y), self.origin_xy_yaw[2]), self.frame_id, self.stamp_ns
        )


@dataclass(frozen=True)
class Frame:
    """One synchronised RGB-D frame with its pose and the latest map.

    Attributes:
        stamp_ns: time of the color image.
        color: ``(H, W, 3) uint8`` RGB.
        depth_m: ``(H, W) float32`` metres, registered to ``color``; 0 = invalid.
        K: ``(3, 3) float64`` intrinsics of ``color`` (and of the registered depth).
        T_map_cam: ``(4, 4) float64`` color optical frame -> map, or ``None`` when no pose was found.
        grid: latest occupancy grid at or before ``stamp_ns``, or ``None``.
        index: position of this frame in the synchronised stream (0-based).
        depth_stamp_ns: time of the depth image paired with the color image.
        depth_repaired_m: ``depth_m`` repaired before registration (on the depth sensor's own image,
            as the paper repairs it), registered like ``depth_m``; ``None`` when the frame was not
            repaired while it was read (the pipeline then repairs ``depth_m``).
    """

    stamp_ns: int
    color: NDArray[np.uint8]
    depth_m: NDArray[np.float32]
    K: NDArray[np.float64]
    T_map_cam: NDArray[np.float64] | None
    grid: OccupancyGrid | None = None
    index: int = 0
    depth_stamp_ns: int = 0
    depth_repaired_m: NDArray[np.float32] | None = None

    def __post_init__(self) -> None:
        c, d = self.color, self.depth_m
        if c.ndim != 3 or c.shape[2] != 3 or c.dtype != np.uint8 or c.size == 0:
            raise RecordError(f"color is {c.dtype} of shape {c.shape}, expected (H, W, 3) uint8")
        if d.shape != c.shape[:2]:
            raise RecordError(
                f"depth is {d.shape[1] if d.ndim == 2 else '?'}x{d.shape[0]}, color {c.shape[1]}x{c.shape[0]}: they must be registered"
            )
        _check_K("camera matrix K", self.K, c.shape[1], c.shape[0])
        if self.T_map_cam is not None:
            _shape("camera pose T_map_cam", _finite("camera pose T_map_cam", self.T_map_cam), (4, 4))


@dataclass(frozen=True)
class Detections:
    """Boxes of one image.

    Attributes:
        boxes_xyxy: ``(N, 4) float32`` ``[x0, y0, x1, y1]`` in image pixels (pixel-edge coordinates).
        labels: ``(N,) int64`` indices into ``classes``.
        scores: ``(N,) float32`` confidences.
        propagated: ``(N,) bool``: carried from a neighbouring frame by MGP rather than detected.
        classes: the class names ``labels`` index.
    """

    boxes_xyxy: NDArray[np.float32]
    labels: NDArray[np.int64]
    scores: NDArray[np.float32]
    propagated: NDArray[np.bool_]
    classes: tuple[str, ...]

    @classmethod
    def empty(cls, classes: tuple[str, ...]) -> Detections:
        return cls(np.zeros((0, 4), np.float32), np.zeros(0, np.int64), np.zeros(0, np.float32), np.zeros(0, bool), classes)

    def __len__(self) -> int:
        return len(self.scores)

    @property
    def names(self) -> list[str]:
        """The class name of every box."""
        return [self.classes[int(k)] for k in self.labels]

    def select(self, keep: NDArray[np.bool_] | NDArray[np.int64]) -> Detections:
        """The boxes picked by a mask or index array."""
        return Detections(self.boxes_xyxy[keep], self.labels[keep], self.scores[keep], self.propagated[keep], self.classes)
