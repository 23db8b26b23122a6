"""Label Studio's data formats: the labelling config, rectangle results, task image URLs.

Label Studio stores a rectangle as ``value = {x, y, width, height, rotation}``: the top-left corner
and the size in **percent** of the image (origin at the image's top-left corner, y down), and a
rotation in degrees, clockwise about that corner. :func:`percent_to_xyxy` and
:func:`xyxy_to_percent` are the one place where these meet semmap's pixel boxes
(``xyxy``, pixel-edge coordinates: pixel u spans [u, u+1)).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qs, quote, urlsplit
from xml.sax.saxutils import quoteattr

import numpy as np
from numpy.typing import NDArray

from toolkit.errors import InputError, UsageError
from toolkit.records import Detections

__all__ = [
    "LabelConfig",
    "image_url_kind",
    "local_files_path",
    "local_files_url",
    "parse_label_config",
    "percent_to_xyxy",
    "prediction_result",
    "rectangles_of",
    "xyxy_to_percent",
]

# Distinct colours for the label buttons (Label Studio picks random ones otherwise).
_COLOURS = ("#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4", "#f032e6", "#bfef45", "#fabed4", "#469990")


@dataclass(frozen=True)
class LabelConfig:
    """What semmap needs of a project's labelling config.

    Attributes:
        labels: class names of the ``RectangleLabels`` control, in config order.
        from_name: the control's ``name`` (results carry it as ``from_name``).
        to_name: the ``Image`` tag's ``name`` (``to_name``).
        data_key: the task data field that holds the image URL (``$image`` -> ``image``).
    """

    labels: tuple[str, ...]
    from_name: str = "label"
    to_name: str = "image"
    data_key: str = "image"

    def xml(self) -> str:
        """The config as Label Studio XML: one zoomable image and one RectangleLabels control."""
        lines = [
            "<View>",
            f'  <Image name={quoteattr(self.to_name)} value="${self.data_key}" zoom="true" zoomControl="true"/>',
            f"  <RectangleLabels name={quoteattr(self.from_name)} toName={quoteattr(self.to_name)}>",
        ]
        for k, name in enumerate(self.labels):
            lines.append(f"    <Label value={quoteattr(name)} background={quoteattr(_COLOURS[k % len(_COLOURS)])}/>")
        lines += ["  </RectangleLabels>", "</View>"]
        return "\n".join(lines) + "\n"

    def with_labels(self, labels: tuple[str, ...]) -> LabelConfig:
        """The same tags with another label list."""
        return LabelConfig(labels, self.from_name, self.to_name, self.data_key)


def parse_label_config(xml: str, where: str = "label config") -> LabelConfig:
    """Read the first ``RectangleLabels`` control and the ``Image`` tag it points at.

    Raises:
        UsageError: not XML, or no RectangleLabels control on an Image (``where`` names the project).
    """
    try:
        root = ET.fromstring(xml)  # noqa: S314 - a labelling config from the user's own server
    except ET.ParseError as e:
        raise UsageError(f"{where}: the labelling config is not XML ({e})") from None
    control = next((el for el in root.iter() if el.tag == "RectangleLabels"), None)
    if control is None:
        raise UsageError(f"{where}: the labelling config has no RectangleLabels control (semmap labels boxes)")
    to_name = control.get("toName", "")
    image = next((el for el in root.iter() if el.tag == "Image" and el.get("name") == to_name), None)
    if image is None:
        raise UsageError(f"{where}: RectangleLabels points at {to_name!r}, which is not an Image tag")
    value = image.get("value", "")
    if not value.startswith("$"):
        raise UsageError(f"{where}: the Image tag's value {value!r} is not a task field ($name)")
    labels = tuple(el.get("value", "") for el in control.iter() if el.tag == "Label")
    return LabelConfig(labels, control.get("name", "label"), to_name, value[1:])


def percent_to_xyxy(value: dict[str, Any], width: int, height: int) -> NDArray[np.float64]:
    """A Label Studio rectangle ``value`` as a pixel box ``[x0, y0, x1, y1]`` in an image of ``width`` x ``height``.

    A rotated rectangle becomes the axis-aligned box around its four corners (the rotation is done
    in pixels, so it is right for images that are not square). The box is clipped to the image.
    """
    x0 = float(value["x"]) * width / 100.0
    y0 = float(value["y"]) * height / 100.0
    w = float(value["width"]) * width / 100.0
    h = float(value["height"]) * height / 100.0
    rot = float(value.get("rotation") or 0.0)
    if rot % 360.0:
        c, s = math.cos(math.radians(rot)), math.sin(math.radians(rot))
        # corners relative to the top-left corner, rotated clockwise on screen (y points down)
        corners = np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])
        xs = x0 + corners[:, 0] * c - corners[:, 1] * s
        ys = y0 + corners[:, 0] * s + corners[:, 1] * c
        box = np.array([xs.min(), ys.min(), xs.max(), ys.max()])
    else:
        box = np.array([x0, y0, x0 + w, y0 + h])
    box[[0, 2]] = np.clip(box[[0, 2]], 0.0, width)
    box[[1, 3]] = np.clip(box[[1, 3]], 0.0, height)
    return box


def xyxy_to_percent(box: NDArray[np.floating] | list[float], width: int, height: int) -> dict[str, float]:
    """A pixel box ``[x0, y0, x1, y1]`` as Label Studio's ``{x, y, width, height, rotation}`` (percent)."""
    x0, y0, x1, y1 = (float(v) for v in box)
    return {
        "x": 100.0 * x0 / width,
        "y": 100.0 * y0 / height,
        "width": 100.0 * (x1 - x0) / width,
        "height": 100.0 * (y1 - y0) / height,
        "rotation": 0.0,
    }


