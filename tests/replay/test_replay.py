"""The replay loop on a simulated session with the ground-truth oracle as detector: every output is
written and the map finds what the camera saw."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any
from unittest.mock import ANY

import numpy as np
import pytest

from replay.evaluate import seen_objects
from replay.run import TruthDetector, evaluate_map, replay
from toolkit.config import PipelineConfig, config_from_dict
from toolkit.detector.constants import BUNDLED_WEIGHTS
from toolkit.errors import SyncError, UsageError
from toolkit.semantic_map import MapObject, SemanticMap
from toolkit.session import open_session
from toolkit.sim.session import KinectRig, SimSpec, simulate_session, truth_path


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("replay")
    spec = SimSpec(world="apartment", frames=150, seed=1, color_encoding="jpeg", rig=KinectRig(color_size=(320, 180)))
    return simulate_session(root / "s.bag", "ros1", spec).session


def test_replay_with_the_oracle_writes_every_output_and_finds_objects(sim: Path, tmp_path: Path) -> None:
    truth = json.loads(truth_path(sim).read_text())
    res = replay(sim, tmp_path / "run", PipelineConfig(), TruthDetector(truth), tuple(truth["classes"]), truth=truth)
    out = tmp_path / "run"
    for name in (
        "semantic_map.png",
        "semantic_map_raw.png",
        "semantic_map.txt",
        "semantic_map.json",
        "map.pgm",
        "map.yaml",
        "layers.npz",
        "detections.jsonl",
        "run.json",
        "evaluation.json",
    ):
        assert (out / name).exists(), name
    assert res.used == res.frames == 150
    lines = (out / "semantic_map.txt").read_text().splitlines()
    assert lines[1] == "resolution 0.05"
    objs = [ln.split() for ln in lines if ln and not ln.startswith("#") and ln.split()[0].isdigit()]
    assert len(objs) == len(res.semantic_map.objects) >= 1
    ev = res.evaluation
    assert ev is not None
    matched = sum(v["matched"] for v in ev["per_class"].values())
    assert matched >= 1
    assert ev["mean_position_error_m"] < 0.6
    frames = ev["frames"]
    assert frames["without_mgp"]["recall"] == pytest.approx(1.0)  # the oracle misses nothing
    assert frames["with_mgp"]["tp"] >= frames["without_mgp"]["tp"]
    det = [json.loads(ln) for ln in (out / "detections.jsonl").read_text().splitlines()]
    assert len(det) == 150
    with_cells = [b for d in det for b in d["boxes"] if b.get("cell")]
    assert with_cells and all(len(b["point_map"]) == 3 for b in with_cells)
    layers = np.load(out / "layers.npz")
    assert layers["probabilities"].shape[0] == len(truth["classes"])
    run = json.loads((out / "run.json").read_text())
    assert (
        run["frames_used"] == 150
        and run["config_hash"]
        and set(run["timings_ms_per_frame"]) >= {"repair", "detect", "mgp", "fusion"}
    )


def test_evaluation_matching_rule() -> None:
    truth = {
        "classes": ["sofa", "chair"],
        "frames": [
            {"objects": [{"id": 1, "visible_fraction": 1.0, "pixels": 999}, {"id": 2, "visible_fraction": 1.0, "pixels": 999}]}
        ],
        "world": {
            "objects": [
                {"id": 1, "label": "sofa", "centre": [1.0, 1.0, 0.4], "size": [1.0, 0.8, 0.8], "yaw": 0.0},
                {"id": 2, "label": "chair", "centre": [3.0, 1.0, 0.4], "size": [0.5, 0.5, 0.9], "yaw": 0.7},
                {"id": 3, "label": "chair", "centre": [9.0, 9.0, 0.4], "size": [0.5, 0.5, 0.9], "yaw": 0.0},  # never seen
            ]
        },
    }

    def obj(i: int, label: str, rect: tuple[float, float, float, float]) -> MapObject:
        return MapObject(i, label, 0, 0, 1, 1, rect, 0.9, 1, 1, 0)

    smap = SemanticMap(
        (
            obj(1, "sofa", (1.2, 0.8, 1.6, 1.2)),
            obj(2, "chair", (4.0, 1.0, 4.2, 1.2)),
            obj(3, "sofa", (7.0, 7.0, 7.5, 7.5)),
            obj(4, "chair", (8.8, 8.8, 9.2, 9.2)),  # on the chair the camera never saw: ignored, not an error
            obj(5, "sofa", (8.8, 8.8, 9.2, 9.2)),  # there too, but of another class: an error
        ),
        0.05,
        (0, 0, 0),
        10,
        10,
    )
    ev = evaluate_map(smap, truth)
    assert ev["per_class"]["sofa"] == {
        "true_objects": 1,
        "map_objects": 3,
        "ignored": 0,
        "matched": 1,
        "precision": pytest.approx(1 / 3),
        "recall": 1.0,
        "f1": pytest.approx(0.5),
    }
    chair = ev["per_class"]["chair"]
    assert chair["matched"] == 0  # 1.0 m away: beyond 0.5 m
    assert chair["map_objects"] == 2 and chair["ignored"] == 1 and chair["precision"] == 0.0  # 0 of 1 counted
    # the strict rule ignores it too: its rectangle covers the unseen chair's footprint (IoU >= 0.25)
    assert ev["strict"]["per_class"]["chair"]["ignored"] == 1 and ev["strict"]["overall"]["ignored"] == 1
    assert ev["mean_position_error_m"] == pytest.approx(0.4)
    # The sofa's map rectangle covers 0.12 m2 of its 0.8 m2 footprint: IoU 0.12 / 0.84, below the
    # strict rule's 0.25, so the strict rule matches nothing.
    assert ev["mean_footprint_iou"] == pytest.approx(0.12 / 0.84)
    assert ev["strict"]["per_class"]["sofa"]["matched"] == 0 and ev["strict"]["overall"]["f1"] == 0.0
    assert ev["overall"]["matched"] == 1 and ev["overall"]["ignored"] == 1
    assert ev["overall"]["precision"] == pytest.approx(1 / 4)  # 5 map objects, 1 ignored


def test_the_seen_rule_leaves_out_objects_only_glimpsed() -> None:
    """A sofa of which only a sliver was ever in view (3,000+ pixels, 6 % of it) counts under the old
    "glimpsed" rule, not under the default "in_view" one, where a map object on it is ignored; a
    chair once 30 % in view counts under both, and one 30 % in view only beyond the depth range
    under neither."""
    truth = {
        "classes": ["sofa", "chair"],
        "frames": [
            {
                "objects": [
                    {"id": 1, "visible_fraction": 0.06, "pixels": 9000, "distance_m": 3.0},
                    {"id": 2, "visible_fraction": 0.29, "pixels": 900, "distance_m": 2.0},
                    {"id": 3, "visible_fraction": 0.9, "pixels": 900, "distance_m": 6.0},
                ]
            },
            {"objects": [{"id": 2, "visible_fraction": 0.3, "pixels": 150, "distance_m": 4.5}]},
        ],
        "world": {
            "objects": [
                {"id": 1, "label": "sofa", "centre": [1.0, 1.0, 0.4], "size": [1.0, 0.8, 0.8], "yaw": 0.0},
                {"id": 2, "label": "chair", "centre": [3.0, 1.0, 0.4], "size": [0.5, 0.5, 0.9], "yaw": 0.0},
                {"id": 3, "label": "chair", "centre": [6.0, 1.0, 0.4], "size": [0.5, 0.5, 0.9], "yaw": 0.0},
            ]
        },
    }
    assert seen_objects(truth) == {2} and seen_objects(truth, seen="glimpsed") == {1, 2}
    assert seen_objects(truth, max_range_m=10.0) == {2, 3}

    def obj(i: int, label: str, rect: tuple[float, float, float, float]) -> MapObject:
        return MapObject(i, label, 0, 0, 1, 1, rect, 0.9, 1, 1, 0)

    smap = SemanticMap((obj(1, "sofa", (0.6, 0.7, 1.4, 1.3)), obj(2, "chair", (2.8, 0.8, 3.2, 1.2))), 0.05, (0, 0, 0), 10, 10)
    now, before = evaluate_map(smap, truth), evaluate_map(smap, truth, seen="glimpsed")
    assert now["seen_rule"] == "in_view" and now["glimpsed_only"] == [{"id": 1, "label": "sofa"}]
    assert now["per_class"]["sofa"]["true_objects"] == 0 and now["per_class"]["sofa"]["ignored"] == 1
    assert before["per_class"]["sofa"]["true_objects"] == 1 and before["per_class"]["sofa"]["matched"] == 1
    assert before["glimpsed_only"] == [] and now["per_class"]["chair"] == before["per_class"]["chair"]
    # Without the sofa on the map, only the old rule counts a miss.
    chair_only = SemanticMap((smap.objects[1],), 0.05, (0, 0, 0), 10, 10)
    assert evaluate_map(chair_only, truth)["mean_f1"] == 1.0
    assert evaluate_map(chair_only, truth, seen="glimpsed")["mean_f1"] == pytest.approx(0.5)
    with pytest.raises(UsageError, match="seen rule 'all' is not one of in_view, glimpsed"):
        evaluate_map(smap, truth, seen="all")


def test_replay_never_replaces_another_sessions_run_or_a_users_files(
    sim: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 16: ``replay A/s.bag`` then ``replay B/s.bag`` both went to runs/replay/s_bag/ (the first
    run silently replaced), and ``--out DIR`` overwrote a user's own map.yaml in DIR."""
    import shutil

    from click.testing import CliRunner

    from toolkit.cli.main import cli
    from toolkit.files import MARKER, read_marker

    other = tmp_path / "B" / "s.bag"
    other.parent.mkdir()
    shutil.copy(sim, other)
    shutil.copy(truth_path(sim), truth_path(other))
    monkeypatch.chdir(tmp_path)
    run = CliRunner().invoke
    args = ["--detector", "truth", "--limit", "20", "--no-mgp"]
    for session, folder in ((sim, "s_bag"), (other, "s_bag-2"), (sim, "s_bag")):  # the same session: its own folder again
        r = run(cli, ["replay", str(session), *args])
        assert r.exit_code == 0, r.output
        rj = json.loads((tmp_path / "runs" / "replay" / folder / "run.json").read_text())
        assert rj["session"] == str(session.resolve())
    assert sorted(p.name for p in (tmp_path / "runs" / "replay").iterdir()) == ["s_bag", "s_bag-2"]
    assert read_marker(tmp_path / "runs" / "replay" / "s_bag-2") == {
        "kind": "replay",
        "owner": str(other.resolve()),
        "semmap": ANY,
    }
    # A folder of the user's: refused, one line, nothing in it touched; --force writes into it.
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "map.yaml").write_text("image: my_map.pgm\n")
    r = run(cli, ["replay", str(sim), "--out", str(mine), *args])
    assert r.exit_code == 2 and r.output.strip().splitlines()[-1] == (
        f"Error: {mine}: exists and holds files semmap did not write; choose another --out (or pass --force)"
    )
    assert sorted(p.name for p in mine.iterdir()) == ["map.yaml"] and (mine / "map.yaml").read_text() == "image: my_map.pgm\n"
    # Another session's run folder given as --out: refused too.
    r = run(cli, ["replay", str(other), "--out", str(tmp_path / "runs" / "replay" / "s_bag"), *args])
    assert r.exit_code == 2 and f"holds the replay of {sim.resolve()}" in r.output
    r = run(cli, ["replay", str(sim), "--out", str(mine), "--force", *args])
    assert r.exit_code == 0, r.output
    assert (mine / "run.json").exists() and (mine / MARKER).exists()
    # A run folder of an older semmap (no marker, a run.json) is recognised as that session's.
    (tmp_path / "runs" / "replay" / "s_bag" / MARKER).unlink()
    r = run(cli, ["replay", str(sim), *args])
    assert r.exit_code == 0 and not (tmp_path / "runs" / "replay" / "s_bag-3").exists()


