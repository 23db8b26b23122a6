"""The synchronised frame iterator: color + depth pairs with intrinsics, pose and the latest map.

Two passes over the session. The first reads the small topics whole: TF (dynamic and static) and the
first CameraInfo of each camera. The second streams the images and the map in log order: each color
image is paired with the depth image nearest in time within ``time_tolerance_ms`` (each depth used at
most once), decoded only once paired, registered into the color camera when needed, and given
``T_map_cam`` at its stamp. Queues are bounded, so memory stays flat however long the session is.
Every dropped image is counted with its reason in :class:`SyncStats`. A resumed replay starts the
second pass at a :class:`ResumePoint`: the pairs before it are made again from the stamps alone and
not decoded.

Example:
    >>> with open_session("run.bag") as s:                                    # doctest: +SKIP
    ...     it = FrameIterator(s, PipelineConfig())
    ...     for frame in it:
    ...         print(frame.stamp_ns, frame.depth_m.shape)
    ...     print(it.stats.dropped)
"""

from __future__ import annotations

import json
import time
from collections import Counter, deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from toolkit.config import PipelineConfig
from toolkit.errors import DecodeError, RecordError, SyncError, TFError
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
from toolkit.session.tfbytes import parse_tf, standard_tf_layout

__all__ = ["FrameIterator", "ResumePoint", "SyncStats", "first_info", "load_tf"]

_QUEUE_MAX = 256


@dataclass
class SyncStats:
    """What the iterator read, paired and dropped (reasons are counted)."""

    color_read: int = 0
    depth_read: int = 0
    frames: int = 0
    dropped: Counter[str] = field(default_factory=Counter)
    skipped: Counter[str] = field(default_factory=Counter)
    notes: list[str] = field(default_factory=list)

    def drop(self, reason: str, err: Exception | None = None) -> str | None:
        """Count a dropped frame; the first error of each reason is kept as a note (returned)."""
        self.dropped[reason] += 1
        if err is not None and self.dropped[reason] == 1:
            self.notes.append(str(err))
            return self.notes[-1]
        return None

    def skip(self, topic: str, err: DecodeError) -> None:
        """Count a message (a map) or part of one (a transform) left out as ``"<topic>: <reason>"``;
        the first of each is kept as a note."""
        key = f"{topic}: {err.reason}"
        self.skipped[key] += 1
        if self.skipped[key] == 1:
            self.notes.append(str(err))

    def as_dict(self) -> dict[str, Any]:
        """Plain dict for JSON."""
        return plain_fields(self)


def load_tf(session: Session, roles: Roles, max_extrapolation_ns: int, stats: SyncStats | None = None) -> tuple[TFBuffer, int]:
    """Read every TF message of the session into a buffer; returns it and the number of messages.

    A message that does not decode, and every impossible transform (non-finite, zero quaternion), is
    left out, counted in ``stats.skipped`` (by topic and reason) when ``stats`` is given.
    """
    buf = TFBuffer(max_extrapolation_ns)
    topics = list(roles.tf) + list(roles.tf_static)
    n = 0
    index: Counter[str] = Counter()
    if topics:
        fields = session.fielddefs()
        fast: dict[tuple[str, str], bool] = {}  # (topic, type): read straight from the bytes
        for msg in session.messages(topics):
            i = index[msg.topic]
            index[msg.topic] += 1
            bad: list[DecodeError] = []
            serialization = session.topics[msg.topic].serialization
            key = (msg.topic, msg.msgtype)
            if key not in fast:
                fast[key] = session.topics[msg.topic].decodable and standard_tf_layout(fields, msg.msgtype, serialization)
            parsed = parse_tf(msg.data, serialization) if fast[key] else None
            if parsed is not None:
                edges = parsed
            else:
                try:
                    edges = dec.decode_tf(session.decode(msg), f"{msg.topic} message {i}", bad)
                except DecodeError as failed:
                    bad.append(failed)
                    edges = []
            for fault in bad:
                if stats is not None:
                    stats.skip(msg.topic, fault)
            buf.add_many(edges, static=msg.topic in roles.tf_static)
            n += 1
    return buf, n


def first_info(session: Session, topic: str | None, what: str) -> CameraIntrinsics | None:
    """The first usable CameraInfo on ``topic`` (``None`` without a topic or a message).

    Raises:
        SyncError: no message on the topic describes a camera; names the first one's fault.
    """
    if topic is None:
        return None
    first: DecodeError | None = None
    for i, msg in enumerate(session.messages([topic])):
        try:
            return dec.decode_camera_info(session.decode(msg), f"{topic} message {i}")
        except DecodeError as err:
            first = first or err
    if first is None:
        return None
    raise SyncError(
        f"{session.path}: no usable CameraInfo for the {what} camera: {first}; "
        f"pass a camera_calibration YAML (session.{'depth_' if what == 'depth' else ''}intrinsics_file)"
    )


