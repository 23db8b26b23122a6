"""``semmap simulate session``: a robot exploring a world, logged as a real stack would log it.

Topics (iai_kinect2, Hokuyo, a 2D SLAM stack and a differential-drive base)::

    /kinect2/qhd/image_color_rect   sensor_msgs/Image bgr8 (or rgb8), 30 Hz   kinect2_rgb_optical_frame
    /kinect2/qhd/image_color_rect/compressed   CompressedImage JPEG (with --jpeg, instead of the above)
    /kinect2/qhd/camera_info        CameraInfo of the color camera
    /kinect2/sd/image_depth_rect    sensor_msgs/Image 16UC1 mm 512x424, 30 Hz kinect2_ir_optical_frame
    /kinect2/sd/camera_info         CameraInfo of the depth camera
    /kinect2/qhd/image_depth_rect   16UC1 depth registered to color (with --registered-depth)
    /scan                           sensor_msgs/LaserScan 10 Hz, 683 beams over 240 deg   laser
    /odom                           nav_msgs/Odometry 50 Hz (odom -> base_link)
    /tf                             odom -> base_link 50 Hz; map -> odom 20 Hz (the SLAM correction)
    /tf_static                      base_link -> laser, base_link -> kinect2_link -> optical frames
    /map                            nav_msgs/OccupancyGrid about 1 Hz, growing as the robot explores

Header stamps are sensor times; receive (log) times lag them by a few to tens of milliseconds, the
color and depth of a frame are a few milliseconds apart, as on a real robot. The ground truth goes
beside the session as ``<OUT>.truth.json`` (schema 1, documented in the README).
"""

from __future__ import annotations

import heapq
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.errors import UsageError
from toolkit.files import atomic_write_text
from toolkit.geometry import invert_transform, quat_from_yaw, transform_from_tq
from toolkit.plain import plain_fields
from toolkit.records import CameraIntrinsics, StampedTransform
from toolkit.session.register import register_depth
from toolkit.session.writer import SESSION_FORMATS, SessionWriter
from toolkit.sim.mapping import GridMapper
from toolkit.sim.render import KinectDepthModel, LaserModel, Renderer, kinect_defects
from toolkit.sim.robot import drive_route
from toolkit.sim.truth import VisibleObject, visible_objects
from toolkit.sim.world import CLASSES, World, make_world

__all__ = ["KinectRig", "SimSpec", "SimulateResult", "simulate_session", "truth_path"]

OPTICAL = np.array([-0.5, 0.5, -0.5, 0.5])
"""Rotation of a REP-103 optical frame (z forward, x right, y down) in a body frame (x forward, z up)."""

TRUTH_SCHEMA = 1


@dataclass(frozen=True)
class KinectRig:
    """The Kinect v2 and the laser on the robot.

    The color camera's intrinsics scale those of the 1920x1080 sensor (f = 1060 px) to
    ``color_size``; the depth camera is the 512x424 ToF sensor (f = 365.5 px), 5.2 cm beside it.
    """

    color_size: tuple[int, int] = (960, 540)
    depth_size: tuple[int, int] = (512, 424)
    mount_xyz: tuple[float, float, float] = (0.1, 0.0, 0.45)
    ir_offset_m: float = -0.052
    laser_xyz: tuple[float, float, float] = (0.15, 0.0, 0.25)

    def color_camera(self) -> CameraIntrinsics:
        w, h = self.color_size
        fx, fy = 1060.0 * w / 1920.0, 1060.0 * h / 1080.0
        K = np.array([[fx, 0, (w - 1) / 2], [0, fy, (h - 1) / 2], [0, 0, 1.0]])
        return CameraIntrinsics(w, h, K, np.zeros(5), "plumb_bob", "kinect2_rgb_optical_frame")

    def depth_camera(self) -> CameraIntrinsics:
        w, h = self.depth_size
        s = w / 512.0
        K = np.array([[365.5 * s, 0, 254.9 * s], [0, 365.5 * s, 205.4 * s], [0, 0, 1.0]])
        return CameraIntrinsics(w, h, K, np.zeros(5), "plumb_bob", "kinect2_ir_optical_frame")

    def T_base_color(self) -> np.ndarray:
        return transform_from_tq(self.mount_xyz, OPTICAL)

    def T_color_ir(self) -> np.ndarray:
        return transform_from_tq([self.ir_offset_m, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])

    def T_base_laser(self) -> np.ndarray:
        return transform_from_tq(self.laser_xyz, [0.0, 0.0, 0.0, 1.0])


