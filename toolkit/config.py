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

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from toolkit.errors import ConfigError
from toolkit.files import atomic_write_text

__all__ = [
    "CameraConfig",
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
    "write_config_file",
]


def param(
    default: Any,
    help: str,
    *,
    min: float | None = None,
    max: float | None = None,
    choices: tuple[Any, ...] | None = None,
    odd: bool = False,
    length: int | None = None,
) -> Any:
    """Declare a config field with its help text and the checks applied on load.

    Args:
        default: default value (lists are copied per instance).
        help: one-line comment written by ``semmap config init``.
        min: inclusive lower bound for numbers (each element for lists).
        max: inclusive upper bound for numbers (each element for lists).
        choices: allowed values.
        odd: the integer must be odd (window sizes).
        length: exact length of a list value.
    """
    meta = {"help": help, "min": min, "max": max, "choices": choices, "odd": odd, "length": length}
    if isinstance(default, list):
        items = list(default)
        return field(default_factory=lambda: list(items), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class SessionConfig:
    """Which topics of a logged session feed the pipeline, and how their times are matched."""

    color_topic: str | None = param(None, "color image topic (Image or CompressedImage); null = detect")
    depth_topic: str | None = param(None, "depth image topic (16UC1 mm, 32FC1 m, compressedDepth); null = detect")
    color_info_topic: str | None = param(None, "CameraInfo of the color camera; null = detect")
    depth_info_topic: str | None = param(None, "CameraInfo of the depth camera; null = detect")
    scan_topic: str | None = param(None, "LaserScan topic; null = detect")
    map_topic: str | None = param(None, "OccupancyGrid topic of the SLAM map; null = detect")
    odom_topic: str | None = param(None, "nav_msgs/Odometry topic; null = detect")
    map_frame: str = param("map", "fixed frame of the SLAM map")
    robot_frame: str = param("base_link", "robot body frame")
    stamp_source: str = param(
        "header", "time of a message: its header stamp or the bag's receive time", choices=("header", "receive")
    )
    time_tolerance_ms: float = param(20.0, "max color-depth stamp difference for a pair", min=0.0, max=1000.0)
    tf_extrapolation_ms: float = param(100.0, "how far beyond the first/last transform a lookup may reach", min=0.0, max=10000.0)
    intrinsics_file: str | None = param(None, "camera_calibration YAML for color when the bag has no CameraInfo")
    depth_intrinsics_file: str | None = param(None, "camera_calibration YAML for depth when the bag has none")
    depth_unit_m: float = param(0.001, "metres per unit of integer depth images (0.001 = mm)", min=1e-6, max=1.0)


@dataclass(frozen=True)
class CameraConfig:
    """Camera mounting, used when the session has no TF from the robot to the camera."""

    frame_id: str | None = param(None, "optical frame of the color camera; null = the image's frame_id")
    translation_m: list[float] = param(
        [0.1, 0.0, 0.45], "camera origin in the robot frame (x forward, y left, z up), metres", length=3
    )
    rotation_xyzw: list[float] = param(
        [-0.5, 0.5, -0.5, 0.5],
        "robot->optical rotation quaternion (default: level camera looking forward, REP-103 optical axes)",
        length=4,
        min=-1.0,
        max=1.0,
    )


@dataclass(frozen=True)
class RepairConfig:
    """Bilateral-style fill of invalid depth pixels (the paper's repair)."""

    enabled: bool = param(True, "repair depth before localisation")
    backend: str = param(
        "numba", "implementation: numba (CPU, compiled) or torch (CPU or CUDA, batched)", choices=("numba", "torch")
    )
    device: str = param("auto", "torch device", choices=("auto", "cpu", "cuda"))
    window_px: int = param(11, "square window side, pixels (the paper: 11)", min=3, max=51, odd=True)
    sigma_space_px: float = param(3.0, "spatial Gaussian sigma, pixels", min=0.1, max=100.0)
    sigma_range: float = param(0.1, "range-term sigma for range_ref=median, metres", min=1e-6, max=100.0)
    sigma_guide: float = param(12.0, "range-term sigma for range_ref=guide, guide units (0-255)", min=1e-3, max=1000.0)
    range_ref: str = param("median", "reference of the range term for an invalid pixel", choices=("median", "guide", "none"))
    max_gap_px: int = param(0, "extra passes fill holes up to this width; 0 = one pass", min=0, max=512)
    crop_rows: int = param(0, "rows skipped at top and bottom (the paper: 12)", min=0, max=200)


@dataclass(frozen=True)
class DetectorConfig:
    """Light_L SSD detector."""

    weights: str | None = param(None, "checkpoint file; null = the bundled model")
    runtime: str = param("torch", "inference runtime", choices=("torch", "onnxruntime"))
    device: str = param("auto", "torch device", choices=("auto", "cpu", "cuda"))
    score_threshold: float = param(0.5, "minimum class score of a kept box", min=0.0, max=1.0)
    nms_iou: float = param(0.45, "IoU above which same-class boxes are suppressed", min=0.0, max=1.0)
    max_detections: int = param(100, "boxes kept per image", min=1, max=10000)
    detect_every: int = param(1, "run the detector every N frames (MGP fills the rest)", min=1, max=1000)


@dataclass(frozen=True)
class MgpConfig:
    """Motion-guided propagation of boxes with pyramidal Lucas-Kanade."""

    enabled: bool = param(True, "propagate boxes between frames")
    direction: str = param("forward", "propagate to later frames, earlier ones, or both", choices=("forward", "backward", "both"))
    max_corners_per_box: int = param(12, "corners searched in each box (their mean flow moves it)", min=1, max=10000)
    track_scale: float = param(
        0.5, "corners are found and tracked on the image scaled by this (1 = full resolution)", min=0.1, max=1.0
    )
    quality_level: float = param(0.01, "goodFeaturesToTrack quality level", min=1e-6, max=1.0)
    min_distance_px: float = param(5.0, "minimum distance between corners, pixels", min=0.0, max=1000.0)
    lk_window_px: int = param(11, "Lucas-Kanade window side, pixels of the tracking image", min=3, max=101, odd=True)
    pyramid_levels: int = param(2, "pyramid levels above the tracking image", min=0, max=8)
    min_tracked_fraction: float = param(0.5, "drop a box when tracked/total corners is below this", min=0.0, max=1.0)
    fb_max_px: float = param(
        1.0, "a corner counts as tracked when tracking it back lands this close (0 = LK status only)", min=0.0, max=100.0
    )
    score_decay: float = param(1.0, "a propagated box's score is multiplied by this per frame", min=0.0, max=1.0)
    min_score: float = param(
        0.7,
        "a box whose (decayed) score is below this is not propagated: the detector's unsure boxes are its false ones "
        "more often, and MGP would repeat them in every frame",
        min=0.0,
        max=1.0,
    )
    max_scale_step: float = param(
        1.1, "a box also scales by its corners' spread, by at most this factor per frame (1 = move only)", min=1.0, max=2.0
    )
    keep_border: bool = param(True, "a box side at the image border stays at the border when the box moves")
    max_age_frames: int = param(
        5, "a box is carried at most this many frames after a detection last confirmed it (0 = no limit)", min=0, max=100000
    )
    nms_iou: float = param(0.5, "IoU for merging propagated and fresh boxes", min=0.0, max=1.0)
    fresh_wins: bool = param(
        True,
        "a fresh detection replaces the propagated box of its class it overlaps by more than nms_iou, whatever "
        "their scores (the detector measures, the flow predicts); false: plain NMS by score, as in the paper",
    )
    backward_frames: int = param(
        3, "direction backward/both: boxes of up to this many later frames are carried back to each frame", min=1, max=100
    )


@dataclass(frozen=True)
class LocaliseConfig:
    """From a box and its registered depth to the object's point in the camera frame (the paper's eq. 5)."""

    method: str = param(
        "centroid",
        "centroid: mean of the box's valid 3-D points; cluster: only the points near the nearest strong depth mode",
        choices=("centroid", "cluster"),
    )
    min_points: int = param(20, "a box with fewer valid depth points is not localised", min=1, max=1000000)
    edge_margin_px: int = param(
        -1, "a box this close to the image border is cut off and not localised (-1: localise every box)", min=-1, max=1000
    )
    min_raw_fraction: float = param(
        0.1,
        "a box whose share of valid depth before repair is below this is not localised (the repair only invents its depth)",
        min=0.0,
        max=1.0,
    )


@dataclass(frozen=True)
class GeometricLikelihoods:
    """P(M(G) | L): probability of a cell's geometric class given that the object is there."""

    obstacle: float = param(0.55, "M1: the cell is occupied in the SLAM grid", min=0.0, max=1.0)
    unknown: float = param(0.15, "M2: the cell is unknown", min=0.0, max=1.0)
    near_obstacle: float = param(0.2, "M3: free, within near_m of an obstacle", min=0.0, max=1.0)
    free: float = param(0.1, "M4: free, far from obstacles", min=0.0, max=1.0)


@dataclass(frozen=True)
class FusionConfig:
    """Per-class Bayes fusion of detections into the grid (the paper's eqs. 11-13)."""

    prior: float = param(0.5, "P(L) of a cell before any evidence", min=0.001, max=0.999)
    p_detect_given_object: float = param(0.8, "P(O|L): the detector fires when the object is there", min=0.001, max=0.999)
    p_detect_given_empty: float = param(0.1, "P(O|not L): the detector fires on an empty cell", min=0.001, max=0.999)
    geometric_given_object: GeometricLikelihoods = field(
        default_factory=GeometricLikelihoods, metadata={"help": "P(M|L) per geometric class"}
    )
    geometric_given_empty: GeometricLikelihoods = field(
        default_factory=lambda: GeometricLikelihoods(obstacle=0.3, unknown=0.2, near_obstacle=0.2, free=0.3),
        metadata={"help": "P(M|not L) per geometric class"},
    )
    near_m: float = param(0.2, "a free cell this close to an obstacle is M3", min=0.0, max=10.0)
    geometry_on_miss: bool = param(
        False, "also apply P(M|L)/P(M|~L) on a miss (the paper's eq. 13 read literally: the same static evidence every frame)"
    )
    clamp_min: float = param(0.12, "lowest stored probability (clamped log-odds)", min=0.001, max=0.5)
    clamp_max: float = param(0.97, "highest stored probability (clamped log-odds)", min=0.5, max=0.999)
    threshold: float = param(0.7, "a cell holds the object when P(L) ends above this", min=0.0, max=1.0)
    max_range_m: float = param(4.5, "misses are counted only up to this depth", min=0.1, max=50.0)
    view_heights_m: list[float] = param(
        [0.3, 0.7],
        "a cell counts as looked at when its centre at one of these heights is seen in the depth image",
        min=0.0,
        max=10.0,
    )
    view_tolerance_m: float = param(0.15, "depth may fall this short of a cell and still see it", min=0.0, max=5.0)
    box_margin_m: float = param(
        1.0, "cells in a box's viewing sector up to this far behind its point get no miss of its class", min=0.0, max=50.0
    )


@dataclass(frozen=True)
class MappingConfig:
    """How a box becomes map evidence (object extent) and when evidence becomes an object."""

    extent: bool = param(
        True,
        "a box puts evidence on its object's footprint (its depth points segmented from the background, "
        "projected to the grid and extended away from the camera by the object's depth); false = one cell per box (the paper)",
    )
    floor_m: float = param(0.05, "depth points below this height above the map plane are floor, not object", min=-1.0, max=2.0)
    ceiling_m: float = param(2.2, "depth points above this height are not object (ceiling, lamps)", min=0.1, max=10.0)
    gap_m: float = param(
        0.1, "segmentation: an empty depth gap this long separates the object from what lies behind it", min=0.01, max=2.0
    )
    front_m: float = param(0.3, "segmentation: the object may reach this far in front of its depth mode", min=0.0, max=5.0)
    object_depth_m: list[str] = param(
        ["sofa=0.9", "chair=0.55", "desk=0.7", "cabinet=0.5", "bed=2.0", "tv=0.25"],
        "typical depth (front to back) of each class, metres, as class=depth; evidence reaches this far behind the visible face",
    )
    default_depth_m: float = param(0.6, "object depth of a class object_depth_m does not name", min=0.0, max=10.0)
    behind_weight: float = param(
        0.5, "evidence on the cells behind the visible face counts this much of a hit on the face itself", min=0.0, max=1.0
    )
    max_box_pixels: int = param(
        3000,
        "depth pixels of a box read for its segmentation, on a regular lattice (0 = every pixel)",
        min=0,
        max=10_000_000,
    )
    max_points: int = param(400, "depth points per box used for the footprint (a random but fixed subsample)", min=10, max=100000)
    min_frames: int = param(
        6, "an object is emitted only when its observations come from at least this many frames", min=1, max=100000
    )
    min_viewpoint_spread_m: float = param(
        0.0,
        "... and the camera positions of those observations spread at least this much (rms about their mean, metres)",
        min=0.0,
        max=100.0,
    )
    min_detected: int = param(
        3, "... and at least this many of them are fresh detections (not MGP-propagated)", min=0, max=100000
    )
    one_object_per_instance: bool = param(
        True, "a region that holds an instance of a larger region of its class, with few cells, is a fragment of it and goes"
    )
    fragment_share: float = param(
        0.3,
        "... few cells: less than this share of the larger region's (similar sizes are two objects side by side)",
        min=0.0,
        max=1.0,
    )
    association_overlap: float = param(
        0.2, "an observation joins the object instance that owns at least this share of its footprint cells", min=0.0, max=1.0
    )
    confusion_support_share: float = param(
        0.3,
        "an object whose rectangle lies inside one of another class seen in many more frames (this share or less of "
        "them) is the detector confusing that object, and goes (0 = keep all)",
        min=0.0,
        max=1.0,
    )
    confusion_overlap: float = param(0.3, "... inside: at least this share of the weaker object's rectangle", min=0.0, max=1.0)
    stacked_classes: list[str] = param(["tv"], "classes that stand on others (a tv on a desk) and are never compared so")


@dataclass(frozen=True)
class PostprocessConfig:
    """Turning labelled cells into object rectangles."""

    closing_kernel_cells: int = param(3, "side of the morphological closing kernel, cells", min=1, max=99, odd=True)
    min_area_cells: int = param(4, "regions smaller than this are dropped", min=1, max=1000000)
    connectivity: int = param(8, "connected-components neighbourhood", choices=(4, 8))
    position: str = param(
        "rectangle",
        "an object's position: the centre of its rectangle, or the mean of its cells weighted by their observations",
        choices=("rectangle", "evidence"),
    )
    min_evidence_share: float = param(
        0.3,
        "a region's rectangle bounds only its cells observed at least this share as often as its most observed cell (0 = all)",
        min=0.0,
        max=1.0,
    )


@dataclass(frozen=True)
class PipelineConfig:
    """Everything a replay run needs, one section per stage."""

    session: SessionConfig = field(default_factory=SessionConfig, metadata={"help": "session topics and timing"})
    camera: CameraConfig = field(default_factory=CameraConfig, metadata={"help": "camera mounting fallback"})
    repair: RepairConfig = field(default_factory=RepairConfig, metadata={"help": "depth repair"})
    detector: DetectorConfig = field(default_factory=DetectorConfig, metadata={"help": "object detector"})
    mgp: MgpConfig = field(default_factory=MgpConfig, metadata={"help": "motion-guided propagation"})
    localise: LocaliseConfig = field(default_factory=LocaliseConfig, metadata={"help": "object localisation"})
    fusion: FusionConfig = field(default_factory=FusionConfig, metadata={"help": "Bayes fusion"})
    mapping: MappingConfig = field(default_factory=MappingConfig, metadata={"help": "object extent and instances"})
    postprocess: PostprocessConfig = field(default_factory=PostprocessConfig, metadata={"help": "map post-processing"})


# ---------------------------------------------------------------------------------------------- loading


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if origin is list:
        return f"list of {_type_name(typing.get_args(tp)[0])}"
    if tp is type(None):
        return "null"
    return getattr(tp, "__name__", str(tp))


def _convert(value: Any, tp: Any, where: str, meta: dict[str, Any]) -> Any:
    """Check ``value`` against type ``tp`` and the field's checks; return the converted value."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        non_null = [a for a in args if a is not type(None)]
        return _convert(value, non_null[0], where, meta)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping of keys, got {type(value).__name__}")
        return _build(tp, value, where)
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if meta.get("length") is not None and len(value) != meta["length"]:
            raise ConfigError(f"{where}: expected {meta['length']} values, got {len(value)}")
        (item_tp,) = typing.get_args(tp)
        return [_convert(v, item_tp, f"{where}[{i}]", meta) for i, v in enumerate(value)]
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        out: Any = value
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        out = value
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        out = float(value)
    elif tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        out = value
    else:  # pragma: no cover - a field type this loader does not know is a programming error
        raise AssertionError(f"unsupported config type {tp!r} at {where}")
    choices = meta.get("choices")
    if choices is not None and out not in choices:
        raise ConfigError(f"{where}: {out!r} is not one of {', '.join(map(str, choices))}")
    lo, hi = meta.get("min"), meta.get("max")
    if lo is not None and out < lo:
        raise ConfigError(f"{where}: {out!r} is below the minimum {lo}")
    if hi is not None and out > hi:
        raise ConfigError(f"{where}: {out!r} is above the maximum {hi}")
    if meta.get("odd") and out % 2 == 0:
        raise ConfigError(f"{where}: {out!r} must be odd")
    return out


def _build(cls: type, data: dict[str, Any], where: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in data:
        if key not in fields:
            raise ConfigError(f"{where}: unknown key {key!r}; allowed keys: {', '.join(fields)}")
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _convert(value, hints[name], f"{where}.{name}" if where else name, dict(fields[name].metadata))
    return cls(**kwargs)


def config_from_dict(data: dict[str, Any] | None, source: str = "<config>") -> PipelineConfig:
    """Build and validate a :class:`PipelineConfig` from plain data.

    Args:
        data: nested mapping as read from YAML; ``None`` gives all defaults.
        source: name used in error messages (usually the file path).

    Raises:
        ConfigError: a key is unknown, or a value has the wrong type or lies out of range. The message
            starts with ``source`` and the dotted key.
    """
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: the top level must be a mapping of sections, got {type(data).__name__}")
    hints = typing.get_type_hints(PipelineConfig)
    fields = [f.name for f in dataclasses.fields(PipelineConfig)]
    kwargs = {}
    for key, value in data.items():
        if key not in fields:
            raise ConfigError(f"{source}: unknown key {key!r}; allowed keys: {', '.join(fields)}")
        if value is None:
            value = {}
        kwargs[key] = _convert(value, hints[key], f"{source}: {key}", {})
    return PipelineConfig(**kwargs)


def load_config(path: str | os.PathLike[str] | None) -> PipelineConfig:
    """Load a pipeline config from a YAML file; ``None`` gives the defaults.

    Raises:
        ConfigError: the file is missing, not YAML, or holds invalid keys or values.
    """
    if path is None:
        return PipelineConfig()
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError as err:
        raise ConfigError(f"{p}: config file not found") from err
    except OSError as err:
        raise ConfigError(f"{p}: cannot read config file: {err.strerror}") from err
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        line = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{p}: not valid YAML{line}: {getattr(err, 'problem', err)}") from err
    return config_from_dict(data, source=str(p))


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dict of a config dataclass (JSON- and YAML-safe)."""
    return dataclasses.asdict(cfg)


def config_hash(cfg: PipelineConfig) -> str:
    """Stable short hash of the effective config (sha256 of its canonical JSON, 16 hex digits)."""
    blob = json.dumps(config_to_dict(cfg), sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def _yaml_scalar(value: Any) -> str:
    return (
        json.dumps(value)
        if isinstance(value, str)
        else yaml.safe_dump(value, default_flow_style=True).strip().removesuffix("...").strip()
    )


def _dump_section(obj: Any, indent: int, lines: list[str]) -> None:
    pad = "  " * indent
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        help_text = f.metadata.get("help", "")
        if dataclasses.is_dataclass(value):
            lines.append(f"{pad}# {help_text}")
            lines.append(f"{pad}{f.name}:")
            _dump_section(value, indent + 1, lines)
            continue
        extra = []
        if f.metadata.get("choices"):
            extra.append("one of " + ", ".join(map(str, f.metadata["choices"])))
        if f.metadata.get("min") is not None or f.metadata.get("max") is not None:
            extra.append(f"range [{f.metadata.get('min')}, {f.metadata.get('max')}]")
        comment = help_text + (f" ({'; '.join(extra)})" if extra else "")
        lines.append(f"{pad}{f.name}: {_yaml_scalar(value)}  # {comment}")


def dump_config_yaml(cfg: PipelineConfig, header: str | None = None) -> str:
    """YAML text of ``cfg`` with every key and a comment on each, loadable by :func:`load_config`."""
    lines: list[str] = []
    if header:
        lines.extend(f"# {h}" for h in header.splitlines())
    for f in dataclasses.fields(cfg):
        lines.append("")
        lines.append(f"# {f.metadata['help']}")
        lines.append(f"{f.name}:")
        _dump_section(getattr(cfg, f.name), 1, lines)
    return "\n".join(lines).lstrip("\n") + "\n"


def write_config_file(path: str | os.PathLike[str], cfg: PipelineConfig | None = None, *, overwrite: bool = False) -> Path:
    """Write a commented config file atomically (temp file, then rename).

    Raises:
        UsageError-derived ConfigError: the file exists and ``overwrite`` is false.
    """
    p = Path(path)
    if p.exists() and not overwrite:
        raise ConfigError(f"{p}: file exists; pass --force to overwrite it")
    text = dump_config_yaml(cfg or PipelineConfig(), header="semmap pipeline config; every key is optional.")
    atomic_write_text(p, text)
    return p
