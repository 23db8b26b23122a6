"""The detector: SSD300 with the paper's Light_L base net (or torchvision's VGG16 baseline), and its checkpoints.

Light_L replaces SSD's VGG16 base with a plain conv-pool stack (3x3 convolutions with batch norm and
ReLU, 2x2 max-pools) of about 1.5 M parameters that yields SSD300's two base source maps, 38x38 and
19x19. SSD's auxiliary layers follow (1x1 reduce, 3x3 stride 2, down to 1x1), at half VGG-SSD's
widths, giving the six source maps with 4/6/6/6/4/4 default boxes per cell (8,732 boxes) as in
SSD300. Everything else is torchvision's SSD: default boxes, matching, the smooth-L1 + softmax loss
with 3:1 hard negatives, and batched NMS.

A checkpoint (``torch.save`` of a plain dict, loadable with ``weights_only=True``) holds the weights
and the metadata needed to rebuild and use the model: classes, input size, mean/std, base net, the
training command, the dataset fingerprint and the semmap version.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from toolkit.detector.constants import BUNDLED_WEIGHTS, IMAGE_MEAN, IMAGE_STD
from toolkit.records import Detections

if TYPE_CHECKING:
    from toolkit.detector.inference import Detector, export_onnx, postprocess, preprocess
    from toolkit.detector.model import (
        BASE_NETS,
        LightLBackbone,
        SSDCore,
        build_model,
        default_boxes,
        fuse_batchnorm,
        load_checkpoint,
        model_stats,
        save_checkpoint,
    )

# Loaded on first use (PEP 562): torch and torchvision take seconds to import, and a detector that
# runs an exported network with ONNX Runtime needs neither.
_LAZY = {
    **dict.fromkeys(("Detector", "export_onnx", "postprocess", "preprocess"), "toolkit.detector.inference"),
    **dict.fromkeys(
        (
            "BASE_NETS",
            "LightLBackbone",
            "SSDCore",
            "build_model",
            "default_boxes",
            "fuse_batchnorm",
            "load_checkpoint",
            "model_stats",
            "save_checkpoint",
        ),
        "toolkit.detector.model",
    ),
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "BASE_NETS",
    "BUNDLED_WEIGHTS",
    "IMAGE_MEAN",
    "IMAGE_STD",
    "Detections",
    "Detector",
    "LightLBackbone",
    "SSDCore",
    "build_model",
    "default_boxes",
    "export_onnx",
    "fuse_batchnorm",
    "load_checkpoint",
    "model_stats",
    "postprocess",
    "preprocess",
    "save_checkpoint",
]