def prediction_result(dets: Detections, cfg: LabelConfig, width: int, height: int, prefix: str = "p") -> list[dict[str, Any]]:
    """The ``result`` list of a prediction: one ``rectanglelabels`` region per box, with its score.

    Raises:
        UsageError: a box's class is not one of the project's labels.
    """
    out = []
    for k, (box, name, score) in enumerate(zip(dets.boxes_xyxy, dets.names, dets.scores, strict=True)):
        if name not in cfg.labels:
            raise UsageError(f"class {name!r} is not a label of the project (labels: {', '.join(cfg.labels)})")
        out.append(
            {
                "id": f"{prefix}{k}",
                "from_name": cfg.from_name,
                "to_name": cfg.to_name,
                "type": "rectanglelabels",
                "original_width": int(width),
                "original_height": int(height),
                "image_rotation": 0,
                "score": round(float(score), 4),
                "value": {**xyxy_to_percent(box, width, height), "rectanglelabels": [name]},
            }
        )
    return out


def rectangles_of(
    result: list[dict[str, Any]], width: int, height: int, where: str = "result"
) -> list[tuple[str, NDArray[np.float64]]]:
    """``(label, xyxy pixel box)`` of every labelled rectangle of an annotation or prediction result.

    Regions that are not rectangles, or carry no label, are left out.

    Raises:
        InputError: a region that is not an object, labels that are not a list of strings, or a
            coordinate that is not a finite number (``where`` names the task in the message).
    """
    if not isinstance(result, list):
        raise InputError(f"{where}: 'result' is a {type(result).__name__}, not a list of regions")
    out = []
    for i, r in enumerate(result):
        if not isinstance(r, dict):
            raise InputError(f"{where}, region {i}: a {type(r).__name__}, not an object")
        v = r.get("value") or {}
        if not isinstance(v, dict):
            raise InputError(f"{where}, region {i}: 'value' is a {type(v).__name__}, not an object")
        names = v.get("rectanglelabels") or v.get("labels") or []
        if r.get("type") not in ("rectanglelabels", "rectangle", "labels") or not names:
            continue
        if not isinstance(names, list) or not all(isinstance(n, str) and n for n in names):
            raise InputError(f'{where}, region {i}: labels {names!r} are not a list of names (Label Studio writes ["sofa"])')
        if not all(k in v for k in ("x", "y", "width", "height")):
            continue
        for k in ("x", "y", "width", "height", "rotation"):
            x = v.get(k, 0.0)
            if x is None and k == "rotation":
                continue
            if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
                unit = "degrees" if k == "rotation" else "percent of the image"
                raise InputError(f"{where}, region {i}: value.{k} = {x!r} is not a finite number ({unit})")
        out.append((names[0], percent_to_xyxy(v, width, height)))
    return out


def local_files_url(relative_path: str) -> str:
    """The task URL Label Studio serves a local file under its ``LOCAL_FILES_DOCUMENT_ROOT`` by."""
    return "/data/local-files/?d=" + quote(relative_path.replace("\\", "/"), safe="/")


def local_files_path(url: str) -> str | None:
    """The ``d`` path of a local-files URL (relative to the document root), or ``None`` for other URLs."""
    parts = urlsplit(url)
    if not parts.path.rstrip("/").endswith("/data/local-files"):
        return None
    d = parse_qs(parts.query).get("d")
    return d[0] if d else None


def image_url_kind(url: str) -> str:
    """``local-files``, ``upload`` (stored by the server), ``http`` (elsewhere) or ``path`` (a plain file path)."""
    if local_files_path(url) is not None:
        return "local-files"
    parts = urlsplit(url)
    if parts.path.startswith("/data/upload/"):
        return "upload"
    if parts.scheme in ("http", "https"):
        return "http"
    return "path"