def _insert(queue: deque[tuple[int, RawMessage, Any]], item: tuple[int, RawMessage, Any]) -> None:
    """Append ``item`` keeping ``queue`` in stamp order (a message stamped out of order, even far in the
    future or the past, then waits its turn instead of holding up or flushing the others)."""
    if not queue or queue[-1][0] <= item[0]:
        queue.append(item)
        return
    i = len(queue) - 1
    while i > 0 and queue[i - 1][0] > item[0]:
        i -= 1
    queue.insert(i, item)


@dataclass
class _Pending:
    """A paired, decoded frame whose depth is being registered (``job``: a future, or the result)."""

    topic: str
    stamp_ns: int
    color: NDArray[np.uint8]
    cam: CameraIntrinsics
    pose: NDArray[np.float64] | None
    grid: OccupancyGrid | None
    depth_stamp_ns: int
    job: Any
    pair: int = 0


@dataclass(frozen=True)
class ResumePoint:
    """Where a resumed iteration picks a session up again without decoding what came before.

    Pairing is repeated (it needs only the messages' stamps), but the first ``pairs`` color + depth
    pairs are neither decoded nor registered: the frames they made are the ones before ``index``.
    What decoding them decided is carried here so the resumed iterator counts and checks the same:
    ``late`` holds the drops and notes of those pairs as ``(pair, reason or None, note or None)``,
    ``sizes`` each stream's image size fixed by the first frame, ``registration`` the depth-to-color
    transform found on the first pair. Made by :meth:`FrameIterator.resume_point`; plain JSON.
    """

    index: int
    pairs: int
    late: tuple[tuple[int, str | None, str | None], ...] = ()
    sizes: dict[str, tuple[int, ...]] = field(default_factory=dict)
    registration: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps(
            {"index": self.index, "pairs": self.pairs, "late": self.late, "sizes": self.sizes, "registration": self.registration}
        )

    @classmethod
    def from_json(cls, text: str) -> ResumePoint:
        """Raises ``ValueError``, ``KeyError`` or ``TypeError`` on a damaged record."""
        d = json.loads(text)
        late = tuple((int(k), None if r is None else str(r), None if n is None else str(n)) for k, r, n in d["late"])
        sizes = {str(k): tuple(int(v) for v in vs) for k, vs in d["sizes"].items()}
        reg = dict(d["registration"])
        if int(d["index"]) < 0 or int(d["pairs"]) < int(d["index"]):
            raise ValueError(f"resume point of {d['index']} frames after {d['pairs']} pairs")
        if any(len(v) < 2 for v in sizes.values()):
            raise ValueError(f"image sizes {sizes}")
        if "checked_pair" in reg:
            reg["checked_pair"] = int(reg["checked_pair"])
            reg["depth_from_color"] = bool(reg["depth_from_color"])
            T = reg["T_color_depth"]
            if T is not None:
                m = np.array(T, np.float64)
                if m.shape != (4, 4) or not np.isfinite(m).all():
                    raise ValueError("the depth-to-color transform is not a finite 4x4 matrix")
        if "extrinsic_note_pair" in reg:
            reg["extrinsic_note_pair"] = int(reg["extrinsic_note_pair"])
        return cls(int(d["index"]), int(d["pairs"]), late, sizes, reg)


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
        register_ahead: repair and register the depth of up to this many frames in a thread of its
            own while the iterating thread reads and decodes the next messages (0: in the iterating
            thread). Frames come out in the same order with the same contents either way.
        thread_setup: run first in that thread (the repair kernel's thread count is per thread).
        resume: a :class:`ResumePoint` of an earlier iteration of the same session and config: its
            frames are skipped without being decoded, and the first frame yielded has its ``index``.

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
        register_ahead: int = 0,
        thread_setup: Callable[[], None] | None = None,
        resume: ResumePoint | None = None,
    ) -> None:
        self.session = session
        self._resume = resume
        self._first_index = resume.index if resume else 0
        self._start_pairs()
        self.register_ahead = max(0, register_ahead)
        self._thread_setup = thread_setup
        self.config = config or PipelineConfig()
        self.require_pose = require_pose
        self.limit = limit
        rc = self.config.repair
        self.repair_sensor = repair and rc.enabled and rc.at == "sensor" and rc.range_ref != "guide"
        self.repair_s = 0.0
        #: seconds in repair and registration (in the registering thread when ``register_ahead``)
        self.register_s = 0.0
        #: seconds the iterating thread waited for the registering thread
        self.wait_s = 0.0
        self.stats = SyncStats()
        self.roles = detect_roles(session.topics, self.config.session)
        self.tf: TFBuffer | None = None
        self.poses: CameraPoses | None = None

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
        self.tf, _ = load_tf(self.session, roles, int(s.tf_extrapolation_ms * 1e6), self.stats)
        self.poses = CameraPoses(self.tf, self.config)
        if s.intrinsics_file:
            color_cam = load_camera_yaml(s.intrinsics_file)
        else:
            cam = first_info(self.session, roles.color_info, "color")
            if cam is None:
                raise SyncError(
                    f"{self.session.path}: no CameraInfo for {roles.color}: pass --intrinsics FILE "
                    "(camera_calibration YAML) or set session.intrinsics_file"
                )
            color_cam = cam
        depth_cam = (
            load_camera_yaml(s.depth_intrinsics_file)
            if s.depth_intrinsics_file
            else first_info(self.session, roles.depth_info, "depth")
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

    def _pose(self, cam_frame: str, stamp_ns: int, pair: int) -> NDArray[np.float64] | None:
        assert self.poses is not None
        hit = self.poses(cam_frame, stamp_ns)
        if hit is None:
            return None
        if self.poses.used_extrinsic and "extrinsic_note_pair" not in self._registration:
            s, c = self.config.session, self.config.camera
            self._note(
                pair,
                f"no TF from {s.robot_frame} to {c.frame_id or cam_frame}: used the configured camera extrinsic (camera.translation_m, camera.rotation_xyzw)",
            )
            self._registration["extrinsic_note_pair"] = pair
        return hit[1]

    def _start_pairs(self) -> None:
        """The state that decoding the pairs builds up, as it stands at the resume point (or empty)."""
        rp = self._resume
        #: the drops and notes decided while decoding each pair: (pair, reason or None, note or None)
        self._late: list[tuple[int, str | None, str | None]] = list(rp.late) if rp else []
        #: the pair each yielded frame came from, from frame index ``self._first_index`` on
        self._frame_pairs: list[int] = []
        self._sizes: dict[str, tuple[int, ...]] = dict(rp.sizes) if rp else {}
        self._sizes_pair: dict[str, int] = dict.fromkeys(self._sizes, -1)
        self._registration: dict[str, Any] = dict(rp.registration) if rp else {}

    def _drop(self, pair: int, reason: str, err: Exception | None = None) -> None:
        """Count a frame dropped while its pair was decoded (remembered for :meth:`resume_point`)."""
        self._late.append((pair, reason, self.stats.drop(reason, err)))

    def drop_frame(self, frame: Frame, reason: str) -> None:
        """Count a frame this iterator yielded as dropped by its consumer (a replay drops the frames
        that come before the first ``/map``), so that a :meth:`resume_point` after it carries it too."""
        self._drop(self._frame_pairs[frame.index - self._first_index], reason)

    def _note(self, pair: int, note: str) -> None:
        self._late.append((pair, None, note))
        self.stats.notes.append(note)

    def resume_point(self, index: int) -> ResumePoint | None:
        """What a resumed iteration needs to start at frame ``index`` (a frame this iterator
        yielded, or the one after the last) without decoding the pairs before it; ``None`` at 0.

        Raises:
            ValueError: ``index`` beyond the frames yielded so far, or before the first.
        """
        if index < self._first_index:
            raise ValueError(f"frame {index} comes before this iterator's first, {self._first_index}")
        if index == self._first_index:
            return self._resume
        k = index - 1 - self._first_index
        if k >= len(self._frame_pairs):
            raise ValueError(f"frame {index - 1} has not been read yet")
        pairs = self._frame_pairs[k] + 1
        # Copies first: the reading thread of a pipelined replay may be adding to them.
        late = tuple(e for e in list(self._late) if e[0] < pairs)
        sizes = {r: v for r, v in dict(self._sizes).items() if self._sizes_pair.get(r, -1) < pairs}
        reg: dict[str, Any] = {}
        if self._registration.get("checked_pair", pairs) < pairs:
            reg.update({k: self._registration[k] for k in ("checked_pair", "T_color_depth", "depth_from_color")})
        if self._registration.get("extrinsic_note_pair", pairs) < pairs:
            reg["extrinsic_note_pair"] = self._registration["extrinsic_note_pair"]
        return ResumePoint(index, pairs, late, sizes, reg)

    def _register(
        self, depth: NDArray[np.float32], depth_cam: CameraIntrinsics, cam: CameraIntrinsics, T: NDArray[np.float64]
    ) -> tuple[NDArray[np.float32], NDArray[np.float32] | None]:
        """The depth registered into the color camera, repaired first when the sensor's depth is
        repaired (:attr:`repair_sensor`): ``(depth, repaired or None)``."""
        t0 = time.perf_counter()
        try:
            if not self.repair_sensor:
                return register_depth(depth, depth_cam, cam, T), None
            fixed = repair_depth(depth, self.config.repair).depth
            self.repair_s += time.perf_counter() - t0
            return register_depth_pair(depth, fixed, depth_cam, cam, T)
        finally:
            self.register_s += time.perf_counter() - t0

    # ------------------------------------------------------------------------------------------ iteration
    def __iter__(self) -> Iterator[Frame]:
        color_cam, depth_cam = self._setup()
        self._start_pairs()
        s, roles = self.config.session, self.roles
        tol = int(s.time_tolerance_ms * 1e6)
        topics = [t for t in (roles.color, roles.depth, roles.map) if t is not None]
        colors: deque[tuple[int, RawMessage, Any]] = deque()
        depths: deque[tuple[int, RawMessage, Any]] = deque()
        grid: OccupancyGrid | None = None
        reg = self._registration
        T_color_depth: NDArray[np.float64] | None = (
            np.array(reg["T_color_depth"], np.float64).reshape(4, 4) if reg.get("T_color_depth") is not None else None
        )
        registration_checked = "checked_pair" in reg
        if reg.get("depth_from_color") and depth_cam is None and "color" in self._sizes:
            h, w = self._sizes["color"][:2]
            depth_cam = color_cam if (color_cam.width, color_cam.height) == (w, h) else color_cam.scaled(w, h)
        produced = maps = 0
        sizes = self._sizes
        last_depth: list[int | None] = [None]
        # The pairs a resumed iteration skips, and what decoding them decided (see ResumePoint).
        pair = 0
        skip = 0
        if self._resume is not None:
            skip = self._resume.pairs
            produced = self.stats.frames = self._resume.index
        restore = deque(self._resume.late if self._resume is not None else ())

        def restored(upto: int) -> None:
            # What decoding the skipped pairs up to ``upto`` decided, counted where the original run
            # counted it (between the same pairing drops), so the notes come in the same order.
            while restore and restore[0][0] <= upto:
                _, reason, note = restore.popleft()
                if reason is not None:
                    self.stats.dropped[reason] += 1
                if note is not None:
                    self.stats.notes.append(note)

        def emit(c_stamp: int, c_msg: RawMessage, c_obj: Any, d_stamp: int, d_msg: RawMessage, d_obj: Any) -> _Pending | None:
            nonlocal T_color_depth, registration_checked, depth_cam
            try:
                color = self._color(c_msg, c_obj)
            except DecodeError as err:
                self._drop(pair, f"color {err.reason}", err)
                return None
            try:
                depth = self._depth(d_msg, d_obj)
            except DecodeError as err:
                self._drop(pair, f"depth {err.reason}", err)
                return None
            for role, arr in (("color", color), ("depth", depth)):  # the first frame fixes each stream's size
                if min(arr.shape[:2]) < dec.MIN_IMAGE_SIDE:
                    topic = c_msg.topic if role == "color" else d_msg.topic
                    self._drop(
                        pair,
                        f"{role} image too small",
                        DecodeError(
                            f"{topic}: an image of {arr.shape[1]}x{arr.shape[0]}, below {dec.MIN_IMAGE_SIDE} px a side: dropped"
                        ),
                    )
                    return None
                if role not in sizes:
                    sizes[role] = arr.shape[:2]
                    self._sizes_pair[role] = pair
                size = sizes[role]
                if arr.shape[:2] != size:
                    self._drop(
                        pair,
                        f"{role} size differs from the stream's",
                        DecodeError(
                            f"{c_msg.topic if role == 'color' else d_msg.topic}: an image of {arr.shape[1]}x{arr.shape[0]} "
                            f"in a stream of {size[1]}x{size[0]}: dropped"
                        ),
                    )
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
                        self._note(pair, f"no TF between {d_frame} and {c_frame}: depth taken as registered")
                reg["checked_pair"] = pair
                reg["T_color_depth"] = T_color_depth.tolist() if T_color_depth is not None else None
                reg["depth_from_color"] = depth_cam is None
                if depth_cam is None:
                    if depth.shape != color.shape[:2]:
                        raise SyncError(
                            f"{self.session.path}: depth {roles.depth} is {depth.shape[1]}x{depth.shape[0]} and color is "
                            f"{color.shape[1]}x{color.shape[0]}, and no CameraInfo for the depth camera: set "
                            "session.depth_intrinsics_file"
                        )
                    depth_cam = cam
            assert depth_cam is not None
            pose = self._pose(c_frame, c_stamp, pair)
            if pose is None and self.require_pose:
                self._drop(pair, "no pose (TF)")
                return None
            job: Future[tuple[NDArray[np.float32], NDArray[np.float32] | None]] | tuple[NDArray[np.float32], None]
            if needs_registration(depth_cam.scaled(depth.shape[1], depth.shape[0]), cam, T_color_depth):
                T = T_color_depth if T_color_depth is not None else np.eye(4)
                job = _submit(self._register, depth, depth_cam, cam, T)
            else:
                job = (depth, None)
            return _Pending(c_msg.topic, c_stamp, color, cam, pose, grid, d_stamp, job, pair)

        def finish(item: _Pending) -> Frame | None:
            if isinstance(item.job, Future):
                t0 = time.perf_counter()
                depth, repaired = item.job.result()
                self.wait_s += time.perf_counter() - t0
            else:
                depth, repaired = item.job
            try:
                return Frame(
                    stamp_ns=item.stamp_ns,
                    color=item.color,
                    depth_m=depth,
                    K=item.cam.K.copy(),
                    T_map_cam=item.pose,
                    grid=item.grid,
                    index=self.stats.frames,
                    depth_stamp_ns=item.depth_stamp_ns,
                    depth_repaired_m=repaired,
                )
            except RecordError as err:
                self._drop(item.pair, err.reason, RecordError(f"{item.topic} at {item.stamp_ns} ns: {err}", err.reason))
                return None

        pool = ThreadPoolExecutor(1, "semmap-register", self._thread_setup) if self.register_ahead else None
        pending: deque[_Pending] = deque()

        def _submit(fn: Callable[..., Any], *args: Any) -> Any:
            if pool is None:
                return fn(*args)
            return pool.submit(fn, *args)

        def ready(final: bool) -> Iterator[Frame]:
            # The oldest pending frame is finished once its depth is, or at once when the look-ahead is full.
            while pending:
                head = pending[0]
                if not final and len(pending) <= self.register_ahead and isinstance(head.job, Future) and not head.job.done():
                    return
                pending.popleft()
                frame = finish(head)
                if frame is not None:
                    self.stats.frames += 1
                    self._frame_pairs.append(head.pair)
                    yield frame

        def resolve(final: bool) -> Iterator[Frame]:
            nonlocal pair
            # Decide the oldest color once no later depth can be closer to it.
            while colors:
                c_stamp, c_msg, c_obj = colors[0]
                # A closer depth may still come while the depth read last (in log order) is older.
                waiting = last_depth[0] is None or last_depth[0] < c_stamp + tol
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
                    self.stats.drop("no depth within tolerance")
                    continue
                d_stamp, d_msg, d_obj = depths[best]
                del depths[best]
                if pair < skip:  # made a frame before the resume point, or was dropped there
                    restored(pair)
                    pair += 1
                    continue
                item = emit(c_stamp, c_msg, c_obj, d_stamp, d_msg, d_obj)
                pair += 1
                if item is not None:
                    pending.append(item)
                yield from ready(final=False)
            if final:
                yield from ready(final=True)

        try:
            for msg in self.session.messages(topics):
                if self.limit is not None and produced >= self.limit:
                    return
                if msg.topic == roles.map:
                    try:
                        grid = dec.decode_occupancy_grid(self.session.decode(msg), f"{msg.topic} message {maps}")
                    except DecodeError as err:
                        self.stats.skip(msg.topic, err)
                    maps += 1
                    continue
                role = "color" if msg.topic == roles.color else "depth"
                try:
                    obj = self.session.decode(msg)
                    stamp = self._stamp(msg, obj)
                except DecodeError as err:
                    self.stats.drop(f"{role} {err.reason}", err)
                    continue
                if role == "color":
                    self.stats.color_read += 1
                    _insert(colors, (stamp, msg, obj))
                else:
                    self.stats.depth_read += 1
                    last_depth[0] = stamp
                    _insert(depths, (stamp, msg, obj))
                    if len(depths) > _QUEUE_MAX:
                        depths.popleft()
                        self.stats.drop("depth without color")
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
        finally:
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)
