"""Per-class Bayes fusion of object observations into the SLAM grid (the paper's eqs. 11-13).

Every cell G keeps, per class l, P(L) as clamped log-odds. The cell's geometric class M(G) comes from
the current occupancy grid: M1 obstacle, M2 unknown, M3 free within ``near_m`` of an obstacle, M4 free.
With the detector channel O and the geometric channel independent given L, Bayes' rule (eq. 12)
becomes, in log-odds,

    detection (O):  l <- l + log(P(O|L) / P(O|~L)) + log(P(M|L) / P(M|~L))
    miss (~O, eq. 13): l <- l + log(P(~O|L) / P(~O|~L)) + log(P(M|L) / P(M|~L))

A miss is applied to the cells of a class that lie in the camera's field this frame (horizontal field
of view, up to ``max_range_m``, not behind an obstacle in the grid) and got no observation of it.
Cells inside the viewing sector of a box of that class (up to ``box_margin_m`` behind its point) get
no miss either: the box says the object is in there, the point only says where its mean lies.
Each cell changes at most once per class and frame. Values are clamped to
[``clamp_min``, ``clamp_max``] so that evidence can always be overturned.

The layers follow the SLAM map: when a new grid has another origin or size (the map grew), they are
moved into its frame by the whole-cell offset (resampled by nearest cell if the resolution changed).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from toolkit.config import FusionConfig
from toolkit.records import OccupancyGrid

__all__ = [
    "GEO_FREE",
    "GEO_NEAR",
    "GEO_OBSTACLE",
    "GEO_UNKNOWN",
    "Hit",
    "SemanticFusion",
    "geometric_classes",
    "grid_from_state",
    "grid_state",
    "move_layers",
    "same_geometry",
    "sector_cells",
    "seen_in_depth",
    "visible_cells",
]

GEO_OBSTACLE, GEO_UNKNOWN, GEO_NEAR, GEO_FREE = 0, 1, 2, 3
OCCUPIED = 65  # map_server's default occupied threshold (percent)


def geometric_classes(grid: OccupancyGrid, near_m: float) -> NDArray[np.uint8]:
    """M(G) per cell: 0 obstacle, 1 unknown, 2 free near an obstacle, 3 free."""
    d = grid.data
    obstacle = d >= OCCUPIED
    out = np.full(d.shape, GEO_FREE, np.uint8)
    out[d < 0] = GEO_UNKNOWN
    if obstacle.any() and near_m > 0:
        dist = cv2.distanceTransform((~obstacle).astype(np.uint8), cv2.DIST_L2, 5) * grid.resolution_m
        out[(dist <= near_m) & (d >= 0) & ~obstacle] = GEO_NEAR
    out[obstacle] = GEO_OBSTACLE
    return out


def visible_cells(
    grid: OccupancyGrid, cam_xy: tuple[float, float], heading: float, hfov: float, max_range: float, *, backend: str = "numba"
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """``(rows, cols)`` of the grid cells a camera at ``cam_xy`` looking along ``heading`` (radians in
    the map) sees: rays across ``hfov`` stop at the first obstacle cell (which is itself visible).

    ``backend``: ``numba`` walks each ray only as far as it goes (:func:`toolkit._map_kernel.cast_rays`);
    ``numpy`` computes every sample of every ray and masks (the reference; the same cells)."""
    res = grid.resolution_m
    n_rays = max(8, math.ceil(hfov * max_range / res))
    n_steps = max(2, math.ceil(max_range / (0.5 * res)))
    ang = heading + np.linspace(-hfov / 2, hfov / 2, n_rays)
    dist = np.arange(1, n_steps + 1) * 0.5 * res
    if backend == "numba":
        from toolkit._map_kernel import cast_rays

        ox, oy, yaw = grid.origin_xy_yaw
        r: NDArray[np.int64] = np.empty(n_rays * n_steps, np.int64)
        c: NDArray[np.int64] = np.empty(n_rays * n_steps, np.int64)
        data = grid.data
        n = cast_rays(
            np.cos(ang), np.sin(ang), dist, float(cam_xy[0]), float(cam_xy[1]), float(ox), float(oy),
            float(np.cos(yaw)), float(np.sin(yaw)), float(res), data, OCCUPIED, r, c,
        )  # fmt: skip
        r, c = r[:n], c[:n]
    elif backend == "numpy":
        s = dist[None, :]
        xs = cam_xy[0] + np.cos(ang)[:, None] * s  # (rays, steps) world x, m
        ys = cam_xy[1] + np.sin(ang)[:, None] * s
        cr = grid.world_to_cell(np.stack([xs.ravel(), ys.ravel()], 1))
        cols, rows = cr[:, 0].reshape(xs.shape), cr[:, 1].reshape(xs.shape)
        inside = (cols >= 0) & (cols < grid.width) & (rows >= 0) & (rows < grid.height)
        occ = np.zeros(cols.shape, bool)
        occ[inside] = grid.data[rows[inside], cols[inside]] >= OCCUPIED
        # Everything after the first obstacle (or after leaving the grid) along a ray is hidden.
        blocked: NDArray[np.int64] = np.cumsum(occ | ~inside, axis=1) - (occ & inside)
        seen = inside & (blocked == 0)
        r, c = rows[seen], cols[seen]
    else:
        raise ValueError(f"visible_cells backend {backend!r}: choose numba or numpy")
    if r.size == 0:
        return r, c
    # De-duplicate on a local window around the view (cheaper than sorting all samples).
    r0, c0 = int(r.min()), int(c.min())
    local = np.zeros((int(r.max()) - r0 + 1, int(c.max()) - c0 + 1), bool)
    local[r - r0, c - c0] = True
    lr, lc = np.nonzero(local)
    return lr.astype(np.int64) + r0, lc.astype(np.int64) + c0


def _logit(p: float) -> float:
    return math.log(p / (1 - p))


def seen_in_depth(
    visible: tuple[NDArray[np.int64], NDArray[np.int64]],
    grid: OccupancyGrid,
    T_map_cam: NDArray[np.float64],
    K: NDArray[np.float64],
    depth_m: NDArray[np.float32],
    heights_m: tuple[float, ...] = (0.3, 0.7),
    tolerance_m: float = 0.15,
    *,
    backend: str = "numba",
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """The ``visible`` cells the camera really looked at this frame: a cell counts when, at one of
    ``heights_m`` above the map plane, its centre projects into the image and the depth measured
    there reaches it (at least its depth minus ``tolerance_m``). This drops what the 2-D cast cannot
    know: cells below the image's lower edge (a low bench right in front of the robot), cells hidden
    by things the laser grid lacks, and cells where the depth is a hole.

    ``depth_m``: ``(H, W) float32`` metres registered to the color image of ``K``; 0 = invalid.
    ``backend``: ``numba`` projects and looks up the points in one compiled loop
    (:func:`toolkit._map_kernel.look_up_depth`); ``numpy`` is the reference it equals."""
    if backend not in ("numba", "numpy"):
        raise ValueError(f"seen_in_depth backend {backend!r}: choose numba or numpy")
    rows, cols = visible
    if rows.size == 0:
        return visible
    h, w = depth_m.shape
    R, t = T_map_cam[:3, :3], T_map_cam[:3, 3]
    seen = np.zeros(rows.shape, bool)
    xy = grid.cell_to_world(np.stack([cols, rows], 1))
    if backend == "numba":
        from toolkit._map_kernel import look_up_depth

        fx, cx, fy, cy = float(K[0, 0]), float(K[0, 2]), float(K[1, 1]), float(K[1, 2])
    for z in heights_m:
        p_map = np.concatenate([xy, np.full((len(xy), 1), z)], 1)
        p_cam = (p_map - t) @ R  # R^T (p - t), row-wise; numpy's product in both backends
        if backend == "numba":
            look_up_depth(np.ascontiguousarray(p_cam), fx, cx, fy, cy, depth_m, float(tolerance_m), seen)
            continue
        zc = p_cam[:, 2]
        front = zc > 0.1
        u = np.full(zc.shape, -1, np.int64)
        v = np.full(zc.shape, -1, np.int64)
        u[front] = np.floor(K[0, 0] * p_cam[front, 0] / zc[front] + K[0, 2] + 0.5).astype(np.int64)
        v[front] = np.floor(K[1, 1] * p_cam[front, 1] / zc[front] + K[1, 2] + 0.5).astype(np.int64)
        ok = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        d = np.zeros(zc.shape, np.float32)
        d[ok] = depth_m[v[ok], u[ok]]
        seen |= ok & (d > 0) & (d >= zc - tolerance_m)
    return rows[seen], cols[seen]


def sector_cells(
    visible: tuple[NDArray[np.int64], NDArray[np.int64]],
    grid: OccupancyGrid,
    cam_xy: tuple[float, float],
    bearings: tuple[float, float],
    max_dist_m: float,
) -> NDArray[np.int64]:
    """Linear indices (``row * width + col``) of the ``visible`` cells whose centre lies between the two
    ``bearings`` (radians in the map, seen from ``cam_xy``) and within ``max_dist_m`` of the camera:
    the part of the view a detection box covers. A box says its object is somewhere in there, so
    those cells must not count as a miss of its class."""
    rows, cols = visible
    if rows.size == 0:
        return rows
    res = grid.resolution_m
    centres = grid.cell_to_world(np.stack([cols, rows], 1))
    dx = centres[:, 0] - cam_xy[0]
    dy = centres[:, 1] - cam_xy[1]
    lo, hi = bearings
    mid = (lo + hi) / 2
    half = abs(math.remainder(hi - lo, 2 * math.pi)) / 2
    off = np.abs(np.remainder(np.arctan2(dy, dx) - mid + math.pi, 2 * math.pi) - math.pi)
    # A cell is in the sector when any part of it is: widen by the angle a half cell subtends.
    dist = np.hypot(dx, dy)
    inside = (off <= half + np.arctan2(0.71 * res, np.maximum(dist, res))) & (dist <= max_dist_m)
    return (rows[inside] * grid.width + cols[inside]).astype(np.int64)


def move_layers(layers: np.ndarray, old: OccupancyGrid, new: OccupancyGrid, fill: float, reduce: str = "auto") -> np.ndarray:
    """``(K, H, W)`` per-cell layers of grid ``old`` expressed in grid ``new`` (the SLAM map grew, moved
    or changed resolution); cells ``new`` has and ``old`` had not get ``fill``. Every world<->cell step
    goes through :class:`OccupancyGrid`, so origins with a yaw are honoured.

    Same resolution and yaw: a whole-cell shift. Otherwise every new cell takes the old cell under
    its centre; where several old cells fall into one coarser new cell, ``reduce`` decides: ``max``
    (an object seen in any of the finer cells stays), ``sum`` (counts), or ``auto``: sum for integer
    layers, max for the others."""
    out = np.full((layers.shape[0], new.height, new.width), fill, layers.dtype)
    if old.resolution_m == new.resolution_m and old.origin_xy_yaw[2] == new.origin_xy_yaw[2]:
        dc, dr = (int(v) for v in new.world_to_cell(old.cell_to_world(np.array([[0, 0]])))[0])
        r0, c0 = max(0, dr), max(0, dc)
        r1, c1 = min(new.height, dr + old.height), min(new.width, dc + old.width)
        if r1 > r0 and c1 > c0:
            out[:, r0:r1, c0:c1] = layers[:, r0 - dr : r1 - dr, c0 - dc : c1 - dc]
        return out
    rr, cc = np.mgrid[0 : new.height, 0 : new.width]
    oc, orr = old.world_to_cell(new.cell_to_world(np.stack([cc.ravel(), rr.ravel()], 1))).T
    ok = (oc >= 0) & (oc < old.width) & (orr >= 0) & (orr < old.height)
    flat = out.reshape(layers.shape[0], -1)
    flat[:, ok] = layers[:, orr[ok], oc[ok]]
    if new.resolution_m > old.resolution_m:
        r2, c2 = np.mgrid[0 : old.height, 0 : old.width]
        nc, nr = new.world_to_cell(old.cell_to_world(np.stack([c2.ravel(), r2.ravel()], 1))).T
        inside = (nc >= 0) & (nc < new.width) & (nr >= 0) & (nr < new.height)
        src = layers.reshape(layers.shape[0], -1)
        for k in range(layers.shape[0]):
            if reduce == "sum" or (reduce == "auto" and np.issubdtype(layers.dtype, np.integer)):
                acc = np.zeros((new.height, new.width), layers.dtype)
                np.add.at(acc, (nr[inside], nc[inside]), src[k][inside])
                out[k] = acc
            else:
                top = np.full((new.height, new.width), -np.inf)
                np.maximum.at(top, (nr[inside], nc[inside]), src[k][inside].astype(np.float64))
                out[k] = np.where(np.isfinite(top), top, out[k]).astype(layers.dtype)
    return out


def same_geometry(a: OccupancyGrid, b: OccupancyGrid) -> bool:
    """Whether two grids share origin, resolution and size, so per-cell layers need no moving."""
    return (a.origin_xy_yaw, a.resolution_m, a.data.shape) == (b.origin_xy_yaw, b.resolution_m, b.data.shape)


def grid_state(grid: OccupancyGrid, prefix: str = "grid") -> dict[str, Any]:
    """An occupancy grid as arrays (for ``np.savez``); :func:`grid_from_state` reads them back."""
    return {
        f"{prefix}_data": grid.data,
        f"{prefix}_meta": np.array([grid.resolution_m, *grid.origin_xy_yaw], np.float64),
        f"{prefix}_stamp": np.int64(grid.stamp_ns),
        f"{prefix}_frame": np.array(grid.frame_id),
    }


def grid_from_state(st: Mapping[str, Any], prefix: str = "grid") -> OccupancyGrid:
    """The grid :func:`grid_state` wrote."""
    m = np.asarray(st[f"{prefix}_meta"])
    return OccupancyGrid(
        np.asarray(st[f"{prefix}_data"]).copy(),
        float(m[0]),
        (float(m[1]), float(m[2]), float(m[3])),
        str(st[f"{prefix}_frame"]),
        int(st[f"{prefix}_stamp"]),
    )


@dataclass(frozen=True)
class Hit:
    """One observation in the grid: class index, cell ``(row, col)``, whether it came from MGP."""

    label: int
    row: int
    col: int
    propagated: bool = False


class SemanticFusion:
    """The per-class probability layers of one replay."""

    def __init__(self, classes: tuple[str, ...], cfg: FusionConfig | None = None) -> None:
        self.classes = classes
        self.cfg = c = cfg or FusionConfig()
        g_l, g_n = c.geometric_given_object, c.geometric_given_empty
        geo_ratio = np.array(
            [
                math.log(g_l.obstacle / g_n.obstacle),
                math.log(g_l.unknown / g_n.unknown),
                math.log(g_l.near_obstacle / g_n.near_obstacle),
                math.log(g_l.free / g_n.free),
            ],
            np.float32,
        )
        self.l_hit = (math.log(c.p_detect_given_object / c.p_detect_given_empty) + geo_ratio).astype(np.float32)
        miss_geo = geo_ratio if c.geometry_on_miss else np.zeros_like(geo_ratio)
        self.l_miss = (math.log((1 - c.p_detect_given_object) / (1 - c.p_detect_given_empty)) + miss_geo).astype(np.float32)
        self.l0 = _logit(c.prior)
        self.lo, self.hi = _logit(c.clamp_min), _logit(c.clamp_max)
        self.grid: OccupancyGrid | None = None
        self.geo: NDArray[np.uint8] | None = None
        # Stored cell-major (H, W, C): a frame's update touches all classes of a cell together, so
        # one cache line serves them; the public views are class-major (C, H, W).
        self._lo: NDArray[np.float32] = np.zeros((0, 0, len(classes)), np.float32)
        self._hits: NDArray[np.int32] = np.zeros((0, 0, len(classes)), np.int32)
        self._hits_p: NDArray[np.int32] = np.zeros((0, 0, len(classes)), np.int32)
        self.frames = 0

    @property
    def logodds(self) -> NDArray[np.float32]:
        """``(C, H, W)`` log-odds (a view)."""
        return np.moveaxis(self._lo, -1, 0)

    @property
    def hits(self) -> NDArray[np.int32]:
        """``(C, H, W)`` detected observations per cell (a view)."""
        return np.moveaxis(self._hits, -1, 0)

    @property
    def hits_propagated(self) -> NDArray[np.int32]:
        """``(C, H, W)`` MGP-propagated observations per cell (a view)."""
        return np.moveaxis(self._hits_p, -1, 0)

    # ------------------------------------------------------------------------------------------ grid
    def set_grid(self, grid: OccupancyGrid) -> None:
        """Adopt a (new) SLAM grid, moving the layers into its frame."""
        old = self.grid
        c = len(self.classes)
        shape = (grid.height, grid.width, c)
        if old is None:
            self._lo = np.full(shape, self.l0, np.float32)
            self._hits = np.zeros(shape, np.int32)
            self._hits_p = np.zeros(shape, np.int32)
        elif not same_geometry(old, grid):

            def move(a: np.ndarray, fill: float) -> np.ndarray:
                return np.ascontiguousarray(np.moveaxis(self._moved(np.moveaxis(a, -1, 0), old, grid, fill), 0, -1))

            self._lo = move(self._lo, self.l0)
            self._hits = move(self._hits, 0)
            self._hits_p = move(self._hits_p, 0)
        self.grid = grid
        self.geo = geometric_classes(grid, self.cfg.near_m)

    @staticmethod
    def _moved(layers: np.ndarray, old: OccupancyGrid, new: OccupancyGrid, fill: float) -> np.ndarray:
        return move_layers(layers, old, new, fill)

    # ------------------------------------------------------------------------------------------ update
    def update(
        self,
        hits: list[Hit],
        visible: tuple[NDArray[np.int64], NDArray[np.int64]] | None,
        shielded: list[tuple[int, NDArray[np.int64]]] | None = None,
    ) -> None:
        """One frame: raise the hit cells of their class, lower the visible cells of each class that got
        no hit. ``shielded``: ``(class, linear cell indices)`` that get no miss of that class this frame
        (the cells in the viewing sector of a box of that class, see :func:`sector_cells`)."""
        if self.grid is None:
            raise RuntimeError("SemanticFusion.update before set_grid")
        g = self.grid
        cells = [
            (h.label, np.array([h.row * g.width + h.col], np.int64), h.propagated, 1.0)
            for h in hits
            if 0 <= h.row < g.height and 0 <= h.col < g.width
        ]
        self.update_cells(cells, visible, shielded)

    def update_cells(
        self,
        hits: Sequence[tuple[int, NDArray[np.int64], bool, float]],
        visible: tuple[NDArray[np.int64], NDArray[np.int64]] | None,
        shielded: Sequence[tuple[int, NDArray[np.int64]]] | None = None,
        visible_by_class: Mapping[int, tuple[NDArray[np.int64], NDArray[np.int64]]] | None = None,
    ) -> None:
        """:meth:`update` with the hits as ``(class, linear cell indices row * width + col, propagated,
        weight)``: a box's evidence may cover many cells (its object's footprint), some of them
        surer than others. A hit adds ``weight`` times the hit log-odds (1 = the full Bayes update).
        Indices must lie in the grid. Per class and cell the strongest hit of the frame counts, and a
        cell hit by a detected and a propagated box of one class counts as detected.
        ``visible_by_class``: for the classes it names, the cells whose misses count instead of
        ``visible`` (only when ``visible`` is given)."""
        if self.grid is None or self.geo is None:
            raise RuntimeError("SemanticFusion.update before set_grid")
        self.frames += 1
        n_cls = len(self.classes)
        flat = self._lo.reshape(-1, n_cls)
        geo = self.geo.reshape(-1)
        hit_idx: list[NDArray[np.int64]] = []
        hit_w: list[NDArray[np.float32]] = []
        for k in range(n_cls):
            mine = [(c, prop, w) for lab, c, prop, w in hits if lab == k and c.size]
            if not mine:
                hit_idx.append(np.zeros(0, np.int64))
                hit_w.append(np.zeros(0, np.float32))
                continue
            cells = np.concatenate([c for c, _, _ in mine])
            weights = np.concatenate([np.full(c.size, w, np.float32) for c, _, w in mine])
            detected = np.concatenate([np.full(c.size, not prop) for c, prop, _ in mine])
            idx, inv = np.unique(cells, return_inverse=True)
            w = np.zeros(idx.size, np.float32)
            np.maximum.at(w, inv, weights)
            det = np.zeros(idx.size, bool)
            np.logical_or.at(det, inv, detected)
            self._hits.reshape(-1, n_cls)[idx[det], k] += 1
            self._hits_p.reshape(-1, n_cls)[idx[~det], k] += 1
            hit_idx.append(idx)
            hit_w.append(w)
        saved = [flat[idx, k] for k, idx in enumerate(hit_idx)]
        keep = [(k, idx, flat[idx, k]) for k, idx in (shielded or []) if idx.size and visible is not None]
        own = np.array(sorted(visible_by_class or {}) if visible is not None else [], np.int64)
        if visible is not None and visible[0].size:
            # Misses for every class over the whole view in one gather/scatter ...
            vis = visible[0] * self.grid.width + visible[1]
            undo = flat[np.ix_(vis, own)] if own.size else None
            flat[vis] = np.clip(flat[vis] + self.l_miss[geo[vis]][:, None], self.lo, self.hi)
            if undo is not None:  # ... except for the classes that see with their own cells ...
                flat[np.ix_(vis, own)] = undo
        for k in own.tolist():  # ... which get theirs there.
            r, c = (visible_by_class or {})[k]
            idx = r * self.grid.width + c
            flat[idx, k] = np.clip(flat[idx, k] + self.l_miss[geo[idx]], self.lo, self.hi)
        for k, idx, before in keep:  # ... shielded cells get their pre-miss value back ...
            flat[idx, k] = before
        for k, idx in enumerate(hit_idx):
            if idx.size:  # ... and the hit cells their pre-miss value plus the hit update.
                flat[idx, k] = np.clip(saved[k] + hit_w[k] * self.l_hit[geo[idx]], self.lo, self.hi)

    # ------------------------------------------------------------------------------------------ resume
    def state(self) -> dict[str, Any]:
        """Everything :meth:`restore` needs to go on exactly where this fusion stands (arrays only,
        for ``np.savez``)."""
        if self.grid is None:
            return {"frames": np.int64(self.frames)}
        return {
            "frames": np.int64(self.frames),
            "logodds": self._lo.copy(),
            "hits": self._hits.copy(),
            "hits_p": self._hits_p.copy(),
            **grid_state(self.grid),
        }

    def restore(self, st: Mapping[str, Any]) -> None:
        """Go back to a :meth:`state` (of a fusion with the same classes and config)."""
        self.frames = int(st["frames"])
        if "logodds" not in st:
            return
        self.set_grid(grid_from_state(st))
        lo = np.asarray(st["logodds"])
        if lo.shape != self._lo.shape:
            raise ValueError(f"fusion state holds layers of shape {lo.shape}, expected {self._lo.shape}")
        self._lo, self._hits, self._hits_p = lo.copy(), np.asarray(st["hits"]).copy(), np.asarray(st["hits_p"]).copy()

    # ------------------------------------------------------------------------------------------ results
    def probabilities(self) -> NDArray[np.float32]:
        """``(C, H, W)`` P(L) per class and cell."""
        return np.ascontiguousarray((1.0 / (1.0 + np.exp(-self.logodds))).astype(np.float32))

    def labelled(self) -> NDArray[np.bool_]:
        """``(C, H, W)``: cells whose P(L) ends above the threshold."""
        return self.probabilities() > self.cfg.threshold
