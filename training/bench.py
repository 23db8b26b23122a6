"""``semmap bench detect``: frames/s of the whole detector (pre-processing, network, post-processing).

Light_L and the VGG16 baseline run on the same 960x540 RGB frames in one run, batch 1 and batched,
on the CPU (and CUDA when torch sees one). With ``--weights`` the Light_L model is the trained one;
otherwise both have random weights, whose post-processing (more candidate boxes above the score
threshold) is slower than a trained model's.
"""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from toolkit.detector import build_model, load_checkpoint, model_stats

__all__ = ["bench_detect"]


def _fps(model: Any, frames: list[np.ndarray], device: torch.device, batch: int, min_s: float) -> float:
    def run() -> None:
        with torch.inference_mode():
            ims = [torch.from_numpy(f).to(device).permute(2, 0, 1).float().div_(255) for f in frames[:batch]]
            out = model(ims)
            if device.type == "cuda":
                torch.cuda.synchronize()
            _ = [o["boxes"].cpu() for o in out]

    run()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < min_s or n < 2:
        run()
        n += 1
    return n * batch / (time.perf_counter() - t0)


def bench_detect(
    weights: str | Path | None = None, batch: int = 8, min_s: float = 3.0, vgg: bool = True, threads: int | None = None
) -> dict[str, Any]:
    """Frames/s per model, device and batch size, with parameter counts and GFLOPs."""
    if threads:
        torch.set_num_threads(threads)
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (540, 960, 3), dtype=np.uint8) for _ in range(batch)]
    if weights:
        sim = Path(weights)
        light, meta, _ = load_checkpoint(sim)
        n_cls = len(meta["classes"])
    else:
        n_cls = 6
        light = build_model(n_cls, "light_l")
    models = {"light_l": light.eval()}
    if vgg:
        models["vgg16"] = build_model(n_cls, "vgg16").eval()
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    res: dict[str, Any] = {
        "benchmark": "detect",
        "input": "960x540 RGB uint8, resized to 300x300 inside the model",
        "weights": str(weights) if weights else "random",
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "machine": {
            "platform": platform.platform(),
            "cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        },
        "models": {},
    }
    for name, m in models.items():
        entry: dict[str, Any] = model_stats(m)
        for dev in devices:
            md = m.to(dev)
            entry[f"{dev.type}_batch1_fps"] = round(_fps(md, frames, dev, 1, min_s if name == "light_l" else min_s / 2), 2)
            if name == "light_l" or dev.type == "cuda":
                entry[f"{dev.type}_batch{batch}_fps"] = round(_fps(md, frames, dev, batch, min_s), 2)
        res["models"][name] = entry
    if "vgg16" in res["models"]:
        a, b = res["models"]["light_l"]["cpu_batch1_fps"], res["models"]["vgg16"]["cpu_batch1_fps"]
        res["light_l_vs_vgg16_cpu_batch1"] = round(a / b, 2)
    return res
