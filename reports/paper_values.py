"""The figures the paper reports, for the reference columns beside the measured ones.

Transcribed from the paper's tables (Chinese text, section 5). The report cites them as the source
``paper`` with a JSON pointer into :data:`PAPER`, like every other number it prints.
"""

from __future__ import annotations

from typing import Any

__all__ = ["PAPER"]

PAPER: dict[str, Any] = {
    # Table 2: depth repair frames/s, 11-pixel window.
    "table2": {
        "i7-6700 CPU": 15,
        "GTX 1070 GPU": 530,
        "Jetson TX1 CPU": 2,
        "Jetson TX1 GPU": 90,
    },
    # Table 3: frames/s and mean average precision per base net and platform.
    "table3": {
        "GTX 1070": {"VGG_16": {"fps": 49, "map": 0.942}, "Light_L": {"fps": 140, "map": 0.916}},
        "Jetson TX1": {"VGG_16": {"fps": 1.5, "map": 0.942}, "Light_L": {"fps": 8, "map": 0.916}},
    },
    # Table 4: frame-level detection recall without and with MGP on four robot videos.
    "table4": {
        "video 1": {"without_mgp": 0.85, "with_mgp": 0.88},
        "video 2": {"without_mgp": 0.84, "with_mgp": 0.91},
        "video 3": {"without_mgp": 0.34, "with_mgp": 0.53},
        "video 4": {"without_mgp": 0.60, "with_mgp": 0.69},
    },
}
