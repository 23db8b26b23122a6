"""``semmap simulate dataset``: labelled robot-view images from random worlds, in COCO and Pascal VOC layout.

Layout of ``DIR``::

    JPEGImages/<name>.jpg              the images (shared by both layouts)
    Annotations/<name>.xml             Pascal VOC boxes (``difficult`` = heavily occluded or tiny)
    ImageSets/Main/{train,val,test}.txt
    coco/instances_{train,val,test}.json   COCO detection (``file_name`` relative to DIR/JPEGImages)
    dataset.json                       classes, splits with their worlds, counts, the generating command
    .records/                          one JSON per finished image: what a rerun resumes from

Splits are by world: every world's images go to one split, so test worlds are never seen in
training. Viewpoints are at robot height (camera 0.3-0.6 m, nearly level), mostly aimed at a piece of
furniture from 0.8-4 m with jitter, some aimed anywhere (backgrounds, partial views).
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any
from xml.sax.saxutils import escape

import cv2
import numpy as np

from toolkit.errors import UsageError
from toolkit.files import atomic_write_bytes, atomic_write_text
from toolkit.geometry import transform_from_tq
from toolkit.plain import plain_fields
from toolkit.sim.render import Renderer
from toolkit.sim.robot import free_space
from toolkit.sim.session import OPTICAL, KinectRig
from toolkit.sim.truth import visible_objects
from toolkit.sim.world import CLASSES, make_world
from toolkit.version import __version__

__all__ = ["DatasetResult", "DatasetSpec", "box_flags", "simulate_dataset", "voc_xml", "write_index"]

SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class DatasetSpec:
    """What to generate.

    Attributes:
        images: number of images.
        seed: seeds the worlds, viewpoints and noise.
        size: image width and height.
        per_world: images rendered in each random world.
        min_pixels: objects with fewer visible pixels are not annotated.
        difficult_fraction: objects less visible than this are marked ``difficult`` (VOC) / ``ignore`` (COCO).
        jpeg_quality: JPEG quality of the images.
        view_spread: most viewpoints look at one object from within this angle of its front, in
            radians (pi: from every side, as a robot driving past sees chairs edge-on and from behind).
        min_distance: nearest camera distance to that object's face, in metres (a robot in a small
            room sees furniture from closer than 0.8 m, cut by the image border).
    """

    images: int = 2000
    seed: int = 0
    size: tuple[int, int] = (640, 360)
    per_world: int = 40
    min_pixels: int = 40
    difficult_fraction: float = 0.3
    jpeg_quality: int = 92
    view_spread: float = 1.3
    min_distance: float = 0.8

    def __post_init__(self) -> None:
        if not 0.0 <= self.view_spread <= math.pi + 1e-9:
            raise UsageError(f"--view-spread must be within 0 to 180 degrees, got {math.degrees(self.view_spread):g}")
        if not 0.0 < self.min_distance < 4.0:
            raise UsageError(f"--min-distance must be above 0 and below 4 m, got {self.min_distance}")
        if self.images < 1:
            raise UsageError(f"--images must be at least 1, got {self.images}")
        if self.per_world < 1:
            raise UsageError(f"--per-world must be at least 1, got {self.per_world}")


@dataclass(frozen=True)
class DatasetResult:
    """What :func:`simulate_dataset` wrote."""

    root: Path
    images: dict[str, int]
    objects: dict[str, int]
    worlds: dict[str, list[str]]
    resumed: int

    def as_dict(self) -> dict[str, object]:
        return plain_fields(self)


def _plan(spec: DatasetSpec) -> list[tuple[int, str, int]]:
    """``(world index, split, images)`` per world: at least one world per split when there are three."""
    n_worlds = max(1, math.ceil(spec.images / spec.per_world))
    if spec.images >= 3:
        n_worlds = max(n_worlds, 3)
    n_test = max(1, round(0.1 * n_worlds)) if n_worlds >= 3 else 0
    n_val = max(1, round(0.1 * n_worlds)) if n_worlds >= 3 else 0
    splits = ["train"] * (n_worlds - n_val - n_test) + ["val"] * n_val + ["test"] * n_test
    base, extra = divmod(spec.images, n_worlds)
    return [(k, splits[k], base + (1 if k < extra else 0)) for k in range(n_worlds)]


def _world_seed(spec: DatasetSpec, k: int) -> int:
    return int(np.random.default_rng([spec.seed, 99, k]).integers(1 << 31))


def _facing(rng: np.random.Generator, o: Any, spread: float, min_distance: float) -> tuple[float, float, float]:
    """A camera place ``(x, y, yaw)`` looking at object ``o``: ``min_distance`` to 4 m off its face,
    within ``spread`` radians of its front (its local +y), aimed at its centre give or take 0.25 rad."""
    d = o.size[1] / 2 + float(rng.uniform(min_distance, 4.0))
    ang = o.yaw + math.pi / 2 + float(rng.uniform(-spread, spread))
    x, y = o.xy[0] + d * math.cos(ang), o.xy[1] + d * math.sin(ang)
    return x, y, math.atan2(o.xy[1] - y, o.xy[0] - x) + float(rng.normal(0, 0.25))


def _viewpoint(
    rng: np.random.Generator,
    world: Any,
    clear: np.ndarray,
    origin: tuple[float, float],
    spread: float = 1.3,
    min_distance: float = 0.8,
) -> np.ndarray | None:
    """A camera pose ``T_map_cam`` at robot height in free space, or ``None`` after too many tries.

    Nine views in ten look at one labelled object from ``min_distance`` to 4 m off its face and
    within ``spread`` radians of its front; the rest stand anywhere in a room, looking anywhere.
    """
    labelled = [o for o in world.objects if o.label is not None]
    res = 0.1

    def free(x: float, y: float) -> bool:
        r, c = round((y - origin[1]) / res), round((x - origin[0]) / res)
        return 0 <= r < clear.shape[0] and 0 <= c < clear.shape[1] and clear[r, c] >= 0.22

    for _ in range(200):
        if labelled and rng.random() < 0.9:
            o = labelled[int(rng.integers(len(labelled)))]
            x, y, yaw = _facing(rng, o, spread, min_distance)
        else:
            room = world.rooms[int(rng.integers(len(world.rooms)))]
            x, y = float(rng.uniform(room.x0, room.x1)), float(rng.uniform(room.y0, room.y1))
            yaw = float(rng.uniform(-math.pi, math.pi))
        if not free(x, y):
            continue
        z = float(rng.uniform(0.3, 0.6))
        pitch, roll = float(rng.normal(0, 0.05)), float(rng.normal(0, 0.02))
        cy, sy, cp, sp, cr, sr = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch), math.cos(roll), math.sin(roll)
        Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])  # positive pitch looks down
        Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        T = np.eye(4)
        T[:3, :3] = Rz @ Ry @ Rx
        T[:3, 3] = (x, y, z)
        return T @ transform_from_tq([0.0, 0.0, 0.0], OPTICAL)
    return None


def voc_xml(name: str, size: tuple[int, int], anns: list[dict[str, Any]], database: str = "semmap simulate dataset") -> str:
    """One image's Pascal VOC annotation (boxes are pixel-edge XYXY in ``anns``; VOC writes 1-based)."""
    w, h = size
    objs = []
    for a in anns:
        x0, y0, x1, y1 = a["box"]
        # VOC boxes are 1-based inclusive pixel indices.
        objs.append(
            "  <object>\n"
            f"    <name>{escape(a['label'])}</name>\n    <pose>Unspecified</pose>\n"
            f"    <truncated>{int(a['truncated'])}</truncated>\n    <difficult>{int(a['difficult'])}</difficult>\n"
            f"    <bndbox><xmin>{int(x0) + 1}</xmin><ymin>{int(y0) + 1}</ymin><xmax>{int(x1)}</xmax><ymax>{int(y1)}</ymax></bndbox>\n"
            "  </object>\n"
        )
    return (
        "<annotation>\n  <folder>JPEGImages</folder>\n"
        f"  <filename>{name}.jpg</filename>\n  <source><database>{escape(database)}</database></source>\n"
        f"  <size><width>{w}</width><height>{h}</height><depth>3</depth></size>\n  <segmented>0</segmented>\n"
        + "".join(objs)
        + "</annotation>\n"
    )


