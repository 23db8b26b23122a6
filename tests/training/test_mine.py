"""Hard-example mining from simulated sessions, the frame matcher it shares with the evaluation, and
fine-tuning on several datasets from a checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from toolkit.cli.main import cli
from toolkit.detector import load_checkpoint
from toolkit.errors import UsageError
from toolkit.records import Detections, Frame
from toolkit.sim.oracle import TruthDetector, match_frame
from toolkit.sim.session import KinectRig, SimSpec, simulate_session, truth_path
from training.data import has_split, load_split
from training.mine import MineSpec, mine_sessions

CLASSES = ("sofa", "chair", "desk", "cabinet", "bed", "tv")


def _obj(oid: int, label: str, box: list[float], vis: float = 0.9, pixels: int = 5000) -> dict[str, object]:
    return {"id": oid, "label": label, "box": box, "amodal_box": box, "visible_fraction": vis, "pixels": pixels}


def _dets(boxes: list[list[float]], labels: list[str], scores: list[float]) -> Detections:
    return Detections(
        np.array(boxes, np.float32).reshape(-1, 4),
        np.array([CLASSES.index(x) for x in labels], np.int64),
        np.array(scores, np.float32),
        np.zeros(len(boxes), bool),
        CLASSES,
    )


def test_match_frame_tells_hits_confusions_background_ignores_and_misses() -> None:
    frame = {
        "objects": [
            _obj(1, "chair", [10, 10, 60, 80]),
            _obj(2, "desk", [100, 20, 200, 90]),
            _obj(3, "tv", [220, 10, 300, 60]),
            _obj(4, "cabinet", [0, 100, 40, 170], vis=0.1),  # barely visible: an ignore region
        ]
    }
    dets = _dets(
        [[12, 11, 61, 79], [101, 20, 199, 91], [400, 100, 450, 150], [1, 102, 39, 168], [13, 12, 58, 78]],
        ["chair", "sofa", "tv", "cabinet", "chair"],
        [0.9, 0.8, 0.7, 0.6, 0.5],
    )
    m = match_frame(frame, dets, CLASSES)
    assert m.tp == (0,)
    # The desk taken for a sofa is a confusion; the box in empty space is background; the second
    # chair box on the matched chair is a duplicate.
    assert m.fp == (1, 2, 4) and m.fp_kind == ("class", "background", "duplicate")
    assert m.missed == (1, 2)  # the desk and the tv: the barely visible cabinet never counts


class _FlakyDetector:
    """The truth, except that every 10th frame gets a sofa in empty space and every 7th loses its
    first object: known errors on known frames."""

    def __init__(self, truth: dict[str, object]) -> None:
        self.oracle = TruthDetector(truth)
        self.classes = self.oracle.classes
        self.frames: list[int] = []

    def detect(self, frame: Frame) -> Detections:
        d = self.oracle.detect(frame)
        self.frames.append(frame.index)
        boxes, labels, scores = d.boxes_xyxy, d.labels, d.scores
        if frame.index % 7 == 0 and len(boxes):
            boxes, labels, scores = boxes[1:], labels[1:], scores[1:]
        if frame.index % 10 == 0:
            boxes = np.vstack([boxes, [[2, 2, 30, 20]]]).astype(np.float32)
            labels = np.append(labels, 0)
            scores = np.append(scores, 0.9).astype(np.float32)
        return Detections(boxes, labels, scores, np.zeros(len(scores), bool), self.classes)


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("mine")
    spec = SimSpec(world="apartment", frames=40, seed=4, rate_hz=5.0, color_encoding="jpeg", rig=KinectRig(color_size=(320, 180)))
    return simulate_session(root / "s.bag", "ros1", spec).session


def test_mining_keeps_the_wrong_frames_with_their_truth_and_resumes(session: Path, tmp_path: Path) -> None:
    truth = json.loads(truth_path(session).read_text())
    det = _FlakyDetector(truth)
    out = tmp_path / "hard"
    spec = MineSpec(kinds="fp", min_gap=1)
    res = mine_sessions([session], out, det, spec, weights_id="flaky")
    names = sorted(p.stem for p in (out / "JPEGImages").iterdir())
    kept = [int(n.rsplit("_", 1)[1]) for n in names]
    # The sofa in the corner is a false positive on every 10th frame unless a true sofa lies there.
    assert kept and all(k % 10 == 0 for k in kept)
    assert res.images == len(kept) and res.sessions[0]["fp_background"] >= len(kept)
    classes, samples, _ = load_split(out, "train")
    assert tuple(classes) == CLASSES and len(samples) == len(kept)
    by_stamp = {f["index"]: f for f in truth["frames"]}
    for s in samples:
        idx = int(s.image.stem.rsplit("_", 1)[1])
        true = [
            o
            for o in by_stamp[idx]["objects"]
            if o["pixels"] >= 40 and o["box"][2] - o["box"][0] >= 4 and o["box"][3] - o["box"][1] >= 4
        ]
        assert len(s.labels) == len(true)  # every true object of the frame is annotated, not only the errors
        assert s.width == 320 and s.height == 180
    assert not has_split(out, "val")
    # Misses: every 7th frame loses an object; with min_gap 3, no two kept frames are closer than 3.
    det2 = _FlakyDetector(truth)
    res2 = mine_sessions([session], tmp_path / "miss", det2, MineSpec(kinds="miss", min_gap=3), weights_id="flaky")
    kept2 = sorted(int(p.stem.rsplit("_", 1)[1]) for p in (tmp_path / "miss" / "JPEGImages").iterdir())
    assert kept2 and all(k % 7 == 0 for k in kept2) and np.all(np.diff(kept2) >= 3)
    assert res2.sessions[0]["missed"] >= len(kept2)
    # A rerun with the same parameters reads the records back and mines nothing.
    det3 = _FlakyDetector(truth)
    again = mine_sessions([session], out, det3, spec, weights_id="flaky")
    assert again.resumed == 1 and det3.frames == [] and again.images == res.images
    with pytest.raises(UsageError, match="not mined with these parameters"):
        mine_sessions([session], out, det3, MineSpec(kinds="both"), weights_id="flaky")
    with pytest.raises(UsageError, match="no ground truth"):
        mine_sessions([session.parent], tmp_path / "x", det3, spec)


def test_mine_then_fine_tune_on_both_datasets_from_the_cli(session: Path, tmp_path: Path) -> None:
    from toolkit.sim.dataset import DatasetSpec, simulate_dataset

    root = simulate_dataset(tmp_path / "ds", DatasetSpec(images=9, per_world=3, size=(160, 90))).root
    run = CliRunner().invoke
    base = ["train", "--batch", "4", "--workers", "0", "--warmup-iters", "2", "--epochs", "1"]
    r = run(cli, [*base, "--data", str(root), "--out", str(tmp_path / "first")])
    assert r.exit_code == 0, r.output
    first = tmp_path / "first" / "last.pt"
    r = run(cli, ["mine", str(session), "--out", str(tmp_path / "hard"), "--weights", str(first), "--score", "0.0", "--json"])
    assert r.exit_code == 0, r.output
    mined = json.loads(r.stdout)
    # An untrained model is wrong nearly everywhere: hard frames are found and kept min-gap apart.
    assert mined["images"] > 0 and mined["totals"]["hard_frames"] >= mined["images"]
    cmd = [*base, "--data", str(root), "--data", str(tmp_path / "hard"), "--init-weights", str(first)]
    r = run(cli, [*cmd, "--out", str(tmp_path / "tuned")])
    assert r.exit_code == 0, r.output
    _, meta, _ = load_checkpoint(tmp_path / "tuned" / "last.pt")
    assert meta["init_weights"]["path"] == str(first)
    assert len(meta["dataset"]["path"]) == 2 and "+" in meta["dataset"]["train"]
    # Fine-tuning starts from the checkpoint: with lr ~0 the weights stay where they were.
    r = run(cli, [*cmd, "--lr", "1e-12", "--out", str(tmp_path / "still")])
    assert r.exit_code == 0, r.output
    a, _, _ = load_checkpoint(first)
    b, _, _ = load_checkpoint(tmp_path / "still" / "last.pt")
    diffs = [float((pa.detach() - pb.detach()).abs().max()) for pa, pb in zip(a.parameters(), b.parameters(), strict=True)]
    assert max(diffs) < 1e-3
    fresh, _, _ = load_checkpoint(tmp_path / "tuned" / "last.pt")
    assert any(not torch.equal(pa, pb) for pa, pb in zip(a.parameters(), fresh.parameters(), strict=True))
    # Light_L's layers do not depend on the input side: a 300 px model fine-tunes at 268 px, and the
    # new checkpoint says both sizes.
    r = run(cli, [*cmd, "--input-size", "268", "--out", str(tmp_path / "small")])
    assert r.exit_code == 0, r.output
    small, meta, _ = load_checkpoint(tmp_path / "small" / "last.pt")
    assert meta["input_size"] == 268 and meta["init_weights"]["input_size"] == 300
    assert small.transform.min_size == (268,)
    r = run(cli, [*cmd, "--input-size", "250", "--out", str(tmp_path / "tiny")])
    assert r.exit_code == 2 and "--input-size 250" in r.output and "268 to 331" in r.output
    assert not (tmp_path / "tiny").exists()
    # Only the mined set: it has no val split to validate on.
    r = run(cli, [*base, "--data", str(tmp_path / "hard"), "--out", str(tmp_path / "bad")])
    assert r.exit_code == 2 and "no val split" in r.output
