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

import math

import numpy as np
from numpy.typing import NDArray

from toolkit.errors import UsageError
from toolkit.records import OccupancyGrid

__all__ = [
    "LOCALISERS",
    "bearing_points",
    "box_pixels",
    "box_points",
    "box_window",
    "footprint_cells",
    "localise",
    "segment_object",
    "stands_out",
    "to_cell",
    "to_map",
]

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


def box_window(shape: tuple[int, ...], box: NDArray[np.floating]) -> tuple[int, int, int, int]:
    """The pixel columns and rows ``(c0, r0, c1, r1)`` a box (XYXY, pixel edges) covers in an image
    of ``shape``, clipped to it (empty when ``c1 <= c0`` or ``r1 <= r0``)."""
    h, w = shape[:2]
    return max(0, math.floor(box[0])), max(0, math.floor(box[1])), min(w, math.ceil(box[2])), min(h, math.ceil(box[3]))


def box_pixels(
    depth_m: NDArray[np.float32], K: NDArray[np.float64], box: NDArray[np.floating], max_pixels: int = 0
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """:func:`box_points` on a regular pixel lattice of at most about ``max_pixels`` pixels (every
    ``s``-th row and column, ``s`` the smallest stride that fits; 0 = every pixel), with the pixel
    centres ``u``, ``v`` of the points. A big box near the camera holds 100,000 depth pixels;
    a few thousand describe its depth modes and footprint as well at a fraction of the cost."""
    c0, r0, c1, r1 = box_window(depth_m.shape, box)
    if c1 <= c0 or r1 <= r0:
        return np.zeros((0, 3)), np.zeros(0), np.zeros(0)
    area = (c1 - c0) * (r1 - r0)
    s = max(1, int(np.ceil(np.sqrt(area / max_pixels)))) if max_pixels > 0 else 1
    z = depth_m[r0:r1:s, c0:c1:s]
    vv, uu = np.nonzero(z > 0)
    zz = z[vv, uu].astype(np.float64)
    u = (uu * s + c0).astype(np.float64)
    v = (vv * s + r0).astype(np.float64)
    pts = np.empty((len(zz), 3))
    pts[:, 0] = (u - K[0, 2]) / K[0, 0] * zz
    pts[:, 1] = (v - K[1, 2]) / K[1, 1] * zz
    pts[:, 2] = zz
    return pts, u + 0.5, v + 0.5


def _nearest_mode(z: NDArray[np.floating], edges: NDArray[np.floating], min_share: float, relative: float = 0.0) -> int:
    """The nearest local maximum of the depth histogram of ``z`` (over ``edges``, smoothed over three
    bins) holding at least ``min_share`` of the points and ``relative`` of the strongest bin's
    share; the strongest bin when none does."""
    hist, _ = np.histogram(z, bins=edges)
    smooth = np.convolve(hist, [1, 1, 1], mode="same")
    share = smooth / max(1, len(z))
    floor = max(min_share, relative * float(share.max())) if len(share) else min_share
    nb = len(hist)
    for k in range(nb):
        if share[k] >= floor and smooth[k] >= smooth[max(0, k - 1)] and smooth[k] >= smooth[min(nb - 1, k + 1)]:
            return k
    return int(np.argmax(smooth))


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
    edges = np.arange(np.floor(z.min() / 0.05) * 0.05, z.max() + 0.1, 0.05)
    k = _nearest_mode(z, edges, min_share)
    lo, hi = edges[max(0, k - 1)], edges[min(len(edges) - 1, k + 2)]
    near = z[(z >= lo) & (z <= hi)]
    mode = float(np.median(near)) if near.size else float(np.median(z))
    keep = np.abs(pts[:, 2] - mode) <= band_m
    if keep.sum() < max(3, min_points // 4):
        return pts.mean(0)
    return pts[keep].mean(0)


#: :func:`segment_object`'s default: a nearer depth mode must hold this share of the strongest one's
#: points to be the object, so that an occluder reaching into the box does not win.
OCCLUDER_RELATIVE = 0.5


def segment_object(
    points_cam: NDArray[np.float64],
    T_map_cam: NDArray[np.float64],
    central: NDArray[np.bool_] | None = None,
    depth_m: float = 0.6,
    floor_m: float = 0.05,
    ceiling_m: float = 2.2,
    gap_m: float = 0.1,
    front_m: float = 0.3,
    min_share: float = 0.15,
    bin_m: float = 0.05,
    relative: float = OCCLUDER_RELATIVE,
) -> NDArray[np.bool_]:
    """Which of a box's depth points (``(N, 3)`` camera frame, metres) belong to its object.

    The floor (below ``floor_m`` in the map) and what hangs above ``ceiling_m`` go first. The object's
    depth is the nearest depth mode (``bin_m`` bins, smoothed over three) that holds ``min_share``
    of the box's ``central`` points (all points when not given) and at least ``relative`` of the
    strongest mode's (so that an occluder reaching into the box does not win over the object; 0 for
    an object seen through, whose few points lie in front of a stronger mode behind it); from it the
    object reaches back
    along depth while the histogram has no empty gap of ``gap_m`` or more, at most ``depth_m``
    behind the mode, and forward in the same way up to ``front_m``. The wall behind a chair or the
    desk behind a monitor is cut off at the gap; a sofa seen along its length stays whole.
    """
    n = len(points_cam)
    if n == 0:
        return np.zeros(0, bool)
    z_map = points_cam @ T_map_cam[2, :3] + T_map_cam[2, 3]
    keep = (z_map >= floor_m) & (z_map <= ceiling_m)
    if not keep.any():
        return keep
    z = points_cam[:, 2]
    zk = z[keep]
    ref = zk if central is None or not (central & keep).any() else z[central & keep]
    lo0 = float(np.floor(zk.min() / bin_m) * bin_m)
    edges = np.arange(lo0, float(zk.max()) + 2 * bin_m, bin_m)
    hist_all, _ = np.histogram(zk, bins=edges)
    nb = len(hist_all)
    # The nearest depth mode that is at least ``relative`` (half) as strong as the strongest one (and
    # holds min_share of the points): an occluder reaching into the box does not win over the object.
    mode = _nearest_mode(ref, edges, min_share, relative=relative)
    max_gap = max(1, round(gap_m / bin_m))

    def reach(step: int, limit_bins: int) -> int:
        k, empty, last = mode, 0, mode
        while 0 <= k + step < nb and abs(k + step - mode) <= limit_bins:
            k += step
            if hist_all[k] == 0:
                empty += 1
                if empty >= max_gap:
                    break
            else:
                empty, last = 0, k
        return last

    k_hi = reach(+1, int(np.ceil(depth_m / bin_m)))
    k_lo = reach(-1, int(np.ceil(front_m / bin_m)))
    return keep & (z >= edges[k_lo]) & (z < edges[k_hi + 1])


def quantile(values: NDArray[np.floating], q: float) -> float:
    """``np.quantile(values, q)`` (its default, linear interpolation) by a partial sort: on a box's few
    hundred points numpy's general path costs about 0.1 ms, this one 30 times less."""
    pos = q * (len(values) - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, len(values) - 1)
    part = np.partition(values, (lo, hi))
    return float(part[lo] + (part[hi] - part[lo]) * (pos - lo))


def stands_out(
    depth_m: NDArray[np.floating], box: NDArray[np.floating], step_m: float, min_pixels: int = 20, max_pixels: int = 1000
) -> bool | None:
    """Whether what a box frames stands in front of what surrounds the box, in the measured depth
    ``depth_m`` (metres, 0 where nothing was measured): on its left, right or top side, more than
    half of the measured pixels of a band just outside the box (a tenth of the box's shorter side
    wide, at least 4 pixels) lie more than ``step_m`` farther than the near side (10th percentile)
    of the measured pixels of the band just inside it (twice as wide, at most a quarter of the box).
    An object shows what stands behind it on some side; a box on a bare wall or on the floor finds
    the same surface all around. The bottom side is not asked: an object meets the floor there.
    The near side of a band is one depth for the whole band, so the top side of a box on a wall
    seen at a steep slant can pass (the depth across the box's width then spans more than
    ``step_m``): the test errs towards an object. ``None`` when no side has ``min_pixels`` measured
    pixels both inside and outside (the box at the image's edges, or what lies around it beyond the
    sensor's range). Bands of more than ``max_pixels`` pixels are read on a regular subgrid.

    Judged on the recorded boxes of 48 simulated sessions (300 map objects, 30 of them false), an
    object with fewer than a tenth of its detections standing out at 0.25 m was false 11 times in
    15; a false object on a bare wall or floor seldom stands out."""
    w = depth_m.shape[1]
    c0, r0, c1, r1 = box_window(depth_m.shape, box)
    bw, bh = c1 - c0, r1 - r0
    if bw < 4 or bh < 4:
        return None
    ring = max(4, int(0.1 * min(bw, bh)))
    ix, iy = min(max(2, bw // 4), 2 * ring), min(max(2, bh // 4), 2 * ring)
    sides = (  # (outside band, inside band) as (row0, row1, col0, col1)
        ((r0, r1, max(0, c0 - ring), c0), (r0, r1, c0, c0 + ix)),
        ((r0, r1, c1, min(w, c1 + ring)), (r0, r1, c1 - ix, c1)),
        ((max(0, r0 - ring), r0, c0, c1), (r0, r0 + iy, c0, c1)),
    )

    def measured(a: int, b: int, c: int, d: int) -> NDArray[np.floating]:
        stride = max(1, math.isqrt(max(0, (b - a) * (d - c)) // max_pixels))
        band = depth_m[a:b:stride, c:d:stride]
        return band[band > 0]

    judged = False
    for outside, inside in sides:
        out = measured(*outside)
        if out.size < min_pixels:
            continue
        near = measured(*inside)
        if near.size < min_pixels:
            continue
        judged = True
        if 2 * int(np.count_nonzero(out > quantile(near, 0.1) + step_m)) > out.size:
            return True
    return False if judged else None


def face_normal(xy: NDArray[np.float64], min_length_m: float = 0.0) -> NDArray[np.float64] | None:
    """The unit normal (either sign) of the line a face's points ``(N, 2)`` run along in the map
    plane: the minor axis of their spread. ``None`` when the face has no clear direction (fewer than 3
    points, a minor spread of a quarter of the major one or more) or is shorter than ``min_length_m``
    (4 standard deviations along its major axis)."""
    if len(xy) < 3:
        return None
    evals, evecs = np.linalg.eigh(np.cov((xy - xy.mean(0)).T))
    if evals[1] > 0 and 4 * math.sqrt(evals[1]) >= min_length_m and evals[0] < 0.25 * evals[1]:
        return np.asarray(evecs[:, 0], np.float64)
    return None


def footprint_cells(
    points_map: NDArray[np.float64],
    cam_xy: tuple[float, float],
    depth_m: float,
    grid: OccupancyGrid,
    occupied: int = 65,
    *,
    backend: str = "numba",
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """The grid cells an object occupies, from its segmented depth points (``(N, 3)`` map frame), as
    linear indices (``row * width + col``): ``(surface, behind)``.

    ``surface``: the cells of the points. ``behind``: the visible face extended away from the camera
    to the object's typical depth ``depth_m``. The direction is the face's normal in the map plane
    (the minor axis of the points' spread, turned away from the camera; the mean viewing ray when
    the face is too short to tell), so a sofa seen at a slant still grows into its own depth and
    not along the grazing rays. Each point is carried along it until ``depth_m`` behind the face's
    nearest point (5th percentile along the normal), without crossing a wall: a ray that has left
    the occupied cells it started in (the object's own face in the laser map) stops at the next
    occupied cell (``occupied`` percent or more). Only the visible face is measured; the rest of the
    footprint is the class's typical depth, which views from other sides carve back with their misses.

    ``backend``: ``numba`` walks each point's ray only as far as it goes (:func:`toolkit._map_kernel.march`);
    ``numpy`` computes every sample and masks (the reference; the same cells)."""
    empty = np.zeros(0, np.int64)
    if len(points_map) == 0:
        return empty, empty
    xy = points_map[:, :2].astype(np.float64)
    centre = xy.mean(0)
    view = centre - np.asarray(cam_xy, np.float64)
    if float(np.hypot(*view)) < 1e-6:
        return empty, empty
    view /= np.hypot(*view)
    n = view
    # A face at least two cells long with a clear major axis gives the normal.
    if (normal := face_normal(xy, 2 * grid.resolution_m)) is not None:
        n = normal if float(np.dot(normal, view)) >= 0 else -normal
    r = (xy - centre) @ n  # (N,) metres along the normal
    r_end = quantile(r, 0.05) + depth_m
    step = 0.5 * grid.resolution_m
    n_steps = int(np.ceil(max(0.0, r_end - float(r.min())) / step)) + 1
    t = np.arange(n_steps) * step  # (S,) metres beyond each point
    reach = np.maximum(r_end - r, 0.0)
    if backend == "numba":
        from toolkit._map_kernel import march

        ox, oy, yaw = grid.origin_xy_yaw
        first = np.empty(len(xy), np.int64)
        kept = np.empty(len(xy) * n_steps, np.int64)
        k = march(
            np.ascontiguousarray(xy), float(n[0]), float(n[1]), t, reach, float(ox), float(oy),
            float(np.cos(yaw)), float(np.sin(yaw)), float(grid.resolution_m), grid.data, occupied, first, kept,
        )  # fmt: skip
        surface = np.unique(first[first >= 0])
        behind = np.setdiff1d(np.unique(kept[:k]), surface, assume_unique=True)
    elif backend == "numpy":
        pts = xy[:, None, :] + n[None, None, :] * t[None, :, None]  # (N, S, 2)
        cr = grid.world_to_cell(pts.reshape(-1, 2)).reshape(len(r), n_steps, 2)
        inside = grid.contains(cr.reshape(-1, 2)).reshape(len(r), n_steps)
        occ = np.zeros(inside.shape, bool)
        occ[inside] = grid.data[cr[..., 1][inside], cr[..., 0][inside]] >= occupied
        # A ray may start in occupied cells (the object's face); once it has left them, the next
        # occupied cell is something else (the wall behind): it stops there, as at the grid's edge.
        left = np.cumsum(~occ, axis=1) > 0
        wall = occ & left
        stop = np.cumsum(wall | ~inside, axis=1) > 0
        keep = inside & ~stop & (t[None, :] <= reach[:, None])
        lin = cr[..., 1] * grid.width + cr[..., 0]
        surface = np.unique(lin[:, 0][inside[:, 0]])
        behind = np.setdiff1d(np.unique(lin[keep]), surface)
    else:
        raise ValueError(f"footprint_cells backend {backend!r}: choose numba or numpy")
    return surface, behind


def bearing_points(
    box: NDArray[np.floating],
    K: NDArray[np.float64],
    T_map_cam: NDArray[np.float64],
    grid: OccupancyGrid,
    max_range_m: float,
    occupied: int = 65,
    columns: int = 5,
    rows: int = 5,
    min_rays: int = 3,
    central: bool = True,
) -> NDArray[np.float64]:
    """Map-frame points ``(N, 3)`` of a box's object placed by its bearing alone, for a box without
    measured depth (an object the color camera sees beside the depth camera's narrower view).

    Rays through ``columns`` pixel columns of the box's central half (in the map plane, from the
    camera) are marched through ``grid`` in half-cell steps up to ``max_range_m``; each stops at its
    first cell of at least ``occupied`` percent, the object's face as the laser saw it (or what stands
    behind an object the laser sees through: a desk's wall). Each stopping column gives ``rows``
    points, the pixels of the box's central half on that column carried along their rays to the
    stopping distance, so the points keep the heights the box spans. Fewer than ``min_rays`` rays
    stopping (the bearing runs into unknown or free space only): no points. ``central=False``: the
    columns span the whole box (a strip of a box, the part of it the depth camera did not see)."""
    x0, y0, x1, y1 = (float(v) for v in box)
    qx, qy = ((x1 - x0) / 4 if central else 0.0), (y1 - y0) / 4
    # A box's coordinates are pixel edges; K maps pixel centres (pixel i spans i .. i + 1).
    us = np.linspace(x0 + qx, x1 - qx, columns) - 0.5
    vs = np.linspace(y0 + qy, y1 - qy, rows) - 0.5
    uu, vv = np.meshgrid(us, vs, indexing="ij")  # (columns, rows)
    rays_cam = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], -1)
    rays = rays_cam @ T_map_cam[:3, :3].T  # (columns, rows, 3) in the map frame
    origin = T_map_cam[:3, 3]
    flat = np.hypot(rays[..., 0], rays[..., 1])  # horizontal length of each ray per unit of depth
    mid = rays[:, rows // 2, :2] / np.maximum(flat[:, rows // 2, None], 1e-12)  # (columns, 2) unit bearings
    step = 0.5 * grid.resolution_m
    t = np.arange(1, int(max_range_m / step) + 1) * step  # (S,) metres along each bearing
    xy = origin[None, None, :2] + mid[:, None, :] * t[None, :, None]  # (columns, S, 2)
    cr = grid.world_to_cell(xy.reshape(-1, 2))
    inside = grid.contains(cr)
    stops = np.zeros(len(cr), bool)
    stops[inside] = grid.data[cr[inside, 1], cr[inside, 0]] >= occupied
    occ = stops.reshape(len(us), len(t))
    hit = occ.any(1)
    if int(hit.sum()) < min_rays:
        return np.zeros((0, 3))
    dist = t[np.argmax(occ, 1)][hit]  # (H,) horizontal distance to the first occupied cell
    scale = dist[:, None] / np.maximum(flat[hit], 1e-12)  # (H, rows) depth along each pixel's ray
    return (origin[None, None, :] + rays[hit] * scale[..., None]).reshape(-1, 3)


def to_map(point_cam: NDArray[np.float64], T_map_cam: NDArray[np.float64]) -> NDArray[np.float64]:
    """A camera-frame point in the map (eqs. 6-9: camera -> robot -> map, composed in ``T_map_cam``)."""
    return T_map_cam[:3, :3] @ point_cam + T_map_cam[:3, 3]


def to_cell(point_map: NDArray[np.float64], grid: OccupancyGrid) -> tuple[int, int] | None:
    """``(row, col)`` of a map point in ``grid`` (eq. 10 with the map's origin), ``None`` outside it."""
    c, r = grid.world_to_cell(np.asarray(point_map[:2], np.float64)[None, :])[0]
    if 0 <= r < grid.height and 0 <= c < grid.width:
        return int(r), int(c)
    return None
