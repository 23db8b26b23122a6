"""Where the bundled files live, importable without torch: a replay with the ground-truth oracle
needs to know whether the bundled model is there, not the model itself."""

from __future__ import annotations

from pathlib import Path

__all__ = ["BUNDLED_WEIGHTS"]

BUNDLED_WEIGHTS = Path(__file__).resolve().parent / "data" / "light_l_sim.pt"
"""The Light_L checkpoint shipped with semmap (trained on simulated views)."""