def test_replay_and_query_from_the_cli(sim: Path, tmp_path: Path) -> None:
    from click.testing import CliRunner

    from toolkit.cli.main import cli

    run = CliRunner().invoke
    out = tmp_path / "cli"
    r = run(cli, ["replay", str(sim), "--detector", "truth", "--out", str(out), "--limit", "60", "--no-mgp"])
    assert r.exit_code == 0, r.output
    assert "replayed 60 of 60 frames" in r.output
    ev = json.loads((out / "evaluation.json").read_text())
    n_missed, n_false = len(ev["errors"]["missed"]), len(ev["errors"]["false"])
    # the summary counts the errors by cause when there are any (60 frames leave some objects unmapped)
    assert ("  errors: " in r.output) == bool(n_missed or n_false)
    if n_missed:
        assert f"{n_missed} missed (" in r.output
    rj = json.loads((out / "run.json").read_text())
    assert rj["detector"] == {"kind": "truth"} and rj["limit"] == 60 and rj["mgp"] is None
    assert rj["truth_file"] == str(truth_path(sim).resolve()) and rj["session"] == str(sim.resolve())
    data = json.loads((out / "semantic_map.json").read_text())
    labels = {o["label"] for o in data["objects"]}
    for label in labels:
        q = run(cli, ["query", str(out), label, "--json"])
        assert q.exit_code == 0
        assert all(o["label"] == label for o in json.loads(q.output))
    none = run(cli, ["query", str(out), "piano"])
    assert none.exit_code == 0 and "no piano" in none.output
    bad = run(cli, ["query", str(tmp_path), "sofa"])
    assert bad.exit_code == 2 and "not a replay run folder" in bad.output
    nomodel = run(cli, ["replay", str(sim), "--weights", str(tmp_path / "missing.pt"), "--out", str(tmp_path / "x")])
    assert nomodel.exit_code == 2 and "no such checkpoint" in nomodel.output
    # --runtime onnxruntime-int8: the bundled model's 8-bit export, recorded as such
    r = run(cli, ["replay", str(sim), "--runtime", "onnxruntime-int8", "--out", str(tmp_path / "q8"), "--limit", "4"])
    assert r.exit_code == 0, r.output
    det = json.loads((tmp_path / "q8" / "run.json").read_text())["detector"]
    assert (det["kind"], det["runtime"], det["precision"]) == ("model", "onnxruntime", "int8")
    (tmp_path / "own.pt").write_bytes(BUNDLED_WEIGHTS.read_bytes())  # a checkpoint without an 8-bit export
    r = run(
        cli,
        [
            "replay",
            str(sim),
            "--runtime",
            "onnxruntime-int8",
            "--weights",
            str(tmp_path / "own.pt"),
            "--out",
            str(tmp_path / "q"),
        ],
    )
    assert r.exit_code == 2 and "own.int8.onnx: no 8-bit export of" in r.output and "semmap export" in r.output


