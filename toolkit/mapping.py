"""The map-building stage: one call per frame turns its boxes into map evidence and object instances.

:class:`MapBuilder` takes a :class:`~toolkit.records.Frame` (color, registered depth, ``K``,
``T_map_cam``, the latest grid), the depth after repair and the frame's
:class:`~toolkit.records.Detections`, and does everything between a box and the map:

1. **Visibility.** 2-D rays across the camera's field of view up to ``fusion.max_range_m``, stopped
   by obstacles in the grid, then only the cells the depth image really saw
   (:func:`toolkit.fusion.seen_in_depth`, at ``fusion.view_heights_m``; a class named in
   ``fusion.class_view_heights_m``, the tv by default, is looked for at its own heights).
2. **Localisation.** A box is placed only when it is not cut by the image edge (``localise.edge_margin_px``),
   enough of its depth was measured rather than invented by the repair (``localise.min_raw_fraction``)
   and it holds ``localise.min_points`` valid points. With ``mapping.extent`` (the default) its
   points are segmented from floor and background (:func:`toolkit.localise.segment_object`; the
   depth mode of a class in ``mapping.mode_from_top_classes``, the tv, from the upper half of the
   box's centre, above the chair's back that hides a monitor's lower half; a class in
   ``mapping.see_through_classes`` takes the nearest mode even when a stronger one lies behind) and
   the object's **footprint** is their cells extended away from the camera by the class's typical
   depth (:func:`toolkit.localise.footprint_cells`); without it, the paper's one cell per box
   (the centroid of its valid points, eq. 5). A box of a class in ``mapping.bearing_classes`` with
   no measured depth (the color camera sees wider than the depth camera), or the strip of one beside
   the depth camera's view (``mapping.bearing_strip_classes``), gets its face from its bearing: where
   rays through it first meet an occupied cell of the grid (:func:`toolkit.localise.bearing_points`).
3. **Bayes update** (:class:`toolkit.fusion.SemanticFusion`): the footprint cells get a hit of the
   box's class, every other seen cell a miss of each class (only on frames whose boxes are a whole
   detection set: the detector ran, or MGP carried boxes in). A box that could not be placed shields
   its viewing sector from misses of its class (it says the object is in there somewhere).
4. **Instances.** Each placed box is associated with the object instance of its class that owns
   at least ``mapping.association_overlap`` of its footprint cells, or starts a new one. An instance
   counts the frames that observed it, the fresh (not propagated) detections among them and where
   the camera stood. At :meth:`MapBuilder.finish`, a region of labelled cells becomes a map object
   only when its instances were seen in ``mapping.min_frames`` frames from camera positions spread by
   ``mapping.min_viewpoint_spread_m`` (off by default), with ``mapping.min_detected`` fresh
   detections, and, for a class ``mapping.min_top_m`` names, with points reaching that high on
   average (a desk's top, a sofa's back) unless its detections scored ``mapping.low_min_score``
   on average. A region is split in two when fresh boxes of its class say it holds two objects
   (two boxes far apart landed in it in ``mapping.split_min_frames`` frames, and it is longer than
   one object of its class can be: :meth:`MapBuilder.split`). A region much smaller than another
   of its class holding the same instance is a fragment of that object and goes, and an object lying inside an object of another class seen in
   many more frames is a confusion of the detector and goes (:func:`without_confusions`); an object
   of a class that stands on others (``mapping.stands_on``: a tv on a desk or a cabinet) lying on
   none of them needs a high mean score, and one lying on one must reach ``mapping.rise_above_m``
   higher than it (:func:`without_unsupported`).

Every world<->cell conversion goes through :class:`~toolkit.records.OccupancyGrid` (origins with a
yaw included). :meth:`MapBuilder.state` / :meth:`MapBuilder.restore` save and restore everything,
so a resumed replay ends with the identical map.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from toolkit.config import PipelineConfig
from toolkit.errors import ConfigError, UsageError
from toolkit.fusion import SemanticFusion, move_layers, same_geometry, sector_cells, seen_in_depth, visible_cells
from toolkit.localise import (
    OCCLUDER_RELATIVE,
    bearing_points,
    box_pixels,
    box_window,
    face_normal,
    footprint_cells,
    localise,
    quantile,
    segment_object,
    stands_out,
    to_cell,
    to_map,
)
from toolkit.map_rules import without_confusions, without_fragments, without_unsupported
from toolkit.records import Detections, Frame, OccupancyGrid
from toolkit.semantic_map import ObjectSupport, Regions, SemanticMap, evidence_core, extract_objects

__all__ = ["FrameObservations", "MapBuilder", "Observation", "known_window", "min_tops", "object_depths", "stands_on"]

# Columns of the instance table: class, frames, last frame, fresh detections, camera x/y sums and
# sums of squares (metres), parent (union-find: instances that turned out to be one object), and the
# frames the detector ran on with the instance's cells in view (looked at), and the sum of its fresh
# detections' scores, and the tops of the boxes placed by their points (heights, metres) with their count,
# and of its fresh detections those judged by toolkit.localise.stands_out and those that stood out.
_LABEL, _FRAMES, _LAST, _DETECTED, _SX, _SY, _SXX, _SYY, _PARENT, _LOOKED, _SCORE, _TOP, _TOPS, _JUDGED, _OUT = range(15)
_COLUMNS = 15


@dataclass(frozen=True)
class Observation:
    """What one box of a frame became.

    Attributes:
        label: class index.
        score: detector confidence.
        propagated: carried by MGP rather than detected.
        box_xyxy: the box, pixels.
        point_cam: ``(3,)`` metres in the camera frame: the mean of the object's points, or ``None``.
        point_map: ``(3,)`` the same in the map frame.
        cell: ``(row, col)`` of ``point_map`` in the grid, ``None`` outside it.
        footprint_cells: how many grid cells got this box's evidence.
        instance: the object instance it was associated with (``None`` when not placed).
        skipped: why the box put no evidence on the map (``None`` when it did).
    """

    label: int
    score: float
    propagated: bool
    box_xyxy: tuple[float, float, float, float]
    point_cam: NDArray[np.float64] | None = None
    point_map: NDArray[np.float64] | None = None
    cell: tuple[int, int] | None = None
    footprint_cells: int = 0
    instance: int | None = None
    skipped: str | None = None


@dataclass(frozen=True)
class FrameObservations:
    """One frame's contribution to the map."""

    index: int
    stamp_ns: int
    observations: tuple[Observation, ...]
    seen_cells: int


