"""Clean-ups of a finished semantic map: fragments of a better-seen object of the same class,
detector confusions inside a much better-seen object of another class, and objects that stand on
nothing they could stand on."""

from __future__ import annotations

import dataclasses

import numpy as np

from toolkit.geometry import iou_matrix
from toolkit.semantic_map import MapObject, SemanticMap

__all__ = ["without_confusions", "without_fragments", "without_unsupported"]


def _renumbered(smap: SemanticMap, kept: list[MapObject]) -> SemanticMap:
    """``smap`` holding only ``kept`` (in map order), their ids renumbered from 1."""
    return dataclasses.replace(smap, objects=tuple(dataclasses.replace(o, id=i + 1) for i, o in enumerate(kept)))


def _inside(objs: tuple[MapObject, ...]) -> np.ndarray:
    """``[i, j]``: the share of object i's cell rectangle that lies inside object j's."""
    rects = np.array([[o.x, o.y, o.x + o.w, o.y + o.h] for o in objs], np.float64).reshape(-1, 4)
    return iou_matrix(rects, rects, over_a=True)


def without_fragments(smap: SemanticMap, share: float) -> SemanticMap:
    """One object per instance: where regions of one class hold the same object instance and one of
    them has fewer than ``share`` of the cells of a larger one, it is a piece of that object's
    evidence that the closing did not join (a shadow cast past its end) and goes. Regions of similar
    size stay: association can join two objects that stand side by side into one instance. Ids are
    renumbered in order."""
    kept: list[MapObject] = []
    for o in sorted(smap.objects, key=lambda o: -o.cells):
        mine = set(o.support.instances) if o.support is not None else set()
        if any(
            k.label == o.label and k.support is not None and mine & set(k.support.instances) and o.cells < share * k.cells
            for k in kept
        ):
            continue
        kept.append(o)
    kept.sort(key=lambda o: o.id)
    return _renumbered(smap, kept)


def without_confusions(smap: SemanticMap, support_share: float, overlap: float, stacked: tuple[str, ...] = ()) -> SemanticMap:
    """Two objects do not stand on the same floor: where an object's rectangle lies at least
    ``overlap`` inside the rectangle of an object of another class that was observed in more than
    ``1 / support_share`` times as many frames, it is the detector confusing that object for
    another class, and goes (a chair seen edge-on called a cabinet now and then). Classes in
    ``stacked`` (a tv stands on a desk or cabinet) are never compared. ``support_share`` 0 keeps all.
    Ids are renumbered in order."""
    if support_share <= 0:
        return smap

    objs = smap.objects
    inside = _inside(objs)
    frames = [o.support.frames if o.support is not None else 0 for o in objs]
    gone = {
        o.id
        for i, o in enumerate(objs)
        if o.label not in stacked
        and any(
            k.label != o.label and k.label not in stacked and frames[i] < support_share * frames[j] and inside[i, j] >= overlap
            for j, k in enumerate(objs)
        )
    }
    return _renumbered(smap, [o for o in objs if o.id not in gone]) if gone else smap


def without_unsupported(
    smap: SemanticMap, stands_on: dict[str, set[str]], overlap: float, min_score: float, rise_m: float = 0.0
) -> SemanticMap:
    """An object of a class that stands on others (``stands_on``: a tv on a desk or a cabinet) whose
    rectangle lies less than ``overlap`` inside the rectangle of every map object it could stand on
    stays only when its fresh detections scored at least ``min_score`` on average: the detector
    calls a chair's back or a dark picture a tv now and then, weakly, while a tv on a wall or on a
    stand the map missed is found as surely as on a desk. ``min_score`` 0 keeps all. One that does
    lie on a support must reach at least ``rise_m`` higher than the support it lies most inside
    (their :attr:`ObjectSupport.top_m`): a screen rises above its desk, while a chair's back seen
    in front of a desk, or the desk's own edge, called a tv does not. ``rise_m`` 0, or a height
    that is not known, keeps it. Ids are renumbered in order."""
    if not stands_on or (min_score <= 0 and rise_m <= 0):
        return smap
    objs = smap.objects
    inside = _inside(objs)
    gone = set()
    for i, o in enumerate(objs):
        supports = stands_on.get(o.label)
        if not supports:
            continue
        under = [j for j, k in enumerate(objs) if j != i and k.label in supports and inside[i, j] >= overlap]
        if not under:
            score = o.support.mean_score if o.support is not None else 0.0
            if min_score > 0 and score < min_score:
                gone.add(o.id)
            continue
        base = objs[max(under, key=lambda j: inside[i, j])]
        top = o.support.top_m if o.support is not None else None
        floor = base.support.top_m if base.support is not None else None
        if rise_m > 0 and top is not None and floor is not None and top - floor < rise_m:
            gone.add(o.id)
    return _renumbered(smap, [o for o in objs if o.id not in gone]) if gone else smap
