"""The network: SSD300 with the Light_L base (or VGG16), its default boxes, its checkpoints, and the
batch-norm-folded core used for inference and ONNX export."""

from __future__ import annotations

import math
import pickle
from collections import OrderedDict
from pathlib import Path
from typing import Any, ClassVar

import torch
from torch import nn
from torchvision.models.detection.anchor_utils import DefaultBoxGenerator
from torchvision.models.detection.ssd import SSD, SSDHead

from toolkit.detector.constants import BUNDLED_WEIGHTS, IMAGE_MEAN, IMAGE_STD
from toolkit.errors import InputError, UsageError
from toolkit.version import __version__

__all__ = [
    "BASE_NETS",
    "BUNDLED_WEIGHTS",
    "CHECKPOINT_FORMAT",
    "IMAGE_MEAN",
    "IMAGE_STD",
    "LightLBackbone",
    "SSDCore",
    "build_model",
    "default_boxes",
    "fuse_batchnorm",
    "load_checkpoint",
    "model_stats",
    "save_checkpoint",
    "weights_checksum",
]

BASE_NETS = ("light_l", "vgg16")
#: :func:`weights_checksum` of the bundled model (written before checkpoints stored their own)
BUNDLED_WEIGHTS_SHA256 = "bc84f196f3301cd31c62cdb0b71a1b873ff5314aa231e6ecd150876aabac8529"
CHECKPOINT_FORMAT = 1


def _conv(cin: int, cout: int, k: int = 3, stride: int = 1, pad: int | None = None) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride, k // 2 if pad is None else pad, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)
    )


class LightLBackbone(nn.Module):
    """Light_L base net plus SSD's auxiliary layers; returns the six source maps.

    Base (300x300 input; 3x3 convs unless noted): 8 - pool - 16 - pool - 32 - pool - 64, 1x1 128
    [38x38 source] - pool - 192, 256, 288 [19x19 source]: 1.36 M parameters, most of them at 19x19
    where a parameter costs the fewest operations. Extras: (1x1 128, 3x3/2 256) 10x10,
    (1x1 64, 3x3/2 128) 5x5, (1x1 64, 3x3 valid 128) 3x3, (1x1 64, 3x3 valid 128) 1x1.
    """

    out_channels: ClassVar[tuple[int, ...]] = (128, 288, 256, 128, 128, 128)

    def __init__(self) -> None:
        super().__init__()
        self.base1 = nn.Sequential(
            _conv(3, 8),
            nn.MaxPool2d(2),  # 150
            _conv(8, 16),
            nn.MaxPool2d(2),  # 75
            _conv(16, 32),
            nn.MaxPool2d(2, ceil_mode=True),  # 38
            _conv(32, 64),
            _conv(64, 128, 1),
        )
        self.base2 = nn.Sequential(nn.MaxPool2d(2), _conv(128, 192), _conv(192, 256), _conv(256, 288))  # 19
        self.extras = nn.ModuleList(
            [
                nn.Sequential(_conv(288, 128, 1), _conv(128, 256, 3, 2)),  # 10
                nn.Sequential(_conv(256, 64, 1), _conv(64, 128, 3, 2)),  # 5
                nn.Sequential(_conv(128, 64, 1), _conv(64, 128, 3, 1, 0)),  # 3
                nn.Sequential(_conv(128, 64, 1), _conv(64, 128, 3, 1, 0)),  # 1
            ]
        )

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        feats = OrderedDict()
        x = self.base1(x)
        feats["0"] = x
        x = self.base2(x)
        feats["1"] = x
        for k, layer in enumerate(self.extras):
            x = layer(x)
            feats[str(k + 2)] = x
        return feats


