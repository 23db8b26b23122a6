"""A laser occupancy-grid mapper, as a 2D SLAM stack (gmapping, slam_toolbox) publishes its ``/map``.

Each scan is integrated at the SLAM pose of the laser with log-odds updates: the cells a beam
crosses become freer, the cell it ends in more occupied; a beam with nothing in range (``inf``)
clears up to ``free_range_m``, a failed reading (``NaN``) is skipped. The published grid covers the cells observed so far, grown in whole-metre steps
as the robot explores (never shrinking), with ``-1`` unknown, ``0`` free and ``100`` occupied and
its origin at the lower-left corner of cell ``(0, 0)``, as ``map_server`` defines it.
"""

from __future__ import annotations

import math

import numpy as np

from toolkit.records import OccupancyGrid

__all__ = ["GridMapper"]


class GridMapper:
    """Log-odds occupancy mapping on a fixed internal canvas covering ``bounds`` (plus a margin)."""

    L_OCC = 0.9
    L_FREE = -0.4
    L_MIN, L_MAX = -4.0, 4.0

    def __init__(
        self,
        bounds: tuple[float, float, float, float],
        resolution_m: float = 0.05,
        margin_m: float = 2.0,
        free_range_m: float = 4.0,
        chunk_m: float = 1.0,
    ) -> None:
        x0, y0, x1, y1 = bounds
        self.res = resolution_m
        self.ox = math.floor((x0 - margin_m) / chunk_m) * chunk_m
        self.oy = math.floor((y0 - margin_m) / chunk_m) * chunk_m
        self.w = math.ceil((x1 + margin_m - self.ox) / resolution_m)
        self.h = math.ceil((y1 + margin_m - self.oy) / resolution_m)
        self.logodds = np.zeros(self.h * self.w, np.float32)
        self.seen = np.zeros(self.h * self.w, bool)
        self.free_range = free_range_m
        self.chunk = round(chunk_m / resolution_m)
        self._extent: tuple[int, int, int, int] | None = None  # r0, c0, r1, c1 (exclusive)

    def integrate(self, T_map_laser: np.ndarray, angles: np.ndarray, ranges: np.ndarray, range_max: float) -> None:
        """Add one scan taken from the laser pose ``T_map_laser`` (4x4)."""
        a = angles + math.atan2(T_map_laser[1, 0], T_map_laser[0, 0])
        px, py = T_map_laser[0, 3], T_map_laser[1, 3]
        good = ~np.isnan(ranges)  # NaN: a failed reading, says nothing
        a, ranges = a[good], ranges[good]
        hit = np.isfinite(ranges) & (ranges < range_max)
        reach = np.where(hit, ranges, self.free_range).astype(np.float64)
        step = self.res / 2
        m = math.ceil(max(float(reach.max(initial=0.0)), 0.0) / step) + 1
        s = np.arange(m) * step
        along = s[None, :] < (reach[:, None] - self.res * 0.5)
        xs = px + np.cos(a)[:, None] * s[None, :]
        ys = py + np.sin(a)[:, None] * s[None, :]
        free_idx = self._index(xs[along], ys[along])
        ex, ey = px + np.cos(a[hit]) * reach[hit], py + np.sin(a[hit]) * reach[hit]
        occ_idx = self._index(ex, ey)
        free_idx = np.setdiff1d(free_idx, occ_idx)
        occ_idx = np.unique(occ_idx)
        self.logodds[free_idx] = np.maximum(self.logodds[free_idx] + self.L_FREE, self.L_MIN)
        self.logodds[occ_idx] = np.minimum(self.logodds[occ_idx] + self.L_OCC, self.L_MAX)
        self.seen[free_idx] = True
        self.seen[occ_idx] = True

    def _index(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        c = np.floor((x - self.ox) / self.res).astype(np.int64)
        r = np.floor((y - self.oy) / self.res).astype(np.int64)
        ok = (c >= 0) & (c < self.w) & (r >= 0) & (r < self.h)
        return np.unique(r[ok] * self.w + c[ok])

    def grid(self, stamp_ns: int, frame_id: str = "map", min_cells: int = 0) -> OccupancyGrid | None:
        """The map so far (``None`` before the first scan), padded with unknown cells to at least
        ``min_cells`` x ``min_cells`` around the explored part (a big SLAM canvas, for scaling benchmarks)."""
        seen = self.seen.reshape(self.h, self.w)
        rows, cols = np.nonzero(seen.any(1))[0], np.nonzero(seen.any(0))[0]
        if rows.size == 0:
            return None
        k = self.chunk
        r0, r1 = (rows[0] // k) * k, min(self.h, -(-(rows[-1] + 1) // k) * k)
        c0, c1 = (cols[0] // k) * k, min(self.w, -(-(cols[-1] + 1) // k) * k)
        if self._extent is not None:
            pr0, pc0, pr1, pc1 = self._extent
            r0, c0, r1, c1 = min(r0, pr0), min(c0, pc0), max(r1, pr1), max(c1, pc1)
        self._extent = (int(r0), int(c0), int(r1), int(c1))
        lo = self.logodds.reshape(self.h, self.w)[r0:r1, c0:c1]
        data = np.full(lo.shape, -1, np.int8)
        sn = seen[r0:r1, c0:c1]
        data[sn & (lo < -0.3)] = 0
        data[sn & (lo > 0.6)] = 100
        pad_r, pad_c = max(0, min_cells - data.shape[0]), max(0, min_cells - data.shape[1])
        if pad_r or pad_c:  # the explored part in the middle of the canvas
            data = np.pad(data, ((pad_r // 2, pad_r - pad_r // 2), (pad_c // 2, pad_c - pad_c // 2)), constant_values=-1)
        ox, oy = self.ox + (c0 - pad_c // 2) * self.res, self.oy + (r0 - pad_r // 2) * self.res
        return OccupancyGrid(
            data=data,
            resolution_m=self.res,
            origin_xy_yaw=(ox, oy, 0.0),
            frame_id=frame_id,
            stamp_ns=stamp_ns,
        )
