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
import json
import math
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.errors import UsageError
from toolkit.sim.layout import _furnish, _polys_overlap, _structure
from toolkit.sim.scene import CLASSES, DOOR_WIDTH, WALL_THICK, WORLD_NAMES, Doorway, Material, Part, Room, SimObject, World

__all__ = [
    "CLASSES",
    "WALL_THICK",
    "WORLD_NAMES",
    "Material",
    "Part",
    "Room",
    "SimObject",
    "World",
    "_polys_overlap",
    "make_world",
]


@cache
def _floor_plans() -> dict[str, Any]:
    """The named worlds' plans, from ``toolkit/data/floor_plans.json`` (its ``_about`` gives the layout)."""
    text = (Path(__file__).resolve().parent.parent / "data" / "floor_plans.json").read_text(encoding="utf-8")
    return {k: v for k, v in json.loads(text).items() if not k.startswith("_")}


def _named_layout(name: str) -> tuple[list[Room], list[Doorway]]:
    plan = _floor_plans().get(name)
    if plan is None:
        raise UsageError(f"unknown world {name!r}; choose one of {', '.join((*WORLD_NAMES, 'random'))}")
    rooms = [Room(str(n), str(kind), float(x0), float(y0), float(x1), float(y1)) for n, kind, x0, y0, x1, y1 in plan["rooms"]]
    doors = [
        Doorway(int(axis), float(value), float(at), DOOR_WIDTH + float(widen), (int(a), int(b)))
        for axis, value, at, widen, (a, b) in plan["doors"]
    ]
    return rooms, doors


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
