"""Label Studio JSON export -> a COCO or Pascal VOC dataset folder that ``semmap train`` reads.

Per task, the annotation used is the ground-truth one if a task has one, else the latest that was
not skipped. A task whose annotation has no boxes is a **negative** and keeps its image (the
detector learns from it that nothing is there). Tasks without annotations are *unlabelled* and
tasks whose only annotations were skipped are *skipped*; neither goes into the dataset.

Splits are contiguous in time within each session (``data.session``, ordered by ``data.stamp_ns``):
the first frames train, the next ``val_fraction`` validate, the last ``test_fraction`` test.
Neighbouring frames of a session look alike, so a random split would let validation see training
images. Each split with images gets ``coco/instances_<split>.json`` (COCO) or
``ImageSets/Main/<split>.txt`` (VOC); images go to ``JPEGImages/``; ``dataset.json`` records the
classes, counts and source, and the raw export is kept as ``labelstudio_export.json``.

semmap does this itself rather than through label-studio-sdk's converter, because that converter
writes one ``result.json`` without splits, emits one COCO image per annotation (so a task labelled
twice appears twice), turns rotated boxes in percent space (wrong for non-square images) and skips
images it cannot open without saying so. The tests check semmap's boxes against it.
"""

from __future__ import annotations

import json
import os
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from annotate.lsformat import image_url_kind, local_files_path, parse_label_config, rectangles_of
from annotate.push import task_frame_key
from toolkit.errors import SemmapError, UsageError
from toolkit.files import atomic_output
from toolkit.plain import plain_fields

__all__ = [
    "EXPORT_FILE",
    "ConvertResult",
    "ConvertSpec",
    "ImageSource",
    "choose_annotation",
    "convert_export",
    "convert_tasks",
    "offline_images",
    "split_items",
]

EXPORT_FILE = "labelstudio_export.json"
FORMATS = ("coco", "voc")
GENERATOR = "semmap annotate"

ImageSource = Callable[[dict[str, Any], str], "Path | bytes"]
"""``(task, image url) -> a local file or the image's bytes``; raises :class:`SemmapError` when it cannot."""


class ImageMissingError(SemmapError):
    """A task's image cannot be found or fetched."""


@dataclass(frozen=True)
class ConvertSpec:
    """How the dataset is written."""

    fmt: str = "coco"
    val_fraction: float = 0.1
    test_fraction: float = 0.1
    classes: tuple[str, ...] | None = None  # in this order; None: from the export's config or sorted names


@dataclass
class ConvertResult:
    """What went into the dataset."""

    out: Path
    fmt: str
    classes: list[str]
    tasks: int = 0
    images: int = 0
    negatives: int = 0
    unlabelled: int = 0
    skipped: int = 0
    boxes_per_class: dict[str, int] = field(default_factory=dict)
    images_per_class: dict[str, int] = field(default_factory=dict)
    boxes_dropped: int = 0
    unknown_labels: list[str] = field(default_factory=list)
    splits: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """Plain dict for JSON."""
        return plain_fields(self)


@dataclass(frozen=True)
class _Item:
    file: str
    w: int
    h: int
    boxes: list[tuple[str, list[float]]]
    session: str
    order: tuple[int, int]


def _int_or_zero(v: Any) -> int:
    return v if isinstance(v, int) and not isinstance(v, bool) else 0


def choose_annotation(task: dict[str, Any]) -> tuple[str, dict[str, Any] | None]:
    """``(state, annotation)``: ``labelled`` with the annotation used, or ``unlabelled`` / ``skipped``."""
    anns = [a for a in task.get("annotations") or [] if isinstance(a, dict)]
    if not anns:
        return "unlabelled", None
    usable = [a for a in anns if not (a.get("was_cancelled") or a.get("skipped"))]
    if not usable:
        return "skipped", None
    gt = [a for a in usable if a.get("ground_truth")]
    pool = gt or usable
    best = max(pool, key=lambda a: (str(a.get("updated_at") or a.get("created_at") or ""), _int_or_zero(a.get("id"))))
    return "labelled", best