@dataclass(frozen=True)
class SimSpec:
    """What to simulate.

    Attributes:
        world: a named world (``apartment``, ``lab``) or ``random``.
        seed: random-world seed, sensor noise and odometry errors.
        frames: color frames at ``rate_hz``.
        color_encoding: ``bgr8`` or ``rgb8`` raw images, or ``jpeg`` CompressedImage.
        registered_depth: also publish depth registered to the color camera.
        start_ns: time of the first message.
        map_min_cells: pad every /map to at least this many cells a side with unknown cells (0: the
            explored part only, as a SLAM node crops it).
    """

    world: str = "apartment"
    seed: int = 0
    frames: int = 300
    rate_hz: float = 30.0
    rig: KinectRig = field(default_factory=KinectRig)
    color_encoding: str = "bgr8"
    jpeg_quality: int = 90
    registered_depth: bool = False
    depth_model: KinectDepthModel = field(default_factory=KinectDepthModel)
    laser: LaserModel = field(default_factory=LaserModel)
    start_ns: int = 1_765_000_000_000_000_000
    map_period_s: float = 1.0
    map_resolution_m: float = 0.05
    map_min_cells: int = 0

    def __post_init__(self) -> None:
        if self.frames < 1:
            raise UsageError(f"--frames must be at least 1, got {self.frames}")
        if self.color_encoding not in ("bgr8", "rgb8", "jpeg"):
            raise UsageError(f"color encoding {self.color_encoding!r}: choose bgr8, rgb8 or jpeg")
        w, h = self.rig.color_size
        if not (16 <= w <= 4096 and 16 <= h <= 4096):
            raise UsageError(f"color size {w}x{h} is out of range (16..4096 per side)")
        if not 0 <= self.map_min_cells <= 20000:
            raise UsageError(f"--map-cells {self.map_min_cells} is out of range (0..20000)")


@dataclass(frozen=True)
class SimulateResult:
    """What :func:`simulate_session` wrote."""

    session: Path
    truth: Path
    format: str
    frames: int
    messages: dict[str, int]
    seconds: float
    world: str
    path_length_m: float

    def as_dict(self) -> dict[str, object]:
        return plain_fields(self, seconds=round(self.seconds, 3), path_length_m=round(self.path_length_m, 3))


def truth_path(session: str | Path) -> Path:
    """``<OUT>.truth.json`` beside the session file or folder."""
    p = Path(session)
    return p.with_name(p.name.rstrip("/") + ".truth.json")


def load_truth(path: str | Path) -> dict[str, Any]:
    """A simulated session's ground truth (``<session>.truth.json``), checked for what the oracle and
    the map evaluation read: ``classes`` (names), ``frames`` and ``world`` (its ``objects``).

    Raises:
        UsageError: unreadable, not JSON, or a key missing or of the wrong type, naming the file and key.
    """
    p = Path(path)
    try:
        truth = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise UsageError(f"{p}: not a readable truth file ({type(err).__name__}: {' '.join(str(err).split())[:120]})") from None
    if not isinstance(truth, dict):
        raise UsageError(f"{p}: not a semmap truth file (a JSON {type(truth).__name__}, not an object)")
    for key, kind in (("classes", list), ("frames", list), ("world", dict)):
        if not isinstance(truth.get(key), kind):
            what = "missing" if key not in truth else f"a {type(truth[key]).__name__}"
            raise UsageError(f"{p}: not a semmap truth file: '{key}' is {what}, not a {kind.__name__}")
    if not all(isinstance(c, str) and c for c in truth["classes"]):
        raise UsageError(f"{p}: 'classes' must be a list of class names")
    if not isinstance(truth["world"].get("objects", []), list):
        raise UsageError(f"{p}: 'world.objects' must be a list")
    return truth


