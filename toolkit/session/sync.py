"""The synchronised frame iterator: color + depth pairs with intrinsics, pose and the latest map.

Two passes over the session. The first reads the small topics whole: TF (dynamic and static) and the
first CameraInfo of each camera. The second streams the images and the map in log order: each color
image is paired with the depth image nearest in time within ``time_tolerance_ms`` (each depth used at
most once), decoded only once paired, registered into the color camera when needed, and given
``T_map_cam`` at its stamp. Queues are bounded, so memory stays flat however long the session is.
Every dropped image is counted with its reason in :class:`SyncStats`.

Example:
    >>> with open_session("run.bag") as s:                                    # doctest: +SKIP
    ...     it = FrameIterator(s, PipelineConfig())
    ...     for frame in it:
    ...         print(frame.stamp_ns, frame.depth_m.shape)
    ...     print(it.stats.dropped)
"""

from __future__ import annotations

import time
from collections import Counter, deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from toolkit.config import PipelineConfig
from toolkit.errors import DecodeError, SyncError, TFError
from toolkit.plain import plain_fields
from toolkit.records import CameraIntrinsics, Frame, OccupancyGrid
from toolkit.repair import repair_depth
from toolkit.session import decode as dec
from toolkit.session.intrinsics import load_camera_yaml
from toolkit.session.pose import CameraPoses
from toolkit.session.reader import RawMessage, Session
from toolkit.session.register import needs_registration, register_depth, register_depth_pair
from toolkit.session.roles import Roles, detect_roles
from toolkit.session.tf import TFBuffer

__all__ = ["FrameIterator", "SyncStats", "load_tf"]

_QUEUE_MAX = 256


@dataclass
class SyncStats:
    """What the iterator read, paired and dropped (reasons are counted)."""

    color_read: int = 0
    depth_read: int = 0
    frames: int = 0
    dropped: Counter[str] = field(default_factory=Counter)
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """Plain dict for JSON."""
        return plain_fields(self)


def load_tf(session: Session, roles: Roles, max_extrapolation_ns: int) -> tuple[TFBuffer, int]:
    """Read every TF message of the session into a buffer; returns it and the number of messages."""
    buf = TFBuffer(max_extrapolation_ns)
    topics = list(roles.tf) + list(roles.tf_static)
    n = 0
    if topics:
        for msg in session.messages(topics):
            buf.add_many(dec.decode_tf(session.decode(msg)), static=msg.topic in roles.tf_static)
            n += 1
    return buf, n


def _first_info(session: Session, topic: str | None) -> CameraIntrinsics | None:
    if topic is None:
        return None
    for msg in session.messages([topic]):
        return dec.decode_camera_info(session.decode(msg))
    return None


