"""A TF buffer: static and dynamic transforms, chain lookup, interpolation, bounded extrapolation.

Edges are stored per child frame (TF trees give each frame one parent). A lookup walks both frames up
to their common ancestor, interpolates every dynamic edge at the query time (linear translation,
slerp rotation) and fails with :class:`~toolkit.errors.TFError` naming both frames when they are not
connected or when the time lies further than ``max_extrapolation_ns`` outside an edge's data.
"""

from __future__ import annotations

import bisect
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from toolkit.errors import TFError
from toolkit.geometry import invert_transform, slerp, transform_from_tq
from toolkit.records import StampedTransform

__all__ = ["TFBuffer"]


@dataclass
class _Edge:
    parent: str
    static: bool
    stamps: list[int] = field(default_factory=list)
    translations: list[NDArray[np.float64]] = field(default_factory=list)
    rotations: list[NDArray[np.float64]] = field(default_factory=list)


class TFBuffer:
    """Holds a session's transforms and answers ``T_target_source`` at any time.

    Args:
        max_extrapolation_ns: how far before the first or after the last sample of a dynamic edge a
            lookup may reach (the nearest sample is held); beyond it the lookup fails.
    """

    def __init__(self, max_extrapolation_ns: int = 100_000_000) -> None:
        self.max_extrapolation_ns = int(max_extrapolation_ns)
        self._edges: dict[str, _Edge] = {}
        self.reparented: list[str] = []

    # ------------------------------------------------------------------------------------------ filling
    def add(self, tf: StampedTransform, static: bool = False) -> None:
        """Insert one edge sample; samples may arrive in any order."""
        edge = self._edges.get(tf.child)
        if edge is None or edge.parent != tf.parent:
            if edge is not None:
                self.reparented.append(f"{tf.child}: parent changed from {edge.parent} to {tf.parent}")
            edge = _Edge(tf.parent, static)
            self._edges[tf.child] = edge
        if static:
            edge.static = True
            edge.stamps, edge.translations, edge.rotations = [tf.stamp_ns], [tf.translation], [tf.rotation_xyzw]
            return
        i = bisect.bisect_right(edge.stamps, tf.stamp_ns)
        if i > 0 and edge.stamps[i - 1] == tf.stamp_ns:  # same stamp again: the newer sample wins
            edge.translations[i - 1], edge.rotations[i - 1] = tf.translation, tf.rotation_xyzw
            return
        edge.stamps.insert(i, tf.stamp_ns)
        edge.translations.insert(i, tf.translation)
        edge.rotations.insert(i, tf.rotation_xyzw)

    def add_many(self, tfs: Iterable[StampedTransform], static: bool = False) -> None:
        """Insert several samples."""
        for tf in tfs:
            self.add(tf, static)

    # ------------------------------------------------------------------------------------------ queries
    @property
    def frames(self) -> set[str]:
        """Every frame named as parent or child."""
        out = set(self._edges)
        out.update(e.parent for e in self._edges.values())
        return out

    def edges(self) -> list[tuple[str, str, bool, int]]:
        """``(parent, child, static, samples)`` of every edge."""
        return [(e.parent, c, e.static, len(e.stamps)) for c, e in sorted(self._edges.items())]

    def time_range(self, child: str) -> tuple[int, int] | None:
        """First and last stamp of the edge into ``child``, or ``None`` for a static or absent edge."""
        e = self._edges.get(child)
        if e is None or e.static or not e.stamps:
            return None
        return e.stamps[0], e.stamps[-1]

    def max_gap_ns(self, child: str) -> int:
        """Longest interval between consecutive samples of the edge into ``child`` (0 if static)."""
        e = self._edges.get(child)
        if e is None or e.static or len(e.stamps) < 2:
            return 0
        return int(np.max(np.diff(e.stamps)))

    def _chain(self, frame: str) -> list[str]:
        chain = [frame]
        seen = {frame}
        while chain[-1] in self._edges:
            parent = self._edges[chain[-1]].parent
            if parent in seen:  # a loop would make lookups spin; stop at it
                break
            chain.append(parent)
            seen.add(parent)
        return chain

    def can_transform(self, target: str, source: str) -> bool:
        """Whether the two frames are connected in the tree (at some time)."""
        if target == source:
            return True
        return bool(set(self._chain(target)) & set(self._chain(source)))

    def _edge_at(self, child: str, stamp_ns: int, target: str, source: str) -> NDArray[np.float64]:
        e = self._edges[child]
        if e.static:
            return transform_from_tq(e.translations[0], e.rotations[0])
        stamps = e.stamps
        if stamp_ns <= stamps[0] or stamp_ns >= stamps[-1]:
            nearest = 0 if stamp_ns <= stamps[0] else len(stamps) - 1
            gap = abs(stamp_ns - stamps[nearest])
            if gap > self.max_extrapolation_ns:
                side = "before the first" if nearest == 0 else "after the last"
                raise TFError(
                    f"cannot transform {source} -> {target} at {stamp_ns} ns: {gap / 1e6:.1f} ms {side} "
                    f"transform {e.parent} -> {child} (limit {self.max_extrapolation_ns / 1e6:.1f} ms)"
                )
            return transform_from_tq(e.translations[nearest], e.rotations[nearest])
        i = bisect.bisect_right(stamps, stamp_ns)
        t0, t1 = stamps[i - 1], stamps[i]
        a = (stamp_ns - t0) / (t1 - t0)
        trans = (1 - a) * e.translations[i - 1] + a * e.translations[i]
        rot = slerp(e.rotations[i - 1], e.rotations[i], a)
        return transform_from_tq(trans, rot)

    def lookup(self, target: str, source: str, stamp_ns: int) -> NDArray[np.float64]:
        """``T_target_source`` ``(4, 4)`` at ``stamp_ns``: maps points of ``source`` into ``target``.

        Raises:
            TFError: the frames are unknown or not connected, or an edge on the path has no data
                within ``max_extrapolation_ns`` of ``stamp_ns``.
        """
        if target == source:
            return np.eye(4)
        up_t, up_s = self._chain(target), self._chain(source)
        common = next((f for f in up_s if f in set(up_t)), None)
        if common is None:
            known = ", ".join(sorted(self.frames)) or "none"
            raise TFError(
                f"cannot transform {source} -> {target}: the frames are not connected in the TF tree (known frames: {known})"
            )
        T_common_source = np.eye(4)
        for child in up_s[: up_s.index(common)]:  # walk source up to the common frame
            T_common_source = self._edge_at(child, stamp_ns, target, source) @ T_common_source
        T_common_target = np.eye(4)
        for child in up_t[: up_t.index(common)]:
            T_common_target = self._edge_at(child, stamp_ns, target, source) @ T_common_target
        return invert_transform(T_common_target) @ T_common_source
