"""Furniture recipes: each labelled class (and clutter) built from boxes and cylinders with
class-typical proportions and randomised, class-typical materials, so the detector learns shapes
and not one colour. Objects live in their own frame: ``x`` along the width, ``y`` to the front,
``z`` up from the base."""

from __future__ import annotations

import numpy as np

from toolkit.sim.scene import Material, Part

__all__ = [
    "FLOORS",
    "RECIPES",
    "WALL_PAINTS",
    "Recipe",
    "box",
    "cylinder",
    "make_bed",
    "make_cabinet",
    "make_chair",
    "make_clutter",
    "make_desk",
    "make_sofa",
    "make_tv",
    "pick",
]


def _jitter(rng: np.random.Generator, rgb: tuple[float, float, float], amount: float = 0.08) -> tuple[float, float, float]:
    c = np.clip(np.array(rgb) * (1 + rng.uniform(-amount, amount, 3)) + rng.uniform(-amount / 3, amount / 3), 0.02, 0.98)
    return (float(c[0]), float(c[1]), float(c[2]))


def pick(rng: np.random.Generator, palette: list[tuple[float, float, float]]) -> tuple[float, float, float]:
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
    c = rgb or pick(rng, FABRICS)
    dark = 1.0 - float(np.mean(c))
    return Material(c, "fabric", float(rng.uniform(0.25, 0.5)), float(rng.uniform(0.12, 0.25)), 0.35 * max(0.0, dark - 0.5))


def _wood(rng: np.random.Generator) -> Material:
    return Material(pick(rng, WOODS), "wood", float(rng.uniform(0.6, 1.2)), float(rng.uniform(0.18, 0.3)), 0.0)


def _laminate(rng: np.random.Generator) -> Material:
    c = pick(rng, LAMINATES)
    return Material(c, "noise", 1.0, 0.06, 0.2 if np.mean(c) < 0.3 else 0.0)


def _metal(rng: np.random.Generator) -> Material:
    return Material(pick(rng, METALS), "metal", 0.5, 0.12, 0.35)


def _plastic(rng: np.random.Generator) -> Material:
    c = pick(rng, PLASTICS)
    return Material(c, "noise", 0.5, 0.05, 0.25 if np.mean(c) < 0.2 else 0.05)


# ----------------------------------------------------------------------------------------- objects
def box(c: tuple[float, float, float], s: tuple[float, float, float], m: int) -> Part:
    return Part("box", c, s, m)


def cylinder(c: tuple[float, float, float], d: float, h: float, m: int) -> Part:
    return Part("cylinder", c, (d, d, h), m)


