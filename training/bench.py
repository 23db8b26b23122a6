"""``semmap bench detect``: frames/s of the whole detector (pre-processing, network, post-processing).

Light_L and the VGG16 baseline run on the same 960x540 RGB frames in one run, batch 1 and batched,
on the CPU (and CUDA when torch sees one). With ``--weights`` the Light_L model is the trained one;
otherwise both have random weights, whose post-processing (more candidate boxes above the
candidate threshold) is slower than a trained model's.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

from toolkit.bench import Goal, envelope
from toolkit.bench.timing import seconds_per_call
from toolkit.detector import build_model, load_checkpoint, model_stats
from toolkit.detector.constants import RUNTIMES

__all__ = ["bench_detect"]


def _fps(model: Any, frames: list[np.ndarray], device: torch.device, batch: int, min_s: float) -> float:
    def run() -> None:
        with torch.inference_mode():
            ims = [torch.from_numpy(f).to(device).permute(2, 0, 1).float().div_(255) for f in frames[:batch]]
            out = model(ims)
            if device.type == "cuda":
                torch.cuda.synchronize()
            _ = [o["boxes"].cpu() for o in out]

    return batch / seconds_per_call(run, min_s, min_calls=2)


def bench_detect(
    weights: str | Path | None = None,
    batch: int = 8,
    min_s: float = 3.0,
    vgg: bool = True,
    threads: int | None = None,
    rounds: int = 1,
) -> dict[str, Any]:
    """Frames/s per model, runtime, device and batch size, with parameter counts and GFLOPs.

    ``rounds`` > 1 times semmap's three CPU runtimes that many times, interleaved (torch, ONNX
    Runtime, 8-bit, then again), and reports each figure's median with every round's value beside
    it (``<key>_rounds``): on a shared machine a slow spell then hits every runtime alike.

    Light_L runs through semmap's :class:`~toolkit.detector.Detector` (the path replay uses) with the
    torch and ONNX Runtime back ends, ONNX Runtime on the float and on the 8-bit export
    (:func:`toolkit.detector.quantize.quantize_onnx`), and as torchvision's whole SSD module; VGG16
    as torchvision's whole SSD module.
    """
    import tempfile

    from toolkit.detector import Detector, save_checkpoint
    from toolkit.detector.quantize import quantize_onnx

    if threads:
        torch.set_num_threads(threads)
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (540, 960, 3), dtype=np.uint8) for _ in range(batch)]
    res: dict[str, Any] = {"weights": str(weights) if weights else "random", "models": {}}
    with tempfile.TemporaryDirectory(prefix="semmap-bench-detect-") as tmp:
        # The Detector works on a copy in the temp folder, so its ONNX export lands there too.
        path = Path(tmp) / "model.pt"
        if weights:
            light, meta, _ = load_checkpoint(weights)
            shutil.copy(weights, path)
        else:
            light = build_model(6, "light_l")
            meta = {"classes": ["c1", "c2", "c3", "c4", "c5", "c6"], "input_size": 300, "base_net": "light_l"}
            save_checkpoint(path, light, meta)
        n_cls = len(meta["classes"])
        size = int(meta["input_size"])
        res["input"] = f"960x540 RGB uint8 frames (resized to {size}x{size})"
        entry: dict[str, Any] = {"input_size": size, **model_stats(light, size)}
        # The 8-bit export is calibrated on the bench's own frames: integer arithmetic takes the same
        # time whatever the ranges, so the figure is the speed of any int8 export of these weights.
        quantize_onnx(path, Path(tmp) / "model.int8.onnx", frames)
        dets = {runtime.replace("-", "_"): Detector(path, "cpu", 0.5, runtime) for runtime in RUNTIMES}
        timed: dict[str, list[float]] = {}
        for _ in range(rounds):
            for key, det in dets.items():
                for b in sorted({1, batch}):
                    timed.setdefault(f"semmap_{key}_cpu_batch{b}_fps", []).append(round(_fps_det(det, frames, b, min_s), 2))
        for name, values in timed.items():
            entry[name] = float(np.median(values))
            if rounds > 1:
                entry[f"{name}_rounds"] = values
        entry["torchvision_ssd_cpu_batch1_fps"] = round(_fps(light.eval(), frames, torch.device("cpu"), 1, min_s), 2)
        if torch.cuda.is_available():
            det = Detector(path, "cuda", 0.5, "torch")
            entry["semmap_torch_cuda_batch1_fps"] = round(_fps_det(det, frames, 1, min_s), 2)
            entry[f"semmap_torch_cuda_batch{batch}_fps"] = round(_fps_det(det, frames, batch, min_s), 2)
        res["models"]["light_l"] = entry
        if vgg:
            v = build_model(n_cls, "vgg16").eval()
            ve: dict[str, Any] = model_stats(v)
            ve["torchvision_ssd_cpu_batch1_fps"] = round(_fps(v, frames, torch.device("cpu"), 1, min_s / 2), 2)
            if torch.cuda.is_available():
                ve["torchvision_ssd_cuda_batch1_fps"] = round(_fps(v.cuda(), frames, torch.device("cuda"), 1, min_s), 2)
            res["models"]["vgg16"] = ve
            a = entry["semmap_torch_cpu_batch1_fps"]
            res["light_l_semmap_torch_vs_vgg16_cpu_batch1"] = round(a / ve["torchvision_ssd_cpu_batch1_fps"], 2)
            res["light_l_torchvision_vs_vgg16_cpu_batch1"] = round(
                entry["torchvision_ssd_cpu_batch1_fps"] / ve["torchvision_ssd_cpu_batch1_fps"], 2
            )
    goals = [
        Goal("Light_L torch CPU batch 1: at least 60 frames/s", entry["semmap_torch_cpu_batch1_fps"], 60.0, "frames/s"),
        Goal(
            "Light_L ONNX Runtime (8-bit export) CPU batch 1: at least 100 frames/s",
            entry["semmap_onnxruntime_int8_cpu_batch1_fps"],
            100.0,
            "frames/s",
        ),
    ]
    if vgg:
        goals.append(Goal("Light_L at least 40x VGG16 (CPU batch 1)", res["light_l_semmap_torch_vs_vgg16_cpu_batch1"], 40.0, "x"))
    return envelope("detect", res, goals)


def _fps_det(det: Any, frames: list[np.ndarray], batch: int, min_s: float) -> float:
    return batch / seconds_per_call(lambda: det(frames[:batch]), min_s, min_calls=2)