def _ns(t_s: float) -> int:
    return round(t_s * 1e9)


def _T_xyyaw(x: float, y: float, yaw: float) -> np.ndarray:
    return transform_from_tq([x, y, 0.0], quat_from_yaw(yaw))


def _stamped(stamp: int, parent: str, child: str, T: np.ndarray) -> StampedTransform:
    from toolkit.geometry import quat_from_matrix

    return StampedTransform(stamp, parent, child, T[:3, 3].copy(), quat_from_matrix(T[:3, :3]))


def simulate_session(
    out: str | Path,
    fmt: str,
    spec: SimSpec | None = None,
    *,
    overwrite: bool = False,
    progress: Callable[[int, int], None] | None = None,
    world: World | None = None,
) -> SimulateResult:
    """Simulate and write one session in ``fmt`` plus its ``.truth.json``.

    Args:
        out: output bag file (ros1, mcap) or folder (ros2-*).
        fmt: one of :data:`~toolkit.session.writer.SESSION_FORMATS`.
        spec: what to simulate.
        overwrite: replace existing outputs.
        progress: called with ``(frames done, frames)``.
        world: use this world instead of building ``spec.world``.

    Raises:
        UsageError: bad format or spec, or the output exists and ``overwrite`` is false.
    """
    spec = spec or SimSpec()
    if fmt not in SESSION_FORMATS:
        raise UsageError(f"unknown session format {fmt!r}; choose one of {', '.join(SESSION_FORMATS)}")
    out = Path(out)
    tpath = truth_path(out)
    if tpath.exists() and not overwrite:
        raise UsageError(f"{tpath}: already exists; pass --force to replace it")
    t_start = time.perf_counter()
    world = world or make_world(spec.world, spec.seed)
    renderer = Renderer(world)
    rig = spec.rig
    cam_c, cam_d = rig.color_camera(), rig.depth_camera()
    T_base_color, T_color_ir, T_base_laser = rig.T_base_color(), rig.T_color_ir(), rig.T_base_laser()
    T_base_ir = T_base_color @ T_color_ir
    lead_s = 0.3  # TF and odometry start before the first image
    dt = 1.0 / spec.rate_hz
    duration = lead_s + spec.frames * dt + 0.3
    traj = drive_route(world, duration, spec.seed)
    rng = np.random.default_rng([spec.seed, 7])
    mapper = GridMapper(world.bounds, spec.map_resolution_m)
    t0 = spec.start_ns

    events: list[tuple[int, int, str, Any]] = []

    def ev(log_ns: int, kind: str, payload: Any) -> None:
        events.append((log_ns, len(events), kind, payload))

    for k in range(int(duration * 50)):
        ts = k / 50
        ev(t0 + _ns(ts) + 2_000_000, "odom", ts)
    for k in range(int(duration * 20)):
        ts = k / 20 + 0.01
        ev(t0 + _ns(ts) + 3_000_000, "slam_tf", ts)
    for k in range(int(duration * spec.laser.rate_hz)):
        ts = k / spec.laser.rate_hz + 0.005
        ev(t0 + _ns(ts) + 8_000_000, "scan", ts)
    for k in range(int(duration / spec.map_period_s) + 1):
        ts = 0.25 + k * spec.map_period_s
        if ts < duration:
            ev(t0 + _ns(ts) + 60_000_000, "map", ts)
    lag = rng.uniform(0.012, 0.03, spec.frames)
    depth_off = rng.uniform(0.002, 0.008, spec.frames)
    for i in range(spec.frames):
        ts = lead_s + i * dt
        ev(t0 + _ns(ts + lag[i]), "frame", (i, ts, ts + depth_off[i]))
    heapq.heapify(events)

    color_topic = "/kinect2/qhd/image_color_rect" + ("/compressed" if spec.color_encoding == "jpeg" else "")
    counts: dict[str, int] = {}
    frames_truth: list[dict[str, object]] = []
    robot_truth: list[list[float]] = []

    poses = []
    for _, _, kind, payload in sorted(events):
        if kind == "frame":
            _, tc, td = payload
            poses.append((_T_xyyaw(*traj.pose(tc)) @ T_base_color, _T_xyyaw(*traj.pose(td)) @ T_base_ir))
    with SessionWriter(out, fmt, overwrite=overwrite) as w:

        def write(topic: str, log_ns: int, msg: Any) -> None:
            w.write(topic, log_ns, msg)
            counts[topic] = counts.get(topic, 0) + 1

        statics = [
            _stamped(t0, "base_link", "laser", T_base_laser),
            _stamped(t0, "base_link", "kinect2_link", transform_from_tq(rig.mount_xyz, [0, 0, 0, 1.0])),
            _stamped(t0, "kinect2_link", cam_c.frame_id, transform_from_tq([0, 0, 0], OPTICAL)),
            _stamped(t0, cam_c.frame_id, cam_d.frame_id, T_color_ir),
        ]
        write("/tf_static", t0, w.tf(statics))
        done = 0
        while events:
            log_ns, _, kind, payload = heapq.heappop(events)
            if kind == "odom":
                ts = payload
                stamp = t0 + _ns(ts)
                T = _T_xyyaw(*traj.odom_pose(ts))
                st = _stamped(stamp, "odom", "base_link", T)
                write("/tf", log_ns, w.tf([st]))
                write("/odom", log_ns, w.odometry(stamp, "odom", "base_link", st.translation, st.rotation_xyzw))
            elif kind == "slam_tf":
                ts = payload
                T_map_odom = _T_xyyaw(*traj.slam_pose(ts)) @ invert_transform(_T_xyyaw(*traj.odom_pose(ts)))
                write("/tf", log_ns, w.tf([_stamped(t0 + _ns(ts), "map", "odom", T_map_odom)]))
            elif kind == "scan":
                ts = payload
                T_true = _T_xyyaw(*traj.pose(ts)) @ T_base_laser
                ranges = spec.laser.scan(renderer, T_true, rng)
                mapper.integrate(_T_xyyaw(*traj.slam_pose(ts)) @ T_base_laser, spec.laser.angles(), ranges, spec.laser.range_max)
                msg = w.laser_scan(
                    t0 + _ns(ts),
                    "laser",
                    spec.laser.angle_min,
                    spec.laser.angle_increment,
                    spec.laser.range_min,
                    spec.laser.range_max,
                    ranges,
                )
                write("/scan", log_ns, msg)
            elif kind == "map":
                grid = mapper.grid(t0 + _ns(payload), min_cells=spec.map_min_cells)
                if grid is not None:
                    write("/map", log_ns, w.occupancy_grid(grid))
            else:
                i, tc, td = payload
                fr = render_frame(renderer, spec, i, *poses[i])
                sc, sd = t0 + _ns(tc), t0 + _ns(td)
                _write_frame(w, write, spec, fr, sc, sd, log_ns, color_topic)
                x, y, yaw = traj.pose(tc)
                frames_truth.append(
                    {
                        "index": i,
                        "stamp_ns": sc,
                        "depth_stamp_ns": sd,
                        "T_map_cam": np.round(poses[i][0], 6).tolist(),
                        "invalid_depth_fraction": round(float((fr.depth_mm == 0).mean()), 4),
                        "objects": [o.as_dict() for o in fr.objects],
                    }
                )
                robot_truth.append([sc, round(x, 5), round(y, 5), round(yaw, 6)])
                done += 1
                if progress is not None:
                    progress(done, spec.frames)
    truth = {
        "schema": TRUTH_SCHEMA,
        "generator": "semmap simulate session",
        "format": fmt,
        "seed": spec.seed,
        "classes": list(CLASSES),
        "start_ns": t0,
        "world": world.as_dict(),
        "cameras": {
            "color": _cam_dict(cam_c, T_base_color),
            "depth": _cam_dict(cam_d, T_base_ir),
        },
        "laser": {"frame_id": "laser", "T_base_laser": np.round(T_base_laser, 6).tolist()},
        "topics": {
            "color": color_topic,
            "depth": "/kinect2/sd/image_depth_rect",
            "registered_depth": "/kinect2/qhd/image_depth_rect" if spec.registered_depth else None,
            "scan": "/scan",
            "map": "/map",
            "odom": "/odom",
        },
        "robot_poses": {"fields": ["stamp_ns", "x", "y", "yaw"], "rows": robot_truth},
        "frames": frames_truth,
    }
    atomic_write_text(tpath, json.dumps(truth, separators=(",", ":")) + "\n")
    return SimulateResult(out, tpath, fmt, spec.frames, counts, time.perf_counter() - t_start, world.name, traj.path_length)