def split_items(groups: dict[str, list[Any]], val_fraction: float, test_fraction: float) -> dict[str, list[Any]]:
    """Split each group (already in time order) into contiguous train | val | test blocks.

    A group of ``n`` gets ``round(n * fraction)`` val and test items, at least one each when ``n``
    allows it (two items for val, three for test), and always at least one train item. If no group
    gave a val item but there are two items or more, the last train item of the largest group
    moves to val, so training always has a validation split.
    """
    out: dict[str, list[Any]] = {"train": [], "val": [], "test": []}
    sizes = {}
    for name in sorted(groups):
        items = groups[name]
        n = len(items)
        n_test = max(1, round(n * test_fraction)) if test_fraction > 0 and n >= 3 else 0
        n_val = max(1, round(n * val_fraction)) if val_fraction > 0 and n >= 2 else 0
        while n_test + n_val > n - 1 and (n_test or n_val):
            if n_test >= n_val and n_test:
                n_test -= 1
            else:
                n_val -= 1
        n_train = n - n_val - n_test
        out["train"] += items[:n_train]
        out["val"] += items[n_train : n_train + n_val]
        out["test"] += items[n_train + n_val :]
        sizes[name] = (n, items[:n_train])
    if val_fraction > 0 and not out["val"] and len(out["train"]) >= 2:
        largest = max(sizes, key=lambda k: sizes[k][0])
        moved = sizes[largest][1][-1]
        out["train"].remove(moved)
        out["val"].append(moved)
    return out


_NAME_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._-")


def safe_stem(key: str, fallback: str) -> str:
    """A file name stem made from a task's frame key that cannot leave the folder it is written in.

    Task data comes from the server, so anyone who can create tasks chooses it: every character
    other than letters, digits, ``.``, ``_`` and ``-`` becomes ``_`` (path separators and ``..``
    included), leading dots go (no hidden files, no ``..``), and the stem is at most 120
    characters; ``fallback`` when nothing is left."""
    stem = "".join(c if c in _NAME_CHARS else "_" for c in key).lstrip(".")[:120]
    return stem if stem.strip("_") else fallback


def _check_task(task: Any, index: int) -> None:
    """A task as Label Studio exports it: an object with an integer ``id`` and a ``data`` object
    whose ``stamp_ns``, when there, is an integer.

    Raises:
        UsageError: naming the task and the field."""
    if not isinstance(task, dict):
        raise UsageError(f"task #{index} of the export is a {type(task).__name__}, not an object")
    tid = task.get("id")
    if not isinstance(tid, int) or isinstance(tid, bool):
        raise UsageError(f"task #{index}: id {tid!r} is not an integer (Label Studio numbers its tasks)")
    data = task.get("data")
    if not isinstance(data, dict):
        raise UsageError(f"task {tid}: 'data' is a {type(data).__name__}, not an object")
    stamp = data.get("stamp_ns")
    if stamp is not None and (isinstance(stamp, bool) or not isinstance(stamp, int)):
        raise UsageError(f"task {tid}: data.stamp_ns {stamp!r} is not an integer (nanoseconds)")
    for key in ("session", "frame"):
        v = data.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, str | int)):
            raise UsageError(f"task {tid}: data.{key} {v!r} is not a name")
    anns = task.get("annotations")
    if anns is not None and not isinstance(anns, list):
        raise UsageError(f"task {tid}: 'annotations' is a {type(anns).__name__}, not a list")


def _inside(root: Path, rel: str) -> Path | None:
    """``root / rel`` when it stays inside ``root`` (``..`` and absolute parts are refused), else None."""
    p = (root / rel.lstrip("/")).resolve()
    return p if p.is_relative_to(root.resolve()) else None


