"""Depth images on disk: read any common depth format into metres, write 16-bit millimetre PNGs."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from toolkit.errors import UsageError
from toolkit.files import atomic_output

__all__ = ["load_depth", "save_depth_png"]


def load_depth(path: str | Path, depth_scale: float | None = None) -> np.ndarray:
    """Depth in metres (float32, 0 = invalid) from a 16-bit PNG/PGM (units per metre ``depth_scale``,
    default 1000 = mm; TUM uses 5000), a 32-bit float TIFF/EXR/PFM in metres, or a ``.npy``."""
    p = Path(path)
    if depth_scale is not None and not (math.isfinite(depth_scale) and depth_scale > 0):
        raise UsageError(f"--depth-scale {depth_scale}: must be a positive number of units per metre (mm: 1000, TUM: 5000)")
    try:
        arr = np.load(p, allow_pickle=False) if p.suffix.lower() == ".npy" else cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    except (ValueError, EOFError, OSError, cv2.error) as err:  # an empty, truncated or foreign .npy; a damaged image
        raise UsageError(
            f"{p}: cannot read as a depth {'array' if p.suffix.lower() == '.npy' else 'image'} ({type(err).__name__})"
        ) from None
    if arr is None:
        raise UsageError(f"{p}: cannot read as an image")
    if not isinstance(arr, np.ndarray):
        raise UsageError(f"{p}: holds no array")
    if arr.ndim != 2:
        raise UsageError(f"{p}: depth must be single-channel, got shape {arr.shape}")
    if arr.dtype == np.uint16:
        return (arr.astype(np.float32) / float(depth_scale or 1000.0)).astype(np.float32)
    if arr.dtype in (np.float32, np.float64):
        out = np.nan_to_num(arr.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        out[out < 0] = 0
        return out / float(depth_scale or 1.0)
    raise UsageError(f"{p}: unsupported depth type {arr.dtype} (want uint16 or float32)")


def save_depth_png(path: str | Path, depth_m: np.ndarray) -> None:
    """16-bit PNG in millimetres, written atomically."""
    mm = np.clip(np.rint(depth_m * 1000.0), 0, 65535).astype(np.uint16)
    ok, buf = cv2.imencode(".png", mm)
    if not ok:
        raise UsageError(f"{path}: cannot encode PNG")
    with atomic_output(Path(path)) as tmp:
        tmp.write_bytes(buf.tobytes())
