"""Floor plans into walls, and furniture into rooms: placed against the walls (backs to the wall,
fronts into the room) without overlapping each other or blocking doorways; chairs in front of desks,
TVs on low cabinets or desks."""

from __future__ import annotations

import math

import numpy as np

from toolkit.sim.furniture import (
    FLOORS,
    RECIPES,
    WALL_PAINTS,
    Recipe,
    box,
    make_cabinet,
    make_chair,
    make_clutter,
    make_desk,
    make_tv,
    pick,
)
from toolkit.sim.scene import WALL_HEIGHT, WALL_THICK, Doorway, Material, Part, Room, SimObject

# Furniture of each room type: (label or "clutter", probability, extra). Placement order matters: big first.
ROOM_FURNITURE: dict[str, list[tuple[str, float]]] = {
    "living": [("sofa", 1.0), ("tv_bench", 0.9), ("chair", 0.6), ("cabinet", 0.5), ("sofa", 0.3), ("clutter", 0.8)],
    "bedroom": [("bed", 1.0), ("cabinet", 0.9), ("desk_set", 0.6), ("tv_bench", 0.3), ("clutter", 0.6)],
    "office": [
        ("desk_set", 1.0),
        ("desk_set", 0.9),
        ("desk_set", 0.5),
        ("cabinet", 0.9),
        ("cabinet", 0.4),
        ("sofa", 0.3),
        ("clutter", 0.7),
    ],
    "kitchen": [("cabinet", 1.0), ("cabinet", 0.9), ("desk_set", 0.6), ("chair", 0.5), ("clutter", 0.5)],
    "corridor": [("cabinet", 0.4), ("clutter", 0.5)],
}


def _walls_from_rooms(rooms: list[Room], doorways: list[Doorway]) -> list[tuple[int, float, float, float]]:
    """Merged wall segments ``(axis, value, a0, a1)``: axis 0 means the line x = value from y = a0 to a1."""
    lines: dict[tuple[int, float], list[tuple[float, float]]] = {}
    for r in rooms:
        for axis, value, a0, a1 in ((0, r.x0, r.y0, r.y1), (0, r.x1, r.y0, r.y1), (1, r.y0, r.x0, r.x1), (1, r.y1, r.x0, r.x1)):
            lines.setdefault((axis, round(value, 3)), []).append((a0, a1))
    segs = []
    for (axis, value), ivs in sorted(lines.items()):
        ivs.sort()
        merged: list[list[float]] = []
        for a0, a1 in ivs:
            if merged and a0 <= merged[-1][1] + 1e-6:
                merged[-1][1] = max(merged[-1][1], a1)
            else:
                merged.append([a0, a1])
        cuts = sorted(
            (d.at - d.width / 2, d.at + d.width / 2) for d in doorways if d.axis == axis and abs(d.value - value) < 1e-3
        )
        for a0, a1 in merged:
            pieces = [(a0, a1)]
            for c0, c1 in cuts:
                nxt = []
                for p0, p1 in pieces:
                    if c1 <= p0 or c0 >= p1:
                        nxt.append((p0, p1))
                        continue
                    if c0 > p0:
                        nxt.append((p0, c0))
                    if c1 < p1:
                        nxt.append((c1, p1))
                pieces = nxt
            segs += [(axis, value, p0, p1) for p0, p1 in pieces if p1 - p0 > 1e-3]
    return segs


