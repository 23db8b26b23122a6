"""``semmap bench repair``: frames/s of the depth repair per backend and device, batch 1 and batched,
beside ``cv2.inpaint`` (Telea, radius 5) and the plain-Python reference, on simulated Kinect frames."""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any

import cv2
import numpy as np

from toolkit.bench.envelope import Goal, envelope
from toolkit.bench.timing import seconds_per_call
from toolkit.config import RepairConfig
from toolkit.errors import UsageError
from toolkit.repair import repair_depth, repair_reference
from toolkit.repair_eval import simulated_samples

__all__ = ["bench_repair"]


def _bench_frames(n: int, seed: int = 0) -> np.ndarray:
    """``n`` simulated 512x424 Kinect frames with 15-25 % invalid pixels (extra blob holes added as needed)."""
    frames = [s[1] for s in simulated_samples(n=max(3, n), seed=seed)]
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        d = frames[k % len(frames)].copy()
        while (d == 0).mean() < 0.15:
            noise = cv2.GaussianBlur(rng.standard_normal(d.shape).astype(np.float32), (0, 0), 4)
            d[noise > np.quantile(noise, 0.97)] = 0
        if (d == 0).mean() > 0.25:
            continue
        out.append(d)
    if not out:
        raise UsageError("could not draw benchmark frames with 15-25 % invalid pixels")
    while len(out) < n:
        out.append(out[len(out) % len(out)])
    return np.stack(out[:n])


def bench_repair(cfg: RepairConfig | None = None, batch: int = 16, min_s: float = 1.0, reference: bool = True) -> dict[str, Any]:
    """Frames/s per backend and device, batch 1 and batched, beside cv2.inpaint (Telea r5) and the reference."""
    import torch

    base = cfg or RepairConfig()
    frames = _bench_frames(batch)
    one = frames[0]
    res: dict[str, Any] = {
        "frame": f"{one.shape[1]}x{one.shape[0]}",
        "invalid_fraction": [round(float((f == 0).mean()), 3) for f in frames],
        "window_px": base.window_px,
        "range_ref": base.range_ref,
        "results": {},
    }
    r = res["results"]
    mm = np.rint(one * 1000).astype(np.uint16)
    mask = (mm == 0).astype(np.uint8)
    t_telea = seconds_per_call(lambda: cv2.inpaint(mm, mask, 5, cv2.INPAINT_TELEA), min_s)
    r["cv2_inpaint_telea_r5"] = {"frames_per_s": round(1 / t_telea, 2)}
    for ref in ("median", "guide", "none"):
        c = dataclasses.replace(base, range_ref=ref, backend="numba")
        g = np.full(one.shape, 128.0, np.float32) if ref == "guide" else None
        t1 = seconds_per_call(functools.partial(repair_depth, one, c, g), min_s)
        r[f"numba_{ref}_batch1"] = {"frames_per_s": round(1 / t1, 1), "vs_telea": round(t_telea / t1, 1)}
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for dev in devices:
        sync = torch.cuda.synchronize if dev == "cuda" else None
        for ref in ("median", "guide", "none"):
            c = dataclasses.replace(base, range_ref=ref, backend="torch", device=dev)
            from toolkit.repair import repair_torch

            tb = torch.from_numpy(frames).to(dev)
            t1d = tb[:1]
            gb = torch.full_like(tb, 128.0) if ref == "guide" else None
            g1 = gb[:1] if gb is not None else None
            on_dev_1 = seconds_per_call(functools.partial(repair_torch, t1d, c, g1), min_s, sync)
            on_dev_b = seconds_per_call(functools.partial(repair_torch, tb, c, gb), min_s, sync) / batch

            def with_copies(c: RepairConfig = c, dev: str = dev, g: Any = g1) -> Any:
                t = torch.from_numpy(one[None]).to(dev)
                return repair_torch(t, c, g).cpu()

            copy_1 = seconds_per_call(with_copies, min_s, sync)
            r[f"torch_{dev}_{ref}"] = {
                "batch1_on_device_fps": round(1 / on_dev_1, 1),
                f"batch{batch}_on_device_fps": round(1 / on_dev_b, 1),
                "batch1_with_copies_fps": round(1 / copy_1, 1),
            }
    if reference:
        small = dataclasses.replace(base, range_ref=base.range_ref)
        t0 = time.perf_counter()
        repair_reference(one, small, np.full(one.shape, 128.0, np.float32) if base.range_ref == "guide" else None)
        r["reference_python"] = {"frames_per_s": round(1 / (time.perf_counter() - t0), 4)}
    res["cuda"] = torch.cuda.is_available()
    res["note"] = "GPU timings synchronise the device; 'with_copies' includes host->device and device->host transfers"
    ours = r[f"numba_{base.range_ref}_batch1"]
    goals = [
        Goal(f"numba {base.range_ref} batch 1: at least 300 frames/s on CPU", ours["frames_per_s"], 300.0, "frames/s"),
        Goal(f"numba {base.range_ref} batch 1: at least 25x cv2.inpaint Telea", ours["vs_telea"], 25.0, "x"),
    ]
    return envelope("repair", res, goals)
