"""Indoor worlds for the simulator: floor plans of rooms and doorways, furnished with labelled objects.

A world is a set of axis-aligned rooms on a plan; the walls between them are merged and cut by
doorways. Each room has a type (living, bedroom, office, kitchen, corridor) whose furniture is placed
against the walls (backs to the wall, fronts into the room) without overlapping each other or
blocking doorways; chairs go in front of desks, TVs stand on low cabinets or desks. Every object is
built from parts (boxes and cylinders) with class-typical proportions and randomised, class-typical
materials, so the detector has to learn shapes and not one colour.

Objects live in their own frame: ``x`` to the right along the object's width, ``y`` to its front,
``z`` up from its base; ``yaw`` turns that frame into the map. Named worlds (:data:`WORLD_NAMES`)
have a fixed plan and furniture; ``random`` draws a new plan from the seed. Everything is
deterministic for a given name and seed.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import numpy as np

from toolkit.errors import UsageError

__all__ = [
    "CLASSES",
    "WORLD_NAMES",
    "Material",
    "Part",
    "Room",
    "SimObject",
    "World",
    "make_world",
]

CLASSES = ("sofa", "chair", "desk", "cabinet", "bed", "tv")
"""The labelled classes, in the order of their ids (1-based in datasets; 0 is the background)."""

WORLD_NAMES = ("apartment", "lab")

WALL_HEIGHT = 2.6
WALL_THICK = 0.1
DOOR_WIDTH = 0.95


@dataclass(frozen=True)
class Material:
    """How a surface looks to the color camera and behaves for the depth camera.

    Attributes:
        rgb: base colour, linear 0..1.
        texture: ``plain``, ``noise``, ``wood``, ``fabric``, ``tiles``, ``screen`` or ``metal``.
        scale_m: size of one texture tile in metres.
        contrast: texture amplitude (0 = flat colour).
        dropout: 0..1, how readily the time-of-flight camera loses this surface (dark, shiny).
    """

    rgb: tuple[float, float, float]
    texture: str = "noise"
    scale_m: float = 1.0
    contrast: float = 0.15
    dropout: float = 0.0


@dataclass(frozen=True)
class Part:
    """A box or an upright cylinder in its owner's frame (object frame, or map for structure).

    ``size`` is ``(sx, sy, sz)``; a cylinder has diameter ``sx`` (``sy`` ignored) and height ``sz``.
    ``centre`` is the centre of the part.
    """

    kind: str
    centre: tuple[float, float, float]
    size: tuple[float, float, float]
    material: int


@dataclass(frozen=True)
class SimObject:
    """One object of the world.

    Attributes:
        id: 1-based id, unique in the world (0 is structure: walls, floor, ceiling).
        label: one of :data:`CLASSES`, or ``None`` for unlabelled clutter.
        xy: centre of the footprint in the map, metres.
        z0: height of the object's base (0 on the floor; a TV on a cabinet stands higher).
        yaw: rotation of the object frame in the map, radians.
        size: footprint and height ``(width, depth, height)`` in metres.
        parts: the geometry, in the object frame.
        materials: the parts' materials (``Part.material`` indexes this).
        room: index of the room it stands in.
    """

    id: int
    label: str | None
    xy: tuple[float, float]
    z0: float
    yaw: float
    size: tuple[float, float, float]
    parts: tuple[Part, ...]
    materials: tuple[Material, ...]
    room: int

    def footprint(self, margin: float = 0.0) -> np.ndarray:
        """The four footprint corners ``(4, 2)`` in the map, grown by ``margin``."""
        w, d = self.size[0] / 2 + margin, self.size[1] / 2 + margin
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        local = np.array([[-w, -d], [w, -d], [w, d], [-w, d]])
        return local @ np.array([[c, s], [-s, c]]) + np.array(self.xy)

    def as_dict(self) -> dict[str, object]:
        """Ground-truth record (see the truth schema in :mod:`toolkit.sim.truth`)."""
        return {
            "id": self.id,
            "label": self.label,
            "centre": [round(self.xy[0], 4), round(self.xy[1], 4), round(self.z0 + self.size[2] / 2, 4)],
            "size": [round(v, 4) for v in self.size],
            "yaw": round(self.yaw, 5),
            "footprint": [[round(float(a), 4), round(float(b), 4)] for a, b in self.footprint()],
            "room": self.room,
        }


@dataclass(frozen=True)
class Room:
    """An axis-aligned room ``(x0, y0, x1, y1)`` in metres."""

    name: str
    kind: str
    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def centre(self) -> tuple[float, float]:
        return ((self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2)

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        return self.x0 + margin <= x <= self.x1 - margin and self.y0 + margin <= y <= self.y1 - margin


@dataclass(frozen=True)
class Doorway:
    """A gap of ``width`` in the wall line ``axis = value`` (``axis`` 0: x = value, 1: y = value) at ``at``."""

    axis: int
    value: float
    at: float
    width: float
    rooms: tuple[int, int]

    @property
    def xy(self) -> tuple[float, float]:
        return (self.value, self.at) if self.axis == 0 else (self.at, self.value)


@dataclass(frozen=True)
class World:
    """A furnished floor plan."""

    name: str
    seed: int
    rooms: tuple[Room, ...]
    doorways: tuple[Doorway, ...]
    walls: tuple[Part, ...]
    structure_materials: tuple[Material, ...]
    objects: tuple[SimObject, ...]
    bounds: tuple[float, float, float, float]
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    notes: tuple[str, ...] = field(default=())

    def labelled(self) -> list[SimObject]:
        return [o for o in self.objects if o.label is not None]

    def as_dict(self) -> dict[str, object]:
        """Ground-truth description of the world (rooms, doorways, walls, objects)."""
        return {
            "name": self.name,
            "seed": self.seed,
            "bounds": [round(v, 4) for v in self.bounds],
            "rooms": [
                {"name": r.name, "kind": r.kind, "rect": [round(v, 4) for v in (r.x0, r.y0, r.x1, r.y1)]} for r in self.rooms
            ],
            "doorways": [{"xy": [round(v, 4) for v in d.xy], "width": d.width, "rooms": list(d.rooms)} for d in self.doorways],
            "walls": [
                {"centre": [round(v, 4) for v in w.centre[:2]], "size": [round(v, 4) for v in w.size[:2]]}
                for w in self.walls
                if w.size[2] == WALL_HEIGHT and w.material == 0  # walls, not lintels, floor or ceiling
            ],
            "objects": [o.as_dict() for o in self.objects],
        }


# ----------------------------------------------------------------------------------------- palettes
def _jitter(rng: np.random.Generator, rgb: tuple[float, float, float], amount: float = 0.08) -> tuple[float, float, float]:
    c = np.clip(np.array(rgb) * (1 + rng.uniform(-amount, amount, 3)) + rng.uniform(-amount / 3, amount / 3), 0.02, 0.98)
    return (float(c[0]), float(c[1]), float(c[2]))


def _pick(rng: np.random.Generator, palette: list[tuple[float, float, float]]) -> tuple[float, float, float]:
    return _jitter(rng, palette[int(rng.integers(len(palette)))])


FABRICS = [(0.35, 0.36, 0.38), (0.16, 0.22, 0.45), (0.45, 0.30, 0.20), (0.22, 0.38, 0.25), (0.70, 0.62, 0.48), (0.55, 0.12, 0.12)]
WOODS = [(0.55, 0.36, 0.20), (0.72, 0.55, 0.36), (0.35, 0.22, 0.12), (0.80, 0.70, 0.52)]
LAMINATES = [(0.85, 0.85, 0.82), (0.25, 0.25, 0.27), (0.60, 0.62, 0.66), (0.72, 0.55, 0.36)]
METALS = [(0.55, 0.56, 0.58), (0.12, 0.12, 0.13), (0.75, 0.76, 0.78)]
PLASTICS = [(0.85, 0.85, 0.85), (0.10, 0.10, 0.10), (0.75, 0.25, 0.15), (0.20, 0.40, 0.65), (0.30, 0.55, 0.35)]
LINENS = [(0.90, 0.90, 0.88), (0.85, 0.80, 0.70), (0.70, 0.78, 0.88)]
WALL_PAINTS = [(0.86, 0.84, 0.78), (0.78, 0.82, 0.84), (0.88, 0.80, 0.70), (0.75, 0.80, 0.72), (0.90, 0.90, 0.90)]
FLOORS = [(0.55, 0.40, 0.26), (0.62, 0.60, 0.56), (0.40, 0.42, 0.45), (0.70, 0.58, 0.42)]


def _fabric(rng: np.random.Generator, rgb: tuple[float, float, float] | None = None) -> Material:
    c = rgb or _pick(rng, FABRICS)
    dark = 1.0 - float(np.mean(c))
    return Material(c, "fabric", float(rng.uniform(0.25, 0.5)), float(rng.uniform(0.12, 0.25)), 0.35 * max(0.0, dark - 0.5))


def _wood(rng: np.random.Generator) -> Material:
    return Material(_pick(rng, WOODS), "wood", float(rng.uniform(0.6, 1.2)), float(rng.uniform(0.18, 0.3)), 0.0)


def _laminate(rng: np.random.Generator) -> Material:
    c = _pick(rng, LAMINATES)
    return Material(c, "noise", 1.0, 0.06, 0.2 if np.mean(c) < 0.3 else 0.0)


def _metal(rng: np.random.Generator) -> Material:
    return Material(_pick(rng, METALS), "metal", 0.5, 0.12, 0.35)


def _plastic(rng: np.random.Generator) -> Material:
    c = _pick(rng, PLASTICS)
    return Material(c, "noise", 0.5, 0.05, 0.25 if np.mean(c) < 0.2 else 0.05)


# ----------------------------------------------------------------------------------------- objects
def _box(c: tuple[float, float, float], s: tuple[float, float, float], m: int) -> Part:
    return Part("box", c, s, m)


def _cyl(c: tuple[float, float, float], d: float, h: float, m: int) -> Part:
    return Part("cylinder", c, (d, d, h), m)


def _legs(w: float, d: float, h: float, t: float, m: int, inset: float, round_legs: bool = False) -> list[Part]:
    out = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            c = (sx * (w / 2 - inset - t / 2), sy * (d / 2 - inset - t / 2), h / 2)
            out.append(_cyl(c, t, h, m) if round_legs else _box(c, (t, t, h), m))
    return out


Recipe = tuple[tuple[float, float, float], list[Part], list[Material]]


def make_sofa(rng: np.random.Generator) -> Recipe:
    w, d, h = rng.uniform(1.5, 2.2), rng.uniform(0.8, 0.95), rng.uniform(0.75, 0.9)
    cover = _fabric(rng)
    cushion = Material(_jitter(rng, cover.rgb, 0.05), "fabric", cover.scale_m, cover.contrast * 1.2, cover.dropout)
    feet = _wood(rng) if rng.random() < 0.5 else _metal(rng)
    mats = [cover, cushion, feet]
    arm_w, back_d, foot_h = rng.uniform(0.12, 0.22), rng.uniform(0.16, 0.24), 0.06
    arm_h = rng.uniform(0.55, 0.65)
    seat_top = rng.uniform(0.42, 0.47)
    parts = [_box((0, 0, foot_h + (seat_top - 0.16 - foot_h) / 2), (w, d, seat_top - 0.16 - foot_h), 0)]
    parts.append(_box((0, -d / 2 + back_d / 2, foot_h + (h - foot_h) / 2), (w, back_d, h - foot_h), 0))
    for sx in (-1, 1):
        parts.append(_box((sx * (w / 2 - arm_w / 2), 0, foot_h + (arm_h - foot_h) / 2), (arm_w, d, arm_h - foot_h), 0))
    n = 2 if w < 1.8 else 3
    inner = w - 2 * arm_w
    cw = inner / n
    for i in range(n):
        x = -inner / 2 + cw * (i + 0.5)
        parts.append(_box((x, back_d / 2, seat_top - 0.08), (cw - 0.015, d - back_d - 0.01, 0.16), 1))
        parts.append(
            _box((x, -d / 2 + back_d + 0.06, seat_top + (h - seat_top) * 0.45), (cw - 0.02, 0.12, (h - seat_top) * 0.8), 1)
        )
    parts += _legs(w, d, foot_h, 0.05, 2, 0.04, round_legs=True)
    return (w, d, h), parts, mats


def make_chair(rng: np.random.Generator) -> Recipe:
    w = rng.uniform(0.42, 0.52)
    d = w * rng.uniform(0.95, 1.1)
    seat_h = rng.uniform(0.43, 0.48)
    h = seat_h + rng.uniform(0.38, 0.5)
    frame = _wood(rng) if rng.random() < 0.5 else _metal(rng)
    seat = _fabric(rng) if rng.random() < 0.5 else _plastic(rng)
    mats = [frame, seat]
    t = rng.uniform(0.03, 0.045)
    parts = _legs(w, d, seat_h - 0.04, t, 0, 0.01, round_legs=frame.texture == "metal")
    parts.append(_box((0, 0, seat_h - 0.02), (w, d, 0.05), 1))
    back_h = h - seat_h
    parts.append(_box((0, -d / 2 + 0.025, seat_h + back_h * 0.6), (w, 0.035, back_h * 0.8), 1))
    for sx in (-1, 1):
        parts.append(_box((sx * (w / 2 - t / 2 - 0.01), -d / 2 + 0.025, seat_h + back_h / 2), (t, t, back_h), 0))
    return (w, d, h), parts, mats


def make_desk(rng: np.random.Generator) -> Recipe:
    w, d, h = rng.uniform(1.0, 1.6), rng.uniform(0.6, 0.8), rng.uniform(0.72, 0.76)
    top = _wood(rng) if rng.random() < 0.6 else _laminate(rng)
    legs = _metal(rng) if rng.random() < 0.6 else _wood(rng)
    drawer = _laminate(rng)
    handle = _metal(rng)
    mats = [top, legs, drawer, handle]
    parts = [_box((0, 0, h - 0.015), (w, d, 0.03), 0)]
    if rng.random() < 0.5:
        parts += _legs(w, d, h - 0.03, 0.05, 1, 0.03)
    else:
        for sx in (-1, 1):
            parts.append(_box((sx * (w / 2 - 0.03), 0, (h - 0.03) / 2), (0.03, d - 0.06, h - 0.03), 1))
    if rng.random() < 0.6:  # a drawer unit under one end
        side = 1 if rng.random() < 0.5 else -1
        uw = 0.4
        x = side * (w / 2 - 0.08 - uw / 2)
        parts.append(_box((x, 0.0, (h - 0.05) / 2 + 0.02), (uw, d - 0.12, h - 0.09), 2))
        for k in range(3):
            z = 0.12 + k * (h - 0.2) / 3 + (h - 0.2) / 6
            parts.append(_box((x, (d - 0.12) / 2 + 0.01, z), (0.12, 0.025, 0.02), 3))
    return (w, d, h), parts, mats


def make_cabinet(rng: np.random.Generator, low: bool = False) -> Recipe:
    if low:
        w, d, h = rng.uniform(1.1, 1.6), rng.uniform(0.38, 0.5), rng.uniform(0.42, 0.58)
    else:
        w, d, h = rng.uniform(0.6, 1.2), rng.uniform(0.4, 0.6), rng.uniform(0.9, 1.9)
    body = _wood(rng) if rng.random() < 0.5 else _laminate(rng)
    door = Material(_jitter(rng, body.rgb, 0.12), body.texture, body.scale_m, body.contrast, body.dropout)
    handle = _metal(rng)
    plinth = Material(tuple(0.5 * v for v in body.rgb), "plain", 1.0, 0.03, 0.1)  # type: ignore[arg-type]
    mats = [body, door, handle, plinth]
    parts = [_box((0, 0, 0.05), (w - 0.04, d - 0.04, 0.1), 3), _box((0, -0.01, 0.1 + (h - 0.1) / 2), (w, d - 0.02, h - 0.1), 0)]
    n = 2 if w > 0.7 else 1
    if low:
        n = 3 if w > 1.3 else 2
    dw = (w - 0.04) / n
    for i in range(n):
        x = -w / 2 + 0.02 + dw * (i + 0.5)
        parts.append(_box((x, d / 2 - 0.005, 0.1 + (h - 0.1) / 2), (dw - 0.012, 0.02, h - 0.14), 1))
        hx = x + (dw / 2 - 0.06) * (1 if i % 2 == 0 and n > 1 else -1)
        hz = 0.1 + (h - 0.1) * (0.8 if low else 0.5)
        parts.append(_box((hx, d / 2 + 0.015, hz), (0.02, 0.03, min(0.15, h * 0.15)), 2))
    return (w, d, h), parts, mats


def make_bed(rng: np.random.Generator) -> Recipe:
    w, d = rng.uniform(1.0, 1.8), rng.uniform(1.95, 2.15)
    frame_h, matt = rng.uniform(0.25, 0.35), rng.uniform(0.18, 0.24)
    head_h = rng.uniform(0.85, 1.15)
    frame = _wood(rng) if rng.random() < 0.6 else _fabric(rng)
    linen = Material(_pick(rng, LINENS), "fabric", 0.3, 0.06, 0.0)
    blanket = _fabric(rng)
    pillow = Material(_pick(rng, LINENS), "fabric", 0.25, 0.05, 0.0)
    mats = [frame, linen, blanket, pillow]
    parts = [_box((0, 0, frame_h / 2), (w, d, frame_h), 0)]
    parts.append(_box((0, 0.01, frame_h + matt / 2), (w - 0.04, d - 0.06, matt), 1))
    top = frame_h + matt
    parts.append(_box((0, d * 0.15, top + 0.03), (w + 0.02, d * 0.62, 0.06), 2))
    parts.append(_box((0, d * 0.15 + d * 0.31, (top + 0.06) / 2 + 0.02), (w + 0.02, 0.03, top + 0.02), 2))  # blanket overhang
    parts.append(_box((0, -d / 2 + 0.03, head_h / 2), (w + 0.04, 0.06, head_h), 0))
    n = 1 if w < 1.3 else 2
    for i in range(n):
        x = -w / 2 + (w / n) * (i + 0.5)
        parts.append(_box((x, -d / 2 + 0.28, top + 0.06), (min(0.6, w / n - 0.1), 0.35, 0.12), 3))
    return (w, d, head_h), parts, mats


def make_tv(rng: np.random.Generator, monitor: bool = False) -> Recipe:
    w = rng.uniform(0.5, 0.7) if monitor else rng.uniform(0.9, 1.4)
    sh = w * 9 / 16
    bezel = Material(_pick(rng, [(0.08, 0.08, 0.09), (0.18, 0.18, 0.2), (0.6, 0.6, 0.62)]), "plain", 1.0, 0.03, 0.3)
    screen_on = rng.random() < 0.35
    screen = (
        Material(_pick(rng, [(0.25, 0.35, 0.6), (0.5, 0.45, 0.3), (0.3, 0.55, 0.4)]), "noise", 0.3, 0.5, 0.5)
        if screen_on
        else Material((0.02, 0.02, 0.025), "screen", 1.0, 0.05, 0.8)
    )
    stand = Material(_pick(rng, METALS), "metal", 0.5, 0.1, 0.4)
    mats = [bezel, screen, stand]
    stand_h = rng.uniform(0.08, 0.14) if monitor else rng.uniform(0.06, 0.1)
    d_stand = rng.uniform(0.16, 0.22) if monitor else rng.uniform(0.22, 0.3)
    t = 0.03 if monitor else rng.uniform(0.04, 0.07)
    z_c = stand_h + sh / 2 + 0.02
    parts = [
        _box((0, 0, 0.01), (w * (0.35 if monitor else 0.5), d_stand, 0.02), 2),
        _box((0, -0.01, stand_h / 2 + 0.02), (0.05, 0.03, stand_h + 0.04), 2),
        _box((0, 0, z_c), (w, t, sh + 0.03), 0),
        _box((0, t / 2 + 0.002, z_c + 0.003), (w - 0.03, 0.004, sh - 0.01), 1),
    ]
    return (w, max(d_stand, t), z_c + sh / 2 + 0.015), parts, mats


def make_clutter(rng: np.random.Generator) -> Recipe:
    kind = int(rng.integers(3))
    if kind == 0:  # a plant in a pot
        d = rng.uniform(0.25, 0.4)
        pot = _plastic(rng)
        leaves = Material(_jitter(rng, (0.15, 0.40, 0.12)), "fabric", 0.15, 0.4, 0.1)
        h = rng.uniform(0.7, 1.3)
        parts = [_cyl((0, 0, 0.15), d, 0.3, 0), _cyl((0, 0, 0.3 + (h - 0.3) / 2), d * 1.6, h - 0.3, 1)]
        return (d * 1.6, d * 1.6, h), parts, [pot, leaves]
    if kind == 1:  # cardboard boxes
        c = Material(_jitter(rng, (0.62, 0.46, 0.28)), "noise", 0.4, 0.1, 0.0)
        w, dd = rng.uniform(0.3, 0.6), rng.uniform(0.3, 0.5)
        h1 = rng.uniform(0.25, 0.45)
        parts = [_box((0, 0, h1 / 2), (w, dd, h1), 0), _box((0.02, -0.01, h1 + 0.12), (w * 0.7, dd * 0.7, 0.24), 0)]
        return (w, dd, h1 + 0.24), parts, [c]
    d = rng.uniform(0.28, 0.38)  # a bin
    h = rng.uniform(0.4, 0.65)
    return (d, d, h), [_cyl((0, 0, h / 2), d, h, 0)], [_plastic(rng)]


RECIPES = {"sofa": make_sofa, "chair": make_chair, "desk": make_desk, "cabinet": make_cabinet, "bed": make_bed, "tv": make_tv}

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


# ----------------------------------------------------------------------------------------- layout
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
        Material(_pick(rng, WALL_PAINTS), "noise", 2.0, 0.05, 0.0),
        Material(_pick(rng, FLOORS), "tiles" if rng.random() < 0.5 else "wood", float(rng.uniform(0.4, 0.8)), 0.25, 0.01),
        Material((0.92, 0.92, 0.9), "plain", 2.0, 0.02, 0.0),
        Material((0.95, 0.95, 0.93), "plain", 1.0, 0.02, 0.0),  # door frames
    ]
    parts = []
    for axis, value, a0, a1 in _walls_from_rooms(rooms, doorways):
        length = a1 - a0 + WALL_THICK
        mid = (a0 + a1) / 2
        if axis == 0:
            parts.append(_box((value, mid, WALL_HEIGHT / 2), (WALL_THICK, length, WALL_HEIGHT), 0))
        else:
            parts.append(_box((mid, value, WALL_HEIGHT / 2), (length, WALL_THICK, WALL_HEIGHT), 0))
    for d in doorways:  # a lintel over every doorway
        h = 2.05
        if d.axis == 0:
            parts.append(_box((d.value, d.at, (h + WALL_HEIGHT) / 2), (WALL_THICK, d.width, WALL_HEIGHT - h), 3))
        else:
            parts.append(_box((d.at, d.value, (h + WALL_HEIGHT) / 2), (d.width, WALL_THICK, WALL_HEIGHT - h), 3))
    x0 = min(r.x0 for r in rooms)
    y0 = min(r.y0 for r in rooms)
    x1 = max(r.x1 for r in rooms)
    y1 = max(r.y1 for r in rooms)
    cx, cy, sx, sy = (x0 + x1) / 2, (y0 + y1) / 2, x1 - x0 + 1, y1 - y0 + 1
    parts.append(_box((cx, cy, -0.05), (sx, sy, 0.1), 1))
    parts.append(_box((cx, cy, WALL_HEIGHT + 0.05), (sx, sy, 0.1), 2))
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


# ----------------------------------------------------------------------------------------- worlds
def _named_layout(name: str) -> tuple[list[Room], list[Doorway]]:
    if name == "apartment":
        rooms = [
            Room("living room", "living", 0.0, 0.0, 5.5, 4.5),
            Room("hall", "corridor", 5.5, 0.0, 7.3, 4.5),
            Room("bedroom", "bedroom", 7.3, 0.0, 11.5, 4.5),
            Room("kitchen", "kitchen", 0.0, 4.5, 4.0, 7.8),
            Room("study", "office", 5.5, 4.5, 9.5, 7.8),
        ]
        doors = [
            Doorway(0, 5.5, 2.6, DOOR_WIDTH, (0, 1)),
            Doorway(0, 7.3, 1.4, DOOR_WIDTH, (1, 2)),
            Doorway(1, 4.5, 1.8, DOOR_WIDTH + 0.3, (0, 3)),
            Doorway(1, 4.5, 6.4, DOOR_WIDTH, (1, 4)),
        ]
        return rooms, doors
    if name == "lab":
        rooms = [
            Room("lab", "office", 0.0, 0.0, 8.0, 6.0),
            Room("corridor", "corridor", 0.0, 6.0, 12.0, 7.8),
            Room("office", "office", 8.0, 0.0, 12.0, 6.0),
            Room("lounge", "living", 4.0, 7.8, 9.0, 11.5),
        ]
        doors = [
            Doorway(1, 6.0, 2.0, DOOR_WIDTH, (0, 1)),
            Doorway(1, 6.0, 10.0, DOOR_WIDTH, (2, 1)),
            Doorway(0, 8.0, 3.0, DOOR_WIDTH, (0, 2)),
            Doorway(1, 7.8, 6.5, DOOR_WIDTH + 0.4, (1, 3)),
        ]
        return rooms, doors
    raise UsageError(f"unknown world {name!r}; choose one of {', '.join((*WORLD_NAMES, 'random'))}")


def _random_layout(rng: np.random.Generator) -> tuple[list[Room], list[Doorway]]:
    """Rooms on a ``rows x cols`` grid of random sizes, joined by doorways along a spanning tree (plus extras)."""
    rows, cols = int(rng.integers(1, 3)), int(rng.integers(2, 4))
    widths = rng.uniform(3.4, 5.5, cols)
    heights = rng.uniform(3.2, 5.0, rows)
    xs = np.concatenate([[0.0], np.cumsum(widths)])
    ys = np.concatenate([[0.0], np.cumsum(heights)])
    kinds = ["living", "bedroom", "office", "kitchen"]
    rooms: list[Room] = []
    for r in range(rows):
        for c in range(cols):
            kind = kinds[int(rng.integers(len(kinds)))]
            rooms.append(Room(f"room {len(rooms) + 1}", kind, float(xs[c]), float(ys[r]), float(xs[c + 1]), float(ys[r + 1])))
    # Doorways: a random spanning tree over grid neighbours, plus each remaining edge with p = 0.3.
    edges = []
    for r in range(rows):
        for c in range(cols):
            i = r * cols + c
            if c + 1 < cols:
                edges.append((i, i + 1))
            if r + 1 < rows:
                edges.append((i, i + cols))
    order = rng.permutation(len(edges))
    parent = list(range(len(rooms)))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    doors = []
    for k in order:
        a, b = edges[int(k)]
        joined = find(a) != find(b)
        if joined or rng.random() < 0.3:
            parent[find(a)] = find(b)
            ra, rb = rooms[a], rooms[b]
            if abs(ra.x1 - rb.x0) < 1e-6:  # side by side: wall x = ra.x1
                lo, hi = max(ra.y0, rb.y0), min(ra.y1, rb.y1)
                doors.append(Doorway(0, ra.x1, float(rng.uniform(lo + 0.8, hi - 0.8)), DOOR_WIDTH, (a, b)))
            else:
                lo, hi = max(ra.x0, rb.x0), min(ra.x1, rb.x1)
                doors.append(Doorway(1, ra.y1, float(rng.uniform(lo + 0.8, hi - 0.8)), DOOR_WIDTH, (a, b)))
    return rooms, doors


def _name_seed(name: str) -> int:
    return int.from_bytes(hashlib.sha256(name.encode()).digest()[:4], "little")


def make_world(name: str = "apartment", seed: int = 0) -> World:
    """Build a world.

    Args:
        name: one of :data:`WORLD_NAMES` (fixed plan and furniture, whatever the seed) or ``random``
            (plan, furniture and appearance drawn from ``seed``).
        seed: the random world's seed.

    Raises:
        UsageError: unknown name.
    """
    if name == "random":
        rng = np.random.default_rng([_name_seed("random"), seed])
        rooms, doors = _random_layout(rng)
        world_seed = seed
    else:
        rooms, doors = _named_layout(name)
        rng = np.random.default_rng(_name_seed(name))
        world_seed = 0
    walls, smats, bounds = _structure(rng, rooms, doors)
    objects = _furnish(rng, rooms, doors)
    cx, cy = rooms[0].centre
    start = (cx, cy, float(rng.uniform(-math.pi, math.pi)))
    return World(
        name=name if name != "random" else f"random-{seed}",
        seed=world_seed,
        rooms=tuple(rooms),
        doorways=tuple(doors),
        walls=tuple(walls),
        structure_materials=tuple(smats),
        objects=tuple(objects),
        bounds=bounds,
        start=start,
    )