def _structure(
    rng: np.random.Generator, rooms: list[Room], doorways: list[Doorway]
) -> tuple[list[Part], list[Material], tuple[float, float, float, float]]:
    mats = [
        Material(pick(rng, WALL_PAINTS), "noise", 2.0, 0.05, 0.0),
        Material(pick(rng, FLOORS), "tiles" if rng.random() < 0.5 else "wood", float(rng.uniform(0.4, 0.8)), 0.25, 0.01),
        Material((0.92, 0.92, 0.9), "plain", 2.0, 0.02, 0.0),
        Material((0.95, 0.95, 0.93), "plain", 1.0, 0.02, 0.0),  # door frames
    ]
    parts = []
    for axis, value, a0, a1 in _walls_from_rooms(rooms, doorways):
        length = a1 - a0 + WALL_THICK
        mid = (a0 + a1) / 2
        if axis == 0:
            parts.append(box((value, mid, WALL_HEIGHT / 2), (WALL_THICK, length, WALL_HEIGHT), 0))
        else:
            parts.append(box((mid, value, WALL_HEIGHT / 2), (length, WALL_THICK, WALL_HEIGHT), 0))
    for d in doorways:  # a lintel over every doorway
        h = 2.05
        if d.axis == 0:
            parts.append(box((d.value, d.at, (h + WALL_HEIGHT) / 2), (WALL_THICK, d.width, WALL_HEIGHT - h), 3))
        else:
            parts.append(box((d.at, d.value, (h + WALL_HEIGHT) / 2), (d.width, WALL_THICK, WALL_HEIGHT - h), 3))
    x0 = min(r.x0 for r in rooms)
    y0 = min(r.y0 for r in rooms)
    x1 = max(r.x1 for r in rooms)
    y1 = max(r.y1 for r in rooms)
    cx, cy, sx, sy = (x0 + x1) / 2, (y0 + y1) / 2, x1 - x0 + 1, y1 - y0 + 1
    parts.append(box((cx, cy, -0.05), (sx, sy, 0.1), 1))
    parts.append(box((cx, cy, WALL_HEIGHT + 0.05), (sx, sy, 0.1), 2))
    return parts, mats, (x0, y0, x1, y1)


def _seg_rect_overlap(poly: np.ndarray, rect: tuple[float, float, float, float]) -> bool:
    """Whether convex ``poly`` (4, 2) overlaps the axis-aligned ``rect`` (separating axis test)."""
    rx0, ry0, rx1, ry1 = rect
    rpoly = np.array([[rx0, ry0], [rx1, ry0], [rx1, ry1], [rx0, ry1]])
    return _polys_overlap(poly, rpoly)


def _polys_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    for poly in (a, b):
        for i in range(len(poly)):
            e = poly[(i + 1) % len(poly)] - poly[i]
            n = np.array([-e[1], e[0]])
            pa, pb = a @ n, b @ n
            if pa.max() <= pb.min() or pb.max() <= pa.min():
                return False
    return True


