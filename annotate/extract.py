"""Choose frames of a session worth labelling and write them to a frames folder.

One pass over the color topic (depth is not read). A frame becomes *due* when the camera has moved
``every_m`` metres or turned ``every_deg`` degrees since the last frame taken (pose from TF, else
from the odometry topic), or ``every_s`` seconds have passed (when set; frames without any pose use
time, every second by default). A due frame is taken unless it is
- blurred: the variance of the Laplacian of its gray image (scaled down to 640 px wide) is below
  ``min_sharpness``; the next frames stay due until a sharp one comes;
- a near-duplicate: its 64-bit difference hash is within ``max_dup_bits`` bits of a frame already in
  the folder (from this session or any other); it then counts as taken for the spacing.
Frames whose key is already in the manifest count as taken (their image is written again if it was
lost), so a re-run with the same options adds nothing and a re-run with denser options adds only
the frames in between.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from annotate.manifest import IMAGES, FrameRecord, frame_key, read_manifest, write_manifest
from toolkit.config import PipelineConfig
from toolkit.errors import DecodeError, SyncError, UsageError
from toolkit.files import atomic_write_bytes
from toolkit.plain import plain_fields
from toolkit.session import decode as dec
from toolkit.session.pose import CameraPoses, load_odometry
from toolkit.session.reader import RawMessage, Session, open_session
from toolkit.session.roles import detect_roles
from toolkit.session.sync import load_tf

__all__ = [
    "ExtractResult",
    "ExtractSpec",
    "FrameSelector",
    "SessionColor",
    "dhash64",
    "extract_frames",
    "hamming64",
    "rotation_angle_deg",
    "session_poses",
    "sharpness",
]

SHARPNESS_WIDTH_PX = 640
NO_POSE_EVERY_S = 1.0
_FLUSH_EVERY = 25


@dataclass(frozen=True)
class ExtractSpec:
    """How frames are chosen (defaults are the CLI's)."""

    every_m: float = 0.5  # metres of camera travel between frames (0 = off)
    every_deg: float = 15.0  # degrees of camera rotation between frames (0 = off)
    every_s: float = 0.0  # seconds between frames (0 = off; frames without a pose use 1 s)
    max_frames: int | None = None  # at most this many new frames per run
    min_sharpness: float = 100.0  # variance of the Laplacian (at <= 640 px wide) below which a frame is blurred (0 = off)
    max_dup_bits: int = 4  # dHash distance (of 64 bits) at or below which a frame is a near-duplicate (-1 = off)
    jpeg_quality: int = 95


def sharpness(rgb: NDArray[np.uint8]) -> float:
    """Variance of the Laplacian of the gray image, scaled down to 640 px wide when wider (higher = sharper).

    Wider images are scaled down first so that one threshold suits a Kinect's 1920x1080 and its
    960x540 alike; narrower ones are not scaled up (interpolation would blur them).
    """
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    h, w = gray.shape
    if w > SHARPNESS_WIDTH_PX:
        size = (SHARPNESS_WIDTH_PX, max(1, round(h * SHARPNESS_WIDTH_PX / w)))
        gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
    return float(cv2.Laplacian(gray, cv2.CV_64F).var())


def dhash64(rgb: NDArray[np.uint8]) -> int:
    """64-bit difference hash: the gray image at 9x8, one bit per horizontally adjacent pair (left < right)."""
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    small = cv2.resize(gray, (9, 8), interpolation=cv2.INTER_AREA).astype(np.int16)
    bits = (small[:, 1:] > small[:, :-1]).reshape(-1)
    return int(np.packbits(bits).view(">u8")[0])


def hamming64(h: int, others: NDArray[np.uint64]) -> NDArray[np.int64]:
    """Bit distance between ``h`` and each of ``others``."""
    return np.bitwise_count(others ^ np.uint64(h)).astype(np.int64)


def rotation_angle_deg(T_a: NDArray[np.float64], T_b: NDArray[np.float64]) -> float:
    """The angle of the rotation between two poses, degrees (pan, tilt and roll together)."""
    R = T_a[:3, :3].T @ T_b[:3, :3]
    c = (np.trace(R) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, float(c)))))


