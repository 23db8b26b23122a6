"""The frames folder: ``images/<key>.jpg`` plus ``manifest.jsonl``, one :class:`FrameRecord` per line.

``extract`` and ``propose`` write it; ``push`` reads it. A frame's key is ``<session stem>-<stamp_ns>``,
so the same frame of the same session always gets the same key: that is what makes re-running
``extract`` and ``push`` add only what is new. The manifest is rewritten atomically (temp file,
then rename), so a killed run leaves the previous manifest or the new one, never half of one.
"""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from toolkit.errors import UsageError
from toolkit.files import atomic_write_text

__all__ = ["MANIFEST", "FrameRecord", "frame_key", "read_manifest", "write_manifest"]

MANIFEST = "manifest.jsonl"
IMAGES = "images"


def frame_key(session_name: str, stamp_ns: int) -> str:
    """``<session stem>-<stamp_ns>`` with characters outside ``[A-Za-z0-9_.-]`` replaced by ``_``."""
    stem = session_name.rstrip("/").rsplit("/", 1)[-1]
    for ext in (".bag", ".mcap", ".db3"):
        if stem.endswith(ext):
            stem = stem[: -len(ext)]
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", stem) + f"-{int(stamp_ns)}"


@dataclass(frozen=True)
class FrameRecord:
    """One extracted frame.

    Attributes:
        key: unique name of the frame (``<session stem>-<stamp_ns>``); its image is ``images/<key>.jpg``.
        image: the image path relative to the frames folder.
        session: the session's file or folder name.
        topic: the color topic it came from.
        stamp_ns: header stamp of the color image.
        width, height: image size, pixels.
        pose_frame: the fixed frame of ``T_frame_cam`` (``map``, ``odom``), or ``None`` without a pose.
        T_frame_cam: ``(4, 4)`` color optical frame -> ``pose_frame``, row-major, or ``None``.
        sharpness: variance of the Laplacian of the gray image (scaled down to 640 px wide when wider).
        dhash: 64-bit difference hash of the image (16 hex digits), for the near-duplicate check.
        reason: why it was taken: ``first``, ``distance``, ``turn``, ``time`` or ``propose``.
        seed: for ``propose``: the key of the labelled frame whose boxes were carried here.
    """

    key: str
    image: str
    session: str
    topic: str
    stamp_ns: int
    width: int
    height: int
    pose_frame: str | None
    T_frame_cam: list[list[float]] | None
    sharpness: float
    dhash: str
    reason: str
    seed: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def of_frame(
        cls,
        key: str,
        session: str,
        topic: str,
        stamp_ns: int,
        size: tuple[int, int],
        pose: tuple[str, Any] | None,
        sharpness: float,
        dhash: int,
        reason: str,
        seed: str | None = None,
    ) -> FrameRecord:
        """The record of a frame taken now: its image goes to ``images/<key>.jpg``; ``size`` is
        ``(width, height)``, ``pose`` ``(fixed frame, T_frame_cam)`` or ``None``."""
        T = [[round(float(v), 6) for v in row] for row in pose[1]] if pose is not None else None
        return cls(
            key, f"{IMAGES}/{key}.jpg", session, topic, int(stamp_ns), int(size[0]), int(size[1]),
            pose[0] if pose is not None else None, T, round(sharpness, 1), f"{dhash:016x}", reason, seed,
        )  # fmt: skip

    def to_json(self) -> str:
        """One manifest line (no newline)."""
        d = asdict(self)
        if not d["extra"]:
            del d["extra"]
        if d["seed"] is None:
            del d["seed"]
        return json.dumps(d, separators=(",", ":"))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FrameRecord:
        """From a parsed manifest line."""
        return cls(
            key=str(d["key"]),
            image=str(d["image"]),
            session=str(d["session"]),
            topic=str(d.get("topic", "")),
            stamp_ns=int(d["stamp_ns"]),
            width=int(d["width"]),
            height=int(d["height"]),
            pose_frame=d.get("pose_frame"),
            T_frame_cam=d.get("T_frame_cam"),
            sharpness=float(d.get("sharpness", 0.0)),
            dhash=str(d.get("dhash", "0" * 16)),
            reason=str(d.get("reason", "")),
            seed=d.get("seed"),
            extra=dict(d.get("extra", {})),
        )


def read_manifest(folder: str | Path, *, must_exist: bool = False) -> list[FrameRecord]:
    """The records of ``folder/manifest.jsonl`` in file order (``[]`` when there is none).

    Raises:
        UsageError: ``must_exist`` and no manifest, or a line that is not a frame record.
    """
    path = Path(folder) / MANIFEST
    if not path.exists():
        if must_exist:
            raise UsageError(f"{path}: no manifest; make the folder with 'semmap annotate extract SESSION --out {folder}'")
        return []
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            out.append(FrameRecord.from_dict(json.loads(line)))
        except (ValueError, KeyError, TypeError) as e:
            raise UsageError(f"{path}:{n}: not a frame record ({type(e).__name__}: {e})") from None
    return out


def write_manifest(folder: str | Path, records: list[FrameRecord]) -> Path:
    """Rewrite ``folder/manifest.jsonl`` atomically."""
    path = Path(folder) / MANIFEST
    atomic_write_text(path, "".join(r.to_json() + "\n" for r in records))
    return path
