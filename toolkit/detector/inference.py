"""Inference: pre-processing, torchvision SSD's post-processing in numpy, ONNX export, and the
:class:`Detector` that runs a checkpoint with torch or ONNX Runtime."""

from __future__ import annotations

import base64
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.config import DetectorConfig
from toolkit.detector.constants import BUNDLED_WEIGHTS, IMAGE_MEAN, IMAGE_STD, RUNTIMES
from toolkit.devices import resolve_device
from toolkit.errors import UsageError
from toolkit.geometry import nms
from toolkit.records import Detections, Frame

# torch, torchvision and the model are imported where they are used: a Detector that runs a fresh
# ONNX export with ONNX Runtime needs none of them (their import takes seconds).

ONNX_META_KEY = "semmap"  # the export's metadata entry: classes, input size, base net, mean, std
ONNX_BOXES_KEY = "semmap_default_boxes"  # its default boxes: base64 float32, (N, 4) XYXY in input pixels

__all__ = ["Detector", "export_onnx", "postprocess", "preprocess", "read_onnx_export"]


def preprocess(images: list[np.ndarray], size: int, mean: list[float], std: list[float]) -> np.ndarray:
    """RGB ``uint8`` images of any size -> normalised ``(N, 3, size, size)`` float32 (bilinear resize)."""
    import cv2

    m = np.array(mean, np.float32) * 255.0
    sd = np.array(std, np.float32) * 255.0
    out = np.empty((len(images), 3, size, size), np.float32)
    for k, im in enumerate(images):
        r = cv2.resize(im, (size, size), interpolation=cv2.INTER_LINEAR)
        # One channel plane at a time: numpy broadcasting a 3-vector over the last axis runs an
        # inner loop of 3 (1.5 ms a frame); per plane the same float32 arithmetic is 6x faster.
        for c in range(3):
            np.subtract(r[:, :, c], m[c], out=out[k, c], dtype=np.float32)
            np.divide(out[k, c], sd[c], out=out[k, c])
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


Candidates = tuple[np.ndarray, np.ndarray, np.ndarray]
"""One image's boxes after NMS: ``(N, 4) float32`` XYXY pixels, ``(N,) int64`` 1-based labels, ``(N,) float32`` scores."""


def postprocess(
    cls_logits: np.ndarray,
    bbox_regression: np.ndarray,
    anchors: np.ndarray,
    sizes: list[tuple[int, int]],
    input_size: int,
    score_thresh: float = 0.01,
    nms_thresh: float = 0.45,
    topk: int = 200,
    max_det: int = 200,
) -> list[Candidates]:
    """torchvision SSD's post-processing in numpy: softmax, per-class threshold and top-k, decode,
    batched NMS; boxes scaled from the network input to each image's ``(height, width)``.

    Single-threaded, no torch thread pool to wake (which matters beside ONNX Runtime's threads),
    and only the (anchor, class) pairs above the threshold are decoded: a few dozen of 8,732 x
    classes. The test suite checks it against torchvision's ``postprocess_detections``."""
    logits_all = np.asarray(cls_logits, np.float32)
    regs_all = np.asarray(bbox_regression, np.float32)
    anc = np.asarray(anchors, np.float32)
    out: list[Candidates] = []
    for regs, logits, (h, w) in zip(regs_all, logits_all, sizes, strict=True):
        # The softmax over classes with classes as rows: numpy reduces over 7 contiguous values per
        # anchor slowly (an inner loop of 7), over whole rows fast. The sum adds the rows left to
        # right, as numpy sums 7 values, so the scores are the same to the bit.
        lt = np.ascontiguousarray(logits.T)
        e = np.exp(lt - lt.max(0))
        total = e[0].copy()
        for row in e[1:]:
            total += row
        fg = e[1:] / total
        a_idx, c_idx = np.nonzero((fg > score_thresh).T)  # anchor-major, as before
        sc = fg[c_idx, a_idx]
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
        out.append(((boxes[keep] * scale).astype(np.float32), lab[keep], sc[keep].astype(np.float32)))
    return out