def offline_images(images_root: str | Path | None, export_dir: Path | None = None) -> ImageSource:
    """Find task images on this machine.

    - ``/data/local-files/?d=PATH`` -> ``images_root/PATH`` (Label Studio's ``LOCAL_FILES_DOCUMENT_ROOT``);
    - ``/data/upload/N/NAME`` -> ``images_root/upload/N/NAME`` (a copy of the server's media folder), or
      ``images_root/NAME``;
    - a plain path -> itself, or relative to ``images_root`` / the export's folder;
    - other URLs -> ``images_root/<file name>``.
    """
    root = Path(images_root) if images_root else None

    def find(task: dict[str, Any], url: str) -> Path:
        kind = image_url_kind(url)
        tried: list[Path] = []
        name = url.split("?", 1)[0].rsplit("/", 1)[-1]
        if kind == "local-files":
            d = local_files_path(url) or ""
            if root is None:
                raise ImageMissingError(
                    f"task {task.get('id')}: {url} is a local-files URL: pass --images-root "
                    "(the server's LOCAL_FILES_DOCUMENT_ROOT) or set LOCAL_FILES_DOCUMENT_ROOT"
                )
            inside = _inside(root, d)
            if inside is None:
                raise ImageMissingError(f"task {task.get('id')}: image {url} points outside --images-root {root}; refused")
            tried.append(inside)
        elif kind == "upload":
            rel = url.split("/data/", 1)[1]
            if root is not None:
                cands = [_inside(root, rel), _inside(root / "media", rel), _inside(root, name)]
                if any(c is None for c in cands):
                    raise ImageMissingError(f"task {task.get('id')}: image {url} points outside --images-root {root}; refused")
                tried += [c for c in cands if c is not None]
        elif kind == "path":
            p = Path(url)
            tried.append(p)
            if not p.is_absolute():
                tried += [q / url for q in (root, export_dir) if q is not None]
        elif root is not None:
            tried.append(root / name)
        for p in tried:
            if p.is_file():
                return p
        where = ", ".join(str(p) for p in tried) or "no --images-root given"
        raise ImageMissingError(f"task {task.get('id')}: image {url} not found (tried {where})")

    return find


def _read_image(src: Path | bytes, what: str) -> tuple[bytes, int, int]:
    data = src.read_bytes() if isinstance(src, Path) else src
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ImageMissingError(f"{what}: not a readable image")
    return data, int(img.shape[1]), int(img.shape[0])


def _ext(data: bytes, url: str) -> str:
    if data[:3] == b"\xff\xd8\xff":
        return ".jpg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return ".png"
    suffix = os.path.splitext(url.split("?", 1)[0].rsplit("/", 1)[-1])[1].lower()
    return suffix if 2 <= len(suffix) <= 6 and suffix[1:].isalnum() and suffix.isascii() else ".jpg"


def _voc_xml(fn: str, w: int, h: int, boxes: list[tuple[str, list[float]]]) -> bytes:
    root = ET.Element("annotation")
    ET.SubElement(root, "folder").text = "JPEGImages"
    ET.SubElement(root, "filename").text = fn
    src = ET.SubElement(root, "source")
    ET.SubElement(src, "database").text = "semmap annotate (Label Studio)"
    size = ET.SubElement(root, "size")
    for k, v in (("width", w), ("height", h), ("depth", 3)):
        ET.SubElement(size, k).text = str(v)
    ET.SubElement(root, "segmented").text = "0"
    for name, (x0, y0, x1, y1) in boxes:
        o = ET.SubElement(root, "object")
        ET.SubElement(o, "name").text = name
        ET.SubElement(o, "pose").text = "Unspecified"
        ET.SubElement(o, "truncated").text = "0"
        ET.SubElement(o, "difficult").text = "0"
        bb = ET.SubElement(o, "bndbox")
        # VOC is 1-based and inclusive: the pixel-edge box [x0, x1) covers pixels x0+1 .. x1
        vals = (round(x0) + 1, round(y0) + 1, max(round(x1), round(x0) + 1), max(round(y1), round(y0) + 1))
        for k, v in zip(("xmin", "ymin", "xmax", "ymax"), vals, strict=True):
            ET.SubElement(bb, k).text = str(int(v))
    ET.indent(root)
    return ET.tostring(root, encoding="utf-8", xml_declaration=True)


def _check_out(out: Path) -> None:
    if not out.exists():
        return
    if not out.is_dir():
        raise UsageError(f"{out}: exists and is not a folder")
    meta = out / "dataset.json"
    if any(out.iterdir()):
        try:
            gen = json.loads(meta.read_text()).get("generator", "")
        except (OSError, ValueError):
            gen = ""
        if not str(gen).startswith(GENERATOR):
            raise UsageError(f"{out}: exists and is not a dataset semmap annotate wrote; choose another --out")