def object_depths(entries: list[str], classes: tuple[str, ...], default: float) -> NDArray[np.float64]:
    """Per class index, the typical object depth from ``mapping.object_depth_m`` entries ``class=depth``.

    Raises:
        ConfigError: an entry is not ``name=number`` or the number is negative.
    """
    return _class_metres("mapping.object_depth_m", "depth", "sofa=0.9", entries, classes, default)


def min_tops(entries: list[str], classes: tuple[str, ...]) -> NDArray[np.float64]:
    """Per class index, the height an object's points must reach from ``mapping.min_top_m`` entries
    ``class=height`` (0 for a class not named: no rule).

    Raises:
        ConfigError: an entry is not ``name=number`` or the number is negative.
    """
    return _class_metres("mapping.min_top_m", "height", "desk=0.6", entries, classes, 0.0)


def class_view_heights(entries: list[str], classes: tuple[str, ...]) -> dict[int, tuple[float, ...]]:
    """``fusion.class_view_heights_m`` entries ``class=height`` as ``{class index: heights}``; a class
    named more than once gets every height, one the session's classes lack is left out.

    Raises:
        ConfigError: an entry is not ``name=number`` or the number is negative.
    """
    out: dict[int, list[float]] = {}
    for k, v in _class_entries("fusion.class_view_heights_m", "height", "tv=0.9", entries, classes):
        out.setdefault(k, []).append(v)
    return {k: tuple(v) for k, v in sorted(out.items())}


def _class_entries(key: str, what: str, example: str, entries: list[str], classes: tuple[str, ...]) -> list[tuple[int, float]]:
    """``class=metres`` entries of config ``key`` as ``(class index, metres)``, in order; entries of a
    class the session lacks are left out.

    Raises:
        ConfigError: an entry is not ``name=number`` or the number is negative.
    """
    out = []
    for e in entries:
        name, sep, value = e.partition("=")
        try:
            v = float(value)
        except ValueError:
            v = -1.0
        if not sep or v < 0 or not math.isfinite(v):
            raise ConfigError(f"{key}: {e!r} is not class={what} (metres, >= 0), e.g. {example!r}")
        if name.strip() in classes:
            out.append((classes.index(name.strip()), v))
    return out


def _class_metres(
    key: str, what: str, example: str, entries: list[str], classes: tuple[str, ...], default: float
) -> NDArray[np.float64]:
    out = np.full(len(classes), default, np.float64)
    for k, v in _class_entries(key, what, example, entries, classes):
        out[k] = v
    return out


def stands_on(entries: list[str]) -> dict[str, set[str]]:
    """``mapping.stands_on`` entries ``class=support,support`` as ``{class: {support, ...}}``.

    Raises:
        ConfigError: an entry is not ``name=name[,name...]``.
    """
    out: dict[str, set[str]] = {}
    for e in entries:
        name, sep, rest = e.partition("=")
        supports = {t.strip() for t in rest.split(",")}
        if not sep or not name.strip() or "" in supports:
            raise ConfigError(f"mapping.stands_on: {e!r} is not class=support[,support...], e.g. 'tv=desk,cabinet'")
        out.setdefault(name.strip(), set()).update(supports)
    return out


def _heading_and_hfov(frame: Frame) -> tuple[tuple[float, float], float, float]:
    assert frame.T_map_cam is not None
    z = frame.T_map_cam[:3, 2]
    w = frame.color.shape[1]
    hfov = 2 * math.atan(w / (2 * frame.K[0, 0]))
    return (float(frame.T_map_cam[0, 3]), float(frame.T_map_cam[1, 3])), math.atan2(z[1], z[0]), hfov


def _box_bearings(frame: Frame, box: NDArray[np.floating]) -> tuple[float, float]:
    """Map-frame bearings (radians) of the rays through a box's left and right edges."""
    assert frame.T_map_cam is not None
    R = frame.T_map_cam[:3, :3]
    fx, cx = frame.K[0, 0], frame.K[0, 2]
    out = []
    for u in (float(box[0]), float(box[2])):
        d = R @ np.array([(u - 0.5 - cx) / fx, 0.0, 1.0])
        out.append(math.atan2(d[1], d[0]))
    return out[0], out[1]


def _raw_fraction(depth_m: NDArray[np.float32], box: NDArray[np.floating]) -> float:
    """Share of a box's pixels with a valid depth in the unrepaired image."""
    c0, r0, c1, r1 = box_window(depth_m.shape, box)
    if c1 <= c0 or r1 <= r0:
        return 0.0
    box = depth_m[r0:r1, c0:c1]
    # On a float32 image count the pixels by their bits (a float is non-zero when a bit other than
    # the sign's is set): the same count, 10x faster than on the floats.
    valid = np.count_nonzero(box.view(np.uint32) << np.uint32(1)) if box.dtype == np.float32 else np.count_nonzero(box)
    return float(valid) / ((r1 - r0) * (c1 - c0))


_UNMEASURED = "depth mostly invented by the repair"
_BOTTOM_CUT = "cut by the image's bottom edge (mapping.bottom_cut_classes)"


def _off_face(face_xy: NDArray[np.float64], xy: NDArray[np.float64], cam_xy: tuple[float, float]) -> NDArray[np.float64]:
    """How far points ``xy`` lie off the line a measured face's points ``face_xy`` run along (its
    major axis in the map plane), metres; for a face too short to have one, how far their range
    from the camera is from its median range. A strip's grid face that continues the measured one
    lies on that line (a long cabinet seen at a slant too); a desk's strip, whose rays pass under
    the desk to the wall, lies behind it."""
    if (normal := face_normal(face_xy)) is not None:
        return np.abs((xy - face_xy.mean(0)) @ normal)
    cam = np.asarray(cam_xy, np.float64)
    near = float(np.median(np.hypot(*(face_xy - cam).T)))
    return np.abs(np.hypot(*(xy - cam).T) - near)


def _unmeasured_strip(depth_m: NDArray[np.float32], box: NDArray[np.floating], min_share: float) -> NDArray[np.float64] | None:
    """The widest run of a box's columns with less than ``min_share`` valid depth before repair (the
    strip of it beside the depth camera's narrower view), as a box ``(x0, y0, x1, y1)``; ``None``
    when it is under a quarter of the box's width."""
    c0, r0, c1, r1 = box_window(depth_m.shape, box)
    if c1 - c0 < 4 or r1 <= r0:
        return None
    bare = (depth_m[r0:r1, c0:c1] > 0).mean(0) < min_share
    if int(bare.sum()) * 4 < c1 - c0:
        return None
    edges = np.flatnonzero(np.diff(np.concatenate([[0], bare.astype(np.int8), [0]])))
    starts, ends = edges[::2], edges[1::2]
    j = int(np.argmax(ends - starts))
    if (ends[j] - starts[j]) * 4 < c1 - c0:
        return None
    return np.array([c0 + starts[j], float(box[1]), c0 + ends[j], float(box[3])], np.float64)