def _export_info(props: dict[str, str]) -> tuple[dict[str, Any], np.ndarray] | None:
    """The metadata and default boxes in an export's metadata entries, or ``None`` when they are
    missing (an export of a semmap before exports carried their default boxes) or damaged."""
    if ONNX_META_KEY not in props or ONNX_BOXES_KEY not in props:
        return None
    try:
        info = json.loads(props[ONNX_META_KEY])
        boxes = np.frombuffer(base64.b64decode(props[ONNX_BOXES_KEY]), "<f4").reshape(-1, 4).astype(np.float32)
    except ValueError:  # bad JSON, bad base64 (binascii.Error is a ValueError), a length not of whole boxes
        return None
    if not isinstance(info, dict) or not {"classes", "input_size"} <= set(info):
        return None
    return info, boxes


def read_onnx_export(path: Path) -> tuple[dict[str, Any], np.ndarray] | None:
    """The metadata and default boxes an :func:`export_onnx` file carries, or ``None`` when it lacks
    them (written by a semmap before exports carried their default boxes, or not by semmap) or
    cannot be read (cut short)."""
    import onnx

    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception:  # protobuf's DecodeError on a file cut short, OSError
        return None
    return _export_info({p.key: p.value for p in proto.metadata_props})


def export_onnx(weights: str | Path, out: str | Path, opset: int = 18) -> Path:
    """Write the network of a checkpoint (:class:`SSDCore`, dynamic batch) as ONNX, with its metadata
    and its default boxes (so that running it with ONNX Runtime needs neither torch nor torchvision)."""
    import onnx
    import torch

    from toolkit.detector.model import SSDCore, default_boxes, fuse_batchnorm, load_checkpoint
    from toolkit.files import atomic_output

    model, meta, _ = load_checkpoint(weights)
    core = fuse_batchnorm(SSDCore(model).eval())
    size = int(meta["input_size"])
    x = torch.zeros(2, 3, size, size)
    boxes = default_boxes(model, size).numpy().astype("<f4")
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
        proto = onnx.load(str(tmp))
        info = {"classes": meta["classes"], "input_size": size, "base_net": meta["base_net"]}
        info.update(mean=meta.get("mean", IMAGE_MEAN), std=meta.get("std", IMAGE_STD))
        for key, value in ((ONNX_META_KEY, json.dumps(info)), (ONNX_BOXES_KEY, base64.b64encode(boxes.tobytes()).decode())):
            entry = proto.metadata_props.add()
            entry.key, entry.value = key, value
        onnx.save(proto, str(tmp))
    return target


