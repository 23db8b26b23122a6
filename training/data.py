"""Detection datasets in COCO or Pascal VOC layout (what ``semmap simulate dataset`` and
``semmap annotate pull`` write), with SSD's training augmentation from torchvision ``transforms.v2``.

``DIR`` is recognised as:
- COCO: ``DIR/coco/instances_<split>.json`` (or ``DIR/annotations/instances_<split>.json``), images
  under ``DIR/JPEGImages`` or ``DIR/images`` or ``DIR/<split>``;
- VOC: ``DIR/Annotations/*.xml`` with ``DIR/ImageSets/Main/<split>.txt`` and ``DIR/JPEGImages``.
Class names come from the COCO categories (in id order) or, for VOC, from ``dataset.json`` when it
lists them, else the sorted names found in the annotations.
"""

from __future__ import annotations

import hashlib
import json
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torchvision import tv_tensors
from torchvision.transforms import v2

from toolkit.errors import UsageError

__all__ = [
    "DetectionDataset",
    "RepeatFactorSampler",
    "Sample",
    "collate",
    "eval_transform",
    "has_split",
    "load_split",
    "read_rgb",
    "repeat_factors",
    "ssd_train_transform",
]


@dataclass(frozen=True)
class Sample:
    """One image's annotations: boxes ``(N, 4)`` XYXY pixels, 1-based labels, difficult flags."""

    image: Path
    boxes: np.ndarray
    labels: np.ndarray
    difficult: np.ndarray
    width: int
    height: int


def _coco_json(root: Path, split: str) -> Path | None:
    for c in (root / "coco" / f"instances_{split}.json", root / "annotations" / f"instances_{split}.json"):
        if c.exists():
            return c
    return None


def _image_dir(root: Path, split: str) -> Path:
    for c in (root / "JPEGImages", root / "images", root / split):
        if c.is_dir():
            return c
    raise UsageError(f"{root}: no image folder (JPEGImages/, images/ or {split}/)")


def _load_coco(root: Path, path: Path, split: str) -> tuple[list[str], list[Sample], list[Path]]:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise UsageError(f"{path}: not a COCO json ({e})") from None
    cats = sorted(data.get("categories", []), key=lambda c: c["id"])
    if not cats:
        raise UsageError(f"{path}: no categories")
    classes = [c["name"] for c in cats]
    to_label = {c["id"]: k + 1 for k, c in enumerate(cats)}
    by_img: dict[int, list[dict[str, Any]]] = {}
    for a in data.get("annotations", []):
        by_img.setdefault(a["image_id"], []).append(a)
    img_dir = _image_dir(root, split)
    samples = []
    for im in data["images"]:
        anns = by_img.get(im["id"], [])
        boxes = np.array(
            [[a["bbox"][0], a["bbox"][1], a["bbox"][0] + a["bbox"][2], a["bbox"][1] + a["bbox"][3]] for a in anns], np.float32
        )
        samples.append(
            Sample(
                img_dir / im["file_name"],
                boxes.reshape(-1, 4),
                np.array([to_label[a["category_id"]] for a in anns], np.int64),
                np.array([bool(a.get("ignore", 0) or a.get("iscrowd", 0)) for a in anns], bool),
                int(im["width"]),
                int(im["height"]),
            )
        )
    return classes, samples, [path]


