"""The things a simulated world is made of: materials, parts, objects, rooms, doorways, the world."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "CLASSES",
    "DOOR_WIDTH",
    "WALL_HEIGHT",
    "WALL_THICK",
    "WORLD_NAMES",
    "Doorway",
    "Material",
    "Part",
    "Room",
    "SimObject",
    "World",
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