def convert_tasks(
    tasks: list[dict[str, Any]],
    out: str | Path,
    spec: ConvertSpec,
    images: ImageSource,
    *,
    raw_export: bytes | None = None,
    source: dict[str, Any] | None = None,
    data_key: str = "image",
) -> ConvertResult:
    """Write the dataset for exported ``tasks`` into ``out`` (replacing a dataset semmap wrote there before).

    The folder is built beside ``out`` and renamed onto it at the end, so a failure leaves the
    previous dataset as it was.

    Raises:
        UsageError: bad format or fractions, or ``out`` holds something else.
        ImageMissingError: a labelled task's image cannot be found; the message names the task and the paths tried.
    """
    if spec.fmt not in FORMATS:
        raise UsageError(f"--format {spec.fmt!r}: choose coco or voc")
    if not (0 <= spec.val_fraction < 1 and 0 <= spec.test_fraction < 1 and spec.val_fraction + spec.test_fraction < 1):
        raise UsageError("--val and --test fractions must be in [0, 1) and sum to less than 1")
    out = Path(out)
    _check_out(out)
    classes = list(spec.classes or ())
    res = ConvertResult(out, spec.fmt, classes, tasks=len(tasks))
    labelled: list[tuple[dict[str, Any], dict[str, Any]]] = []
    for k, t in enumerate(tasks):
        _check_task(t, k)
        state, ann = choose_annotation(t)
        if state == "unlabelled":
            res.unlabelled += 1
        elif state == "skipped":
            res.skipped += 1
        else:
            assert ann is not None
            labelled.append((t, ann))
    if not spec.classes:
        found = sorted(
            {name for t, a in labelled for name, _ in rectangles_of(a.get("result") or [], 100, 100, f"task {t.get('id')}")}
        )
        classes = found
    with atomic_output(out, directory=True) as tmp:
        (tmp / "JPEGImages").mkdir(parents=True)
        items: list[_Item] = []
        names_used: set[str] = set()
        for t, ann in labelled:
            url = str((t.get("data") or {}).get(data_key) or "")
            if not url:
                raise ImageMissingError(f"task {t.get('id')}: no {data_key!r} field in its data")
            data, w, h = _read_image(images(t, url), f"task {t.get('id')} image {url}")
            tid = safe_stem(str(t.get("id")), "x")
            key = safe_stem(task_frame_key(t, data_key) or "", f"task{tid}")
            fn = key + _ext(data, url)
            if fn in names_used:
                fn = f"{key}-{tid}{_ext(data, url)}"
            names_used.add(fn)
            (tmp / "JPEGImages" / fn).write_bytes(data)
            boxes = []
            for name, box in rectangles_of(ann.get("result") or [], w, h, f"task {t.get('id')}"):
                if box[2] - box[0] < 1 or box[3] - box[1] < 1:
                    res.boxes_dropped += 1
                    continue
                if name not in classes:
                    classes.append(name)
                    res.unknown_labels.append(name)
                boxes.append((name, [round(float(v), 2) for v in box]))
            if not boxes:
                res.negatives += 1
            for name in {n for n, _ in boxes}:
                res.images_per_class[name] = res.images_per_class.get(name, 0) + 1
            for name, _ in boxes:
                res.boxes_per_class[name] = res.boxes_per_class.get(name, 0) + 1
            d = t.get("data") or {}
            order = (int(d.get("stamp_ns") or 0), int(t.get("id") or 0))
            items.append(_Item(fn, w, h, boxes, str(d.get("session") or ""), order))
        groups: dict[str, list[_Item]] = {}
        for it in sorted(items, key=lambda i: i.order):
            groups.setdefault(it.session, []).append(it)
        splits = {k: v for k, v in split_items(groups, spec.val_fraction, spec.test_fraction).items() if v}
        res.images = len(items)
        res.classes = classes
        res.splits = {k: len(v) for k, v in splits.items()}
        cat = {c: k + 1 for k, c in enumerate(classes)}
        if spec.fmt == "coco":
            (tmp / "coco").mkdir()
            for split, its in splits.items():
                imgs: list[dict[str, Any]] = []
                anns: list[dict[str, Any]] = []
                for i, it in enumerate(its, 1):
                    imgs.append({"id": i, "file_name": it.file, "width": it.w, "height": it.h})
                    for name, (x0, y0, x1, y1) in it.boxes:
                        bw, bh = round(x1 - x0, 2), round(y1 - y0, 2)
                        anns.append(
                            {
                                "id": len(anns) + 1,
                                "image_id": i,
                                "category_id": cat[name],
                                "bbox": [x0, y0, bw, bh],
                                "area": round(bw * bh, 2),
                                "iscrowd": 0,
                                "ignore": 0,
                            }
                        )
                doc = {
                    "info": {"description": f"{GENERATOR}: Label Studio annotations", "version": "1"},
                    "images": imgs,
                    "annotations": anns,
                    "categories": [{"id": cat[c], "name": c, "supercategory": "object"} for c in classes],
                }
                (tmp / "coco" / f"instances_{split}.json").write_text(json.dumps(doc, indent=1) + "\n")
        else:
            (tmp / "Annotations").mkdir()
            (tmp / "ImageSets" / "Main").mkdir(parents=True)
            for split, its in splits.items():
                for it in its:
                    stem = it.file.rsplit(".", 1)[0]
                    (tmp / "Annotations" / f"{stem}.xml").write_bytes(_voc_xml(it.file, it.w, it.h, it.boxes))
                ids = "".join(it.file.rsplit(".", 1)[0] + "\n" for it in its)
                (tmp / "ImageSets" / "Main" / f"{split}.txt").write_text(ids)
        if raw_export is not None:
            (tmp / EXPORT_FILE).write_bytes(raw_export)
        counts = {k: v for k, v in res.as_dict().items() if k not in ("out", "fmt", "classes", "splits")}
        meta = {
            "schema": 1,
            "generator": f"{GENERATOR} ({(source or {}).get('command', 'convert')})",
            "format": spec.fmt,
            "classes": classes,
            "splits": res.splits,
            "split_rule": f"contiguous in time per session: val {spec.val_fraction}, test {spec.test_fraction}",
            "counts": counts,
            "source": {**(source or {}), "export": EXPORT_FILE if raw_export is not None else None},
        }
        (tmp / "dataset.json").write_text(json.dumps(meta, indent=1) + "\n")
    return res