def _legs(w: float, d: float, h: float, t: float, m: int, inset: float, round_legs: bool = False) -> list[Part]:
    out = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            c = (sx * (w / 2 - inset - t / 2), sy * (d / 2 - inset - t / 2), h / 2)
            out.append(cylinder(c, t, h, m) if round_legs else box(c, (t, t, h), m))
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
    parts = [box((0, 0, foot_h + (seat_top - 0.16 - foot_h) / 2), (w, d, seat_top - 0.16 - foot_h), 0)]
    parts.append(box((0, -d / 2 + back_d / 2, foot_h + (h - foot_h) / 2), (w, back_d, h - foot_h), 0))
    for sx in (-1, 1):
        parts.append(box((sx * (w / 2 - arm_w / 2), 0, foot_h + (arm_h - foot_h) / 2), (arm_w, d, arm_h - foot_h), 0))
    n = 2 if w < 1.8 else 3
    inner = w - 2 * arm_w
    cw = inner / n
    for i in range(n):
        x = -inner / 2 + cw * (i + 0.5)
        parts.append(box((x, back_d / 2, seat_top - 0.08), (cw - 0.015, d - back_d - 0.01, 0.16), 1))
        parts.append(
            box((x, -d / 2 + back_d + 0.06, seat_top + (h - seat_top) * 0.45), (cw - 0.02, 0.12, (h - seat_top) * 0.8), 1)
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
    parts.append(box((0, 0, seat_h - 0.02), (w, d, 0.05), 1))
    back_h = h - seat_h
    parts.append(box((0, -d / 2 + 0.025, seat_h + back_h * 0.6), (w, 0.035, back_h * 0.8), 1))
    for sx in (-1, 1):
        parts.append(box((sx * (w / 2 - t / 2 - 0.01), -d / 2 + 0.025, seat_h + back_h / 2), (t, t, back_h), 0))
    return (w, d, h), parts, mats


def make_desk(rng: np.random.Generator) -> Recipe:
    w, d, h = rng.uniform(1.0, 1.6), rng.uniform(0.6, 0.8), rng.uniform(0.72, 0.76)
    top = _wood(rng) if rng.random() < 0.6 else _laminate(rng)
    legs = _metal(rng) if rng.random() < 0.6 else _wood(rng)
    drawer = _laminate(rng)
    handle = _metal(rng)
    mats = [top, legs, drawer, handle]
    parts = [box((0, 0, h - 0.015), (w, d, 0.03), 0)]
    if rng.random() < 0.5:
        parts += _legs(w, d, h - 0.03, 0.05, 1, 0.03)
    else:
        for sx in (-1, 1):
            parts.append(box((sx * (w / 2 - 0.03), 0, (h - 0.03) / 2), (0.03, d - 0.06, h - 0.03), 1))
    if rng.random() < 0.6:  # a drawer unit under one end
        side = 1 if rng.random() < 0.5 else -1
        uw = 0.4
        x = side * (w / 2 - 0.08 - uw / 2)
        parts.append(box((x, 0.0, (h - 0.05) / 2 + 0.02), (uw, d - 0.12, h - 0.09), 2))
        for k in range(3):
            z = 0.12 + k * (h - 0.2) / 3 + (h - 0.2) / 6
            parts.append(box((x, (d - 0.12) / 2 + 0.01, z), (0.12, 0.025, 0.02), 3))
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
    parts = [box((0, 0, 0.05), (w - 0.04, d - 0.04, 0.1), 3), box((0, -0.01, 0.1 + (h - 0.1) / 2), (w, d - 0.02, h - 0.1), 0)]
    n = 2 if w > 0.7 else 1
    if low:
        n = 3 if w > 1.3 else 2
    dw = (w - 0.04) / n
    for i in range(n):
        x = -w / 2 + 0.02 + dw * (i + 0.5)
        parts.append(box((x, d / 2 - 0.005, 0.1 + (h - 0.1) / 2), (dw - 0.012, 0.02, h - 0.14), 1))
        hx = x + (dw / 2 - 0.06) * (1 if i % 2 == 0 and n > 1 else -1)
        hz = 0.1 + (h - 0.1) * (0.8 if low else 0.5)
        parts.append(box((hx, d / 2 + 0.015, hz), (0.02, 0.03, min(0.15, h * 0.15)), 2))
    return (w, d, h), parts, mats


def make_bed(rng: np.random.Generator) -> Recipe:
    w, d = rng.uniform(1.0, 1.8), rng.uniform(1.95, 2.15)
    frame_h, matt = rng.uniform(0.25, 0.35), rng.uniform(0.18, 0.24)
    head_h = rng.uniform(0.85, 1.15)
    frame = _wood(rng) if rng.random() < 0.6 else _fabric(rng)
    linen = Material(pick(rng, LINENS), "fabric", 0.3, 0.06, 0.0)
    blanket = _fabric(rng)
    pillow = Material(pick(rng, LINENS), "fabric", 0.25, 0.05, 0.0)
    mats = [frame, linen, blanket, pillow]
    parts = [box((0, 0, frame_h / 2), (w, d, frame_h), 0)]
    parts.append(box((0, 0.01, frame_h + matt / 2), (w - 0.04, d - 0.06, matt), 1))
    top = frame_h + matt
    parts.append(box((0, d * 0.15, top + 0.03), (w + 0.02, d * 0.62, 0.06), 2))
    parts.append(box((0, d * 0.15 + d * 0.31, (top + 0.06) / 2 + 0.02), (w + 0.02, 0.03, top + 0.02), 2))  # blanket overhang
    parts.append(box((0, -d / 2 + 0.03, head_h / 2), (w + 0.04, 0.06, head_h), 0))
    n = 1 if w < 1.3 else 2
    for i in range(n):
        x = -w / 2 + (w / n) * (i + 0.5)
        parts.append(box((x, -d / 2 + 0.28, top + 0.06), (min(0.6, w / n - 0.1), 0.35, 0.12), 3))
    return (w, d, head_h), parts, mats


def make_tv(rng: np.random.Generator, monitor: bool = False) -> Recipe:
    w = rng.uniform(0.5, 0.7) if monitor else rng.uniform(0.9, 1.4)
    sh = w * 9 / 16
    bezel = Material(pick(rng, [(0.08, 0.08, 0.09), (0.18, 0.18, 0.2), (0.6, 0.6, 0.62)]), "plain", 1.0, 0.03, 0.3)
    screen_on = rng.random() < 0.35
    screen = (
        Material(pick(rng, [(0.25, 0.35, 0.6), (0.5, 0.45, 0.3), (0.3, 0.55, 0.4)]), "noise", 0.3, 0.5, 0.5)
        if screen_on
        else Material((0.02, 0.02, 0.025), "screen", 1.0, 0.05, 0.8)
    )
    stand = Material(pick(rng, METALS), "metal", 0.5, 0.1, 0.4)
    mats = [bezel, screen, stand]
    stand_h = rng.uniform(0.08, 0.14) if monitor else rng.uniform(0.06, 0.1)
    d_stand = rng.uniform(0.16, 0.22) if monitor else rng.uniform(0.22, 0.3)
    t = 0.03 if monitor else rng.uniform(0.04, 0.07)
    z_c = stand_h + sh / 2 + 0.02
    parts = [
        box((0, 0, 0.01), (w * (0.35 if monitor else 0.5), d_stand, 0.02), 2),
        box((0, -0.01, stand_h / 2 + 0.02), (0.05, 0.03, stand_h + 0.04), 2),
        box((0, 0, z_c), (w, t, sh + 0.03), 0),
        box((0, t / 2 + 0.002, z_c + 0.003), (w - 0.03, 0.004, sh - 0.01), 1),
    ]
    return (w, max(d_stand, t), z_c + sh / 2 + 0.015), parts, mats


def make_clutter(rng: np.random.Generator) -> Recipe:
    kind = int(rng.integers(3))
    if kind == 0:  # a plant in a pot
        d = rng.uniform(0.25, 0.4)
        pot = _plastic(rng)
        leaves = Material(_jitter(rng, (0.15, 0.40, 0.12)), "fabric", 0.15, 0.4, 0.1)
        h = rng.uniform(0.7, 1.3)
        parts = [cylinder((0, 0, 0.15), d, 0.3, 0), cylinder((0, 0, 0.3 + (h - 0.3) / 2), d * 1.6, h - 0.3, 1)]
        return (d * 1.6, d * 1.6, h), parts, [pot, leaves]
    if kind == 1:  # cardboard boxes
        c = Material(_jitter(rng, (0.62, 0.46, 0.28)), "noise", 0.4, 0.1, 0.0)
        w, dd = rng.uniform(0.3, 0.6), rng.uniform(0.3, 0.5)
        h1 = rng.uniform(0.25, 0.45)
        parts = [box((0, 0, h1 / 2), (w, dd, h1), 0), box((0.02, -0.01, h1 + 0.12), (w * 0.7, dd * 0.7, 0.24), 0)]
        return (w, dd, h1 + 0.24), parts, [c]
    d = rng.uniform(0.28, 0.38)  # a bin
    h = rng.uniform(0.4, 0.65)
    return (d, d, h), [cylinder((0, 0, h / 2), d, h, 0)], [_plastic(rng)]


RECIPES = {"sofa": make_sofa, "chair": make_chair, "desk": make_desk, "cabinet": make_cabinet, "bed": make_bed, "tv": make_tv}