def _cam_dict(cam: CameraIntrinsics, T_base_cam: np.ndarray) -> dict[str, object]:
    return {
        "frame_id": cam.frame_id,
        "width": cam.width,
        "height": cam.height,
        "K": np.round(cam.K, 6).tolist(),
        "T_base_cam": np.round(T_base_cam, 6).tolist(),
    }


@dataclass(frozen=True)
class RenderedFrame:
    """The sensor images of one camera frame and what they show."""

    rgb: np.ndarray
    depth_mm: np.ndarray
    registered_mm: np.ndarray | None
    objects: list[VisibleObject]


def render_frame(renderer: Renderer, spec: SimSpec, i: int, T_map_color: np.ndarray, T_map_ir: np.ndarray) -> RenderedFrame:
    """Color, defective depth (and registered depth) and visible objects of frame ``i``.

    Each frame draws its noise from generators seeded by ``(spec.seed, i)``, so the output does not
    depend on the order or the process in which frames are rendered.
    """
    rig = spec.rig
    cam_c, cam_d = rig.color_camera(), rig.depth_camera()
    rgb, view = renderer.render_color(cam_c, T_map_color, np.random.default_rng([spec.seed, 11, i]))
    dview = renderer.view(cam_d, T_map_ir)
    depth = kinect_defects(dview, cam_d, T_map_ir, renderer, np.random.default_rng([spec.seed, 13, i]), spec.depth_model)
    reg = None
    if spec.registered_depth:
        reg_m = register_depth(depth.astype(np.float32) / 1000.0, cam_d, cam_c, rig.T_color_ir())
        reg = np.rint(reg_m * 1000.0).astype(np.uint16)
    objs = visible_objects(renderer, view, cam_c, T_map_color, min_pixels=1)
    return RenderedFrame(rgb, depth, reg, objs)


