"""From labelled cells to a semantic map: per class, morphological closing, connected components,
dropping small regions, bounding rectangles (the paper's section 4.3); and its description file.

Cell coordinates follow the occupancy grid's data: ``x`` is the column, ``y`` the row, with row 0
at the map origin (the lower edge in the world, as ``nav_msgs/OccupancyGrid`` stores it); a
rectangle ``(x, y, w, h)`` covers columns ``x .. x+w-1`` and rows ``y .. y+h-1``. World rectangles are
in metres in the map frame.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from toolkit.config import PostprocessConfig
from toolkit.errors import UsageError
from toolkit.records import OccupancyGrid

__all__ = ["MapObject", "ObjectSupport", "Regions", "SemanticMap", "evidence_core", "extract_objects"]


@dataclass(frozen=True)
class ObjectSupport:
    """The observations behind a map object.

    Attributes:
        frames: frames that observed it (summed over the instances it holds).
        detected: fresh (not MGP-propagated) detections among them.
        viewpoint_spread_m: rms distance of the observing camera positions from their mean, metres.
        instances: the object instances (ids) it holds.
        looked: frames the detector ran on with the object in view (its cells seen in the depth
            image, or detected).
        score_sum: the scores of the fresh detections, summed.
        top_sum: the tops of its placed boxes' points (each box's ``mapping.top_quantile`` of their
            heights above the map plane, metres), summed.
        top_count: how many boxes ``top_sum`` holds.
        judged: fresh detections judged by :func:`toolkit.localise.stands_out` (``mapping.min_standing_out_share``).
        stood_out: how many of those showed the object in front of what surrounds its box.
    """

    frames: int
    detected: int
    viewpoint_spread_m: float
    instances: tuple[int, ...]
    looked: int = 0
    score_sum: float = 0.0
    top_sum: float = 0.0
    top_count: int = 0
    judged: int = 0
    stood_out: int = 0

    @property
    def standing_out_share(self) -> float | None:
        """Share of the judged fresh detections that stood out (``None`` when none was judged)."""
        return self.stood_out / self.judged if self.judged > 0 else None

    @property
    def top_m(self) -> float | None:
        """How high the object's points reach on average over its boxes, metres (``None`` without boxes placed by their points)."""
        return self.top_sum / self.top_count if self.top_count > 0 else None

    @property
    def mean_score(self) -> float:
        """Mean score of the fresh detections (0 without any)."""
        return self.score_sum / self.detected if self.detected > 0 else 0.0

    @property
    def detection_rate(self) -> float:
        """Fresh detections per frame the detector looked at the object (1.0 when it never looked)."""
        return self.detected / self.looked if self.looked > 0 else 1.0


@dataclass(frozen=True)
class MapObject:
    """One object of the semantic map."""

    id: int
    label: str
    x: int
    y: int
    w: int
    h: int
    world_rect: tuple[float, float, float, float]
    probability: float
    cells: int
    evidence: int
    evidence_propagated: int
    position: tuple[float, float] | None = None
    support: ObjectSupport | None = None

    @property
    def centre_m(self) -> tuple[float, float]:
        """The object's position in the map, metres: the rectangle's centre, or with
        ``postprocess.position: evidence`` the mean of its cells weighted by their observations."""
        if self.position is not None:
            return self.position
        x0, y0, x1, y1 = self.world_rect
        return ((x0 + x1) / 2, (y0 + y1) / 2)


