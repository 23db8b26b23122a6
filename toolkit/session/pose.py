"""The one camera-pose lookup: where the color camera was at a stamp, from TF or odometry.

The frame iterator asks for poses in the map frame only; ``semmap annotate`` also takes ``odom``
and, without TF, the odometry topic. Where TF has no robot -> camera link, the configured
``camera`` extrinsic (``camera.translation_m``, ``camera.rotation_xyzw``) is used.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from toolkit.config import PipelineConfig
from toolkit.errors import ConfigError, DecodeError, RecordError, TFError
from toolkit.geometry import transform_from_tq
from toolkit.records import check_rotation
from toolkit.session import decode as dec
from toolkit.session.reader import Session
from toolkit.session.tf import TFBuffer

__all__ = ["CameraPoses", "load_odometry"]

Pose = NDArray[np.float64]


def load_odometry(session: Session, topic: str | None) -> list[tuple[int, Pose]]:
    """``(stamp_ns, T_odom_base)`` of every decodable message on the odometry ``topic``, by stamp."""
    out: list[tuple[int, Pose]] = []
    if topic is None or not session.topics[topic].decodable:
        return out
    for msg in session.messages([topic]):
        try:
            o = dec.decode_odometry(session.decode(msg), topic)
        except DecodeError:
            continue
        out.append((o.stamp_ns, transform_from_tq(o.translation, o.rotation_xyzw)))
    out.sort(key=lambda x: x[0])
    return out


class CameraPoses:
    """``poses(cam_frame, stamp_ns)`` -> ``(fixed frame, T_fixed_cam)`` or ``None``.

    The fixed frames are tried in order (default: the map frame alone); for each, TF to the camera's
    frame, else TF to the robot frame times the configured extrinsic (:attr:`used_extrinsic` then
    turns true). Odometry messages, when given, answer last: the nearest one within the TF
    extrapolation tolerance, in ``odom``.
    """

    def __init__(
        self,
        tf: TFBuffer,
        config: PipelineConfig,
        fixed_frames: Sequence[str] | None = None,
        odometry: Sequence[tuple[int, Pose]] = (),
    ) -> None:
        self.tf, self.config = tf, config
        self.fixed_frames = tuple(fixed_frames) if fixed_frames is not None else (config.session.map_frame,)
        self._odom = list(odometry)
        self._odom_stamps = np.array([s for s, _ in self._odom], np.int64)
        c = config.camera
        try:
            check_rotation("camera.rotation_xyzw", c.rotation_xyzw)
        except RecordError as err:
            raise ConfigError(f"config: {err}") from None
        self._T_base_cam = transform_from_tq(c.translation_m, c.rotation_xyzw)
        self.used_extrinsic = False

    def __call__(self, cam_frame: str, stamp_ns: int) -> tuple[str, Pose] | None:
        s = self.config.session
        frame = self.config.camera.frame_id or cam_frame
        for fixed in self.fixed_frames:
            try:
                if self.tf.can_transform(fixed, frame):
                    return fixed, self.tf.lookup(fixed, frame, stamp_ns)
                if self.tf.can_transform(fixed, s.robot_frame):
                    T = self.tf.lookup(fixed, s.robot_frame, stamp_ns) @ self._T_base_cam
                    self.used_extrinsic = True
                    return fixed, T
            except TFError:
                continue
        if self._odom:
            n = len(self._odom)
            i = int(np.clip(np.searchsorted(self._odom_stamps, stamp_ns), 1, n) - 1)
            j = min(i + 1, n - 1)
            k = i if abs(self._odom_stamps[i] - stamp_ns) <= abs(self._odom_stamps[j] - stamp_ns) else j
            if abs(int(self._odom_stamps[k]) - stamp_ns) <= s.tf_extrapolation_ms * 1e6:
                return "odom", self._odom[k][1] @ self._T_base_cam
        return None
