"""The config sections: one dataclass per pipeline stage, collected in :class:`PipelineConfig`.

Every field carries its help text, allowed range or values in its metadata (:func:`param`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


def param(
    default: Any,
    help: str,
    *,
    min: float | None = None,
    max: float | None = None,
    choices: tuple[Any, ...] | None = None,
    odd: bool = False,
    length: int | None = None,
    quaternion: bool = False,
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
        quaternion: the list is a quaternion ``(x, y, z, w)`` of non-zero norm.
    """
    meta = {"help": help, "min": min, "max": max, "choices": choices, "odd": odd, "length": length, "quaternion": quaternion}
    if isinstance(default, list):
        items = list(default)
        return field(default_factory=lambda: list(items), metadata=meta)
    return field(default=default, metadata=meta)


def share(default: float, help: str) -> Any:
    """A :func:`param` that is a fraction, 0 to 1."""
    return param(default, help, min=0.0, max=1.0)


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
        quaternion=True,
    )


@dataclass(frozen=True)
class RepairConfig:
    """Bilateral-style fill of invalid depth pixels (the paper's repair)."""

    enabled: bool = param(True, "repair depth before localisation")
    at: str = param(
        "sensor",
        "sensor: repair the depth camera's own image before it is registered to the color camera (the paper; "
        "depth that comes registered, and range_ref=guide, are repaired as they come); registered: after registration",
        choices=("sensor", "registered"),
    )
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
    runtime: str = param(
        "torch",
        "inference runtime (onnxruntime-int8: the checkpoint's 8-bit export)",
        choices=("torch", "onnxruntime", "onnxruntime-int8"),
    )
    device: str = param("auto", "torch device", choices=("auto", "cpu", "cuda"))
    score_threshold: float = share(0.5, "minimum class score of a kept box")
    nms_iou: float = share(0.45, "IoU above which same-class boxes are suppressed")
    max_detections: int = param(100, "boxes kept per image", min=1, max=10000)
    flip_tta: bool = param(
        False, "also detect on the mirror image and merge both sets of boxes by NMS (twice the network's work)"
    )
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
    min_tracked_fraction: float = share(0.5, "drop a box when tracked/total corners is below this")
    fb_max_px: float = param(
        1.0, "a corner counts as tracked when tracking it back lands this close (0 = LK status only)", min=0.0, max=100.0
    )
    score_decay: float = share(1.0, "a propagated box's score is multiplied by this per frame")
    min_score: float = share(
        0.7,
        "a box whose (decayed) score is below this is not propagated: the detector's unsure boxes are its false ones "
        "more often, and MGP would repeat them in every frame",
    )
    max_scale_step: float = param(
        1.1, "a box also scales by its corners' spread, by at most this factor per frame (1 = move only)", min=1.0, max=2.0
    )
    keep_border: bool = param(True, "a box side at the image border stays at the border when the box moves")
    max_age_frames: int = param(
        5, "a box is carried at most this many frames after a detection last confirmed it (0 = no limit)", min=0, max=100000
    )
    nms_iou: float = share(0.5, "IoU for merging propagated and fresh boxes")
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
    min_raw_fraction: float = share(
        0.1, "a box whose share of valid depth before repair is below this is not localised (the repair only invents its depth)"
    )