@dataclass(frozen=True)
class SemanticMap:
    """The objects, with the grid geometry they are expressed in."""

    objects: tuple[MapObject, ...]
    resolution_m: float
    origin_xy_yaw: tuple[float, float, float]
    width: int
    height: int

    def description(self) -> str:
        """The paper's description file: resolution and origin, then ``id label x y w h`` per object."""
        ox, oy, oyaw = self.origin_xy_yaw
        lines = [
            "# semmap semantic map: x y w h in grid cells (x = column, y = row from the map origin)",
            f"resolution {self.resolution_m:.6g}",
            f"origin {ox:.6g} {oy:.6g} {oyaw:.6g}",
            f"size {self.width} {self.height}",
            "# id label x y w h",
        ]
        lines += [f"{o.id} {o.label} {o.x} {o.y} {o.w} {o.h}" for o in self.objects]
        return "\n".join(lines) + "\n"

    def as_json(self) -> str:
        """The same with world coordinates, probabilities and evidence counts."""
        return json.dumps(
            {
                "resolution_m": self.resolution_m,
                "origin": list(self.origin_xy_yaw),
                "size": [self.width, self.height],
                "objects": [
                    {
                        "id": o.id,
                        "label": o.label,
                        "cell_rect": [o.x, o.y, o.w, o.h],
                        "world_rect_m": [round(v, 4) for v in o.world_rect],
                        "centre_m": [round(v, 4) for v in o.centre_m],
                        "probability": round(o.probability, 4),
                        "cells": o.cells,
                        "evidence_detected": o.evidence,
                        "evidence_propagated": o.evidence_propagated,
                        **(
                            {
                                "frames": o.support.frames,
                                "detections": o.support.detected,
                                "viewpoint_spread_m": round(o.support.viewpoint_spread_m, 3),
                                "looked_at": o.support.looked,
                                "mean_score": round(o.support.mean_score, 4),
                                **({"top_m": round(top, 3)} if (top := o.support.top_m) is not None else {}),
                                **({"judged": o.support.judged, "stood_out": o.support.stood_out} if o.support.judged else {}),
                            }
                            if o.support is not None
                            else {}
                        ),
                    }
                    for o in self.objects
                ],
            },
            indent=1,
        )

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> SemanticMap:
        """The map :meth:`as_json` wrote (already parsed).

        Raises:
            UsageError: a key is missing or has the wrong type.
        """
        try:
            objects = []
            for o in data["objects"]:
                x, y, w, h = (int(v) for v in o["cell_rect"])
                rect = tuple(float(v) for v in o["world_rect_m"])
                support = None
                if "frames" in o:
                    support = ObjectSupport(
                        int(o["frames"]),
                        int(o.get("detections", 0)),
                        float(o.get("viewpoint_spread_m", 0.0)),
                        (),
                        int(o.get("looked_at", 0)),
                        float(o.get("mean_score", 0.0)) * int(o.get("detections", 0)),
                        float(o.get("top_m", 0.0)),
                        int("top_m" in o),
                        int(o.get("judged", 0)),
                        int(o.get("stood_out", 0)),
                    )
                objects.append(
                    MapObject(
                        int(o["id"]),
                        str(o["label"]),
                        x,
                        y,
                        w,
                        h,
                        (rect[0], rect[1], rect[2], rect[3]),
                        float(o["probability"]),
                        int(o["cells"]),
                        int(o["evidence_detected"]),
                        int(o["evidence_propagated"]),
                        (float(o["centre_m"][0]), float(o["centre_m"][1])),
                        support,
                    )
                )
            ox, oy, oyaw = (float(v) for v in data["origin"])
            return cls(tuple(objects), float(data["resolution_m"]), (ox, oy, oyaw), int(data["size"][0]), int(data["size"][1]))
        except (KeyError, TypeError, ValueError, IndexError) as err:
            raise UsageError(f"semantic map JSON: missing or malformed key {err}") from err

    def query(self, label: str) -> list[MapObject]:
        """The objects of one label."""
        return [o for o in self.objects if o.label == label]


Regions = list[tuple[NDArray[np.bool_] | int, int | None]]
"""The objects of one class's regions: each a region id of the connected-components image, or a
mask (a part of a region, or regions joined), with the count its core is measured against (``None``:
its own most observed cell; a part of a split region is measured against the whole region's)."""


def evidence_core(
    region: NDArray[np.bool_], counts: NDArray[np.integer], share: float, top: int | None = None
) -> NDArray[np.bool_]:
    """A region's core: its cells observed at least ``share`` as often as its most observed cell
    (shadows cast from one viewpoint only fall away), or as ``top`` when given (a part of a region
    split between objects is measured against the whole region's); the whole region when none was
    observed that often."""
    if top is None:
        top = int(counts[region].max()) if region.any() else 0
    if top <= 0 or share <= 0:
        return region
    core = region & (counts >= share * top)
    return core if core.any() else region


