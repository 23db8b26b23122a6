"""semmap's core library: session I/O, geometry, depth repair, detector model, MGP, fusion, maps.

Nothing here imports ``annotate``, ``training``, ``replay`` or ``reports``; they stand on it.
"""

from __future__ import annotations

from toolkit.config import PipelineConfig, load_config
from toolkit.errors import ConfigError, DecodeError, SemmapError, SessionError, SyncError, TFError, UsageError
from toolkit.records import CameraIntrinsics, Frame, LaserScan, OccupancyGrid, Odometry, StampedTransform
from toolkit.version import __version__

__all__ = [
    "CameraIntrinsics",
    "ConfigError",
    "DecodeError",
    "Frame",
    "LaserScan",
    "OccupancyGrid",
    "Odometry",
    "PipelineConfig",
    "SemmapError",
    "SessionError",
    "StampedTransform",
    "SyncError",
    "TFError",
    "UsageError",
    "__version__",
    "load_config",
]