def _write_frame(
    w: SessionWriter,
    write: Callable[[str, int, Any], None],
    spec: SimSpec,
    fr: RenderedFrame,
    sc: int,
    sd: int,
    log_ns: int,
    color_topic: str,
) -> None:
    rig = spec.rig
    cam_c, cam_d = rig.color_camera(), rig.depth_camera()
    if spec.color_encoding == "jpeg":
        write(color_topic, log_ns, w.compressed_image(sc, cam_c.frame_id, fr.rgb, "jpeg", spec.jpeg_quality))
    elif spec.color_encoding == "bgr8":
        write(color_topic, log_ns, w.image(sc, cam_c.frame_id, fr.rgb[..., ::-1], "bgr8"))
    else:
        write(color_topic, log_ns, w.image(sc, cam_c.frame_id, fr.rgb, "rgb8"))
    write("/kinect2/qhd/camera_info", log_ns, w.camera_info(sc, cam_c))
    dlog = log_ns + 1_000_000
    write("/kinect2/sd/image_depth_rect", dlog, w.image(sd, cam_d.frame_id, fr.depth_mm, "16UC1"))
    write("/kinect2/sd/camera_info", dlog, w.camera_info(sd, cam_d))
    if fr.registered_mm is not None:
        write("/kinect2/qhd/image_depth_rect", dlog + 500_000, w.image(sc, cam_c.frame_id, fr.registered_mm, "16UC1"))