class Detector:
    """A loaded model for inference on RGB ``uint8`` images of any size.

    ``runtime = torch`` runs :class:`SSDCore` in torch (channels-last); ``onnxruntime`` runs its ONNX
    export on the CPU (written next to the checkpoint as ``<weights>.onnx`` when missing, older than
    the checkpoint, damaged or without its default boxes; a fresh export loads without torch);
    ``onnxruntime-int8`` runs its 8-bit export ``<weights>.int8.onnx`` (``semmap export --int8``;
    :attr:`runtime` is then ``onnxruntime`` and :attr:`precision` ``int8``). ``weights`` may also
    name an export (``.onnx``) to run as it is. Pre- and post-processing are shared, so the runtimes
    differ only by the network's arithmetic. ``flip_tta``: each image is also detected mirrored (in
    the same batch), and the two sets of boxes merged by the class-wise NMS.
    """

    def __init__(
        self,
        weights: str | Path | None = None,
        device: str = "auto",
        score_threshold: float = 0.5,
        runtime: str = "torch",
        nms_iou: float = 0.45,
        max_detections: int = 200,
        threads: int = 0,
        flip_tta: bool = False,
    ) -> None:
        path = Path(weights) if weights else BUNDLED_WEIGHTS
        if weights is None and not path.exists():
            raise UsageError(f"the bundled detector weights ({path}) are not in this checkout; pass --weights")
        self.weights_path = path
        self.score_threshold = score_threshold
        self.nms_iou, self.max_detections = nms_iou, max_detections
        self.runtime = runtime
        self.threads = 0
        self.flip_tta = flip_tta
        int8 = runtime == "onnxruntime-int8"
        if int8:
            self.runtime = runtime = "onnxruntime"  # the runtime; the precision is recorded apart
        if path.suffix == ".onnx" and runtime != "onnxruntime":
            raise UsageError(f"{path}: an ONNX export runs with --runtime onnxruntime (detector.runtime), not {runtime}")
        if runtime == "onnxruntime":
            self._load_onnx(path, device, threads, int8)
        elif runtime == "torch":
            import torch

            from toolkit.detector.model import SSDCore, default_boxes, fuse_batchnorm, load_checkpoint

            self.device: Any = torch.device(resolve_device(device, "detector device"))
            model, meta, _ = load_checkpoint(path, "cpu")
            self._describe(meta)
            self.anchors = default_boxes(model, self.size).numpy()
            core = fuse_batchnorm(SSDCore(model).eval())
            self.core = core.to(self.device).to(memory_format=torch.channels_last)
        else:
            raise UsageError(f"unknown runtime {runtime!r}; choose {', '.join(RUNTIMES)}")

    def _describe(self, meta: dict[str, Any]) -> None:
        self.meta = meta
        self.precision: str = str(meta.get("precision", "float32"))
        self.classes: list[str] = list(meta["classes"])
        self.size = int(meta["input_size"])
        self.mean, self.std = list(meta.get("mean", IMAGE_MEAN)), list(meta.get("std", IMAGE_STD))

    def _load_onnx(self, path: Path, device: str, threads: int, int8: bool = False) -> None:
        """ONNX Runtime on ``<weights>.onnx``, exported first (with torch) when it is missing, older
        than the checkpoint, damaged or without its default boxes; otherwise the export's own
        metadata is all it reads (no torch, no ``onnx`` package). ``int8``: on the checkpoint's
        8-bit export ``<weights>.int8.onnx`` instead (made by ``semmap export --int8``, never here:
        it needs calibration images), refused when it was made from another checkpoint. ``weights``
        may be an export itself (``.onnx``): it is run as it is, never written.

        Raises:
            UsageError: no such checkpoint or export, not a device name, an export without
                semmap's metadata or that ONNX Runtime cannot load, or (``int8``) no 8-bit export of
                this checkpoint.
        """
        import onnxruntime as ort

        if not path.exists():
            raise UsageError(f"{path}: no such {'export' if path.suffix == '.onnx' else 'checkpoint'}")
        if device not in ("auto", "cpu") and not device.startswith("cuda"):
            raise UsageError(f"detector device {device!r}: not a device (auto, cpu, cuda or cuda:N)")
        self.device = "cpu"  # whatever was asked: this runtime's session runs on the CPU provider
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # ORT threads spin-wait after a run and then starve the other stages' threads.
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        opts.intra_op_num_threads = threads
        self.threads = threads
        onnx_path = path.with_suffix(".onnx")

        def load(file: Path) -> tuple[Any, tuple[dict[str, Any], np.ndarray] | None]:
            session = ort.InferenceSession(str(file), opts, providers=["CPUExecutionProvider"])
            return session, _export_info(dict(session.get_modelmeta().custom_metadata_map))

        given = path if path.suffix == ".onnx" else path.with_suffix(".int8.onnx") if int8 else None
        if given is not None:
            make = f"semmap export --weights {path} --int8 --calibration DATASET"
            if not given.exists():
                raise UsageError(f"{given}: no 8-bit export of {path}; make one with: {make}")
            try:
                session, export = load(given)
            except Exception as exc:  # InvalidProtobuf / Fail / InvalidGraph: not an ONNX model ONNX Runtime can run
                raise UsageError(f"{given}: ONNX Runtime cannot load it ({str(exc).splitlines()[0][:160]})") from None
            if export is None:
                raise UsageError(f"{given}: not a semmap export (no classes, input size or default boxes in its metadata)")
            info = export[0]
            if int8 and info.get("precision") != "int8":
                raise UsageError(
                    f"{given}: a {info.get('precision', 'float32')} export; the onnxruntime-int8 runtime runs 8-bit ones"
                )
            if path.suffix != ".onnx":  # the checkpoint's own 8-bit export: made from these weights?
                import hashlib

                made_from = info.get("quantization", {}).get("checkpoint_sha256")
                if made_from != hashlib.sha256(path.read_bytes()).hexdigest():
                    raise UsageError(f"{given}: made from another checkpoint than {path}; make it again with: {make}")
        else:
            session, export = None, None
            if onnx_path.exists() and onnx_path.stat().st_mtime >= path.stat().st_mtime:
                try:
                    session, export = load(onnx_path)
                except Exception:  # ONNX Runtime's InvalidProtobuf/Fail on a damaged file: written again below
                    session = None
            if session is None or export is None:
                export_onnx(path, onnx_path)
                session, export = load(onnx_path)
                if export is None:
                    raise UsageError(f"{onnx_path}: the export lacks semmap's metadata")
        self.session = session
        info, self.anchors = export
        self._describe(info)

    @classmethod
    def from_config(cls, cfg: DetectorConfig, weights: str | Path | None = None, threads: int = 0) -> Detector:
        """The detector a pipeline config describes; ``weights`` overrides ``cfg.weights``; ``threads``:
        ONNX Runtime's intra-op threads (0 = its default)."""
        return cls(
            weights or cfg.weights,
            cfg.device,
            cfg.score_threshold,
            cfg.runtime,
            cfg.nms_iou,
            cfg.max_detections,
            threads,
            cfg.flip_tta,
        )

    def candidates(self, images: list[np.ndarray], min_score: float = 0.01) -> list[Candidates]:
        """Candidates after NMS (score > ``min_score``) as numpy arrays: boxes in image pixels, labels
        1-based, scores; with :attr:`flip_tta`, those of each image and of its mirror image merged.

        Dropping candidates below a threshold before NMS keeps the same boxes above it (a box only
        suppresses lower-scored ones), so :meth:`__call__` filters first and saves the NMS work."""
        return self._flipped_too(images, min_score) if self.flip_tta else self._network_candidates(images, min_score)

    def _network_candidates(self, images: list[np.ndarray], min_score: float) -> list[Candidates]:
        """One network call on ``images`` (a batch) and the post-processing."""
        x = preprocess(images, self.size, self.mean, self.std)
        if self.runtime == "torch":
            import torch

            with torch.inference_mode():
                t = torch.from_numpy(x).to(self.device).contiguous(memory_format=torch.channels_last)
                logits, regs = (o.float().cpu().numpy() for o in self.core(t))
        else:
            logits, regs = self.session.run(None, {"images": x})
        sizes = [im.shape[:2] for im in images]
        return postprocess(logits, regs, self.anchors, sizes, self.size, min_score, self.nms_iou, max_det=self.max_detections)

    def detect(self, frame: Frame) -> Detections:
        """The boxes of one frame's color image (the :class:`toolkit.pipeline.FrameDetector` protocol)."""
        return self([frame.color])[0]

    def detect_many(self, frames: list[Frame]) -> list[Detections]:
        """The boxes of several frames in one network call (a batch; images of any sizes)."""
        return self([f.color for f in frames])

    def _flipped_too(self, images: list[np.ndarray], min_score: float) -> list[Candidates]:
        """Candidates of each image and of its mirror image (in one batch), the mirror's boxes
        flipped back, merged by the same class-wise NMS."""
        both = self._network_candidates([*images, *(np.ascontiguousarray(im[:, ::-1]) for im in images)], min_score)
        out = []
        for im, (b0, l0, s0), (b1, l1, s1) in zip(images, both[: len(images)], both[len(images) :], strict=True):
            w = float(im.shape[1])
            b1 = np.stack([w - b1[:, 2], b1[:, 1], w - b1[:, 0], b1[:, 3]], 1).astype(np.float32) if len(b1) else b1
            b, lab, sc = np.concatenate([b0, b1]), np.concatenate([l0, l1]), np.concatenate([s0, s1])
            keep = nms(b, sc, self.nms_iou, lab)[: self.max_detections]
            out.append((b[keep], lab[keep], sc[keep]))
        return out

    def __call__(self, images: list[np.ndarray]) -> list[Detections]:
        """Detections at or above the score threshold (labels index :attr:`classes`)."""
        out = []
        names = tuple(self.classes)
        low = max(0.01, float(np.nextafter(np.float32(self.score_threshold), np.float32(-1.0))))
        for b, lab, s in self.candidates(images, low):
            keep = s >= self.score_threshold
            out.append(
                Detections(
                    b[keep].astype(np.float32),
                    lab[keep].astype(np.int64) - 1,
                    s[keep].astype(np.float32),
                    np.zeros(int(keep.sum()), bool),
                    names,
                )
            )
        return out