class FrameIterator:
    """Iterate synchronised :class:`~toolkit.records.Frame` records of a session.

    Args:
        session: an open session.
        config: pipeline config (its ``session`` and ``camera`` sections are used).
        require_pose: drop frames without ``T_map_cam`` (counted as ``no pose``) instead of yielding
            them with ``T_map_cam=None``.
        limit: stop after this many frames.
        repair: repair depth that needs registering before it is registered, when the config's
            ``repair`` section says so (``enabled``, ``at = sensor``, a range reference other than
            ``guide``): the frame then carries :attr:`~toolkit.records.Frame.depth_repaired_m`
            beside the raw ``depth_m``. The seconds it took are in :attr:`repair_s`.

    Raises:
        SyncError: (when iteration starts) the session has no color or depth topic, or no intrinsics.
    """

    def __init__(
        self,
        session: Session,
        config: PipelineConfig | None = None,
        *,
        require_pose: bool = True,
        limit: int | None = None,
        repair: bool = False,
    ) -> None:
        self.session = session
        self.config = config or PipelineConfig()
        self.require_pose = require_pose
        self.limit = limit
        rc = self.config.repair
        self.repair_sensor = repair and rc.enabled and rc.at == "sensor" and rc.range_ref != "guide"
        self.repair_s = 0.0
        self.stats = SyncStats()
        self.roles = detect_roles(session.topics, self.config.session)
        self.tf: TFBuffer | None = None
        self.poses: CameraPoses | None = None
        self._fallback_note = False

    # ------------------------------------------------------------------------------------------ setup
    def _setup(self) -> tuple[CameraIntrinsics, CameraIntrinsics | None]:
        s, roles = self.config.session, self.roles
        missing = [r for r, t in (("color", roles.color), ("depth", roles.depth)) if t is None]
        if missing:
            images = ", ".join(roles.candidates.get("color", []) + roles.candidates.get("depth", [])) or "none"
            raise SyncError(
                f"{self.session.path}: no {' or '.join(missing)} image topic found (image topics: {images}); "
                f"set session.{missing[0]}_topic in the config"
            )
        for t in (roles.color, roles.depth):
            info = self.session.topics[t]  # type: ignore[index]
            if not info.decodable:
                raise SyncError(f"{self.session.path}: topic {t} cannot be decoded: {info.problem}")
        self.tf, _ = load_tf(self.session, roles, int(s.tf_extrapolation_ms * 1e6))
        self.poses = CameraPoses(self.tf, self.config)
        if s.intrinsics_file:
            color_cam = load_camera_yaml(s.intrinsics_file)
        else:
            cam = _first_info(self.session, roles.color_info)
            if cam is None:
                raise SyncError(
                    f"{self.session.path}: no CameraInfo for {roles.color}: pass --intrinsics FILE "
                    "(camera_calibration YAML) or set session.intrinsics_file"
                )
            color_cam = cam
        depth_cam = (
            load_camera_yaml(s.depth_intrinsics_file) if s.depth_intrinsics_file else _first_info(self.session, roles.depth_info)
        )
        return color_cam, depth_cam

    def _stamp(self, msg: RawMessage, obj: Any) -> int:
        if self.config.session.stamp_source == "receive":
            return msg.log_time_ns
        return dec.header_stamp_ns(obj)

    # ------------------------------------------------------------------------------------------ decoding
    def _color(self, msg: RawMessage, obj: Any) -> NDArray[np.uint8]:
        if msg.msgtype.endswith("CompressedImage"):
            return dec.decode_compressed_color(obj, msg.topic)
        return dec.decode_color(obj, msg.topic)

    def _depth(self, msg: RawMessage, obj: Any) -> NDArray[np.float32]:
        unit = self.config.session.depth_unit_m
        if msg.msgtype.endswith("CompressedImage"):
            return dec.decode_compressed_depth(obj, unit, msg.topic)
        return dec.decode_depth(obj, unit, msg.topic)

    def _pose(self, cam_frame: str, stamp_ns: int) -> NDArray[np.float64] | None:
        assert self.poses is not None
        hit = self.poses(cam_frame, stamp_ns)
        if hit is None:
            return None
        if self.poses.used_extrinsic and not self._fallback_note:
            s, c = self.config.session, self.config.camera
            self.stats.notes.append(
                f"no TF from {s.robot_frame} to {c.frame_id or cam_frame}: used the configured camera extrinsic (camera.translation_m, camera.rotation_xyzw)"
            )
            self._fallback_note = True
        return hit[1]

    # ------------------------------------------------------------------------------------------ iteration
    def __iter__(self) -> Iterator[Frame]:
        color_cam, depth_cam = self._setup()
        s, roles = self.config.session, self.roles
        tol = int(s.time_tolerance_ms * 1e6)
        topics = [t for t in (roles.color, roles.depth, roles.map) if t is not None]
        colors: deque[tuple[int, RawMessage, Any]] = deque()
        depths: deque[tuple[int, RawMessage, Any]] = deque()
        grid: OccupancyGrid | None = None
        T_color_depth: NDArray[np.float64] | None = None
        registration_checked = False
        produced = 0

        def emit(c_stamp: int, c_msg: RawMessage, c_obj: Any, d_stamp: int, d_msg: RawMessage, d_obj: Any) -> Frame | None:
            nonlocal T_color_depth, registration_checked, depth_cam
            try:
                color = self._color(c_msg, c_obj)
                depth = self._depth(d_msg, d_obj)
            except DecodeError as err:
                self.stats.dropped["decode error"] += 1
                if self.stats.dropped["decode error"] == 1:
                    self.stats.notes.append(str(err))
                return None
            cam = color_cam
            if (cam.width, cam.height) != (color.shape[1], color.shape[0]):
                cam = cam.scaled(color.shape[1], color.shape[0])
            c_frame = str(c_obj.header.frame_id).lstrip("/")
            d_frame = str(d_obj.header.frame_id).lstrip("/")
            if not registration_checked:
                registration_checked = True
                if d_frame and c_frame and d_frame != c_frame:
                    assert self.tf is not None
                    try:
                        T_color_depth = self.tf.lookup(c_frame, d_frame, c_stamp)
                    except TFError:
                        self.stats.notes.append(f"no TF between {d_frame} and {c_frame}: depth taken as registered")
                if depth_cam is None:
                    if depth.shape != color.shape[:2]:
                        raise SyncError(
                            f"{self.session.path}: depth {roles.depth} is {depth.shape[1]}x{depth.shape[0]} and color is "
                            f"{color.shape[1]}x{color.shape[0]}, and no CameraInfo for the depth camera: set "
                            "session.depth_intrinsics_file"
                        )
                    depth_cam = cam
            assert depth_cam is not None
            repaired = None
            if needs_registration(depth_cam.scaled(depth.shape[1], depth.shape[0]), cam, T_color_depth):
                T = T_color_depth if T_color_depth is not None else np.eye(4)
                if self.repair_sensor:
                    t0 = time.perf_counter()
                    fixed = repair_depth(depth, self.config.repair).depth
                    self.repair_s += time.perf_counter() - t0
                    depth, repaired = register_depth_pair(depth, fixed, depth_cam, cam, T)
                else:
                    depth = register_depth(depth, depth_cam, cam, T)
            pose = self._pose(c_frame, c_stamp)
            if pose is None and self.require_pose:
                self.stats.dropped["no pose (TF)"] += 1
                return None
            return Frame(
                stamp_ns=c_stamp,
                color=color,
                depth_m=depth,
                K=cam.K.copy(),
                T_map_cam=pose,
                grid=grid,
                index=self.stats.frames,
                depth_stamp_ns=d_stamp,
                depth_repaired_m=repaired,
            )

        def resolve(final: bool) -> Iterator[Frame]:
            # Decide the oldest color once no later depth can be closer to it.
            while colors:
                c_stamp, c_msg, c_obj = colors[0]
                waiting = not depths or depths[-1][0] < c_stamp + tol  # a closer depth may still come
                if not final and waiting and len(colors) < _QUEUE_MAX:
                    return
                colors.popleft()
                while depths and depths[0][0] < c_stamp - tol:
                    depths.popleft()
                    self.stats.dropped["depth without color"] += 1
                best = None
                for i, (d_stamp, _, _) in enumerate(depths):
                    if d_stamp > c_stamp + tol:
                        break
                    if best is None or abs(d_stamp - c_stamp) < abs(depths[best][0] - c_stamp):
                        best = i
                if best is None:
                    self.stats.dropped["no depth within tolerance"] += 1
                    continue
                d_stamp, d_msg, d_obj = depths[best]
                del depths[best]
                frame = emit(c_stamp, c_msg, c_obj, d_stamp, d_msg, d_obj)
                if frame is not None:
                    self.stats.frames += 1
                    yield frame

        for msg in self.session.messages(topics):
            if self.limit is not None and produced >= self.limit:
                return
            if msg.topic == roles.map:
                try:
                    grid = dec.decode_occupancy_grid(self.session.decode(msg))
                except DecodeError as err:
                    self.stats.notes.append(str(err))
                continue
            try:
                obj = self.session.decode(msg)
                stamp = self._stamp(msg, obj)
            except DecodeError as err:
                self.stats.dropped["decode error"] += 1
                if self.stats.dropped["decode error"] == 1:
                    self.stats.notes.append(str(err))
                continue
            if msg.topic == roles.color:
                self.stats.color_read += 1
                colors.append((stamp, msg, obj))
            else:
                self.stats.depth_read += 1
                depths.append((stamp, msg, obj))
                if len(depths) > _QUEUE_MAX:
                    depths.popleft()
                    self.stats.dropped["depth without color"] += 1
            for frame in resolve(final=False):
                produced += 1
                yield frame
                if self.limit is not None and produced >= self.limit:
                    return
        for frame in resolve(final=True):
            produced += 1
            yield frame
            if self.limit is not None and produced >= self.limit:
                return
        if depths:
            self.stats.dropped["depth without color"] += len(depths)
