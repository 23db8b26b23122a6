"""Typed pipeline configuration: one dataclass per stage, collected in :class:`PipelineConfig`.

A run is described by one YAML file whose top-level sections are the fields of
:class:`PipelineConfig` (``session``, ``camera``, ``repair``, ``detector``, ``mgp``, ``fusion``,
``postprocess``). Every key is optional; a missing key keeps its default. Loading checks types, ranges
and allowed values, and rejects unknown keys naming the key, the file and the allowed keys.

Example:
    >>> cfg = config_from_dict({"repair": {"window_px": 7}})
    >>> cfg.repair.window_px
    7
"""

from toolkit.config.load import config_from_dict, config_hash, config_to_dict, dump_config_yaml, load_config, write_config_file
from toolkit.config.sections import (
    CameraConfig,
    ComputeConfig,
    DetectorConfig,
    FusionConfig,
    GeometricLikelihoods,
    LocaliseConfig,
    MappingConfig,
    MgpConfig,
    PipelineConfig,
    PostprocessConfig,
    RepairConfig,
    SessionConfig,
    param,
    share,
)

__all__ = [
    "CameraConfig",
    "ComputeConfig",
    "DetectorConfig",
    "FusionConfig",
    "GeometricLikelihoods",
    "LocaliseConfig",
    "MappingConfig",
    "MgpConfig",
    "PipelineConfig",
    "PostprocessConfig",
    "RepairConfig",
    "SessionConfig",
    "config_from_dict",
    "config_hash",
    "config_to_dict",
    "dump_config_yaml",
    "load_config",
    "param",
    "share",
    "write_config_file",
]