def box_flags(
    box: Any, amodal_box: Any, visible_fraction: float, size: tuple[int, int], difficult_fraction: float = 0.3
) -> tuple[bool, bool, bool]:
    """``(keep, truncated, difficult)`` of one visible object's box: boxes under 4 pixels a side are
    not kept; ``truncated`` when the whole object would cross the image edge; ``difficult`` when less
    than ``difficult_fraction`` of it is visible or a side is under 12 pixels."""
    w, h = size
    x0, y0, x1, y1 = box
    ax0, ay0, ax1, ay1 = amodal_box
    truncated = ax0 <= 0.5 or ay0 <= 0.5 or ax1 >= w - 0.5 or ay1 >= h - 0.5
    difficult = visible_fraction < difficult_fraction or min(x1 - x0, y1 - y0) < 12
    return bool(x1 - x0 >= 4 and y1 - y0 >= 4), bool(truncated), bool(difficult)


def open_dataset_folder(root: Path, params: dict[str, Any], *, overwrite: bool, what: str) -> Path:
    """Prepare ``root`` as a resumable VOC+COCO dataset folder built with ``params``; returns its records folder.

    A folder that already holds files is reused only when its ``.records/params.json`` equals
    ``params`` (a run being resumed); otherwise it is replaced with ``overwrite`` and refused without.
    ``what`` ends the refusal ("a dataset of these parameters", "mined with these parameters").

    Raises:
        UsageError: ``root`` holds something else and ``overwrite`` is false.
    """
    rec_dir = root / ".records"
    pfile = rec_dir / "params.json"
    if root.exists() and any(root.iterdir()):
        same = pfile.exists() and json.loads(pfile.read_text()) == json.loads(json.dumps(params))
        if not same:
            if not overwrite:
                raise UsageError(f"{root}: not empty and not {what}; pass --force to replace it")
            shutil.rmtree(root)
    for sub in ("JPEGImages", "Annotations", "ImageSets/Main", "coco", ".records"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    atomic_write_text(pfile, json.dumps(params, indent=1) + "\n")
    return rec_dir


def simulate_dataset(
    root: str | Path,
    spec: DatasetSpec | None = None,
    *,
    overwrite: bool = False,
    progress: Callable[[int, int], None] | None = None,
    command: str | None = None,
) -> DatasetResult:
    """Render the dataset into ``root``, resuming from the images a previous run with the same spec finished.

    Raises:
        UsageError: ``root`` holds a different dataset (or other files) and ``overwrite`` is false.
    """
    spec = spec or DatasetSpec()
    root = Path(root)
    params = {"spec": asdict(spec), "semmap": __version__}
    rec_dir = open_dataset_folder(root, params, overwrite=overwrite, what="a dataset of these parameters")
    rig = KinectRig(color_size=spec.size)
    cam = rig.color_camera()
    plan = _plan(spec)
    total = sum(n for _, _, n in plan)
    done = resumed = 0
    records: list[dict[str, Any]] = []
    worlds: dict[str, list[str]] = {s: [] for s in SPLITS}
    for k, split, n in plan:
        wseed = _world_seed(spec, k)
        names = [f"w{k:04d}_{i:04d}" for i in range(n)]
        have = {nm: rec_dir / f"{nm}.json" for nm in names}
        world = None
        renderer = clear = origin = None
        for i, nm in enumerate(names):
            if have[nm].exists() and (root / "JPEGImages" / f"{nm}.jpg").exists():
                records.append(json.loads(have[nm].read_text()))
                resumed += 1
            else:
                if world is None:
                    world = make_world("random", wseed)
                    renderer = Renderer(world)
                    clear, origin = free_space(world)
                assert renderer is not None
                assert clear is not None
                assert origin is not None
                rng = np.random.default_rng([spec.seed, k, i])
                T = _viewpoint(rng, world, clear, origin, spec.view_spread, spec.min_distance)
                if T is None:
                    raise UsageError(f"world random-{wseed}: no free viewpoint found")
                rgb, view = renderer.render_color(cam, T, rng)
                anns = []
                for o in visible_objects(renderer, view, cam, T, min_pixels=spec.min_pixels):
                    keep, truncated, difficult = box_flags(
                        o.box, o.amodal_box, o.visible_fraction, (cam.width, cam.height), spec.difficult_fraction
                    )
                    if keep:
                        anns.append({**o.as_dict(), "truncated": truncated, "difficult": difficult})
                ok, buf = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, spec.jpeg_quality])
                if not ok:
                    raise UsageError(f"cannot encode image {nm}")
                atomic_write_bytes(root / "JPEGImages" / f"{nm}.jpg", buf.tobytes())
                atomic_write_text(root / "Annotations" / f"{nm}.xml", voc_xml(nm, spec.size, anns))
                rec = {
                    "name": nm,
                    "split": split,
                    "world": f"random-{wseed}",
                    "T_map_cam": np.round(T, 6).tolist(),
                    "objects": anns,
                }
                atomic_write_text(have[nm], json.dumps(rec) + "\n")
                records.append(rec)
            done += 1
            if progress is not None:
                progress(done, total)
        worlds[split].append(f"random-{wseed}")
    return _assemble(root, spec, records, worlds, resumed, command)


