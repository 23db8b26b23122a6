"""numba kernels of the map stage: the 2-D visibility cast (:func:`toolkit.fusion.visible_cells`) and
the march of a footprint's points away from the camera (:func:`toolkit.localise.footprint_cells`).

Both walk each ray only as far as it goes (up to its first obstacle, or its reach) instead of
computing every sample of every ray and masking afterwards. The float64 arithmetic of a sample is
the numpy reference's, in the same order (``OccupancyGrid.world_to_cell``: subtract the origin,
rotate by the yaw, divide by the resolution, clip, floor), so both give the same cells; the tests
compare them with the numpy versions kept beside them.
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["cast_rays", "look_up_depth", "march"]

_FAR = 2.0**62  # world_to_cell's clip: far points stay far outside the grid instead of overflowing


@nb.njit(cache=True, nogil=True, inline="always")
def _cell(x, y, ox, oy, c, s, res):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """``(col, row)`` of a world point, as ``OccupancyGrid.world_to_cell`` computes it."""
    px = x - ox
    py = y - oy
    lx = (c * px + s * py) / res
    ly = (-s * px + c * py) / res
    lx = min(max(lx, -_FAR), _FAR)
    ly = min(max(ly, -_FAR), _FAR)
    return np.int64(np.floor(lx)), np.int64(np.floor(ly))


@nb.njit(cache=True, nogil=True)
def cast_rays(cos_a, sin_a, dist, cam_x, cam_y, ox, oy, c, s, res, data, occupied, rows, cols):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """Walk the rays ``(cos_a[i], sin_a[i])`` from ``(cam_x, cam_y)`` through the samples ``dist``
    (metres); write the cells each sees into ``rows``/``cols`` (room for ``len(cos_a) * len(dist)``)
    and return how many. A ray stops at the first obstacle cell (``data >= occupied``, itself seen)
    or when it leaves the grid."""
    h, w = data.shape
    n = 0
    for i in range(cos_a.shape[0]):
        ca = cos_a[i]
        sa = sin_a[i]
        for j in range(dist.shape[0]):
            col, row = _cell(cam_x + ca * dist[j], cam_y + sa * dist[j], ox, oy, c, s, res)
            if col < 0 or col >= w or row < 0 or row >= h:
                break
            rows[n] = row
            cols[n] = col
            n += 1
            if data[row, col] >= occupied:
                break
    return n


@nb.njit(cache=True, nogil=True)
def march(xy, nx, ny, t, reach, ox, oy, c, s, res, data, occupied, first, kept):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """Carry each point ``xy[k]`` along the normal ``(nx, ny)`` through the offsets ``t`` (metres).

    ``first[k]``: the linear cell (``row * width + col``) of the point itself, or -1 outside the
    grid. ``kept`` (room for ``len(xy) * len(t)``) gets the linear cells of the samples within
    ``reach[k]`` before the ray stops; returns how many. A ray stops when it leaves the grid, or at
    an occupied cell (``data >= occupied``) once it has left the occupied cells it started in."""
    h, w = data.shape
    n = 0
    for k in range(xy.shape[0]):
        x0 = xy[k, 0]
        y0 = xy[k, 1]
        first[k] = -1
        left = False
        for j in range(t.shape[0]):
            col, row = _cell(x0 + nx * t[j], y0 + ny * t[j], ox, oy, c, s, res)
            if col < 0 or col >= w or row < 0 or row >= h:
                break
            lin = row * w + col
            if j == 0:
                first[k] = lin
            occ = data[row, col] >= occupied
            if not occ:
                left = True
            elif left:
                break
            if t[j] > reach[k]:
                break  # the offsets grow: no later sample is within reach either
            kept[n] = lin
            n += 1
    return n


@nb.njit(cache=True, nogil=True)
def look_up_depth(p_cam, fx, cx, fy, cy, depth, tolerance, seen):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """OR into ``seen`` which points ``p_cam`` (``(N, 3)`` camera frame, float64) the depth image
    reaches: in front of the camera (z > 0.1 m), projecting into the image (pinhole ``fx, cx, fy,
    cy``, rounded half up), where the depth is valid and at least ``z - tolerance``. The float64
    arithmetic and the float32 -> float64 comparison are numpy's in
    :func:`toolkit.fusion.seen_in_depth`, in the same order."""
    h, w = depth.shape
    fw = np.float64(w)
    fh = np.float64(h)
    for i in range(p_cam.shape[0]):
        zc = p_cam[i, 2]
        if not zc > 0.1:
            continue
        u = np.floor(fx * p_cam[i, 0] / zc + cx + 0.5)
        v = np.floor(fy * p_cam[i, 1] / zc + cy + 0.5)
        if not (u >= 0 and u < fw and v >= 0 and v < fh):
            continue
        d = np.float64(depth[np.int64(v), np.int64(u)])
        if d > 0 and d >= zc - tolerance:
            seen[i] = True