class _KilledError(Exception):
    """A replay killed part-way (raised from its progress callback)."""


def _kill_at(frame: int) -> Any:
    """A progress callback that kills the replay when it reaches ``frame``."""

    def progress(done: int, _total: int) -> None:
        if done == frame:
            raise _KilledError

    return progress


@pytest.mark.parametrize("direction", ["forward", "both"])
def test_an_interrupted_replay_resumes_to_the_same_map(sim: Path, tmp_path: Path, direction: str) -> None:
    truth = json.loads(truth_path(sim).read_text())
    classes = tuple(truth["classes"])
    base = PipelineConfig()
    cfg = dataclasses.replace(
        base,
        mgp=dataclasses.replace(base.mgp, direction=direction),
        detector=dataclasses.replace(base.detector, detect_every=1 if direction == "forward" else 2),
    )
    full = replay(sim, tmp_path / "full", cfg, TruthDetector(truth), classes, truth=truth, limit=100, checkpoint_every=20)

    with pytest.raises(_KilledError):
        replay(
            sim,
            tmp_path / "cut",
            cfg,
            TruthDetector(truth),
            classes,
            truth=truth,
            limit=100,
            checkpoint_every=20,
            progress=_kill_at(70),
        )
    assert (tmp_path / "cut" / "state.npz").exists()
    assert not (tmp_path / "cut" / "semantic_map.txt").exists()
    again = replay(
        sim, tmp_path / "cut", cfg, TruthDetector(truth), classes, truth=truth, limit=100, checkpoint_every=20, resume=True
    )
    assert again.used == full.used == 100
    for name in ("semantic_map.txt", "semantic_map.json", "detections.jsonl", "evaluation.json"):
        assert (tmp_path / "cut" / name).read_text() == (tmp_path / "full" / name).read_text(), name
    a, b = np.load(tmp_path / "full" / "layers.npz"), np.load(tmp_path / "cut" / "layers.npz")
    assert np.array_equal(a["probabilities"], b["probabilities"])
    assert not (tmp_path / "cut" / "state.npz").exists()
    run = json.loads((tmp_path / "cut" / "run.json").read_text())
    assert run["resumed_at_frame"] == 60
    # The reader skipped the 60 frames before undecoded, and still counts them as the full run does.
    whole = json.loads((tmp_path / "full" / "run.json").read_text())
    assert (run["frames_read"], run["dropped"], run["skipped_messages"]) == (
        whole["frames_read"],
        whole["dropped"],
        whole["skipped_messages"],
    )
    # The stage times add the earlier run's (saved in the state) to this run's, reading net of repair.
    ms = run["timings_ms_per_frame"]
    assert ms["read"] >= 0 and ms["repair"] > 0
    other = PipelineConfig(mgp=dataclasses.replace(cfg.mgp, score_decay=0.5))
    with pytest.raises(_KilledError):
        replay(sim, tmp_path / "c2", cfg, TruthDetector(truth), classes, limit=100, checkpoint_every=20, progress=_kill_at(70))
    with pytest.raises(Exception, match="another session, config, detector or options"):
        replay(sim, tmp_path / "c2", other, TruthDetector(truth), classes, limit=100, checkpoint_every=20, resume=True)
    # Nor does a run go on with another detector (here the boxes the first run recorded).
    from toolkit.recorded import RecordedDetector

    rec = RecordedDetector(tmp_path / "full", classes, cfg.detector.detect_every)
    with pytest.raises(Exception, match="another session, config, detector or options"):
        replay(sim, tmp_path / "c2", cfg, rec, classes, limit=100, checkpoint_every=20, resume=True)
    from click.testing import CliRunner

    from toolkit.cli.main import cli

    args = ["replay", str(sim), "--detector", "truth", "--out", str(tmp_path / "c2"), "--limit", "100", "--resume"]
    args += ["--mgp", direction, "--detect-every", str(cfg.detector.detect_every)]
    r = CliRunner().invoke(cli, args, catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "c2" / "run.json").read_text())["resumed_at_frame"] == 60
    assert (tmp_path / "c2" / "semantic_map.txt").read_text() == (tmp_path / "full" / "semantic_map.txt").read_text()