def extract_objects(
    labelled: NDArray[np.bool_],
    probabilities: NDArray[np.float32],
    grid: OccupancyGrid,
    classes: tuple[str, ...],
    cfg: PostprocessConfig | None = None,
    hits: NDArray[np.int32] | None = None,
    hits_propagated: NDArray[np.int32] | None = None,
    emit: Callable[[int, NDArray[np.bool_]], ObjectSupport | None] | None = None,
    regroup: Callable[[int, NDArray[np.int32], list[int]], Regions] | None = None,
) -> SemanticMap:
    """Rectangles of the labelled regions of every class (``labelled`` and ``probabilities`` are ``(C, H, W)``).

    ``emit(class, region)``: the support of a region (a ``(H, W)`` mask), or ``None`` to drop it (not
    enough observations). World rectangles are the bounds of the cell rectangle's corners in the map
    (the grid's origin yaw included). ``regroup(class, lab, ids)``: the objects the class's regions
    ``ids`` of the connected-components image ``lab`` hold (:data:`Regions`): a region split between
    two objects, two regions of one object joined; each is then dropped, emitted and bounded as a
    region."""
    cfg = cfg or PostprocessConfig()
    k = np.ones((cfg.closing_kernel_cells, cfg.closing_kernel_cells), np.uint8)
    res = grid.resolution_m
    objects: list[MapObject] = []
    for c, name in enumerate(classes):
        mask = labelled[c].astype(np.uint8)
        if not mask.any():
            continue
        closed = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, k) if cfg.closing_kernel_cells > 1 else mask
        n, lab, stats, _ = cv2.connectedComponentsWithStats(closed, connectivity=cfg.connectivity)
        counts = None if hits is None else hits[c] + (hits_propagated[c] if hits_propagated is not None else 0)
        ids = [j for j in range(1, n) if int(stats[j][4]) >= cfg.min_area_cells]
        regions: Regions = regroup(c, np.asarray(lab, np.int32), ids) if regroup is not None else [(j, None) for j in ids]
        for item, top in regions:
            region = lab == item if isinstance(item, int) else item
            area = int(region.sum())
            if area < cfg.min_area_cells:
                continue
            rr, cc = np.nonzero(region)
            x, y, w, h = int(cc.min()), int(rr.min()), int(cc.max() - cc.min() + 1), int(rr.max() - rr.min() + 1)
            support = emit(c, region) if emit is not None else None
            if emit is not None and support is None:
                continue
            prob = (
                float(probabilities[c][region & (mask > 0)].mean())
                if (region & (mask > 0)).any()
                else float(probabilities[c][region].mean())
            )
            if hits is not None and cfg.min_evidence_share > 0:
                assert counts is not None
                core = evidence_core(region, counts, cfg.min_evidence_share, top)
                if not np.array_equal(core, region):
                    rr, cc = np.nonzero(core)
                    x, y, w, h = int(cc.min()), int(rr.min()), int(cc.max() - cc.min() + 1), int(rr.max() - rr.min() + 1)
                    region, area = core, int(core.sum())
            ev = int(hits[c][region].sum()) if hits is not None else 0
            evp = int(hits_propagated[c][region].sum()) if hits_propagated is not None else 0
            corners = grid.cell_to_world(np.array([[x, y], [x + w, y], [x + w, y + h], [x, y + h]], np.float64) - 0.5)
            rect = (
                float(corners[:, 0].min()),
                float(corners[:, 1].min()),
                float(corners[:, 0].max()),
                float(corners[:, 1].max()),
            )
            position = None
            if cfg.position == "evidence" and hits is not None and ev + evp > 0:
                rows, cols = np.nonzero(region)
                wts = hits[c][rows, cols].astype(np.float64)
                if hits_propagated is not None:
                    wts += hits_propagated[c][rows, cols]
                mean_cr = np.array([[np.dot(wts, cols) / wts.sum(), np.dot(wts, rows) / wts.sum()]])
                px, py = grid.cell_to_world(mean_cr)[0]
                position = (float(px), float(py))
            objects.append(MapObject(len(objects) + 1, name, x, y, w, h, rect, prob, int(area), ev, evp, position, support))
    return SemanticMap(tuple(objects), res, grid.origin_xy_yaw, grid.width, grid.height)