def _assemble(
    root: Path, spec: DatasetSpec, records: list[dict[str, Any]], worlds: dict[str, list[str]], resumed: int, command: str | None
) -> DatasetResult:
    meta = {
        "generator": "semmap simulate dataset",
        "command": command,
        "semmap": __version__,
        "classes": list(CLASSES),
        "spec": asdict(spec),
    }
    images, objects = write_index(root, records, CLASSES, spec.size, meta, "semmap simulated robot-view dataset", worlds)
    return DatasetResult(root, images, objects, worlds, resumed)


def write_index(
    root: Path,
    records: list[dict[str, Any]],
    classes: tuple[str, ...] | list[str],
    size: tuple[int, int],
    meta: dict[str, Any],
    description: str,
    worlds: dict[str, list[str]] | None = None,
    splits: tuple[str, ...] = SPLITS,
) -> tuple[dict[str, int], dict[str, int]]:
    """The index files of a dataset whose images and VOC annotations are written:
    ``ImageSets/Main/<split>.txt``, ``coco/instances_<split>.json`` for every split in ``splits``
    (``file_name`` relative to ``JPEGImages``; a record's ``size`` overrides ``size``) and
    ``dataset.json`` (``meta`` with the splits' counts and the layout). Returns images and objects per split."""
    cat_id = {c: i + 1 for i, c in enumerate(classes)}
    images: dict[str, int] = {}
    objects: dict[str, int] = {}
    for split in splits:
        recs = [r for r in records if r["split"] == split]
        atomic_write_text(root / "ImageSets" / "Main" / f"{split}.txt", "".join(r["name"] + "\n" for r in recs))
        coco_images: list[dict[str, Any]] = []
        coco_anns: list[dict[str, Any]] = []
        for img_id, r in enumerate(recs, 1):
            w, h = r.get("size", size)
            coco_images.append({"id": img_id, "file_name": f"{r['name']}.jpg", "width": w, "height": h, "world": r["world"]})
            for a in r["objects"]:
                x0, y0, x1, y1 = a["box"]
                coco_anns.append(
                    {
                        "id": len(coco_anns) + 1,
                        "image_id": img_id,
                        "category_id": cat_id[a["label"]],
                        "bbox": [x0, y0, round(x1 - x0, 2), round(y1 - y0, 2)],
                        "area": round((x1 - x0) * (y1 - y0), 2),
                        "iscrowd": 0,
                        "ignore": int(a["difficult"]),
                        "visible_fraction": a["visible_fraction"],
                    }
                )
        coco = {
            "info": {"description": f"{description} ({split})", "version": __version__},
            "images": coco_images,
            "annotations": coco_anns,
            "categories": [{"id": i, "name": c, "supercategory": "furniture"} for c, i in cat_id.items()],
        }
        atomic_write_text(root / "coco" / f"instances_{split}.json", json.dumps(coco) + "\n")
        images[split] = len(recs)
        objects[split] = len(coco_anns)
    full = {
        **meta,
        "splits": {
            s: {"images": images[s], "objects": objects[s], **({"worlds": worlds[s]} if worlds is not None else {})}
            for s in splits
        },
        "layout": {"voc": ["JPEGImages", "Annotations", "ImageSets/Main"], "coco": "coco/instances_<split>.json"},
    }
    atomic_write_text(root / "dataset.json", json.dumps(full, indent=1) + "\n")
    return images, objects
