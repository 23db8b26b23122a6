"""Camera intrinsics from ``camera_calibration`` YAML files (what ``cameracalibrator`` writes).

The file holds ``image_width``, ``image_height``, ``camera_name``, ``camera_matrix`` (``rows``, ``cols``,
``data``), ``distortion_model``, ``distortion_coefficients``, and optionally ``rectification_matrix``
and ``projection_matrix``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from toolkit.errors import ConfigError, RecordError
from toolkit.files import atomic_write_text
from toolkit.records import CameraIntrinsics

__all__ = ["load_camera_yaml", "write_camera_yaml"]


def _matrix(data: dict[str, Any], key: str, rows: int, cols: int, path: Path) -> np.ndarray:
    block = data.get(key)
    if not isinstance(block, dict) or "data" not in block:
        raise ConfigError(f"{path}: key {key!r} must be a mapping with 'rows', 'cols' and 'data'")
    try:
        values = np.asarray(block["data"], dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(f"{path}: {key}.data {block['data']!r} is not a list of numbers") from None
    if values.size != rows * cols:
        raise ConfigError(f"{path}: {key}.data has {values.size} values, expected {rows}x{cols}")
    return values.reshape(rows, cols)


def load_camera_yaml(path: str | os.PathLike[str], frame_id: str = "") -> CameraIntrinsics:
    """Read a ``camera_calibration`` YAML file.

    Raises:
        ConfigError: the file is missing, not YAML, or lacks a required key.
    """
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        raise ConfigError(f"{p}: intrinsics file not found") from err
    except (OSError, yaml.YAMLError) as err:
        raise ConfigError(f"{p}: cannot read intrinsics file: {err}") from err
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a camera_calibration mapping")
    for key in ("image_width", "image_height", "camera_matrix"):
        if key not in data:
            raise ConfigError(f"{p}: missing key {key!r} (camera_calibration format)")
    K = _matrix(data, "camera_matrix", 3, 3, p)
    D: np.ndarray = np.zeros(0)
    try:
        if "distortion_coefficients" in data:
            D = np.asarray(data["distortion_coefficients"].get("data", []), dtype=np.float64)
        w, h = data["image_width"], data["image_height"]
        if isinstance(w, bool) or isinstance(h, bool) or not isinstance(w, int) or not isinstance(h, int):
            raise ConfigError(f"{p}: image_width {w!r} and image_height {h!r} must be integers")
        return CameraIntrinsics(
            width=w, height=h, K=K, D=D, distortion_model=str(data.get("distortion_model", "plumb_bob")), frame_id=frame_id
        )
    except RecordError as err:
        raise ConfigError(f"{p}: {err}") from None
    except (AttributeError, TypeError, ValueError) as err:
        raise ConfigError(f"{p}: distortion_coefficients: {err}") from None


def write_camera_yaml(path: str | os.PathLike[str], cam: CameraIntrinsics, name: str = "camera") -> None:
    """Write ``cam`` as a ``camera_calibration`` YAML file (atomically)."""
    P = np.zeros((3, 4))
    P[:, :3] = cam.K
    data = {
        "image_width": cam.width,
        "image_height": cam.height,
        "camera_name": name,
        "camera_matrix": {"rows": 3, "cols": 3, "data": cam.K.ravel().tolist()},
        "distortion_model": cam.distortion_model,
        "distortion_coefficients": {"rows": 1, "cols": int(cam.D.size), "data": cam.D.tolist()},
        "rectification_matrix": {"rows": 3, "cols": 3, "data": np.eye(3).ravel().tolist()},
        "projection_matrix": {"rows": 3, "cols": 4, "data": P.ravel().tolist()},
    }
    atomic_write_text(path, yaml.safe_dump(data, sort_keys=False))
