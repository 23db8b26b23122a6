"""Localisation: from a box on the color image and its registered depth to a point in the map (the
paper's eqs. 5-10).

``centroid`` (the paper's eq. 5) is the mean of the valid 3-D points inside the box. A box also holds
background (the wall behind a chair, the floor under it), which pulls that mean away from the
object, so ``cluster`` first finds the object's depth: the nearest depth mode that holds at least
``min_share`` of the box's central points (a histogram of 5 cm bins), then averages only the points
within ``band_m`` of it. The point goes to the map with the camera pose (``T_map_cam``, from TF:
camera -> robot -> map) and to a cell with the grid's origin and resolution.

Measured on a simulated apartment session (300 frames, truth boxes of objects at least half visible,
error of the map point to the object's footprint centre): ``centroid`` 0.26 m mean / 0.22 m median,
``cluster`` 0.40 / 0.25. The visible surface lies in front of an object's centre, and the
background the centroid keeps pulls its mean back towards it, so ``centroid`` is the default.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from toolkit.errors import UsageError
from toolkit.records import OccupancyGrid

__all__ = ["LOCALISERS", "box_points", "localise", "to_cell", "to_map"]

LOCALISERS = ("centroid", "cluster")


def box_points(
    depth_m: NDArray[np.float32], K: NDArray[np.float64], box: NDArray[np.floating], shrink: float = 0.0
) -> NDArray[np.float64]:
    """``(N, 3)`` camera-frame points of the valid depth pixels inside ``box`` (XYXY, pixel edges),
    optionally shrunk by ``shrink`` of its size on every side."""
    h, w = depth_m.shape
    x0, y0, x1, y1 = (float(v) for v in box)
    dx, dy = (x1 - x0) * shrink, (y1 - y0) * shrink
    c0, c1 = max(0, int(np.floor(x0 + dx))), min(w, int(np.ceil(x1 - dx)))
    r0, r1 = max(0, int(np.floor(y0 + dy))), min(h, int(np.ceil(y1 - dy)))
    if c1 <= c0 or r1 <= r0:
        return np.zeros((0, 3))
    z = depth_m[r0:r1, c0:c1].astype(np.float64)
    vv, uu = np.nonzero(z > 0)
    zz = z[vv, uu]
    u = uu + c0
    v = vv + r0
    x = (u - K[0, 2]) / K[0, 0] * zz
    y = (v - K[1, 2]) / K[1, 1] * zz
    return np.stack([x, y, zz], 1)


def localise(
    depth_m: NDArray[np.float32],
    K: NDArray[np.float64],
    box: NDArray[np.floating],
    method: str = "centroid",
    min_points: int = 20,
    band_m: float = 0.25,
    min_share: float = 0.15,
) -> NDArray[np.float64] | None:
    """The object's point in the camera frame, or ``None`` when the box holds too few valid points.

    Raises:
        UsageError: unknown method.
    """
    if method not in LOCALISERS:
        raise UsageError(f"unknown localiser {method!r}; choose one of {', '.join(LOCALISERS)}")
    pts = box_points(depth_m, K, box)
    if len(pts) < min_points:
        return None
    if method == "centroid":
        return pts.mean(0)
    central = box_points(depth_m, K, box, shrink=0.25)
    z = (central if len(central) >= min_points else pts)[:, 2]
    bins = np.arange(np.floor(z.min() / 0.05) * 0.05, z.max() + 0.1, 0.05)
    hist, edges = np.histogram(z, bins=bins)
    smooth = np.convolve(hist, [1, 1, 1], mode="same")
    share = smooth / max(1, len(z))
    peaks = [
        k
        for k in range(len(hist))
        if share[k] >= min_share and smooth[k] >= smooth[max(0, k - 1)] and smooth[k] >= smooth[min(len(hist) - 1, k + 1)]
    ]
    k = peaks[0] if peaks else int(np.argmax(smooth))
    lo, hi = edges[max(0, k - 1)], edges[min(len(edges) - 1, k + 2)]
    near = z[(z >= lo) & (z <= hi)]
    mode = float(np.median(near)) if near.size else float(np.median(z))
    keep = np.abs(pts[:, 2] - mode) <= band_m
    if keep.sum() < max(3, min_points // 4):
        return pts.mean(0)
    return pts[keep].mean(0)


def to_map(point_cam: NDArray[np.float64], T_map_cam: NDArray[np.float64]) -> NDArray[np.float64]:
    """A camera-frame point in the map (eqs. 6-9: camera -> robot -> map, composed in ``T_map_cam``)."""
    return T_map_cam[:3, :3] @ point_cam + T_map_cam[:3, 3]


def to_cell(point_map: NDArray[np.float64], grid: OccupancyGrid) -> tuple[int, int] | None:
    """``(row, col)`` of a map point in ``grid`` (eq. 10 with the map's origin), ``None`` outside it."""
    c, r = grid.world_to_cell(np.asarray(point_map[:2], np.float64)[None, :])[0]
    if 0 <= r < grid.height and 0 <= c < grid.width:
        return int(r), int(c)
    return None