class FrameSelector:
    """Decides which frames are due, by camera travel, rotation and time since the last frame taken."""

    def __init__(self, spec: ExtractSpec) -> None:
        self.spec = spec
        self._last_stamp: int | None = None
        self._last_pose: NDArray[np.float64] | None = None

    def due(self, stamp_ns: int, T: NDArray[np.float64] | None) -> str | None:
        """Why the frame at ``stamp_ns`` with pose ``T`` is due (``first``, ``distance``, ``turn``, ``time``), or ``None``."""
        s = self.spec
        if self._last_stamp is None:
            return "first"
        dt = (stamp_ns - self._last_stamp) / 1e9
        if T is not None and self._last_pose is not None:
            if s.every_m > 0 and float(np.linalg.norm(T[:3, 3] - self._last_pose[:3, 3])) >= s.every_m:
                return "distance"
            if s.every_deg > 0 and rotation_angle_deg(self._last_pose, T) >= s.every_deg:
                return "turn"
            if s.every_s > 0 and dt >= s.every_s:
                return "time"
            return None
        if dt >= (s.every_s or NO_POSE_EVERY_S):
            return "time"
        return None

    def taken(self, stamp_ns: int, T: NDArray[np.float64] | None) -> None:
        """The frame was taken (or already there, or a duplicate): spacing restarts from it."""
        self._last_stamp = stamp_ns
        self._last_pose = T


def session_poses(session: Session, config: PipelineConfig) -> CameraPoses:
    """The color camera's pose at a stamp: TF to the map, else TF to ``odom``, else the odometry topic
    (:class:`toolkit.session.pose.CameraPoses`). Returns ``(fixed frame, T_frame_cam)`` or ``None``."""
    roles = detect_roles(session.topics, config.session)
    tf, _ = load_tf(session, roles, int(config.session.tf_extrapolation_ms * 1e6))
    return CameraPoses(tf, config, (config.session.map_frame, "odom"), load_odometry(session, roles.odom))


class SessionColor:
    """The color topic of an open session: stamps, frame ids and lazily decoded RGB images."""

    def __init__(self, session: Session, config: PipelineConfig) -> None:
        self.session = session
        self.config = config
        roles = detect_roles(session.topics, config.session)
        if roles.color is None:
            found = ", ".join(roles.candidates.get("color", [])) or "none"
            raise SyncError(f"{session.path}: no color image topic found (candidates: {found}); set session.color_topic")
        info = session.topics[roles.color]
        if not info.decodable:
            raise SyncError(f"{session.path}: topic {roles.color} cannot be decoded: {info.problem}")
        self.topic = roles.color
        self.count = info.count

    def messages(self) -> Any:
        """``(raw message, decoded message, stamp_ns, frame_id)`` of every color image in log order."""
        for msg in self.session.messages([self.topic]):
            try:
                obj = self.session.decode(msg)
            except DecodeError:
                continue
            stamp = msg.log_time_ns if self.config.session.stamp_source == "receive" else dec.header_stamp_ns(obj)
            yield msg, obj, stamp, str(obj.header.frame_id).lstrip("/")

    def rgb(self, msg: RawMessage, obj: Any) -> NDArray[np.uint8]:
        """The image as ``(H, W, 3) uint8`` RGB.

        Raises:
            DecodeError: the image does not decode.
        """
        if msg.msgtype.endswith("CompressedImage"):
            return dec.decode_compressed_color(obj, msg.topic)
        return dec.decode_color(obj, msg.topic)


def encode_jpeg(rgb: NDArray[np.uint8], quality: int) -> bytes:
    """JPEG bytes of an RGB image."""
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise UsageError("cannot encode a JPEG image")
    return buf.tobytes()


@dataclass
class ExtractResult:
    """What one run of :func:`extract_frames` did."""

    out: Path
    session: str
    topic: str
    frames_read: int = 0
    new: list[str] = field(default_factory=list)
    already: int = 0
    blurred: int = 0
    duplicates: int = 0
    no_pose: int = 0
    undecodable: int = 0
    restored: int = 0
    reasons: dict[str, int] = field(default_factory=dict)
    total_in_folder: int = 0
    stopped_at_max: bool = False
    seconds: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        """Plain dict for JSON."""
        return plain_fields(self, new=len(self.new), seconds=round(self.seconds, 2))