class _Placer:
    """Places furniture against the walls of one room without collisions."""

    def __init__(self, rng: np.random.Generator, room: Room, room_index: int, doorways: list[Doorway], placed: list[SimObject]):
        self.rng = rng
        self.room = room
        self.index = room_index
        self.placed = placed
        self.keep_free: list[tuple[float, float, float, float]] = []
        for d in doorways:
            if room_index in d.rooms:
                x, y = d.xy
                r = d.width / 2 + 0.35
                self.keep_free.append((x - r, y - r, x + r, y + r))
        cx, cy = room.centre
        self.keep_free.append((cx - 0.45, cy - 0.45, cx + 0.45, cy + 0.45))  # the robot turns here

    def fits(self, obj: SimObject, ignore: tuple[int, ...] = ()) -> bool:
        fp = obj.footprint()
        if not all(self.room.contains(float(x), float(y), WALL_THICK / 2 - 1e-6) for x, y in fp):
            return False
        if any(_seg_rect_overlap(fp, r) for r in self.keep_free):
            return False
        grown = obj.footprint(0.06)
        return not any(o.id not in ignore and o.z0 == 0 and _polys_overlap(grown, o.footprint()) for o in self.placed)

    def against_wall(self, recipe: Recipe, oid: int, label: str | None) -> SimObject | None:
        (w, d, h), parts, mats = recipe
        r = self.room
        for _ in range(60):
            side = int(self.rng.integers(4))  # 0: south wall (face +y), 1: north, 2: west (face +x), 3: east
            gap = WALL_THICK / 2 + 0.02
            if side in (0, 1):
                span = r.x1 - r.x0 - 2 * gap - w
                if span <= 0:
                    continue
                x = r.x0 + gap + w / 2 + self.rng.uniform(0, span)
                y = r.y0 + gap + d / 2 if side == 0 else r.y1 - gap - d / 2
                yaw = 0.0 if side == 0 else math.pi
            else:
                span = r.y1 - r.y0 - 2 * gap - w
                if span <= 0:
                    continue
                y = r.y0 + gap + w / 2 + self.rng.uniform(0, span)
                x = r.x0 + gap + d / 2 if side == 2 else r.x1 - gap - d / 2
                yaw = -math.pi / 2 if side == 2 else math.pi / 2
            obj = SimObject(oid, label, (x, y), 0.0, yaw, (w, d, h), tuple(parts), tuple(mats), self.index)
            if self.fits(obj):
                return obj
        return None

    def free_standing(self, recipe: Recipe, oid: int, label: str | None) -> SimObject | None:
        (w, d, h), parts, mats = recipe
        r = self.room
        for _ in range(60):
            x = self.rng.uniform(r.x0 + 0.3, r.x1 - 0.3)
            y = self.rng.uniform(r.y0 + 0.3, r.y1 - 0.3)
            obj = SimObject(
                oid,
                label,
                (x, y),
                0.0,
                float(self.rng.uniform(-math.pi, math.pi)),
                (w, d, h),
                tuple(parts),
                tuple(mats),
                self.index,
            )
            if self.fits(obj):
                return obj
        return None

    def in_front_of(self, host: SimObject, recipe: Recipe, oid: int, label: str | None) -> SimObject | None:
        (w, d, h), parts, mats = recipe
        for _ in range(20):
            along = self.rng.uniform(-0.25, 0.25) * max(0.0, host.size[0] - w)
            out = host.size[1] / 2 + d / 2 - self.rng.uniform(0.05, 0.2)
            c, s = math.cos(host.yaw), math.sin(host.yaw)
            x = host.xy[0] + c * along - s * out
            y = host.xy[1] + s * along + c * out
            yaw = host.yaw + math.pi + self.rng.uniform(-0.35, 0.35)
            obj = SimObject(oid, label, (x, y), 0.0, yaw, (w, d, h), tuple(parts), tuple(mats), self.index)
            if self.fits(obj, ignore=(host.id,)):
                return obj
        return None

    def on_top_of(self, host: SimObject, recipe: Recipe, oid: int, label: str | None, back: bool) -> SimObject:
        (w, d, h), parts, mats = recipe
        c, s = math.cos(host.yaw), math.sin(host.yaw)
        off = -host.size[1] / 2 + d / 2 + 0.05 if back else 0.0
        along = self.rng.uniform(-0.2, 0.2) * max(0.0, host.size[0] - w)
        x = host.xy[0] + c * along - s * off
        y = host.xy[1] + s * along + c * off
        return SimObject(oid, label, (x, y), host.z0 + host.size[2], host.yaw, (w, d, h), tuple(parts), tuple(mats), self.index)


def _furnish(rng: np.random.Generator, rooms: list[Room], doorways: list[Doorway]) -> list[SimObject]:
    objects: list[SimObject] = []
    for ri, room in enumerate(rooms):
        placer = _Placer(rng, room, ri, doorways, objects)
        for item, prob in ROOM_FURNITURE[room.kind]:
            if rng.random() > prob:
                continue
            oid = len(objects) + 1
            if item == "tv_bench":
                bench = placer.against_wall(make_cabinet(rng, low=True), oid, "cabinet")
                if bench is not None:
                    objects.append(bench)
                    objects.append(placer.on_top_of(bench, make_tv(rng), oid + 1, "tv", back=False))
            elif item == "desk_set":
                desk = placer.against_wall(make_desk(rng), oid, "desk")
                if desk is None:
                    continue
                objects.append(desk)
                if rng.random() < 0.5:
                    objects.append(placer.on_top_of(desk, make_tv(rng, monitor=True), len(objects) + 1, "tv", back=True))
                if rng.random() < 0.85:
                    chair = placer.in_front_of(desk, make_chair(rng), len(objects) + 1, "chair")
                    if chair is not None:
                        objects.append(chair)
            elif item == "clutter":
                obj = placer.against_wall(make_clutter(rng), oid, None)
                if obj is not None:
                    objects.append(obj)
            elif item == "chair" and rng.random() < 0.5:
                obj = placer.free_standing(make_chair(rng), oid, "chair")
                if obj is not None:
                    objects.append(obj)
            else:
                obj = placer.against_wall(RECIPES[item](rng), oid, item)
                if obj is not None:
                    objects.append(obj)
    return objects