def _load_voc(root: Path, split: str) -> tuple[list[str], list[Sample], list[Path]]:
    ids_file = root / "ImageSets" / "Main" / f"{split}.txt"
    if not ids_file.exists():
        raise UsageError(f"{root}: VOC layout without ImageSets/Main/{split}.txt")
    ids = ids_file.read_text().split()
    parsed = []
    names: set[str] = set()
    files = [ids_file]
    for i in ids:
        xml = root / "Annotations" / f"{i}.xml"
        try:
            tree = ET.parse(xml).getroot()  # noqa: S314 - the user's own annotation files
        except (OSError, ET.ParseError) as e:
            raise UsageError(f"{xml}: cannot read VOC annotation ({e})") from None
        files.append(xml)
        objs = []
        for o in tree.findall("object"):
            bb = o.find("bndbox")
            if bb is None:
                raise UsageError(f"{xml}: object without bndbox")
            name = (o.findtext("name") or "").strip()
            names.add(name)
            # VOC boxes are 1-based inclusive: pixel-edge coordinates are (xmin - 1, ymin - 1, xmax, ymax).
            box = [float(bb.findtext(k) or 0) for k in ("xmin", "ymin", "xmax", "ymax")]
            objs.append((name, [box[0] - 1, box[1] - 1, box[2], box[3]], int(o.findtext("difficult") or 0)))
        size = tree.find("size")
        w = int(size.findtext("width") or 0) if size is not None else 0
        h = int(size.findtext("height") or 0) if size is not None else 0
        parsed.append((i, tree.findtext("filename") or f"{i}.jpg", objs, w, h))
    meta = root / "dataset.json"
    classes = json.loads(meta.read_text()).get("classes") if meta.exists() else None
    classes = list(classes) if classes else sorted(names)
    unknown = names - set(classes)
    if unknown:
        raise UsageError(f"{root}: VOC names not in the class list: {', '.join(sorted(unknown))}")
    lab = {c: k + 1 for k, c in enumerate(classes)}
    img_dir = _image_dir(root, split)
    samples = [
        Sample(
            img_dir / fn,
            np.array([o[1] for o in objs], np.float32).reshape(-1, 4),
            np.array([lab[o[0]] for o in objs], np.int64),
            np.array([bool(o[2]) for o in objs], bool),
            w,
            h,
        )
        for _, fn, objs, w, h in parsed
    ]
    return classes, samples, files


def has_split(root: str | Path, split: str) -> bool:
    """Whether ``root`` has annotations for ``split`` (COCO json or a non-empty VOC image set)."""
    r = Path(root)
    if _coco_json(r, split) is not None:
        return True
    ids = r / "ImageSets" / "Main" / f"{split}.txt"
    return (r / "Annotations").is_dir() and ids.exists() and bool(ids.read_text().split())


def load_split(root: str | Path, split: str) -> tuple[list[str], list[Sample], str]:
    """``(classes, samples, fingerprint)`` of one split; the fingerprint hashes the annotation files.

    Raises:
        UsageError: no COCO or VOC layout for ``split`` under ``root``, or malformed annotations.
    """
    r = Path(root)
    if not r.is_dir():
        raise UsageError(f"{r}: no such dataset folder")
    cj = _coco_json(r, split)
    if cj is not None:
        classes, samples, files = _load_coco(r, cj, split)
    elif (r / "Annotations").is_dir():
        classes, samples, files = _load_voc(r, split)
    else:
        raise UsageError(f"{r}: neither COCO (coco/instances_{split}.json) nor VOC (Annotations/) layout")
    if not samples:
        raise UsageError(f"{r}: split {split!r} has no images")
    h = hashlib.sha256()
    for f in files:
        h.update(f.read_bytes())
    return classes, samples, h.hexdigest()[:16]


def read_rgb(path: Path) -> np.ndarray:
    """A dataset image as a contiguous RGB ``uint8`` array.

    Raises:
        UsageError: the file cannot be read as an image.
    """
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise UsageError(f"{path}: cannot read image")
    return np.ascontiguousarray(bgr[..., ::-1])


def ssd_train_transform(size: int = 300, mean: list[float] | None = None) -> v2.Compose:
    """SSD's augmentation: zoom-out, IoU crop, horizontal flip, resize, photometric distortion.

    The image is first scaled to a short side of ``size`` and the (pixel-wise) photometric
    distortion runs last on the ``size`` x ``size`` crop: the same distribution of results as SSD's
    order, at about 60 % of the cost on a robot-camera image.
    """
    fill = [round(255 * m) for m in (mean or [0.485, 0.456, 0.406])]
    return v2.Compose(
        [
            v2.Resize(size, antialias=True),
            v2.RandomZoomOut(fill={tv_tensors.Image: fill, "others": 0}, side_range=(1.0, 3.0), p=0.5),
            v2.RandomIoUCrop(),
            v2.RandomHorizontalFlip(p=0.5),
            v2.Resize((size, size), antialias=True),
            v2.RandomPhotometricDistort(p=0.5),
            v2.SanitizeBoundingBoxes(min_size=2),
            v2.ToDtype(torch.float32, scale=True),
        ]
    )


