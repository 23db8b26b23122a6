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

import math
from collections import OrderedDict
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn
from torchvision.models.detection.anchor_utils import DefaultBoxGenerator
from torchvision.models.detection.ssd import SSD, SSDHead

from toolkit.config import DetectorConfig
from toolkit.devices import resolve_device
from toolkit.errors import UsageError
from toolkit.geometry import nms
from toolkit.records import Detections, Frame
from toolkit.version import __version__

__all__ = [
    "BASE_NETS",
    "BUNDLED_WEIGHTS",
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

BASE_NETS = ("light_l", "vgg16")
IMAGE_MEAN = [0.485, 0.456, 0.406]
IMAGE_STD = [0.229, 0.224, 0.225]
BUNDLED_WEIGHTS = Path(__file__).parent / "data" / "light_l_sim.pt"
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


def _anchors() -> DefaultBoxGenerator:
    return DefaultBoxGenerator(
        [[2], [2, 3], [2, 3], [2, 3], [2], [2]],
        scales=[0.07, 0.15, 0.33, 0.51, 0.69, 0.87, 1.05],
        steps=[8, 16, 32, 64, 100, 300],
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
        anchors = _anchors()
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

    payload = {
        "format": CHECKPOINT_FORMAT,
        "meta": {**meta, "semmap": __version__},
        "state_dict": model.state_dict(),
        **(extra or {}),
    }
    with atomic_output(Path(path)) as tmp:
        torch.save(payload, tmp)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[SSD, dict[str, Any], dict[str, Any]]:
    """Rebuild the model of a checkpoint; returns ``(model, meta, payload)``.

    Raises:
        UsageError: missing file, not a semmap checkpoint, or weights that do not fit the model.
    """
    p = Path(path)
    if not p.exists():
        raise UsageError(f"{p}: no such checkpoint")
    try:
        payload = torch.load(p, map_location=map_location, weights_only=True)
    except Exception as e:
        raise UsageError(f"{p}: not a loadable checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(payload, dict) or "meta" not in payload or "state_dict" not in payload:
        raise UsageError(f"{p}: not a semmap detector checkpoint (no meta/state_dict)")
    meta = payload["meta"]
    try:
        model = build_model(len(meta["classes"]), meta["base_net"], int(meta["input_size"]))
    except KeyError as e:
        raise UsageError(f"{p}: checkpoint metadata lacks {e}") from None
    try:
        model.load_state_dict(payload["state_dict"])
    except RuntimeError as e:
        first = str(e).strip().splitlines()[0]
        raise UsageError(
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


def preprocess(images: list[np.ndarray], size: int, mean: list[float], std: list[float]) -> np.ndarray:
    """RGB ``uint8`` images of any size -> normalised ``(N, 3, size, size)`` float32 (bilinear resize)."""
    import cv2

    m = np.array(mean, np.float32) * 255.0
    sd = np.array(std, np.float32) * 255.0
    out = np.empty((len(images), 3, size, size), np.float32)
    for k, im in enumerate(images):
        r = cv2.resize(im, (size, size), interpolation=cv2.INTER_LINEAR).astype(np.float32)
        out[k] = ((r - m) / sd).transpose(2, 0, 1)
    return out


BOX_CODER_WEIGHTS = (10.0, 10.0, 5.0, 5.0)  # torchvision SSD's
BOX_XFORM_CLIP = math.log(1000.0 / 16)


def _decode(rel: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """torchvision's ``BoxCoder.decode_single`` in numpy: ``(N, 4)`` offsets on ``(N, 4)`` XYXY anchors."""
    wx, wy, ww, wh = BOX_CODER_WEIGHTS
    w = anchors[:, 2] - anchors[:, 0]
    h = anchors[:, 3] - anchors[:, 1]
    cx = anchors[:, 0] + 0.5 * w
    cy = anchors[:, 1] + 0.5 * h
    dw = np.minimum(rel[:, 2] / ww, BOX_XFORM_CLIP)
    dh = np.minimum(rel[:, 3] / wh, BOX_XFORM_CLIP)
    pcx, pcy = rel[:, 0] / wx * w + cx, rel[:, 1] / wy * h + cy
    pw, ph = np.exp(dw) * w, np.exp(dh) * h
    return np.stack([pcx - 0.5 * pw, pcy - 0.5 * ph, pcx + 0.5 * pw, pcy + 0.5 * ph], 1)


def postprocess(
    cls_logits: torch.Tensor | np.ndarray,
    bbox_regression: torch.Tensor | np.ndarray,
    anchors: torch.Tensor | np.ndarray,
    sizes: list[tuple[int, int]],
    input_size: int,
    score_thresh: float = 0.01,
    nms_thresh: float = 0.45,
    topk: int = 200,
    max_det: int = 200,
) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """torchvision SSD's post-processing: softmax, per-class threshold and top-k, decode, batched NMS;
    boxes scaled from the network input to each image's ``(height, width)``.

    Done in numpy (single-threaded, no torch thread pool to wake, which matters beside ONNX
    Runtime's threads), and only the (anchor, class) pairs above the threshold are decoded: a few
    dozen of 8,732 x classes. The test suite checks it against torchvision's ``postprocess_detections``."""
    logits_all = np.asarray(cls_logits, np.float32)
    regs_all = np.asarray(bbox_regression, np.float32)
    anc = np.asarray(anchors, np.float32)
    out = []
    for regs, logits, (h, w) in zip(regs_all, logits_all, sizes, strict=True):
        e = np.exp(logits - logits.max(1, keepdims=True))
        fg = (e / e.sum(1, keepdims=True))[:, 1:]
        a_idx, c_idx = np.nonzero(fg > score_thresh)
        sc = fg[a_idx, c_idx]
        counts = np.bincount(c_idx, minlength=fg.shape[1])
        if (counts > topk).any():  # torchvision keeps the top-k candidates of each class
            keep_mask = np.ones(len(sc), bool)
            for c in np.nonzero(counts > topk)[0]:
                idx = np.nonzero(c_idx == c)[0]
                keep_mask[idx[np.argsort(-sc[idx], kind="stable")[topk:]]] = False
            a_idx, c_idx, sc = a_idx[keep_mask], c_idx[keep_mask], sc[keep_mask]
        boxes = np.clip(_decode(regs[a_idx], anc[a_idx]), 0.0, float(input_size))
        lab = (c_idx + 1).astype(np.int64)
        keep = nms(boxes, sc, nms_thresh, lab)[:max_det]
        scale = np.array([w / input_size, h / input_size, w / input_size, h / input_size], np.float32)
        out.append(
            (
                torch.from_numpy((boxes[keep] * scale).astype(np.float32)),
                torch.from_numpy(lab[keep]),
                torch.from_numpy(sc[keep].astype(np.float32)),
            )
        )
    return out


def export_onnx(weights: str | Path, out: str | Path, opset: int = 18) -> Path:
    """Write the network of a checkpoint (:class:`SSDCore`, dynamic batch) as ONNX, with its metadata."""
    import json

    model, meta, _ = load_checkpoint(weights)
    core = fuse_batchnorm(SSDCore(model).eval())
    size = int(meta["input_size"])
    x = torch.zeros(2, 3, size, size)
    from toolkit.files import atomic_output

    target = Path(out)
    with atomic_output(target) as tmp:
        torch.onnx.export(
            core,
            (x,),
            str(tmp),
            input_names=["images"],
            output_names=["cls_logits", "bbox_regression"],
            dynamic_axes={"images": {0: "batch"}, "cls_logits": {0: "batch"}, "bbox_regression": {0: "batch"}},
            opset_version=opset,
            dynamo=False,
        )
        import onnx

        proto = onnx.load(str(tmp))
        entry = proto.metadata_props.add()
        info = {"classes": meta["classes"], "input_size": size, "base_net": meta["base_net"]}
        info.update(mean=meta.get("mean", IMAGE_MEAN), std=meta.get("std", IMAGE_STD))
        entry.key, entry.value = "semmap", json.dumps(info)
        onnx.save(proto, str(tmp))
    return target


class Detector:
    """A loaded model for inference on RGB ``uint8`` images of any size.

    ``runtime = torch`` runs :class:`SSDCore` in torch (channels-last); ``onnxruntime`` runs its ONNX
    export (written next to the checkpoint as ``<weights>.onnx`` when missing). Pre- and
    post-processing are shared, so the two differ only by the network's arithmetic.
    """

    def __init__(
        self,
        weights: str | Path | None = None,
        device: str = "auto",
        score_threshold: float = 0.5,
        runtime: str = "torch",
        nms_iou: float = 0.45,
        max_detections: int = 200,
    ) -> None:
        dev = resolve_device(device, "detector device")
        path = Path(weights) if weights else BUNDLED_WEIGHTS
        if weights is None and not path.exists():
            raise UsageError(f"the bundled detector weights ({path}) are not in this checkout; pass --weights")
        model, meta, _ = load_checkpoint(path, "cpu")
        self.meta = meta
        self.weights_path = path
        self.classes: list[str] = list(meta["classes"])
        self.size = int(meta["input_size"])
        self.mean, self.std = list(meta.get("mean", IMAGE_MEAN)), list(meta.get("std", IMAGE_STD))
        self.score_threshold = score_threshold
        self.nms_iou, self.max_detections = nms_iou, max_detections
        self.anchors = default_boxes(model, self.size).numpy()
        self.runtime = runtime
        self.device = torch.device(dev)
        if runtime == "torch":
            core = fuse_batchnorm(SSDCore(model).eval())
            self.core = core.to(self.device).to(memory_format=torch.channels_last)
        elif runtime == "onnxruntime":
            import onnxruntime as ort

            onnx_path = path.with_suffix(".onnx")
            if not onnx_path.exists() or onnx_path.stat().st_mtime < path.stat().st_mtime:
                export_onnx(path, onnx_path)
            opts = ort.SessionOptions()
            opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            # ORT threads spin-wait after a run and then starve the torch ops of the post-processing.
            opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
            self.session = ort.InferenceSession(str(onnx_path), opts, providers=["CPUExecutionProvider"])
        else:
            raise UsageError(f"unknown runtime {runtime!r}; choose torch or onnxruntime")

    @classmethod
    def from_config(cls, cfg: DetectorConfig, weights: str | Path | None = None) -> Detector:
        """The detector a pipeline config describes; ``weights`` overrides ``cfg.weights``."""
        return cls(weights or cfg.weights, cfg.device, cfg.score_threshold, cfg.runtime, cfg.nms_iou, cfg.max_detections)

    @torch.inference_mode()
    def raw(self, images: list[np.ndarray], min_score: float = 0.01) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """Candidates after NMS (score > ``min_score``), boxes in image pixels, labels 1-based.

        Dropping candidates below a threshold before NMS keeps the same boxes above it (a box only
        suppresses lower-scored ones), so :meth:`__call__` filters first and saves the NMS work."""
        x = preprocess(images, self.size, self.mean, self.std)
        if self.runtime == "torch":
            t = torch.from_numpy(x).to(self.device).contiguous(memory_format=torch.channels_last)
            logits, regs = (o.float().cpu().numpy() for o in self.core(t))
        else:
            logits, regs = self.session.run(None, {"images": x})
        sizes = [im.shape[:2] for im in images]
        return postprocess(logits, regs, self.anchors, sizes, self.size, min_score, self.nms_iou, max_det=self.max_detections)

    def detect(self, frame: Frame) -> Detections:
        """The boxes of one frame's color image (the :class:`toolkit.pipeline.FrameDetector` protocol)."""
        return self([frame.color])[0]

    def __call__(self, images: list[np.ndarray]) -> list[Detections]:
        """Detections at or above the score threshold (labels index :attr:`classes`)."""
        out = []
        names = tuple(self.classes)
        for b, lab, s in self.raw(images, max(0.01, float(np.nextafter(np.float32(self.score_threshold), np.float32(-1.0))))):
            keep = s >= self.score_threshold
            out.append(
                Detections(
                    b[keep].numpy().astype(np.float32),
                    lab[keep].numpy().astype(np.int64) - 1,
                    s[keep].numpy().astype(np.float32),
                    np.zeros(int(keep.sum()), bool),
                    names,
                )
            )
        return out
