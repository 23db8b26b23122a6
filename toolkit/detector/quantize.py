"""8-bit ONNX exports: the network with int8 weights and uint8 activations, calibrated on images.

ONNX Runtime's static quantisation (QDQ format, per-channel weight scales, min-max activation
ranges from calibration images) turns each convolution into an integer one. On an AVX2 CPU
without VNNI (this project's 2-core machine) the wide convolutions at 19x19 and below run about
1.5x faster; the first convolutions, whose reduction is over few input channels (3 x 3 x 3 = 27
values for the first), run slower as integers than as floats, so convolutions over fewer than
``float_below`` input channels stay float. The export carries semmap's metadata (classes, input
size, normalisation, default boxes) plus ``precision`` and its calibration, so
:class:`toolkit.detector.Detector` runs it like any export (``--weights model.int8.onnx
--runtime onnxruntime``).
"""

from __future__ import annotations

import hashlib
import json
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.errors import InputError, UsageError

__all__ = ["FLOAT_BELOW", "QuantizedExport", "quantize_onnx"]

#: Convolutions over fewer input channels than this stay float (the first two of Light_L: 3 and 8).
FLOAT_BELOW = 16


@dataclass(frozen=True)
class QuantizedExport:
    """What :func:`quantize_onnx` wrote: the file, the convolutions kept float and the calibration."""

    path: Path
    checkpoint_sha256: str
    float_convolutions: tuple[str, ...]
    integer_convolutions: int
    calibration_images: int
    calibration_fingerprint: str

    def as_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "checkpoint_sha256": self.checkpoint_sha256,
            "float_convolutions": list(self.float_convolutions),
            "integer_convolutions": self.integer_convolutions,
            "calibration_images": self.calibration_images,
            "calibration_fingerprint": self.calibration_fingerprint,
        }


def _float_convolutions(model: Any, float_below: int) -> tuple[list[str], int]:
    """Names of the Conv nodes over fewer than ``float_below`` input channels, and how many others."""
    inits = {t.name: tuple(t.dims) for t in model.graph.initializer}
    keep, n_int = [], 0
    for node in model.graph.node:
        if node.op_type != "Conv":
            continue
        dims = inits.get(node.input[1])
        if dims is not None and len(dims) == 4 and dims[1] < float_below:
            keep.append(node.name)
        else:
            n_int += 1
    return keep, n_int


def quantize_onnx(
    weights: str | Path,
    out: str | Path,
    images: Sequence[np.ndarray],
    *,
    float_below: int = FLOAT_BELOW,
    opset: int = 18,
) -> QuantizedExport:
    """Write an 8-bit ONNX export of a checkpoint, calibrated on ``images`` (RGB ``uint8``, any size).

    Calibration runs the float network on the images, pre-processed exactly as the detector does
    (:func:`toolkit.detector.preprocess`), and keeps each activation's min-max range. A few hundred
    images of the scenes the robot will see are enough; they should not be the images the export
    is then evaluated on. The file is written atomically: on any error nothing is left at ``out``.

    Raises:
        UsageError: no calibration images.
        InputError: the checkpoint cannot be read (from :func:`toolkit.detector.load_checkpoint`).
    """
    import onnx
    from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from toolkit.detector.inference import ONNX_META_KEY, _export_info, export_onnx, preprocess
    from toolkit.files import atomic_output

    if not images:
        raise UsageError("int8 calibration needs at least one image")
    target = Path(out)
    digest = hashlib.sha256()
    with tempfile.TemporaryDirectory(prefix="semmap-quantize-") as tmp:
        fp32 = export_onnx(weights, Path(tmp) / "fp32.onnx", opset)
        src = {p.key: p.value for p in onnx.load(str(fp32), load_external_data=False).metadata_props}
        exported = _export_info(src)
        if exported is None:  # export_onnx always writes them; a guard for the type checker and for changes
            raise InputError(f"{fp32}: the float export lacks semmap's metadata")
        info, _ = exported
        size, mean, std = int(info["input_size"]), info["mean"], info["std"]
        prepared = Path(tmp) / "prepared.onnx"
        quant_pre_process(str(fp32), str(prepared))
        keep, n_int = _float_convolutions(onnx.load(str(prepared)), float_below)

        class _Images(CalibrationDataReader):  # type: ignore[misc]  # ONNX Runtime's base class is untyped
            def __init__(self) -> None:
                self._it: Iterator[np.ndarray] = iter(images)

            def get_next(self) -> dict[str, np.ndarray] | None:
                im = next(self._it, None)
                if im is None:
                    return None
                digest.update(np.ascontiguousarray(im).tobytes())
                return {"images": preprocess([im], size, mean, std)}

        quantized = Path(tmp) / "int8.onnx"
        quantize_static(
            str(prepared),
            str(quantized),
            _Images(),
            quant_format=QuantFormat.QDQ,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            per_channel=True,
            calibrate_method=CalibrationMethod.MinMax,
            nodes_to_exclude=keep,
        )
        proto = onnx.load(str(quantized))
        source = hashlib.sha256(Path(weights).read_bytes()).hexdigest()
        result = QuantizedExport(target, source, tuple(keep), n_int, len(images), digest.hexdigest()[:16])
        meta = json.loads(src[ONNX_META_KEY])
        meta["precision"] = "int8"
        meta["quantization"] = {k: v for k, v in result.as_dict().items() if k != "path"}
        src[ONNX_META_KEY] = json.dumps(meta)
        del proto.metadata_props[:]
        for key, value in src.items():
            entry = proto.metadata_props.add()
            entry.key, entry.value = key, value
        with atomic_output(target) as dst:
            onnx.save(proto, str(dst))
    return result