def eval_transform(size: int = 300) -> v2.Compose:
    """Resize and scale only (evaluation)."""
    return v2.Compose([v2.Resize((size, size), antialias=True), v2.ToDtype(torch.float32, scale=True)])


class DetectionDataset(torch.utils.data.Dataset[tuple[Any, dict[str, Any]]]):
    """Images as ``tv_tensors.Image`` with their boxes; difficult boxes are left out of training targets."""

    def __init__(self, samples: list[Sample], transform: v2.Compose | None, keep_difficult: bool = False) -> None:
        self.samples = samples
        self.transform = transform
        self.keep_difficult = keep_difficult

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> tuple[Any, dict[str, Any]]:
        s = self.samples[i]
        img = torch.from_numpy(read_rgb(s.image)).permute(2, 0, 1)
        keep = np.ones(len(s.labels), bool) if self.keep_difficult else ~s.difficult
        h, w = img.shape[-2:]
        target = {
            "boxes": tv_tensors.BoundingBoxes(torch.from_numpy(s.boxes[keep]), format="XYXY", canvas_size=(h, w)),
            "labels": torch.from_numpy(s.labels[keep]),
        }
        image = tv_tensors.Image(img)
        if self.transform is not None:
            image, target = self.transform(image, target)
        return image, target


def repeat_factors(samples: list[Sample], n_classes: int, threshold: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Repeat-factor sampling (Gupta et al., LVIS, 2019): a class held by a share f of the images
    (counting its non-difficult boxes) gets the factor max(1, sqrt(threshold / f)), an image the
    largest factor of its classes (1 with none). Returns the images' factors and, per class (index
    0 = label 1), its image share and factor. ``threshold`` 0 gives every image 1."""
    held = np.zeros((len(samples), n_classes), bool)
    for i, s in enumerate(samples):
        labels = s.labels[~s.difficult]
        labels = labels[(labels >= 1) & (labels <= n_classes)]
        held[i, labels - 1] = True
    share = held.mean(0) if len(samples) else np.zeros(n_classes)
    per_class = np.ones(n_classes)
    if threshold > 0:
        per_class = np.maximum(np.where(share > 0, np.sqrt(threshold / np.maximum(share, 1e-12)), 1.0), 1.0)
    factors = np.where(held.any(1), (held * per_class).max(1), 1.0)
    return factors, share, per_class


class RepeatFactorSampler(torch.utils.data.Sampler[int]):
    """Each epoch, image i appears floor(r_i) times plus once more with probability frac(r_i)
    (stochastic rounding, so rare classes are seen r times as often on average), in a random order;
    both drawn from ``generator``."""

    def __init__(self, factors: np.ndarray, generator: torch.Generator) -> None:
        self.factors = torch.as_tensor(np.asarray(factors, np.float64))
        self.generator = generator
        self._epoch: list[int] | None = None

    def _draw(self) -> list[int]:
        whole = torch.floor(self.factors)
        extra = torch.rand(len(self.factors), generator=self.generator, dtype=torch.float64) < self.factors - whole
        reps = (whole + extra).to(torch.int64)
        idx = torch.repeat_interleave(torch.arange(len(self.factors)), reps)
        return idx[torch.randperm(len(idx), generator=self.generator)].tolist()

    def __iter__(self) -> Any:
        order = self._epoch if self._epoch is not None else self._draw()
        self._epoch = None
        return iter(order)

    def __len__(self) -> int:
        # The next epoch's draw, kept for the iteration that follows (a loader asks its length first).
        if self._epoch is None:
            self._epoch = self._draw()
        return len(self._epoch)


def collate(batch: list[tuple[Any, dict[str, Any]]]) -> tuple[list[Any], list[dict[str, Any]]]:
    return [b[0] for b in batch], [b[1] for b in batch]