def _light_l_last_map(size: int) -> int:
    """The side of Light_L's last source map for a ``size`` x ``size`` input (see the layers)."""
    f = math.ceil((size // 2 // 2) / 2)  # two floor pools, one ceil pool: the 38x38 map at 300
    f = f // 2  # the 19x19 map
    f = math.ceil(math.ceil(f / 2) / 2)  # two 3x3 stride-2 convolutions, padded: 10, then 5
    return f - 4  # two 3x3 valid convolutions: 3, then 1


_ONE_BY_ONE = [s for s in range(64, 2049) if _light_l_last_map(s) == 1]
#: Input sides at which Light_L's last source map is 1x1 (300 is SSD300's).
LIGHT_L_SIZES = range(_ONE_BY_ONE[0], _ONE_BY_ONE[-1] + 1)
#: Why another input side is refused (one wording for checkpoints and ``semmap train --input-size``).
LIGHT_L_SIZE_RULE = (
    f"Light_L's source maps need an input of {LIGHT_L_SIZES.start} to {LIGHT_L_SIZES.stop - 1} pixels (its last map must be 1x1)"
)


def _anchors(size: int = 300) -> DefaultBoxGenerator:
    """SSD300's default boxes; at another input size their centres follow the source maps' own
    grids (``steps=None``: cell centres at ``(j + 0.5) / f``), the same scales and aspect ratios."""
    return DefaultBoxGenerator(
        [[2], [2, 3], [2, 3], [2, 3], [2], [2]],
        scales=[0.07, 0.15, 0.33, 0.51, 0.69, 0.87, 1.05],
        steps=[8, 16, 32, 64, 100, 300] if size == 300 else None,
    )


def build_model(
    num_classes: int,
    base_net: str = "light_l",
    size: int = 300,
    score_thresh: float = 0.01,
    nms_thresh: float = 0.45,
    detections_per_img: int = 200,
) -> SSD:
    """An untrained SSD300 with ``num_classes`` classes plus the background.

    Raises:
        UsageError: unknown base net.
    """
    if base_net == "light_l":
        backbone = LightLBackbone()
        anchors = _anchors(size)
        head = SSDHead(list(backbone.out_channels), anchors.num_anchors_per_location(), num_classes + 1)
        model = SSD(
            backbone,
            anchors,
            (size, size),
            num_classes + 1,
            image_mean=IMAGE_MEAN,
            image_std=IMAGE_STD,
            head=head,
            score_thresh=score_thresh,
            nms_thresh=nms_thresh,
            detections_per_img=detections_per_img,
            topk_candidates=200,
        )
        for m in model.modules():
            if isinstance(m, nn.Conv2d) and m.bias is None:
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        return model
    if base_net == "vgg16":
        from torchvision.models.detection import ssd300_vgg16

        model = ssd300_vgg16(
            weights=None,
            weights_backbone=None,
            num_classes=num_classes + 1,
            score_thresh=score_thresh,
            nms_thresh=nms_thresh,
            detections_per_img=detections_per_img,
            topk_candidates=200,
        )
        model.transform.min_size = (size,)
        model.transform.max_size = size
        return model
    raise UsageError(f"unknown base net {base_net!r}; choose one of {', '.join(BASE_NETS)}")


def model_stats(model: SSD, size: int = 300) -> dict[str, Any]:
    """Parameter counts (base, extras, head, total) and GFLOPs of one ``size`` x ``size`` forward pass."""
    from torch.utils.flop_counter import FlopCounterMode

    def n(m: nn.Module) -> int:
        return sum(p.numel() for p in m.parameters())

    bb = model.backbone
    if isinstance(bb, LightLBackbone):
        base = n(bb.base1) + n(bb.base2)
        extras = n(bb.extras)
    else:  # torchvision's SSDFeatureExtractorVGG
        extras = n(bb.extra)
        base = n(bb) - extras
    head = n(model.head)
    was = model.training
    model.eval()
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        feats = bb(torch.zeros(1, 3, size, size))
        model.head(list(feats.values()))
    model.train(was)
    return {
        "params_base": base,
        "params_extras": extras,
        "params_head": head,
        "params_total": n(model),
        "gflops": fc.get_total_flops() / 1e9,
    }


# ------------------------------------------------------------------------------------------------ checkpoints
def save_checkpoint(path: str | Path, model: SSD, meta: dict[str, Any], extra: dict[str, Any] | None = None) -> None:
    """Write ``{format, meta, state_dict, ...extra}`` atomically (loads with ``weights_only=True``)."""
    from toolkit.files import atomic_output

    state = model.state_dict()
    payload = {
        "format": CHECKPOINT_FORMAT,
        "meta": {**meta, "semmap": __version__},
        "state_dict": state,
        "weights_sha256": weights_checksum(state),
        **(extra or {}),
    }
    with atomic_output(Path(path)) as tmp:
        torch.save(payload, tmp)


def weights_checksum(state_dict: dict[str, Any]) -> str:
    """SHA-256 over every tensor's name, dtype, shape and bytes, in name order: what
    :func:`save_checkpoint` stores so that :func:`load_checkpoint` can tell damaged weights."""
    import hashlib

    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name]
        if not isinstance(t, torch.Tensor):
            continue
        t = t.detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def _check_meta(p: Path, meta: Any) -> None:
    if not isinstance(meta, dict):
        raise InputError(f"{p}: checkpoint 'meta' is a {type(meta).__name__}, not a mapping")
    classes = meta.get("classes")
    if not isinstance(classes, list | tuple) or not classes or not all(isinstance(c, str) and c for c in classes):
        raise InputError(f"{p}: checkpoint meta 'classes' is {classes!r}, not a list of class names")
    if meta.get("base_net") not in ("light_l", "vgg16"):
        raise InputError(f"{p}: checkpoint meta 'base_net' is {meta.get('base_net')!r}, not light_l or vgg16")
    size = meta.get("input_size")
    if isinstance(size, bool) or not isinstance(size, int) or not 64 <= size <= 2048:
        raise InputError(f"{p}: checkpoint meta 'input_size' is {size!r}, not an image side of 64 to 2048 pixels")
    if meta["base_net"] == "light_l" and size not in LIGHT_L_SIZES:
        raise InputError(f"{p}: checkpoint meta 'input_size' is {size}, but {LIGHT_L_SIZE_RULE}")


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[SSD, dict[str, Any], dict[str, Any]]:
    """Rebuild the model of a checkpoint; returns ``(model, meta, payload)``.

    Only tensors and plain data are loaded (``weights_only``): a file that holds other Python
    objects is refused, not run. When the checkpoint stores ``weights_sha256`` (every checkpoint
    this version writes; the bundled model's is :data:`BUNDLED_WEIGHTS_SHA256`), the weights must
    match it.

    Raises:
        UsageError: missing file.
        InputError: not a loadable or not a semmap checkpoint, metadata of the wrong type, weights
            that do not fit the model, or weights that differ from their checksum.
    """
    p = Path(path)
    if not p.exists():
        raise UsageError(f"{p}: no such checkpoint")
    try:
        payload = torch.load(p, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError:
        raise InputError(
            f"{p}: refused: it holds Python objects besides tensors and plain data, which semmap does not load "
            "(a checkpoint semmap wrote never does)"
        ) from None
    except Exception as e:
        first = (str(e).strip().splitlines() or [""])[0][:160]
        raise InputError(f"{p}: not a loadable checkpoint ({type(e).__name__}: {first})") from None
    if not isinstance(payload, dict) or "meta" not in payload or "state_dict" not in payload:
        raise InputError(f"{p}: not a semmap detector checkpoint (no meta/state_dict)")
    meta = payload["meta"]
    _check_meta(p, meta)
    state = payload["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise InputError(f"{p}: checkpoint 'state_dict' is not a mapping of tensors")
    stored = payload.get("weights_sha256") or (BUNDLED_WEIGHTS_SHA256 if p.resolve() == BUNDLED_WEIGHTS else None)
    if stored is not None and stored != weights_checksum(state):
        raise InputError(f"{p}: the weights do not match their checksum: the file was changed or damaged after it was written")
    model = build_model(len(meta["classes"]), meta["base_net"], int(meta["input_size"]))
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        first = str(e).strip().splitlines()[0]
        raise InputError(
            f"{p}: weights do not match a {meta['base_net']} model with {len(meta['classes'])} classes: {first}"
        ) from None
    return model, meta, payload


class SSDCore(nn.Module):
    """The network alone: normalised ``(N, 3, S, S)`` -> class logits ``(N, A, C+1)``, box offsets ``(N, A, 4)``.

    This is what ONNX export writes; :func:`preprocess` and :func:`postprocess` do the rest, the
    same for every runtime.
    """

    def __init__(self, model: SSD) -> None:
        super().__init__()
        self.backbone = model.backbone
        self.head = model.head

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.head(list(self.backbone(x).values()))
        return out["cls_logits"], out["bbox_regression"]


def fuse_batchnorm(module: nn.Module) -> nn.Module:
    """Fold every ``Conv2d -> BatchNorm2d`` pair of ``_conv`` blocks into one biased convolution (inference)."""
    for name, child in module.named_children():
        if (
            isinstance(child, nn.Sequential)
            and len(child) >= 2
            and isinstance(child[0], nn.Conv2d)
            and isinstance(child[1], nn.BatchNorm2d)
        ):
            conv, bn = child[0], child[1]
            assert bn.running_var is not None
            assert bn.running_mean is not None
            fused = nn.Conv2d(
                conv.in_channels,
                conv.out_channels,
                conv.kernel_size,  # type: ignore[arg-type]
                conv.stride,  # type: ignore[arg-type]
                conv.padding,  # type: ignore[arg-type]
                conv.dilation,  # type: ignore[arg-type]
                conv.groups,
                bias=True,
            )
            scale = bn.weight.detach() / torch.sqrt(bn.running_var + bn.eps)
            fused.weight.data = conv.weight.detach() * scale[:, None, None, None]
            bias = conv.bias.detach() if conv.bias is not None else torch.zeros_like(bn.running_mean)
            fused.bias.data = (bias - bn.running_mean) * scale + bn.bias.detach()  # type: ignore[union-attr]
            setattr(module, name, nn.Sequential(fused, *list(child)[2:]))
        else:
            fuse_batchnorm(child)
    return module


def default_boxes(model: SSD, size: int) -> torch.Tensor:
    """The model's default boxes ``(A, 4)`` XYXY in ``size`` x ``size`` pixels."""
    from torchvision.models.detection.image_list import ImageList

    was = model.training
    model.eval()
    with torch.no_grad():
        x = torch.zeros(1, 3, size, size)
        feats = list(model.backbone(x).values())
        anchors = model.anchor_generator(ImageList(x, [(size, size)]), feats)[0]
    model.train(was)
    return anchors