_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff")


def _guess_data_key(tasks: list[dict[str, Any]]) -> str:
    """The task data field that holds the image: ``image``, else the first that looks like an image URL."""
    for t in tasks:
        d = t.get("data") or {}
        if "image" in d:
            return "image"
        for k, v in d.items():
            if isinstance(v, str) and (
                v.startswith(("/data/", "http://", "https://", "s3://", "gs://")) or v.lower().endswith(_IMAGE_SUFFIXES)
            ):
                return str(k)
    return "image"


def convert_export(
    export_file: str | Path,
    out: str | Path,
    spec: ConvertSpec,
    images_root: str | Path | None = None,
    label_config: str | Path | None = None,
) -> ConvertResult:
    """Offline: a Label Studio JSON export file (a task list) -> dataset.

    The class order is ``spec.classes`` when given, else the labels of ``label_config`` (an XML file or
    string, also naming the image field), else the sorted names found in the annotations.

    Raises:
        UsageError: the file is not a Label Studio JSON export.
    """
    path = Path(export_file)
    try:
        raw = path.read_bytes()
        tasks = json.loads(raw)
    except (OSError, ValueError) as e:
        raise UsageError(f"{path}: not a readable JSON export ({type(e).__name__}: {e})") from None
    if isinstance(tasks, dict):
        tasks = [tasks]
    if not isinstance(tasks, list) or not all(isinstance(t, dict) and "data" in t for t in tasks):
        raise UsageError(f"{path}: not a Label Studio JSON export (a list of tasks with 'data')")
    data_key = _guess_data_key(tasks)
    if label_config is not None:
        text = Path(label_config).read_text() if Path(str(label_config)).is_file() else str(label_config)
        cfg = parse_label_config(text, str(label_config))
        spec = ConvertSpec(spec.fmt, spec.val_fraction, spec.test_fraction, spec.classes or cfg.labels)
        data_key = cfg.data_key
    source = {"command": "convert", "export_file": str(path.resolve())}
    return convert_tasks(
        tasks, out, spec, offline_images(images_root, path.parent), raw_export=raw, source=source, data_key=data_key
    )