def test_a_resumed_replay_counts_the_frames_it_skipped_as_the_whole_run_does(
    make_session: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Frames before the first /map and a color image that does not decode, both before the resume
    point: the resumed run, which does not decode those frames again, reports the same drops."""
    from toolkit.errors import DecodeError
    from toolkit.session import decode as dec
    from toolkit.session.sync import FrameIterator

    path = make_session("ros1", frames=40, map_from_frame=5)
    with open_session(path) as s:
        stamps = [f.stamp_ns for f in FrameIterator(s, require_pose=False)]
    real = FrameIterator._color
    decoded: list[int] = []

    def flaky(self: FrameIterator, msg: Any, obj: Any) -> Any:
        stamp = dec.header_stamp_ns(obj)
        decoded.append(stamp)
        if stamp == stamps[12]:
            raise DecodeError(f"{msg.topic}: not a JPEG", "broken")
        return real(self, msg, obj)

    monkeypatch.setattr(FrameIterator, "_color", flaky)
    oracle = TruthDetector({"classes": ["chair"], "frames": []})
    full = replay(path, tmp_path / "full", PipelineConfig(), oracle, ("chair",), checkpoint_every=10)

    with pytest.raises(_KilledError):
        replay(path, tmp_path / "cut", PipelineConfig(), oracle, ("chair",), checkpoint_every=10, progress=_kill_at(30))
    decoded.clear()
    again = replay(path, tmp_path / "cut", PipelineConfig(), oracle, ("chair",), checkpoint_every=10, resume=True)
    a = json.loads((tmp_path / "full" / "run.json").read_text())
    b = json.loads((tmp_path / "cut" / "run.json").read_text())
    assert a["dropped"]["no /map yet"] >= 3 and a["dropped"]["color broken"] == 1
    assert a["dropped"] == b["dropped"] and a["read_notes"] == b["read_notes"]
    assert (again.frames, again.used) == (full.frames, full.used) and full.frames == 39
    assert full.used == 39 - a["dropped"]["no /map yet"]
    assert b["resumed_at_frame"] > 12 and any("not a JPEG" in n for n in b["read_notes"])
    # Only the frames from the resume point on were decoded again.
    assert stamps.index(min(decoded)) > 12 and len(decoded) < 40 - 12
    assert (tmp_path / "cut" / "detections.jsonl").read_text() == (tmp_path / "full" / "detections.jsonl").read_text()
    # A run with a limit that fails after its last frame (here in its outputs) resumes from the state
    # before the limit: the reader had stopped at the limit, so a state there would miss the counts
    # of what it read after it.
    import replay.run as run_module

    real_outputs = run_module.write_outputs
    lim = replay(path, tmp_path / "lim", PipelineConfig(), oracle, ("chair",), limit=30, checkpoint_every=0)
    used = lim.used  # frames 0-29 less those before the /map

    def failing(*args: Any, **kw: Any) -> Any:
        raise _KilledError

    monkeypatch.setattr(run_module, "write_outputs", failing)
    with pytest.raises(_KilledError):
        replay(path, tmp_path / "lim2", PipelineConfig(), oracle, ("chair",), limit=30, checkpoint_every=used)
    assert not (tmp_path / "lim2" / "state.npz").exists()  # the only checkpoint would have been at the limit
    monkeypatch.setattr(run_module, "write_outputs", real_outputs)
    again = replay(path, tmp_path / "lim2", PipelineConfig(), oracle, ("chair",), limit=30, checkpoint_every=used, resume=True)
    assert again.used == lim.used == used
    c = json.loads((tmp_path / "lim" / "run.json").read_text())
    d = json.loads((tmp_path / "lim2" / "run.json").read_text())
    assert (c["dropped"], c["read_notes"], c["frames_read"]) == (d["dropped"], d["read_notes"], d["frames_read"])


def _propagated_by_phase(run_dir: Path) -> dict[int, int]:
    """Frames (of the first 90) holding a propagated box, by frame index modulo 3."""
    out = dict.fromkeys(range(3), 0)
    for ln in (run_dir / "detections.jsonl").read_text().splitlines():
        d = json.loads(ln)
        if any(b["propagated"] for b in d["boxes"]):
            out[d["index"] % 3] += 1
    return out


def test_backward_mgp_carries_later_detections_to_earlier_frames(
    sim: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr("replay.run.RSS_EVERY", 30)  # run.json's memory samples every 30 frames
    truth = json.loads(truth_path(sim).read_text())
    classes = tuple(truth["classes"])
    base = PipelineConfig()
    runs = {}
    for direction in ("forward", "backward", "both"):
        cfg = dataclasses.replace(
            base,
            mgp=dataclasses.replace(base.mgp, direction=direction, backward_frames=1),
            detector=dataclasses.replace(base.detector, detect_every=3),
        )
        res = replay(sim, tmp_path / direction, cfg, TruthDetector(truth), classes, truth=truth, limit=90)
        assert res.used == 90
        runs[direction] = res
    fwd, bwd, both = (_propagated_by_phase(tmp_path / d) for d in ("forward", "backward", "both"))
    # The oracle detects on frames 0, 3, 6, ...: forward MGP fills the two frames after each, backward
    # MGP with a one-frame look-ahead only the frame before each, both fill both. (A detection frame
    # can also keep a carried box where the oracle drops an object that became barely visible.)
    assert fwd[1] > 20 and fwd[2] > 20 and fwd[0] < fwd[1] / 3
    assert bwd[0] == 0 and bwd[1] == 0 and bwd[2] > 20
    assert both[1] >= fwd[1] and both[2] >= fwd[2]
    rec = {d: r.evaluation["frames"]["with_mgp"]["recall"] for d, r in runs.items() if r.evaluation}
    assert rec["both"] > rec["forward"] > rec["backward"] > runs["forward"].evaluation["frames"]["without_mgp"]["recall"]
    run = json.loads((tmp_path / "both" / "run.json").read_text())
    assert run["mgp_stats"]["backward"]["propagated"] > 0 and run["mgp_stats"]["forward"]["propagated"] > 0
    assert run["session_checksum"].startswith("sha256:") and run["peak_rss_mb"] > 50 and run["x_real_time"] > 0
    assert [f for f, _ in run["rss_mb_by_frame"]] == [30, 60, 90]
    assert all(50 < mb <= run["peak_rss_mb"] for _, mb in run["rss_mb_by_frame"])


def test_bench_replay_times_each_case_and_checks_the_goals(sim: Path) -> None:
    from replay.bench import bench_replay, parse_case
    from toolkit.errors import UsageError

    cases = ((1, "forward", 0), (1, "forward", 2), (3, "both", None), (3, "off", None))
    res = bench_replay(sim, detector_kind="truth", cases=cases, limit=30, rounds=2)
    rows = res["cases"]
    for r in rows:  # two rounds each; the row is the slower of the two (the lower median)
        assert len(r["x_real_time_rounds"]) == 2 and r["x_real_time"] == min(r["x_real_time_rounds"])
    assert [(r["detect_every"], r["mgp"], r["workers"]) for r in rows] == [
        (1, "forward", 0),
        (1, "forward", 2),
        (3, "both", 3),
        (3, "off", 3),
    ]
    assert rows[0]["x_sequential"] == 1.0 and rows[2]["x_sequential"] is None
    assert rows[1]["x_sequential"] == pytest.approx(rows[1]["x_real_time"] / rows[0]["x_real_time"], rel=0.01)
    assert rows[1]["threads"]["budget"]["workers"] == 2 and rows[0]["threads"]["budget"]["workers"] == 0
    assert rows[0]["malloc"]["keep_freed_mb"] == 256
    for r in rows:
        assert r["frames"] == 30
        assert r["session_seconds"] == pytest.approx(30 / 30.0, rel=0.02)  # 30 frames of a 30 Hz session
        assert r["x_real_time"] == pytest.approx(r["session_seconds"] / r["seconds"], rel=0.01)
        assert set(r["ms_per_frame"]) >= {"read", "repair", "detect", "mgp", "localise", "fusion"}
        # the replay's seconds hold its setup (session, TF) and its outputs (pictures) besides the frames
        assert r["setup_seconds"] > 0 and r["outputs_seconds"] > 0 and r["setup_seconds"] + r["outputs_seconds"] < r["seconds"]
    assert rows[3]["ms_per_frame"]["mgp"] < rows[2]["ms_per_frame"]["mgp"] / 10
    g = res["goals"]
    # the pipelined rows' speed goal (the baseline's none), and memory
    assert list(g) == ["mapping stages alone (truth detector)", "peak RSS", "RSS growth within a replay"]
    assert g["peak RSS"]["value"] == max(r["peak_rss_mb"] for r in rows) and g["peak RSS"]["target"] == 1536.0
    assert g["RSS growth within a replay"]["value"] is None  # 30 frames: no two samples 100 frames apart
    assert all(r["rss_mb_by_frame"] == [] and r["rss_growth_mb"] is None for r in rows)
    assert g["mapping stages alone (truth detector)"]["value"] == rows[1]["x_real_time"]
    assert g["mapping stages alone (truth detector)"]["met"] == (rows[1]["x_real_time"] >= 4.0)
    assert res["session_checksum"].startswith("sha256:") and res["environment"]["cpu_count"] >= 1
    assert parse_case("3:both") == (3, "both", None) and parse_case("2") == (2, "forward", None)
    assert parse_case("1:forward:0") == (1, "forward", 0)
    assert parse_case("1:forward:3") == (1, "forward", 3)
    for bad in ("x", "1:forward:4", "1:forward:w"):
        with pytest.raises(UsageError, match=f"--case '{bad}'"):
            parse_case(bad)


def test_bench_replay_scaling_reports_each_size_and_keeps_the_map_on_the_known_cells(tmp_path: Path) -> None:
    """``bench replay --scaling`` on tiny sessions: a row per color size and grid canvas, the sessions
    cached and reused, and the map of a big canvas built on its known cells only."""
    from replay.bench import bench_replay_scaling

    kw = {"detector_kind": "truth", "frames": 5, "sizes": ((160, 120), (320, 180)), "grids": (100, 1500), "grid_size": (160, 120)}
    res = bench_replay_scaling(**kw, cache=tmp_path)  # type: ignore[arg-type]
    rows = res["cases"]
    assert [(tuple(r["color_size"]), r["grid_cells"]) for r in rows] == [((160, 120), 100), ((320, 180), 100), ((160, 120), 1500)]
    assert all(r["frames"] == 5 and r["ms_per_frame"] > 0 and set(r["stage_ms_per_frame"]) >= {"read", "localise"} for r in rows)
    # The sim's own map is cropped to what the robot explored; the canvas adds unknown cells the map leaves out
    # (the known cells plus mapping.grid_margin_m, 2 m = 40 cells a side, in whole metres).
    assert max(rows[2]["map_cells"]) <= max(rows[0]["map_cells"]) + 2 * 40 + 2 * 20
    g = res["goals"]["ms per frame, 1500^2-cell grid over 100^2"]
    assert g["value"] == res["grid_growth"] == pytest.approx(rows[2]["ms_per_frame"] / rows[0]["ms_per_frame"], rel=0.01)
    assert g["met"] == (g["value"] <= 1.1)
    stamps = {p: p.stat().st_mtime_ns for p in tmp_path.glob("*.bag")}
    assert len(stamps) == 3
    again = bench_replay_scaling(**{**kw, "sizes": ((160, 120),)}, cache=tmp_path, rounds=2)  # type: ignore[arg-type]
    assert len(again["cases"]) == 2 and all(p.stat().st_mtime_ns == t for p, t in stamps.items())  # reused, not rewritten
    for r in again["cases"]:  # two rounds; the row is the faster (the lower middle) one
        assert len(r["ms_per_frame_rounds"]) == 2 and r["ms_per_frame"] == min(r["ms_per_frame_rounds"])
    # The report reads it: one row per case.
    from click.testing import CliRunner

    from toolkit.cli.main import cli

    (tmp_path / "scaling.json").write_text(json.dumps(res))
    r = CliRunner().invoke(
        cli, ["report", "build", str(tmp_path / "scaling.json"), "--out", str(tmp_path / "rep")], catch_exceptions=False
    )
    assert r.exit_code == 0, r.output
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "semmap bench replay --scaling" in md
    assert f"| 160x120 | 1500 | {rows[2]['map_cells'][0]} | {rows[2]['map_cells'][1]} |" in md


def test_the_pipeline_frame_by_frame_builds_the_map_replay_builds(sim: Path, tmp_path: Path) -> None:
    """A notebook user's loop over ReplayPipeline gives the map of ``semmap replay``, with backward MGP
    holding frames back until their look-ahead is there."""
    from toolkit.pipeline import ReplayPipeline
    from toolkit.session.reader import open_session
    from toolkit.session.sync import FrameIterator

    truth = json.loads(truth_path(sim).read_text())
    base = PipelineConfig()
    cfg = dataclasses.replace(base, mgp=dataclasses.replace(base.mgp, direction="both"))
    pipe = ReplayPipeline(cfg, TruthDetector(truth))
    reached = []
    with open_session(sim) as s:
        for frame in FrameIterator(s, cfg, require_pose=True, limit=150, repair=True):
            if frame.T_map_cam is not None and frame.grid is not None:
                reached += [r.index for r in pipe.step(frame)]
                assert pipe.pending <= cfg.mgp.backward_frames
    held = pipe.pending
    reached += [r.index for r in pipe.drain()]
    assert held == cfg.mgp.backward_frames and reached == sorted(reached) and len(reached) == len(set(reached))
    ours = pipe.finish()
    res = replay(sim, tmp_path / "run", cfg, TruthDetector(truth), limit=150)
    assert ours == res.semantic_map and len(ours.objects) > 0
    lines = (tmp_path / "run" / "detections.jsonl").read_text().splitlines()
    assert [json.loads(line)["index"] for line in lines] == reached


def test_eval_map_scores_a_run_folder_and_names_what_is_missing(sim: Path, tmp_path: Path) -> None:
    from click.testing import CliRunner

    from toolkit.cli.main import cli

    truth = json.loads(truth_path(sim).read_text())
    run_dir = tmp_path / "run"
    res = replay(sim, run_dir, PipelineConfig(), TruthDetector(truth), truth=truth, limit=90, truth_file=truth_path(sim))
    r = CliRunner().invoke(cli, ["eval", "map", str(run_dir), "--json"])
    assert r.exit_code == 0, r.output
    ev = json.loads(r.output)
    assert ev["per_class"] == json.loads((run_dir / "evaluation.json").read_text())["per_class"] == res.evaluation["per_class"]
    assert {"mean_footprint_iou", "strict", "overall", "frames"} <= set(ev)
    human = CliRunner().invoke(cli, ["eval", "map", str(run_dir), str(truth_path(sim))])
    assert human.exit_code == 0 and "class-mean F1" in human.output and "footprint IoU" in human.output
    assert "true objects: those seen (in_view:" in human.output
    old = json.loads(CliRunner().invoke(cli, ["eval", "map", str(run_dir), "--seen", "glimpsed", "--json"]).output)
    assert old["seen_rule"] == "glimpsed" and ev["seen_rule"] == "in_view"
    assert ev["overall"]["true_objects"] == old["overall"]["true_objects"] - len(ev["glimpsed_only"])
    # A run whose session and truth are gone: the truth must be named.
    run = json.loads((run_dir / "run.json").read_text())
    run["truth_file"], run["session"] = None, str(tmp_path / "gone.bag")
    (run_dir / "run.json").write_text(json.dumps(run))
    missing = CliRunner().invoke(cli, ["eval", "map", str(run_dir)])
    assert missing.exit_code == 2 and "gone.bag.truth.json does not exist; pass TRUTH.json" in missing.output
    bad = tmp_path / "bad.json"
    bad.write_text('{"classes": []}')
    wrong = CliRunner().invoke(cli, ["eval", "map", str(run_dir), str(bad)])
    assert wrong.exit_code == 2 and "not a semmap truth file" in wrong.output
    # issue 16: replay --truth with a file without classes was an internal error (KeyError)
    nocls = tmp_path / "nocls.json"
    nocls.write_text('{"frames": [], "world": {}}')
    r = CliRunner().invoke(cli, ["replay", str(sim), "--detector", "truth", "--truth", str(nocls), "--out", str(tmp_path / "t")])
    assert r.exit_code == 2 and r.output.strip().splitlines()[-1] == (
        f"Error: {nocls}: not a semmap truth file: 'classes' is missing, not a list"
    )


def test_the_detector_kind_rule_is_one_for_every_command(tmp_path: Path) -> None:
    from reports.paper import _resolve_detector
    from toolkit.errors import UsageError
    from toolkit.pipeline import detector_kind

    present, absent = tmp_path / "w.pt", tmp_path / "none.pt"
    present.write_bytes(b"x")
    assert detector_kind("auto", present, have_truth=True) == "model"
    assert detector_kind("auto", absent, have_truth=True) == "truth"
    assert detector_kind("auto", absent, have_truth=False) == "model"  # loading then names the missing file
    assert detector_kind("truth", present, have_truth=False) == "truth"
    with pytest.raises(UsageError, match="choose model, truth or auto"):
        detector_kind("vgg", present, have_truth=True)
    # the paper reproduction goes through the same rule, and refuses a weights file that is not there
    assert _resolve_detector(str(present), "auto")[:2] == ("model", present)
    with pytest.raises(UsageError, match=r"none\.pt: no such weights file"):
        _resolve_detector(str(absent), "auto")


def test_repairing_the_sensor_depth_before_registration_gives_a_map_no_worse(sim: Path, tmp_path: Path) -> None:
    """The paper repairs the depth camera's own image; registering first (the old order) repaired the
    enlarged image instead. Same session, same oracle: the map is as right either way."""
    truth = json.loads(truth_path(sim).read_text())
    scores = {}
    for at in ("sensor", "registered"):
        cfg = config_from_dict({"repair": {"at": at}})
        res = replay(sim, tmp_path / at, cfg, TruthDetector(truth), truth=truth)
        run = json.loads((tmp_path / at / "run.json").read_text())
        assert run["config"]["repair"]["at"] == at
        assert res.evaluation is not None
        scores[at] = res.evaluation
    s, r = scores["sensor"], scores["registered"]
    assert s["overall"]["matched"] > 0
    assert s["mean_f1"] >= r["mean_f1"]
    assert s["strict"]["mean_f1"] >= r["strict"]["mean_f1"]
    assert s["mean_position_error_m"] <= r["mean_position_error_m"] + 0.03


class _BatchingOracle(TruthDetector):
    """The oracle with the model's batch entry point (records how many frames each call got); its
    first frame takes a second, long enough for the reading thread to fill its queue."""

    def __init__(self, truth: dict) -> None:
        super().__init__(truth)
        self.calls: list[int] = []
        self.first = True

    def detect(self, frame: Any) -> Any:
        if self.first:
            self.first = False
            time.sleep(1.0)
        return super().detect(frame)

    def detect_many(self, frames: list) -> list:
        self.calls.append(len(frames))
        return [self.detect(f) for f in frames]


@pytest.mark.parametrize(("workers", "batch", "every"), [(1, 1, 2), (2, 1, 2), (2, 3, 1), (3, 1, 2), (3, 3, 1)])
def test_the_pipelined_replay_builds_the_sequential_loops_map(
    sim: Path, tmp_path: Path, workers: int, batch: int, every: int
) -> None:
    truth = json.loads(truth_path(sim).read_text())
    base = {"mgp": {"direction": "both"}, "detector": {"detect_every": every}}
    seq_cfg = config_from_dict({**base, "compute": {"workers": 0}})
    par_cfg = config_from_dict({**base, "compute": {"workers": workers, "detect_batch": batch, "queue_frames": 3}})
    seq = replay(sim, tmp_path / "seq", seq_cfg, TruthDetector(truth), limit=120)
    det = _BatchingOracle(truth)
    par = replay(sim, tmp_path / "par", par_cfg, det, limit=120)
    assert len(seq.semantic_map.objects) > 0 and par.semantic_map == seq.semantic_map
    assert (tmp_path / "par" / "detections.jsonl").read_bytes() == (tmp_path / "seq" / "detections.jsonl").read_bytes()
    assert (tmp_path / "par" / "layers.npz").read_bytes() == (tmp_path / "seq" / "layers.npz").read_bytes()
    run = json.loads((tmp_path / "par" / "run.json").read_text())
    assert run["threads"]["budget"]["workers"] == workers and run["frames_used"] == seq.used
    assert run["config_hash"] == json.loads((tmp_path / "seq" / "run.json").read_text())["config_hash"]
    assert run["malloc"]["keep_freed_mb"] == 256  # the default, recorded (applied where glibc has mallopt)
    if workers >= 2 and batch > 1:
        assert det.calls and max(det.calls) == 3  # the frames that waited while the first was detected
    else:
        assert not det.calls


def test_an_error_while_reading_in_the_reading_thread_reaches_the_caller(sim: Path, tmp_path: Path) -> None:
    """The pipelined replay fails as the sequential one does: the reader's error, in the caller's thread."""
    truth = json.loads(truth_path(sim).read_text())
    for workers in (0, 2):
        cfg = config_from_dict({"compute": {"workers": workers}, "session": {"color_topic": "/no/such/topic"}})
        with pytest.raises(SyncError, match=r"/no/such/topic|no color"):
            replay(sim, tmp_path / f"w{workers}", cfg, TruthDetector(truth), limit=10)


def test_a_replay_with_the_oracle_from_the_cli_does_not_import_torch(sim: Path, tmp_path: Path) -> None:
    # torch and torchvision take seconds to import; the oracle and the map stages need neither
    from fresh_process import semmap_imports

    heavy = ("torch", "torchvision", "onnxruntime")
    assert semmap_imports(["replay", str(sim), "--detector", "truth", "--limit", "12", "--out", str(tmp_path / "r")], heavy) == []
    run = json.loads((tmp_path / "r" / "run.json").read_text())
    assert run["frames_used"] == 12 and run["threads"]["torch"] is None
    # nor does its benchmark, whose envelope records the threads and the GPU without torch
    bench = tmp_path / "bench.json"
    argv = ["bench", "replay", str(sim), "--detector", "truth", "--limit", "12", "--case", "1:forward:0", "--out", str(bench)]
    assert semmap_imports(argv, heavy) == []
    data = json.loads(bench.read_text())
    assert data["threads"]["torch"] is None and "gpu" in data["environment"]


class _JitteredOracle(TruthDetector):
    """The oracle with boxes moved by fractions of a pixel and scores below 1, different per box:
    float32 values that no rounding of ``detections.jsonl`` would keep."""

    def detect(self, frame: Any) -> Any:
        d = super().detect(frame)
        k = np.arange(len(d.scores), dtype=np.float32)
        shift = np.float32(0.0371) * (k[:, None] + 1) + np.float32(frame.index % 7) * np.float32(0.01113)
        scores = np.float32(0.61) + np.float32(0.0377) * ((k + frame.index) % 10)
        return dataclasses.replace(d, boxes_xyxy=(d.boxes_xyxy + shift).astype(np.float32), scores=scores.astype(np.float32))


def test_replaying_recorded_boxes_builds_the_map_the_detector_built(sim: Path, tmp_path: Path) -> None:
    from toolkit.recorded import RecordedDetector

    truth = json.loads(truth_path(sim).read_text())
    classes = tuple(truth["classes"])
    cfg = config_from_dict({"mgp": {"direction": "both"}})
    first = replay(sim, tmp_path / "first", cfg, _JitteredOracle(truth), limit=120)
    assert len(first.semantic_map.objects) > 0
    run = json.loads((tmp_path / "first" / "run.json").read_text())
    assert run["classes"] == list(classes)
    rec = RecordedDetector(tmp_path / "first")  # the run folder; classes from its run.json
    assert len(rec) == 120 and rec.classes == classes
    again = replay(sim, tmp_path / "again", cfg, rec, limit=120)
    assert again.semantic_map == first.semantic_map
    for name in ("detections.jsonl", "layers.npz"):
        assert (tmp_path / "again" / name).read_bytes() == (tmp_path / "first" / name).read_bytes(), name
    rj = json.loads((tmp_path / "again" / "run.json").read_text())
    assert rj["detector"]["kind"] == "recorded" and rj["detector"]["recorded_detect_every"] == 1
    assert rj["detector"]["source"] == {"kind": "truth"}  # what run.json said had detected
    assert rj["detector"]["detections"] == str((tmp_path / "first" / "detections.jsonl").resolve())
    # A record of every frame serves a replay detecting every third frame: the same map as detecting so.
    cfg3 = config_from_dict({"mgp": {"direction": "both"}, "detector": {"detect_every": 3}})
    direct = replay(sim, tmp_path / "direct3", cfg3, _JitteredOracle(truth), limit=120)
    served = replay(
        sim, tmp_path / "served3", cfg3, RecordedDetector(tmp_path / "first" / "detections.jsonl", detect_every=3), limit=120
    )
    assert served.semantic_map == direct.semantic_map and served.semantic_map != first.semantic_map
    assert (tmp_path / "served3" / "layers.npz").read_bytes() == (tmp_path / "direct3" / "layers.npz").read_bytes()


def test_recorded_boxes_that_cannot_serve_a_replay_are_refused_by_name(sim: Path, tmp_path: Path) -> None:
    from click.testing import CliRunner

    from toolkit.cli.main import cli
    from toolkit.errors import InputError, UsageError
    from toolkit.recorded import RecordedDetector

    truth = json.loads(truth_path(sim).read_text())
    every3 = config_from_dict({"detector": {"detect_every": 3}})
    replay(sim, tmp_path / "r3", every3, TruthDetector(truth), limit=30)
    with pytest.raises(UsageError, match=r"ran every 3 frames, so it cannot serve detecting every 2"):
        RecordedDetector(tmp_path / "r3", detect_every=2)
    assert len(RecordedDetector(tmp_path / "r3", detect_every=6)) == 10
    # a record shorter than the replay: the first frame it lacks stops the replay, naming the file
    with pytest.raises(UsageError, match=r"r3/detections.jsonl: no recorded detections for frame 30 "):
        replay(sim, tmp_path / "longer", every3, RecordedDetector(tmp_path / "r3", detect_every=3), limit=60)
    # an older run.json without the class names needs them from elsewhere
    run_file = tmp_path / "r3" / "run.json"
    run = json.loads(run_file.read_text())
    del run["classes"]
    run_file.write_text(json.dumps(run))
    with pytest.raises(UsageError, match=r"run.json does not list the classes"):
        RecordedDetector(tmp_path / "r3", detect_every=3)
    assert RecordedDetector(tmp_path / "r3", truth["classes"], detect_every=3).classes == tuple(truth["classes"])
    with pytest.raises(UsageError, match=r"no .*detections.jsonl"):
        RecordedDetector(tmp_path, detect_every=3)
    rec = RecordedDetector(tmp_path / "r3", truth["classes"], detect_every=3)
    # Into the record's own folder: the replay would replace the boxes it reads.
    with pytest.raises(UsageError, match=r"is the run the recorded boxes come from"):
        replay(sim, tmp_path / "r3", every3, rec, limit=30)
    # A library caller that built the record for another rate is stopped before any output.
    with pytest.raises(UsageError, match=r"ran every 3 frames, so it cannot serve detecting every 2"):
        replay(sim, tmp_path / "x2", config_from_dict({"detector": {"detect_every": 2}}), rec, limit=30)
    # The same bag under another path is the same session (its checksum is the recorded one) ...
    import shutil

    same = tmp_path / "copy" / sim.name
    same.parent.mkdir()
    shutil.copy(sim, same)
    shutil.copy(truth_path(sim), truth_path(same))
    moved = replay(same, tmp_path / "moved", every3, rec, limit=30)
    assert moved.semantic_map.objects
    # ... another file is not, and nothing is written for it.
    other = tmp_path / "other" / sim.name
    other.parent.mkdir()
    other.write_bytes(sim.read_bytes() + b"\0")
    with pytest.raises(UsageError, match=r"recorded from .*s.bag, not .*other/s.bag"):
        replay(other, tmp_path / "o", every3, rec, limit=30)
    assert not (tmp_path / "o").exists()
    # Two frames of one color stamp cannot be told apart by stamp.
    dup = tmp_path / "dup"
    dup.mkdir()
    shutil.copy(tmp_path / "r3" / "run.json", dup / "run.json")
    lines = (tmp_path / "r3" / "detections.jsonl").read_text().splitlines()
    twin = json.loads(lines[3])
    twin["index"] = 99
    (dup / "detections.jsonl").write_text("\n".join([*lines, json.dumps(twin)]) + "\n")
    with pytest.raises(InputError, match=r"frames 3 and 99 have the same color stamp"):
        RecordedDetector(dup, truth["classes"], detect_every=3)
    cli_run = CliRunner().invoke
    both = cli_run(
        cli, ["replay", str(sim), "--detections", str(tmp_path / "r3"), "--detector", "truth", "--out", str(tmp_path / "x")]
    )
    assert both.exit_code == 2 and "takes neither --detector truth nor --weights" in both.output
    ok = cli_run(
        cli,
        [
            "replay",
            str(sim),
            "--detections",
            str(tmp_path / "r3"),
            "--detect-every",
            "3",
            "--limit",
            "30",
            "--out",
            str(tmp_path / "c"),
        ],
    )
    assert ok.exit_code == 0, ok.output
    assert json.loads((tmp_path / "c" / "run.json").read_text())["detector"]["kind"] == "recorded"
    assert (tmp_path / "c" / "semantic_map.json").read_bytes() == (tmp_path / "r3" / "semantic_map.json").read_bytes()
