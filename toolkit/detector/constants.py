"""What the detector package says without torch: where the bundled model lives and the image
normalisation checkpoints default to. A replay with the ground-truth oracle, or a detector that runs
an ONNX export, reads these without importing torch (seconds)."""

from __future__ import annotations

from pathlib import Path

__all__ = ["BUNDLED_WEIGHTS", "IMAGE_MEAN", "IMAGE_STD", "RUNTIMES"]

BUNDLED_WEIGHTS = Path(__file__).resolve().parents[1] / "data" / "light_l_sim.pt"
"""The Light_L checkpoint shipped with semmap (trained on simulated views)."""
IMAGE_MEAN = [0.485, 0.456, 0.406]
IMAGE_STD = [0.229, 0.224, 0.225]
"""ImageNet's per-channel mean and standard deviation (RGB, 0..1): a checkpoint's default normalisation."""
RUNTIMES = ("torch", "onnxruntime", "onnxruntime-int8")
"""Inference runtimes: torch; ONNX Runtime on the float export (``<weights>.onnx``, written on first
use); ONNX Runtime on the checkpoint's 8-bit export (``<weights>.int8.onnx``, from ``semmap export --int8``)."""