def extract_frames(
    session_path: str | Path,
    out: str | Path,
    spec: ExtractSpec | None = None,
    config: PipelineConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> ExtractResult:
    """Add the session's frames worth labelling to the frames folder ``out``.

    Images go to ``out/images/<key>.jpg`` (each written atomically) and records to
    ``out/manifest.jsonl`` (rewritten atomically every 25 frames and at the end, also when the run
    fails), so an interrupted run keeps what it wrote and a re-run continues.

    Raises:
        SessionError: the session cannot be read.
        SyncError: no decodable color topic.
        UsageError: ``out`` is a file, or an option is out of range.
    """
    spec = spec or ExtractSpec()
    cfg = config or PipelineConfig()
    if spec.every_m < 0 or spec.every_deg < 0 or spec.every_s < 0:
        raise UsageError("--every-m, --every-deg and --every-s must be >= 0")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"{out}: exists and is not a folder")
    t0 = time.perf_counter()
    records = read_manifest(out)
    keys = {r.key for r in records}
    hashes = np.array([int(r.dhash, 16) for r in records], np.uint64)
    (out / IMAGES).mkdir(parents=True, exist_ok=True)
    path = Path(session_path)
    name = path.name or str(path)
    with open_session(path) as session:
        color = SessionColor(session, cfg)
        poses = session_poses(session, cfg)
        res = ExtractResult(out, name, color.topic)
        selector = FrameSelector(spec)
        pending = 0
        try:
            for msg, obj, stamp, frame_id in color.messages():
                res.frames_read += 1
                if progress and res.frames_read % 10 == 0:
                    progress(res.frames_read, color.count)
                found = poses(frame_id, stamp)
                T = found[1] if found else None
                if found is None:
                    res.no_pose += 1
                reason = selector.due(stamp, T)
                if reason is None:
                    continue
                key = frame_key(name, stamp)
                if key in keys:
                    res.already += 1
                    selector.taken(stamp, T)
                    image = out / IMAGES / f"{key}.jpg"
                    if not image.is_file():  # listed but lost: write it again
                        with contextlib.suppress(DecodeError):
                            atomic_write_bytes(image, encode_jpeg(color.rgb(msg, obj), spec.jpeg_quality))
                            res.restored += 1
                    continue
                if spec.max_frames is not None and len(res.new) >= spec.max_frames:
                    res.stopped_at_max = True
                    break
                try:
                    rgb = color.rgb(msg, obj)
                except DecodeError:
                    res.undecodable += 1
                    continue
                sharp = sharpness(rgb)
                if spec.min_sharpness > 0 and sharp < spec.min_sharpness:
                    res.blurred += 1
                    continue  # stays due: the next sharp frame is taken
                h = dhash64(rgb)
                if spec.max_dup_bits >= 0 and len(hashes) and int(hamming64(h, hashes).min()) <= spec.max_dup_bits:
                    res.duplicates += 1
                    selector.taken(stamp, T)
                    continue
                rec = FrameRecord.of_frame(key, name, color.topic, stamp, (rgb.shape[1], rgb.shape[0]), found, sharp, h, reason)
                atomic_write_bytes(out / rec.image, encode_jpeg(rgb, spec.jpeg_quality))
                records.append(rec)
                keys.add(key)
                hashes = np.append(hashes, np.uint64(h))
                res.new.append(key)
                res.reasons[reason] = res.reasons.get(reason, 0) + 1
                selector.taken(stamp, T)
                pending += 1
                if pending >= _FLUSH_EVERY:
                    write_manifest(out, records)
                    pending = 0
        finally:
            if pending or not (out / "manifest.jsonl").exists():
                write_manifest(out, records)
    if progress:
        progress(color.count, color.count)
    res.total_in_folder = len(records)
    res.seconds = time.perf_counter() - t0
    return res
