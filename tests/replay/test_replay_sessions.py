"""Replay reads sessions from other recorders without code changes: every storage format, depth as
16UC1 / 32FC1 / compressedDepth, raw or compressed colour, registered or unregistered depth,
intrinsics from CameraInfo or from a YAML file. The sample session sees a flat wall at x = 5 m of
the map, so a box on the image centre must land on that wall whatever the encoding."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from replay.run import replay
from toolkit.config import PipelineConfig
from toolkit.errors import SyncError
from toolkit.records import CameraIntrinsics, Detections, Frame
from toolkit.session.intrinsics import write_camera_yaml
from toolkit.session.sample import _K, WALL_X_M, SampleSpec, write_sample_session

CLASSES = ("wall",)


class CentreBox:
    """A detector (the pipeline's FrameDetector protocol) that always reports one box on the middle of the image."""

    classes = CLASSES

    def detect(self, frame: Frame) -> Detections:
        h, w = frame.color.shape[:2]
        box = np.array([[w * 0.4, h * 0.4, w * 0.6, h * 0.6]], np.float32)
        return Detections(box, np.zeros(1, np.int64), np.ones(1, np.float32), np.zeros(1, bool), CLASSES)


CASES = [
    ("ros1", {"depth_encoding": "16UC1"}),
    ("ros2-sqlite3", {"depth_encoding": "32FC1", "registered": True}),
    ("mcap", {"depth_encoding": "compressedDepth", "compressed": True}),
    ("ros2-mcap", {"registered": True, "with_camera_info": False}),
]


@pytest.mark.parametrize(("fmt", "variant"), CASES, ids=[f"{f}-{'-'.join(f'{k}={v}' for k, v in v.items())}" for f, v in CASES])
def test_replay_places_the_wall_in_every_format_and_encoding(tmp_path: Path, fmt: str, variant: dict[str, object]) -> None:
    spec = SampleSpec(frames=40, color_size=(160, 120), depth_size=(128, 106), **variant)  # type: ignore[arg-type]
    name = "s.bag" if fmt == "ros1" else ("s.mcap" if fmt == "mcap" else "s")
    session = write_sample_session(tmp_path / name, fmt, spec)
    cfg = PipelineConfig()
    if not spec.with_camera_info:
        yaml = tmp_path / "color.yaml"
        K = _K(spec.color_size, 70.0)
        write_camera_yaml(yaml, CameraIntrinsics(*spec.color_size, K, np.zeros(5), "plumb_bob", "camera_color_optical_frame"))
        cfg = dataclasses.replace(cfg, session=dataclasses.replace(cfg.session, intrinsics_file=str(yaml)))
    res = replay(session, tmp_path / "run", cfg, CentreBox(), CLASSES, mgp=False)
    assert res.used == 40
    det = [json.loads(ln) for ln in (tmp_path / "run" / "detections.jsonl").read_text().splitlines()]
    xs = [b["point_map"][0] for d in det for b in d["boxes"] if "point_map" in b]
    assert len(xs) == 40
    # The box's points lie on the wall, so their mean does too (within the repair and depth rounding).
    assert np.median(xs) == pytest.approx(WALL_X_M, abs=0.05)
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert run["frames_used"] == 40 and run["session_checksum"].startswith("sha256:")
    assert run["detector"] == {"kind": "CentreBox"} and run["truth_file"] is None


def test_a_session_without_usable_frames_says_what_is_missing(tmp_path: Path) -> None:
    session = write_sample_session(tmp_path / "s.bag", "ros1", SampleSpec(frames=10, color_size=(160, 120)))
    cfg = PipelineConfig()
    # Depth comes 2 ms after color: with a 0.5 ms tolerance no pair forms.
    cfg = dataclasses.replace(cfg, session=dataclasses.replace(cfg.session, time_tolerance_ms=0.5))
    with pytest.raises(SyncError, match=r"s\.bag: no usable frame .*no depth within tolerance: 10"):
        replay(session, tmp_path / "run", cfg, CentreBox(), CLASSES, mgp=False)
    assert not (tmp_path / "run" / "semantic_map.txt").exists()