@dataclass(frozen=True)
class GeometricLikelihoods:
    """P(M(G) | L): probability of a cell's geometric class given that the object is there."""

    obstacle: float = share(0.55, "M1: the cell is occupied in the SLAM grid")
    unknown: float = share(0.15, "M2: the cell is unknown")
    near_obstacle: float = share(0.2, "M3: free, within near_m of an obstacle")
    free: float = share(0.1, "M4: free, far from obstacles")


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
    threshold: float = share(0.7, "a cell holds the object when P(L) ends above this")
    max_range_m: float = param(4.5, "misses are counted only up to this depth", min=0.1, max=50.0)
    view_heights_m: list[float] = param(
        [0.3, 0.7],
        "a cell counts as looked at when its centre at one of these heights is seen in the depth image",
        min=0.0,
        max=10.0,
    )
    class_view_heights_m: list[str] = param(
        ["tv=0.9"],
        "class=height entries: misses of that class count where the depth sees a cell's centre at its own heights "
        "instead of view_heights_m (a class may be named more than once; a tv stands above the desk whose "
        "underside the default heights look into)",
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
    behind_weight: float = share(
        0.5, "evidence on the cells behind the visible face counts this much of a hit on the face itself"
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
    min_detection_rate: float = share(
        0.0,
        "... and it was detected in at least this share of the frames the detector ran on with the object in view "
        "(a false object is detected now and then, a true one most times it is seen; 0 = off)",
    )
    min_mean_score: float = share(
        0.0, "... and its fresh detections scored at least this on average (a confusion is often weakly scored; 0 = off)"
    )
    min_top_m: list[str] = param(
        ["desk=0.6", "sofa=0.5"],
        "... and, for a class named here as class=height (metres), its points reach at least this high above the map "
        "plane, on average over its boxes (a desk's top stands at about 0.7 m and a sofa's back higher; a bed or a "
        "chair's seat the detector calls a desk or a sofa lies lower)",
    )
    low_min_score: float = share(
        0.85,
        "... unless its fresh detections scored at least this on average: a surely detected object whose top the "
        "camera did not see (behind another, above the image) stays (1 = no exception)",
    )
    top_quantile: float = share(0.9, "how high a box's points reach: this quantile of their heights above the map plane")
    one_object_per_instance: bool = param(
        True, "a region that holds an instance of a larger region of its class, with few cells, is a fragment of it and goes"
    )
    fragment_share: float = share(
        0.3, "... few cells: less than this share of the larger region's (similar sizes are two objects side by side)"
    )
    association_overlap: float = share(
        0.2, "an observation joins the object instance that owns at least this share of its footprint cells"
    )
    split_min_frames: int = param(
        5,
        "a region is two objects when in at least this many frames two fresh boxes of its class, placed at least "
        "split_separation_m apart, both land in it (desks end to end, chairs side by side); it is split between "
        "them (0 = never)",
        min=0,
        max=100000,
    )
    split_separation_m: float = param(0.6, "... apart: the centres of their footprints, metres", min=0.05, max=100.0)
    split_longer_than_m: list[str] = param(
        ["sofa=2.6", "chair=0.8", "desk=1.8", "cabinet=2.0", "bed=2.4", "tv=1.5"],
        "... and only a region whose rectangle is longer than one object of its class can be, as class=metres "
        "(the two boxes of one long sofa seen close are two halves of it); a class not named: any length",
    )
    split_min_balance: float = share(
        0.25,
        "... and only into two parts the weaker of whose cores (the cells their rectangles bound) holds at least this share of the other's cells",
    )
    join_one_object: bool = param(
        True,
        "two regions of a class holding an instance in common, of similar size (fragment_share), together no longer than one "
        "object of the class (split_longer_than_m), that fresh boxes did not see apart (split_min_frames), are one object "
        "if, joined, they make an object whose core is no smaller than the larger region's",
    )
    confusion_support_share: float = share(
        0.3,
        "an object whose rectangle lies inside one of another class seen in many more frames (this share or less of "
        "them) is the detector confusing that object, and goes (0 = keep all)",
    )
    confusion_overlap: float = share(0.3, "... inside: at least this share of the weaker object's rectangle")
    stacked_classes: list[str] = param(["tv"], "classes that stand on others (a tv on a desk) and are never compared so")
    mode_from_top_classes: list[str] = param(
        ["tv"],
        "classes whose depth mode is taken from the upper half of their box's centre (a chair's back in front of a "
        "desk hides the lower half of the monitor on it)",
    )
    bearing_classes: list[str] = param(
        [],
        "classes whose boxes without measured depth (outside the depth camera's narrower view, or none before "
        "repair) are placed by their bearing: rays through the box's central columns, cast in the occupancy grid "
        "from the camera, put its face on the first occupied cells they meet (within fusion.max_range_m)",
    )
    bearing_strip_classes: list[str] = param(
        [],
        "classes whose boxes reaching beside the depth camera's view get that strip's face by bearing the same way, "
        "beside the measured part's points (within bearing_agree_m of their depth)",
    )
    bearing_agree_m: float = param(
        0.3,
        "the strip of a box beside the depth camera's view takes the faces its rays meet only within this distance "
        "of the line the face measured in the rest of the box runs along",
        min=0.0,
        max=50.0,
    )
    bottom_cut_classes: list[str] = param(
        [],
        "classes whose boxes that reach the image's bottom edge (within 2 pixels) are not placed: the object is too "
        "close to be seen whole, and the depth mode of its box is often the floor or what stands behind it",
    )
    min_standing_out_share: float = share(
        0.1,
        "an object is emitted only when at least this share of its fresh detections, of those that could be judged, "
        "show what the box frames standing in front of what surrounds the box on its left, right or top side (a "
        "false box on a bare wall or on the floor finds the same surface all around it; see "
        "toolkit.localise.stands_out; objects without a judged detection stay; 0 = off)",
    )
    standing_out_step_m: float = param(
        0.25,
        "... standing in front: most of the measured depth just outside that side of the box lies this much farther "
        "than the near side of the measured depth just inside it (metres)",
        min=0.01,
        max=10.0,
    )
    standing_out_min_judged: int = param(
        5, "... judged only when at least this many of its fresh detections could be judged", min=1, max=100000
    )
    standing_out_classes: list[str] = param(
        ["sofa", "chair", "desk", "cabinet", "bed"],
        "the classes min_standing_out_share judges (empty: every class); a tv is thin and hangs on or stands against "
        "a wall, so it seldom stands 0.25 m in front of anything",
    )
    see_through_classes: list[str] = param(
        ["chair"],
        "classes seen through (a chair's back and legs show the desk behind them): their depth mode is the nearest "
        "one holding enough of the box's central points, even when a stronger one lies behind it; for other classes a "
        "nearer mode must be at least half as strong, so that an occluder does not win",
    )
    stands_on: list[str] = param(
        ["tv=desk,cabinet"],
        "what an object of a class stands on, as class=support,support: one that lies on none of them in the map "
        "needs the score below (a tv is found on a chair's back more often than on a wall)",
    )
    support_overlap: float = share(0.3, "... it lies on one: at least this share of its rectangle inside the support's")
    unsupported_min_score: float = share(
        0.85, "... its fresh detections must score at least this on average when it lies on none (0 = keep all)"
    )
    rise_above_m: float = param(
        0.3,
        "... and one that lies on one must reach at least this much higher than it (their points' heights, as "
        "min_top_m measures them; a screen rises above its desk, a chair's back seen in front of the desk does not; 0 = off)",
        min=0.0,
        max=5.0,
    )
    grid_margin_m: float = param(
        2.0,
        "the map is built on the occupancy grid's known cells (their bounding box, grown by this margin, whole metres, "
        "never shrinking) rather than the whole canvas a SLAM node publishes; -1 = the whole grid",
        min=-1.0,
        max=1000.0,
    )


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
    min_evidence_share: float = share(
        0.3,
        "a region's rectangle bounds only its cells observed at least this share as often as its most observed cell (0 = all)",
    )


@dataclass(frozen=True)
class ComputeConfig:
    """How a replay uses the machine: which stages overlap, and how many threads each library may use.

    None of it changes the map (with ``detect_batch`` > 1 and the torch runtime a score can differ in
    its last bit), so it is left out of the config hash: a run may be resumed with other values."""

    workers: int = param(
        3,
        "threads beside the main one: 0 = every stage one after another; 1 = reading (decoding, repair, "
        "registration) overlaps the rest; 2 = reading, detection and mapping (MGP, map) each in a thread of its own; "
        "3 = the sensor depth's repair and registration in a thread of their own too",
        min=0,
        max=3,
    )
    queue_frames: int = param(4, "frames each queue between two threads holds", min=1, max=64)
    detect_batch: int = param(1, "frames detected in one network call when that many are waiting (workers 2 or 3)", min=1, max=64)
    detector_threads: int = param(
        0, "threads of the detector's runtime (torch or ONNX Runtime intra-op); 0 = auto", min=0, max=1024
    )
    repair_threads: int = param(0, "numba threads of the depth repair; 0 = auto", min=0, max=1024)
    opencv_threads: int = param(0, "OpenCV's threads (MGP's optical flow, resizing); 0 = auto", min=0, max=1024)
    keep_freed_mb: int = param(
        256,
        "freed memory, MiB, the C library's malloc keeps for reuse (glibc: blocks up to 32 MiB come from its heaps "
        "and are not returned), so each frame's image buffers reuse pages instead of faulting in new ones; "
        "0 = malloc's defaults",
        min=0,
        max=2047,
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
    compute: ComputeConfig = field(
        default_factory=ComputeConfig, metadata={"help": "threads and pipelining (not in the config hash)"}
    )
