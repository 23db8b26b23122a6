"""Frame selection for labelling: distance, turn and time triggers, blurred and near-duplicate frames, re-runs."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from annotate.extract import ExtractSpec, FrameSelector, dhash64, extract_frames, hamming64, rotation_angle_deg, sharpness
from annotate.manifest import read_manifest
from toolkit.cli.main import cli
from toolkit.geometry import quat_from_yaw, transform_from_tq
from toolkit.records import StampedTransform
from toolkit.session.sample import OPTICAL_IN_BASE
from toolkit.session.writer import SessionWriter

T0 = 1_700_000_000_000_000_000
DT = 100_000_000  # 10 Hz
CAM = "cam_optical"


def noise(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (48, 64, 3), dtype=np.uint8)


def blurred(seed: int) -> np.ndarray:
    return cv2.GaussianBlur(noise(seed), (0, 0), 3)


def course() -> list[tuple[float, float, np.ndarray]]:
    """``(x_m, yaw_deg, image)`` per frame: still, then forward 0.1 m per frame, then turning 2 deg per frame.

    Frame 9 (the first due by distance) is blurred; frame 15 (due next) shows frame 0's view again.
    """
    out = []
    for i in range(31):
        x = 0.0 if i <= 4 else min(0.1 * (i - 4), 1.6)
        yaw = 0.0 if i <= 20 else 2.0 * (i - 20)
        img = noise(0) if i <= 4 or i == 15 else blurred(i) if i == 9 else noise(i)
        out.append((x, yaw, img))
    return out


def write_course(path: Path, *, tf: bool = True, odom: bool = False) -> Path:
    with SessionWriter(path, "ros1") as w:
        if tf:
            w.write("/tf_static", T0, w.tf([StampedTransform(T0, "base_link", CAM, np.array([0.1, 0.0, 0.4]), OPTICAL_IN_BASE)]))
        for i, (x, yaw, img) in enumerate(course()):
            t = T0 + i * DT
            q = quat_from_yaw(math.radians(yaw))
            if tf:
                w.write("/tf", t, w.tf([StampedTransform(t, "map", "base_link", np.array([x, 0.0, 0.0]), q)]))
            if odom:
                w.write("/odom", t, w.odometry(t, "odom", "base_link", np.array([x, 0.0, 0.0]), q))
            w.write("/camera/color/image_raw", t + 1000, w.image(t, CAM, img, "rgb8"))
    return path


def key(i: int) -> str:
    return f"course-{T0 + i * DT}"


def test_sharpness_and_hash_tell_blurred_and_repeated_views_apart() -> None:
    assert sharpness(noise(1)) > 1000 > 100 > sharpness(blurred(1))
    h0, h1 = dhash64(noise(0)), dhash64(noise(1))
    assert hamming64(h0, np.array([h0, h1], np.uint64)).tolist()[0] == 0
    assert hamming64(h0, np.array([h1], np.uint64))[0] > 10


def test_selector_triggers_on_distance_turn_and_time() -> None:
    sel = FrameSelector(ExtractSpec(every_m=0.5, every_deg=15, every_s=0))
    T = transform_from_tq([0, 0, 0], OPTICAL_IN_BASE)
    assert sel.due(0, T) == "first"
    sel.taken(0, T)
    assert sel.due(10**9, transform_from_tq([0.49, 0, 0], OPTICAL_IN_BASE)) is None
    assert sel.due(10**9, transform_from_tq([0.5, 0, 0], OPTICAL_IN_BASE)) == "distance"
    turned = transform_from_tq([0, 0, 0], quat_from_yaw(math.radians(16))) @ T
    assert rotation_angle_deg(T, turned) == pytest.approx(16.0)
    assert sel.due(10**9, turned) == "turn"
    assert sel.due(60 * 10**9, T) is None  # time is off while there is a pose
    timed = FrameSelector(ExtractSpec(every_s=2.0))
    timed.taken(0, T)
    assert timed.due(2 * 10**9 - 1, T) is None and timed.due(2 * 10**9, T) == "time"
    no_pose = FrameSelector(ExtractSpec())
    no_pose.taken(0, None)
    assert no_pose.due(999_999_999, None) is None and no_pose.due(10**9, None) == "time"


def test_extract_takes_due_frames_and_skips_blurred_and_duplicates(tmp_path: Path) -> None:
    bag = write_course(tmp_path / "course.bag")
    out = tmp_path / "frames"
    res = extract_frames(bag, out, ExtractSpec(every_m=0.5, every_deg=15))
    assert res.new == [key(0), key(10), key(20), key(28)]
    assert (res.blurred, res.duplicates, res.already, res.frames_read) == (1, 1, 0, 31)
    assert res.reasons == {"first": 1, "distance": 2, "turn": 1}
    recs = read_manifest(out)
    assert [r.key for r in recs] == res.new
    r10 = recs[1]
    assert (r10.session, r10.topic, r10.stamp_ns, r10.width, r10.height) == (
        "course.bag",
        "/camera/color/image_raw",
        T0 + 10 * DT,
        64,
        48,
    )
    assert r10.pose_frame == "map" and r10.T_frame_cam is not None
    np.testing.assert_allclose(np.array(r10.T_frame_cam)[:3, 3], [0.6 + 0.1, 0.0, 0.4], atol=1e-6)
    img = cv2.imread(str(out / r10.image))
    assert img is not None and img.shape == (48, 64, 3)

    (out / r10.image).unlink()
    again = extract_frames(bag, out, ExtractSpec(every_m=0.5, every_deg=15))
    assert again.new == [] and again.already == 4 and len(read_manifest(out)) == 4
    assert again.restored == 1 and (out / r10.image).is_file()

    denser = extract_frames(bag, out, ExtractSpec(every_m=0.25, every_deg=15))
    keys = [r.key for r in read_manifest(out)]
    assert keys[:4] == res.new and len(denser.new) >= 2 and len(set(keys)) == len(keys)
    assert all(k not in res.new for k in denser.new)


def test_extract_max_and_time_without_pose(tmp_path: Path) -> None:
    bag = write_course(tmp_path / "course.bag", tf=False)
    res = extract_frames(bag, tmp_path / "a", ExtractSpec())
    assert res.no_pose == 31 and res.reasons == {"first": 1, "time": 3}
    assert res.new == [key(0), key(10), key(20), key(30)]  # every 1 s at 10 Hz
    assert read_manifest(tmp_path / "a")[1].pose_frame is None
    capped = extract_frames(bag, tmp_path / "b", ExtractSpec(max_frames=2))
    assert len(capped.new) == 2 and capped.stopped_at_max


def test_extract_uses_odometry_when_there_is_no_tf(tmp_path: Path) -> None:
    bag = write_course(tmp_path / "course.bag", tf=False, odom=True)
    res = extract_frames(bag, tmp_path / "f", ExtractSpec(every_m=0.5, every_deg=15))
    assert res.new == [key(0), key(10), key(20), key(28)] and res.no_pose == 0
    assert {r.pose_frame for r in read_manifest(tmp_path / "f")} == {"odom"}


def test_extract_cli_summary_and_json(tmp_path: Path) -> None:
    bag = write_course(tmp_path / "course.bag")
    r = CliRunner().invoke(cli, ["annotate", "extract", str(bag), "--out", str(tmp_path / "f"), "--every-deg", "15"])
    assert r.exit_code == 0, r.output
    assert "4 new frames (distance 2, first 1, turn 1), 0 already there, 1 blurred, 1 near-duplicates skipped" in r.output
    j = CliRunner().invoke(cli, ["annotate", "extract", str(bag), "--out", str(tmp_path / "f"), "--json"])
    assert json.loads(j.stdout)["already"] == 4
    bad = CliRunner().invoke(cli, ["annotate", "extract", str(tmp_path / "nope.bag"), "--out", str(tmp_path / "g")])
    assert bad.exit_code == 2 and "does not exist" in bad.output