def _same_grid(a: OccupancyGrid, b: OccupancyGrid) -> bool:
    return a.stamp_ns == b.stamp_ns and a.data.shape == b.data.shape and a.origin_xy_yaw == b.origin_xy_yaw


def known_window(grid: OccupancyGrid, margin_m: float, previous: OccupancyGrid | None = None) -> OccupancyGrid:
    """The part of ``grid`` the map is built on: the bounding box of its known cells grown by
    ``margin_m``, in whole metres (1 m blocks of the grid's cells), joined with ``previous`` (the
    window the map was built on so far) where that lies in the same frame, so that the window never
    shrinks. A SLAM node may publish a canvas far larger than what the robot saw (gmapping: 4000 x 4000
    cells); per-class layers over all of it would cost memory and time in proportion to its area.
    The whole grid when ``margin_m`` is negative or no cell is known yet.
    """
    if margin_m < 0:
        return grid
    known = grid.data >= 0
    rows = np.flatnonzero(known.any(1))
    if rows.size == 0:
        return grid
    cols = np.flatnonzero(known.any(0))
    m = math.ceil(margin_m / grid.resolution_m - 1e-9)
    r0, r1, c0, c1 = int(rows[0]) - m, int(rows[-1]) + 1 + m, int(cols[0]) - m, int(cols[-1]) + 1 + m
    if previous is not None and previous.resolution_m == grid.resolution_m and previous.origin_xy_yaw[2] == grid.origin_xy_yaw[2]:
        corners = np.array([[0, 0], [previous.width - 1, previous.height - 1]], np.float64)
        (pc0, pr0), (pc1, pr1) = grid.world_to_cell(previous.cell_to_world(corners))
        r0, c0, r1, c1 = min(r0, int(pr0)), min(c0, int(pc0)), max(r1, int(pr1) + 1), max(c1, int(pc1) + 1)
    block = max(1, round(1.0 / grid.resolution_m))
    r0, c0 = max(0, (r0 // block) * block), max(0, (c0 // block) * block)
    r1, c1 = min(grid.height, -(-r1 // block) * block), min(grid.width, -(-c1 // block) * block)
    if (r0, c0, r1, c1) == (0, 0, grid.height, grid.width):
        return grid
    return grid.crop(r0, c0, r1, c1)


class MapBuilder:
    """The semantic map of one replay, built frame by frame (see the module doc)."""

    def __init__(self, classes: tuple[str, ...], cfg: PipelineConfig | None = None) -> None:
        self.classes = tuple(classes)
        self.cfg = cfg or PipelineConfig()
        self.fusion = SemanticFusion(self.classes, self.cfg.fusion)
        m = self.cfg.mapping
        self.depths = object_depths(list(m.object_depth_m), self.classes, m.default_depth_m)
        self.min_tops = min_tops(list(m.min_top_m), self.classes)
        self._split_longer = _class_metres(
            "mapping.split_longer_than_m", "length", "desk=1.8", list(m.split_longer_than_m), self.classes, 0.0
        )
        self._stands_on = stands_on(list(m.stands_on))
        self._own_heights = class_view_heights(list(self.cfg.fusion.class_view_heights_m), self.classes)
        self._from_top = {self.classes.index(c) for c in m.mode_from_top_classes if c in self.classes}
        self._see_through = {self.classes.index(c) for c in m.see_through_classes if c in self.classes}
        self._bearing = {self.classes.index(c) for c in m.bearing_classes if c in self.classes}
        self._bearing_strip = {self.classes.index(c) for c in m.bearing_strip_classes if c in self.classes}
        self._bottom_cut = {self.classes.index(c) for c in m.bottom_cut_classes if c in self.classes}
        judged = m.standing_out_classes or self.classes
        self._judge_out = {self.classes.index(c) for c in judged if c in self.classes} if m.min_standing_out_share > 0 else set()
        self._owner: NDArray[np.int32] = np.zeros((len(self.classes), 0, 0), np.int32)  # (C, H, W) instance id + 1, 0 = none
        self._inst = np.zeros((0, _COLUMNS), np.float64)
        self._n_inst = 0
        # Fresh placed boxes: frame index, class, footprint centre x, y in the map (metres), for splitting regions.
        self._placed = np.zeros((0, 4), np.float64)
        self._n_placed = 0
        self._source: OccupancyGrid | None = None  # the last grid a frame brought (the map's is its known window)
        self.timings = {"localise": 0.0, "fusion": 0.0}  # seconds: placing boxes and visibility; the Bayes update

    @property
    def grid(self) -> OccupancyGrid | None:
        """The grid the map is expressed in (the latest one observed)."""
        return self.fusion.grid

    # ------------------------------------------------------------------------------------------ frame
    def observe(
        self,
        frame: Frame,
        detections: Detections,
        depth_m: NDArray[np.float32] | None = None,
        *,
        detector_ran: bool = True,
        complete: bool = True,
    ) -> FrameObservations:
        """Add one frame. ``depth_m``: its depth after repair (``frame.depth_m``, the raw depth, when not
        given; the raw depth decides whether a box's depth was measured or invented). ``detector_ran``:
        whether the detector looked at this frame (with ``detector.detect_every`` > 1 it skips some);
        only those frames count towards an object's detection rate. ``complete``: ``detections`` are
        all this frame has to say (the detector ran, or MGP carried boxes in); when false the boxes
        add hits but the seen cells get no misses, since nothing looked for objects there.

        Raises:
            UsageError: the frame has no pose or no grid.
        """
        if frame.T_map_cam is None or frame.grid is None:
            raise UsageError(f"frame {frame.index} (stamp {frame.stamp_ns}): the map needs a pose and an occupancy grid")
        t0 = time.perf_counter()
        depth = frame.depth_m if depth_m is None else depth_m
        self._adopt(frame.grid)
        grid = self.fusion.grid
        assert grid is not None
        fc, lc, mc = self.cfg.fusion, self.cfg.localise, self.cfg.mapping
        xy, heading, hfov = _heading_and_hfov(frame)
        cone = visible_cells(grid, xy, heading, hfov, fc.max_range_m)
        visible = cone
        if fc.view_heights_m:
            visible = seen_in_depth(cone, grid, frame.T_map_cam, frame.K, depth, tuple(fc.view_heights_m), fc.view_tolerance_m)
        # Classes with heights of their own (a tv stands above the desk whose underside the default
        # heights look into) take their misses, and so their shielding, from the cells seen there.
        own_visible = {
            k: seen_in_depth(cone, grid, frame.T_map_cam, frame.K, depth, hs, fc.view_tolerance_m)
            for k, hs in self._own_heights.items()
        }
        hits: list[tuple[int, NDArray[np.int64], bool, float]] = []
        detected: list[int] = []
        shielded: list[tuple[int, NDArray[np.int64]]] = []
        obs: list[Observation] = []
        hh, ww = depth.shape
        margin = lc.edge_margin_px
        for b, lab, sc, pr in zip(
            detections.boxes_xyxy, detections.labels, detections.scores, detections.propagated, strict=True
        ):
            k = int(lab)
            box = (float(b[0]), float(b[1]), float(b[2]), float(b[3]))
            skipped = None
            if margin >= 0 and (b[0] <= margin or b[1] <= margin or b[2] >= ww - margin or b[3] >= hh - margin):
                skipped = "cut by the image edge"
            elif k in self._bottom_cut and b[3] >= hh - 2:
                skipped = _BOTTOM_CUT
            elif _raw_fraction(frame.depth_m, b) < lc.min_raw_fraction:
                skipped = _UNMEASURED
            placed = None if skipped else self._place(frame, depth, b, k, xy)
            if skipped == _UNMEASURED and k in self._bearing:
                placed = self._place_by_bearing(frame, b, k, xy)
                skipped = None if placed is not None else skipped

            def shield(reach: float, k: int = k, b: NDArray[np.float32] = b) -> None:
                """No miss of the box's class in its viewing sector up to ``reach`` metres."""
                seen = own_visible.get(k, visible)
                shielded.append((k, sector_cells(seen, grid, xy, _box_bearings(frame, b), reach)))

            if placed is None:
                shield(fc.max_range_m)
                obs.append(Observation(k, float(sc), bool(pr), box, skipped=skipped or "too few depth points or beyond range"))
                continue
            p_cam, p_map, surface, behind, top = placed
            cells = np.concatenate([surface, behind])
            cell = to_cell(p_map, grid)
            if cells.size == 0:
                shield(fc.max_range_m)
                obs.append(Observation(k, float(sc), bool(pr), box, p_cam, p_map, cell, skipped="outside the grid"))
                continue
            if not mc.extent:
                shield(min(fc.max_range_m, math.hypot(p_cam[0], p_cam[2]) + fc.box_margin_m))
            hits.append((k, surface, bool(pr), 1.0))
            if behind.size:
                hits.append((k, behind, bool(pr), mc.behind_weight))
            out = None
            if not pr and k in self._judge_out:
                out = stands_out(frame.depth_m, b, mc.standing_out_step_m)
            inst = self._associate(k, cells, frame.index, xy, bool(pr), float(sc), top, out)
            if not pr:
                detected.append(inst)
                self._record_placed(frame.index, k, cells, grid)
            obs.append(Observation(k, float(sc), bool(pr), box, p_cam, p_map, cell, int(cells.size), inst))
        if detector_ran:
            self._count_looked(visible, detected)
        t1 = time.perf_counter()
        self.fusion.update_cells(hits, visible if complete else None, shielded, own_visible if complete else None)
        self.timings["localise"] += t1 - t0
        self.timings["fusion"] += time.perf_counter() - t1
        return FrameObservations(frame.index, frame.stamp_ns, tuple(obs), int(visible[0].size))

    def _place(
        self, frame: Frame, depth: NDArray[np.float32], box: NDArray[np.floating], label: int, cam_xy: tuple[float, float]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64], NDArray[np.int64], float | None] | None:
        """The object's mean point (camera and map frame), the cells its evidence goes to (those of
        its visible face and those behind it, see :func:`toolkit.localise.footprint_cells`) and how
        high its points reach (``mapping.top_quantile`` of their heights; ``None`` for the paper's
        one point per box)."""
        lc, mc, fc = self.cfg.localise, self.cfg.mapping, self.cfg.fusion
        grid = self.fusion.grid
        assert grid is not None
        assert frame.T_map_cam is not None
        if not mc.extent:
            p_cam = localise(depth, frame.K, box, lc.method, lc.min_points)
            if p_cam is None or p_cam[2] > fc.max_range_m:
                return None
            p_map = to_map(p_cam, frame.T_map_cam)
            cell = to_cell(p_map, grid)
            cells = np.array([cell[0] * grid.width + cell[1]], np.int64) if cell else np.zeros(0, np.int64)
            return p_cam, p_map, cells, np.zeros(0, np.int64), None
        pts, u, v = box_pixels(depth, frame.K, box, mc.max_box_pixels)
        if len(pts) < lc.min_points:
            return None
        # The central half of the box (in pixels) decides the object's depth mode.
        x0, y0, x1, y1 = (float(t) for t in box)
        qx, qy = (x1 - x0) / 4, (y1 - y0) / 4
        central = (u >= x0 + qx) & (u < x1 - qx) & (v >= y0 + qy) & (v < y1 - qy)
        if label in self._from_top:
            upper = central & (v < y0 + 2 * qy)
            central = upper if upper.sum() >= lc.min_points // 4 else central
        depth_prior = float(self.depths[label])
        relative = 0.0 if label in self._see_through else OCCLUDER_RELATIVE
        mask = segment_object(
            pts, frame.T_map_cam, central, depth_prior, mc.floor_m, mc.ceiling_m, mc.gap_m, mc.front_m, relative=relative
        ) & (pts[:, 2] <= fc.max_range_m)
        if int(mask.sum()) < max(3, lc.min_points // 4):
            return None
        obj = pts[mask]
        p_cam = obj.mean(0)
        if len(obj) > mc.max_points:  # a fixed stride keeps the replay deterministic
            obj = obj[np.linspace(0, len(obj) - 1, mc.max_points).astype(np.int64)]
        obj_map = obj @ frame.T_map_cam[:3, :3].T + frame.T_map_cam[:3, 3]
        if label in self._bearing_strip and (strip := _unmeasured_strip(frame.depth_m, box, lc.min_raw_fraction)) is not None:
            # The part of the box beside the depth camera's view gets its face by bearing.
            extra = self._bearing_points(frame, strip, central=False)
            obj_map = np.concatenate([obj_map, extra[_off_face(obj_map[:, :2], extra[:, :2], cam_xy) <= mc.bearing_agree_m]])
        surface, behind = footprint_cells(obj_map, cam_xy, depth_prior, grid)
        top = quantile(obj_map[:, 2], mc.top_quantile)
        return p_cam, to_map(p_cam, frame.T_map_cam), surface, behind, top

    def _place_by_bearing(
        self, frame: Frame, box: NDArray[np.floating], label: int, cam_xy: tuple[float, float]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64], NDArray[np.int64], float] | None:
        """:meth:`_place` for a box without measured depth (``mapping.bearing_classes``): its face
        where the rays through it first meet an occupied cell (:func:`toolkit.localise.bearing_points`),
        between the map's floor and ceiling heights, then the same footprint as a measured face."""
        assert frame.T_map_cam is not None
        assert self.fusion.grid is not None
        pts = self._bearing_points(frame, box)
        if len(pts) < 3:
            return None
        surface, behind = footprint_cells(pts, cam_xy, float(self.depths[label]), self.fusion.grid)
        p_map = pts.mean(0)
        p_cam = frame.T_map_cam[:3, :3].T @ (p_map - frame.T_map_cam[:3, 3])
        return p_cam, p_map, surface, behind, quantile(pts[:, 2], self.cfg.mapping.top_quantile)

    def _bearing_points(self, frame: Frame, box: NDArray[np.floating], central: bool = True) -> NDArray[np.float64]:
        """:func:`toolkit.localise.bearing_points` of a box (or a strip of one) in the map's grid, up
        to ``fusion.max_range_m``, between the map's floor and ceiling heights (``mapping.floor_m``,
        ``mapping.ceiling_m``)."""
        mc = self.cfg.mapping
        assert self.fusion.grid is not None
        assert frame.T_map_cam is not None
        pts = bearing_points(box, frame.K, frame.T_map_cam, self.fusion.grid, self.cfg.fusion.max_range_m, central=central)
        return pts[(pts[:, 2] >= mc.floor_m) & (pts[:, 2] <= mc.ceiling_m)]

    # ------------------------------------------------------------------------------------------ grid
    def _adopt(self, source: OccupancyGrid) -> None:
        """Follow the SLAM map: the fusion layers and the instance owners move into the new grid's
        window of known cells (:func:`known_window`)."""
        last = self._source
        if last is not None and (source is last or _same_grid(source, last)):
            return
        self._source = source
        old = self.fusion.grid
        grid = known_window(source, self.cfg.mapping.grid_margin_m, old)
        self.fusion.set_grid(grid)
        if old is None:
            self._owner = np.zeros((len(self.classes), grid.height, grid.width), np.int32)
        elif not same_geometry(old, grid):
            self._owner = move_layers(self._owner, old, grid, 0, reduce="max")

    # ------------------------------------------------------------------------------------------ instances
    def _find(self, ids: NDArray[np.int64]) -> NDArray[np.int64]:
        """Root instance of each id (0-based)."""
        parent = self._inst[: self._n_inst, _PARENT].astype(np.int64)
        out = ids.copy()
        while True:
            nxt = parent[out]
            if np.array_equal(nxt, out):
                return out
            out = nxt

    def _associate(
        self,
        label: int,
        cells: NDArray[np.int64],
        index: int,
        cam_xy: tuple[float, float],
        propagated: bool,
        score: float = 0.0,
        top: float | None = None,
        stood_out: bool | None = None,
    ) -> int:
        owner = self._owner[label].reshape(-1)
        ids = owner[cells]
        taken = ids[ids > 0].astype(np.int64) - 1
        inst = -1
        if taken.size:
            roots = self._find(taken)
            counts = np.bincount(roots)
            best = int(np.argmax(counts))
            if counts[best] >= self.cfg.mapping.association_overlap * cells.size:
                inst = best
                # Another instance that owns half of this footprint too is the same object.
                for other in np.nonzero(counts >= 0.5 * cells.size)[0]:
                    if int(other) != inst:
                        self._union(inst, int(other))
        if inst < 0:
            inst = self._new_instance(label)
        row = self._inst[inst]
        if row[_LAST] != index:
            row[_FRAMES] += 1
            row[_LAST] = index
            row[_SX] += cam_xy[0]
            row[_SY] += cam_xy[1]
            row[_SXX] += cam_xy[0] ** 2
            row[_SYY] += cam_xy[1] ** 2
        if not propagated:
            row[_DETECTED] += 1
            row[_SCORE] += score
        if top is not None:
            row[_TOP] += top
            row[_TOPS] += 1
        if stood_out is not None:
            row[_JUDGED] += 1
            row[_OUT] += float(stood_out)
        free = cells[ids == 0]
        owner[free] = inst + 1
        return inst

    def _record_placed(self, index: int, label: int, cells: NDArray[np.int64], grid: OccupancyGrid) -> None:
        """Remember where a fresh box's footprint lies (its cells' mean, in the map frame)."""
        if self._n_placed == len(self._placed):
            grown = np.zeros((max(64, 2 * len(self._placed)), 4), np.float64)
            grown[: self._n_placed] = self._placed[: self._n_placed]
            self._placed = grown
        mean_cr = np.array([[float((cells % grid.width).mean()), float((cells // grid.width).mean())]])
        x, y = grid.cell_to_world(mean_cr)[0]
        self._placed[self._n_placed] = (index, label, x, y)
        self._n_placed += 1

    def regroup(self, label: int, lab: NDArray[np.int32], ids: list[int]) -> Regions:
        """The objects the regions ``ids`` of class ``label`` (in the connected-components image
        ``lab``) hold, for :func:`extract_objects`: each region as :meth:`split` gives it (a part's
        core measured against the whole region's most observed cell), then two that are one object
        joined (:meth:`join`). A region left as it was stays its id, so that only one full-grid mask
        of an untouched region exists at a time."""
        ev = self._class_evidence(label)
        parts: Regions = []
        for j in ids:
            region = lab == j
            pieces = self.split(label, region, ev)
            if len(pieces) == 1:
                parts.append((j, None))
            else:
                top = int(ev.counts[region].max())
                parts.extend((p, top) for p in pieces)
        return self.join(label, lab, parts, ev)

    def _class_evidence(self, label: int) -> _ClassEvidence:
        """What :meth:`split` and :meth:`join` read of class ``label``, gathered once per class."""
        f = self.fusion
        grid = f.grid
        assert grid is not None
        rows = self._placed[: self._n_placed]
        rows = rows[rows[:, 1] == label]
        # A box's footprint centre lies on its object's region or just beside it (a desk's face is
        # often placed on the chair in front of it): within a third of the separation.
        reach = max(1, round(self.cfg.mapping.split_separation_m / 3 / grid.resolution_m))
        return _ClassEvidence(f.hits[label] + f.hits_propagated[label], rows, grid.world_to_cell(rows[:, 2:4]), reach)

    def _landed(self, region: NDArray[np.bool_], cells: NDArray[np.int64], reach: int) -> NDArray[np.bool_]:
        """Which boxes (their cells) landed in ``region`` or within ``reach`` cells of it."""
        grid = self.fusion.grid
        assert grid is not None
        near = _grown(region, reach)
        ok = grid.contains(cells)
        inside = np.zeros(len(cells), bool)
        inside[ok] = near[cells[ok, 1], cells[ok, 0]]
        return inside

    def split(self, label: int, region: NDArray[np.bool_], ev: _ClassEvidence) -> list[NDArray[np.bool_]]:
        """``region`` (a ``(H, W)`` mask of class ``label``) as the objects it holds: itself, or its
        parts around two groups of fresh box positions when it is two objects (see
        :class:`_SplitRule`; each part is split again the same way). ``ev``: the class's evidence."""
        m = self.cfg.mapping
        grid = self.fusion.grid
        if m.split_min_frames <= 0 or grid is None or len(ev.rows) < 2 * m.split_min_frames:
            return [region]
        counts = ev.counts
        share, top = self.cfg.postprocess.min_evidence_share, int(counts[region].max())
        rule = _SplitRule(
            m.split_min_frames,
            m.split_separation_m,
            float(self._split_longer[label]),
            m.split_min_balance,
            lambda part: evidence_core(part, counts, share, top),
        )
        if not rule.long(region, grid):
            return [region]
        inside = self._landed(region, ev.cells, ev.reach)
        parts = _split_region(region, ev.rows[inside, 0], ev.rows[inside, 2:4], grid, rule)
        # An object is not lost to a split: when the region is one, so must each part be.
        if len(parts) > 1 and self._emit(label, region) is not None and any(self._emit(label, p) is None for p in parts):
            return [region]
        return parts

    def join(self, label: int, lab: NDArray[np.int32], parts: Regions, ev: _ClassEvidence) -> Regions:
        """Two regions of class ``label`` that are one object, joined (``mapping.join_one_object``):
        they hold an instance in common, neither is a fragment of the other (each core holds at
        least ``mapping.fragment_share`` of the other's cells; smaller pieces go to
        :func:`without_fragments`), their cores together are no longer than one object of the class
        (``mapping.split_longer_than_m``), and fresh boxes did not see them as two (fewer than
        ``mapping.split_min_frames`` frames had boxes ``mapping.split_separation_m`` apart in both):
        one desk whose evidence the chair in front cut in two. ``parts`` as :meth:`regroup` makes
        them (a region id in ``lab``, or a mask); ``ev``: the class's evidence."""
        m = self.cfg.mapping
        grid = self.fusion.grid
        if not m.join_one_object or len(parts) < 2 or grid is None or self._n_inst == 0:
            return parts
        counts, rows, cells, reach = ev.counts, ev.rows, ev.cells, ev.reach
        share = self.cfg.postprocess.min_evidence_share
        owner = self._owner[label]
        limit = float(self._split_longer[label])

        def summary(item: NDArray[np.bool_] | int, top: int | None) -> _Summary:
            mask = lab == item if isinstance(item, int) else item
            rr, cc = np.nonzero(evidence_core(mask, counts, share, top))
            held = owner[mask]
            roots = frozenset(self._find(held[held > 0].astype(np.int64) - 1).tolist()) if held.any() else frozenset()
            bbox = (int(rr.min()), int(cc.min()), int(rr.max()), int(cc.max())) if rr.size else (0, 0, -1, -1)
            return _Summary(int(rr.size), bbox, roots, self._landed(mask, cells, reach))

        # Each entry: a serial number (refusals are remembered by it), the region, its top, its summary.
        items = [(k, item, top, summary(item, top)) for k, (item, top) in enumerate(parts)]
        serial = len(items)
        refused: set[tuple[int, int]] = set()  # pairs whose union would be no object, or a smaller one
        while True:
            best: tuple[int, int, int] | None = None
            for i in range(len(items)):
                ki, si = items[i][0], items[i][3]
                for j in range(i + 1, len(items)):
                    kj, sj = items[j][0], items[j][3]
                    if (ki, kj) in refused:
                        continue
                    if min(si.cells, sj.cells) < m.fragment_share * max(si.cells, sj.cells) or not si.roots & sj.roots:
                        continue
                    r0, c0 = min(si.bbox[0], sj.bbox[0]), min(si.bbox[1], sj.bbox[1])
                    r1, c1 = max(si.bbox[2], sj.bbox[2]), max(si.bbox[3], sj.bbox[3])
                    if (max(r1 - r0, c1 - c0) + 1) * grid.resolution_m > limit:
                        continue
                    if _frames_apart(rows, si.landed, sj.landed, m.split_separation_m) >= max(1, m.split_min_frames):
                        continue
                    if best is None or si.cells + sj.cells > best[0]:
                        best = (si.cells + sj.cells, i, j)
            if best is None:
                return [(item, top) for _, item, top, _ in items]
            _, i, j = best
            (ki, a, ta, sa), (kj, b, tb, sb) = items[i], items[j]
            union = (lab == a if isinstance(a, int) else a) | (lab == b if isinstance(b, int) else b)
            top = None if ta is None and tb is None else int(counts[union].max())
            joined = summary(union, top)
            # Joined, they must make an object whose core is no smaller than the larger one's: the
            # desk boxes that fell on the chair in front of a desk make a hot spot that would shrink
            # the desk's core to itself, or pull its height under the desk's min_top_m.
            if joined.cells < max(sa.cells, sb.cells) or self._emit(label, union) is None:
                refused.add((ki, kj))
                continue
            items[i] = (serial, union, top, joined)
            serial += 1
            del items[j]

    def _count_looked(self, visible: tuple[NDArray[np.int64], NDArray[np.int64]], detected: list[int]) -> None:
        """One more look for every instance with a cell in ``visible`` or a fresh detection this frame."""
        if self._n_inst == 0:
            return
        grid = self.fusion.grid
        assert grid is not None
        flat = visible[0] * grid.width + visible[1]
        owners = self._owner.reshape(len(self.classes), -1)[:, flat].ravel()
        ids: NDArray[np.int64] = np.concatenate([owners[owners > 0].astype(np.int64) - 1, np.asarray(detected, np.int64)])
        if ids.size:
            roots: NDArray[np.int64] = np.unique(self._find(ids))
            self._inst[roots, _LOOKED] += 1

    def _new_instance(self, label: int) -> int:
        if self._n_inst == len(self._inst):
            grown = np.zeros((max(16, 2 * len(self._inst)), _COLUMNS), np.float64)
            grown[: self._n_inst] = self._inst[: self._n_inst]
            self._inst = grown
        i = self._n_inst
        self._inst[i] = 0.0
        self._inst[i, _LABEL] = label
        self._inst[i, _LAST] = -1
        self._inst[i, _PARENT] = i
        self._n_inst += 1
        return i

    def _union(self, keep: int, other: int) -> None:
        """Fold instance ``other``'s counts into ``keep`` (frames observed by both count twice)."""
        a, b = self._inst[keep], self._inst[other]
        for col in (_FRAMES, _DETECTED, _SX, _SY, _SXX, _SYY, _LOOKED, _SCORE, _TOP, _TOPS, _JUDGED, _OUT):
            a[col] += b[col]
            b[col] = 0.0
        b[_PARENT] = keep

    def support(self, label: int, region: NDArray[np.bool_]) -> ObjectSupport:
        """What the instances owning cells of ``region`` (a ``(H, W)`` mask of class ``label``) add up to."""
        ids = self._owner[label][region]
        ids = ids[ids > 0].astype(np.int64) - 1
        if ids.size == 0 or self._n_inst == 0:
            return ObjectSupport(0, 0, 0.0, ())
        roots = np.unique(self._find(ids))
        t = self._inst[roots]
        n = float(t[:, _FRAMES].sum())
        detected, looked, held = int(t[:, _DETECTED].sum()), int(t[:, _LOOKED].sum()), tuple(int(r) for r in roots)
        scores, tops, n_tops = float(t[:, _SCORE].sum()), float(t[:, _TOP].sum()), int(t[:, _TOPS].sum())
        judged, out = int(t[:, _JUDGED].sum()), int(t[:, _OUT].sum())
        if n <= 0:
            return ObjectSupport(0, detected, 0.0, held, looked, scores, tops, n_tops, judged, out)
        mx, my = t[:, _SX].sum() / n, t[:, _SY].sum() / n
        var = t[:, _SXX].sum() / n - mx**2 + t[:, _SYY].sum() / n - my**2
        return ObjectSupport(int(n), detected, math.sqrt(max(var, 0.0)), held, looked, scores, tops, n_tops, judged, out)

    def _emit(self, label: int, region: NDArray[np.bool_]) -> ObjectSupport | None:
        s = self.support(label, region)
        m = self.cfg.mapping
        if (
            s.frames >= m.min_frames
            and s.viewpoint_spread_m >= m.min_viewpoint_spread_m
            and s.detected >= m.min_detected
            and s.detection_rate >= m.min_detection_rate
            and s.mean_score >= m.min_mean_score
            and ((top := s.top_m) is None or top >= self.min_tops[label] or s.mean_score >= m.low_min_score)
            and (
                label not in self._judge_out
                or s.judged < m.standing_out_min_judged
                or s.stood_out >= m.min_standing_out_share * s.judged
            )
        ):
            return s
        return None

    # ------------------------------------------------------------------------------------------ results
    def finish(self) -> SemanticMap:
        """The post-processed semantic map of everything observed so far.

        Raises:
            UsageError: no frame was observed.
        """
        f = self.fusion
        if f.grid is None:
            raise UsageError("MapBuilder.finish: no frame was observed")
        smap = extract_objects(
            f.labelled(),
            f.probabilities(),
            f.grid,
            self.classes,
            self.cfg.postprocess,
            f.hits,
            f.hits_propagated,
            self._emit,
            self.regroup,
        )
        m = self.cfg.mapping
        if m.one_object_per_instance:
            smap = without_fragments(smap, m.fragment_share)
        smap = without_confusions(smap, m.confusion_support_share, m.confusion_overlap, tuple(m.stacked_classes))
        return without_unsupported(smap, self._stands_on, m.support_overlap, m.unsupported_min_score, m.rise_above_m)

    @property
    def instances(self) -> int:
        """How many object instances were started (before merging)."""
        return self._n_inst

    # ------------------------------------------------------------------------------------------ resume
    def state(self) -> dict[str, Any]:
        """Everything :meth:`restore` needs (arrays, for ``np.savez``)."""
        st = {f"fusion_{k}": v for k, v in self.fusion.state().items()}
        st["owner"] = self._owner.copy()
        st["instances"] = self._inst[: self._n_inst].copy()
        st["placed"] = self._placed[: self._n_placed].copy()
        return st

    def restore(self, st: Mapping[str, Any]) -> None:
        """Go back to a :meth:`state` of a builder with the same classes and config."""
        self.fusion.restore({k.removeprefix("fusion_"): v for k, v in st.items() if k.startswith("fusion_")})
        self._owner = np.asarray(st["owner"]).copy()
        inst = np.asarray(st["instances"], np.float64)
        self._n_inst = len(inst)
        self._inst = np.zeros((max(16, len(inst)), _COLUMNS), np.float64)
        # States written before _LOOKED / _SCORE / _TOP / _JUDGED have 9 / 10 / 11 / 13 columns; the missing
        # ones stay 0 (an instance without tops gets no verdict from mapping.min_top_m, one without judged
        # detections none from mapping.min_standing_out_share).
        self._inst[: len(inst), : inst.shape[1] if inst.ndim == 2 else 0] = inst
        # States written before the placed boxes were kept have none: no region of them is split.
        placed = np.asarray(st["placed"], np.float64).reshape(-1, 4) if "placed" in st else np.zeros((0, 4))
        self._n_placed = len(placed)
        self._placed = np.zeros((max(64, len(placed)), 4), np.float64)
        self._placed[: len(placed)] = placed


def _grown(region: NDArray[np.bool_], cells: int) -> NDArray[np.bool_]:
    """``region`` dilated by a square of ``cells`` cells each way (computed on its bounding window)."""
    rr, cc = np.nonzero(region)
    out = np.zeros_like(region)
    if rr.size == 0:
        return out
    r0, c0 = max(0, int(rr.min()) - cells), max(0, int(cc.min()) - cells)
    r1, c1 = min(region.shape[0], int(rr.max()) + cells + 1), min(region.shape[1], int(cc.max()) + cells + 1)
    k = np.ones((2 * cells + 1, 2 * cells + 1), np.uint8)
    out[r0:r1, c0:c1] = cv2.dilate(region[r0:r1, c0:c1].astype(np.uint8), k) > 0
    return out


def _longer_side_m(region: NDArray[np.bool_], grid: OccupancyGrid) -> float:
    """The longer side of a region's cell rectangle, metres."""
    rr, cc = np.nonzero(region)
    if rr.size == 0:
        return 0.0
    return float(max(rr.max() - rr.min(), cc.max() - cc.min()) + 1) * grid.resolution_m


def _frames_apart(rows: NDArray[np.float64], in_a: NDArray[np.bool_], in_b: NDArray[np.bool_], sep: float) -> int:
    """In how many frames a box that landed in one region and a box that landed in the other lay at
    least ``sep`` apart (``rows``: frame index, x, y of each box)."""
    n = 0
    fa, fb = rows[in_a, 0], rows[in_b, 0]
    for f in np.intersect1d(fa, fb):
        a = rows[in_a & (rows[:, 0] == f), 2:4]
        b = rows[in_b & (rows[:, 0] == f), 2:4]
        if float(np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1).max()) >= sep:
            n += 1
    return n


def _two_groups(xy: NDArray[np.float64], frames: NDArray[np.float64], sep: float) -> tuple[NDArray[np.intp], int]:
    """Which of two groups each point joins (Lloyd's iterations from the farthest pair of points seen
    in one frame, taken at that frame's median distance), and in how many frames two points at least
    ``sep`` apart were seen."""
    order = np.argsort(frames, kind="stable")
    f_sorted = frames[order]
    starts = np.flatnonzero(np.r_[True, f_sorted[1:] != f_sorted[:-1]])
    ends = np.r_[starts[1:], len(order)]
    pairs: list[tuple[float, int, int]] = []
    for a, b in zip(starts, ends, strict=True):
        if b - a < 2:
            continue
        idx = order[a:b]
        d = np.linalg.norm(xy[idx, None, :] - xy[None, idx, :], axis=-1)
        pi, pj = np.unravel_index(int(np.argmax(d)), d.shape)
        if d[pi, pj] >= sep:
            pairs.append((float(d[pi, pj]), int(idx[pi]), int(idx[pj])))
    if not pairs:
        return np.zeros(len(xy), np.intp), 0
    pairs.sort()
    _, i, j = pairs[len(pairs) // 2]
    centres = xy[[i, j]].copy()
    group = np.zeros(len(xy), np.intp)
    for _ in range(20):
        d = np.linalg.norm(xy[:, None, :] - centres[None, :, :], axis=-1)
        new = np.argmin(d, axis=1)
        if (new == 0).all() or (new == 1).all():
            break
        centres = np.stack([xy[new == g].mean(0) for g in (0, 1)])
        if np.array_equal(new, group):
            break
        group = new
    return group, len(pairs)


@dataclass(frozen=True)
class _ClassEvidence:
    """One class's evidence for :meth:`MapBuilder.split` and :meth:`MapBuilder.join`: its hit counts
    (detected and propagated), its fresh placed boxes (frame index, class, map x, y), their cells
    ``(col, row)``, and how many cells beside a region a box may land and still count for it."""

    counts: NDArray[np.int32]
    rows: NDArray[np.float64]
    cells: NDArray[np.int64]
    reach: int


@dataclass(frozen=True)
class _Summary:
    """What :meth:`MapBuilder.join` compares of a region: its core's cells and bounding box (rows
    and columns, inclusive), the object instances (roots) owning its cells, and which fresh boxes
    landed in or beside it."""

    cells: int
    bbox: tuple[int, int, int, int]
    roots: frozenset[int]
    landed: NDArray[np.bool_]


@dataclass(frozen=True)
class _SplitRule:
    """When a region of labelled cells is two objects (``mapping.split_*``): in at least
    ``min_frames`` frames two fresh boxes of its class whose footprints' centres lie ``separation_m``
    apart both landed in it; the core of its cells (``core``: what its rectangle would bound) is
    longer than one object of its class can be (``longer_m``: the two boxes of one long sofa seen
    close are two halves of it); the two groups of box positions each hold ``min_frames`` boxes and
    their means lie ``separation_m`` apart; and the weaker part's core holds at least ``balance`` of
    the stronger one's cells (a desk whose boxes mostly fell on the chair in front of it leaves a
    few stray cells, not an object)."""

    min_frames: int
    separation_m: float
    longer_m: float
    balance: float
    core: Callable[[NDArray[np.bool_]], NDArray[np.bool_]]

    def long(self, region: NDArray[np.bool_], grid: OccupancyGrid) -> bool:
        return _longer_side_m(self.core(region), grid) > self.longer_m


def _split_region(
    region: NDArray[np.bool_],
    frames: NDArray[np.float64],
    xy: NDArray[np.float64],
    grid: OccupancyGrid,
    rule: _SplitRule,
    depth: int = 0,
) -> list[NDArray[np.bool_]]:
    """See :meth:`MapBuilder.split`: ``frames`` and ``xy`` are the fresh boxes that landed in ``region``."""
    if len(xy) < 2 * rule.min_frames or depth >= 3 or (depth and not rule.long(region, grid)):
        return [region]
    group, n_pairs = _two_groups(xy, frames, rule.separation_m)
    if n_pairs < rule.min_frames:
        return [region]
    sizes = np.bincount(group, minlength=2)
    if sizes.min() < rule.min_frames:
        return [region]
    centres = np.stack([xy[group == g].mean(0) for g in (0, 1)])
    if float(np.linalg.norm(centres[0] - centres[1])) < rule.separation_m:
        return [region]
    # Every cell goes to the nearer of the two groups' mean positions.
    rr, cc = np.nonzero(region)
    cells_xy = grid.cell_to_world(np.stack([cc, rr], axis=1))
    nearest = np.argmin(((cells_xy[:, None, :] - centres[None, :, :]) ** 2).sum(-1), axis=1)
    halves = []
    for g in (0, 1):
        part = np.zeros_like(region)
        part[rr[nearest == g], cc[nearest == g]] = True
        halves.append(part)
    cores = sorted(int(rule.core(h).sum()) for h in halves)
    if cores[0] < rule.balance * cores[1]:
        return [region]
    parts: list[NDArray[np.bool_]] = []
    for g, part in enumerate(halves):
        mine = group == g
        parts.extend(_split_region(part, frames[mine], xy[mine], grid, rule, depth + 1))
    return parts
