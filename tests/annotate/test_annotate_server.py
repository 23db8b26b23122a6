"""semmap annotate against a real Label Studio server (started once for this module, stopped by its pid).

The whole loop: a simulated session -> extract -> push with a detector's pre-annotations -> a
labeller's annotations through the API -> pull -> ``semmap train`` for one epoch on the pulled
dataset; plus auth, idempotent and interrupted pushes, offline convert of the real export, and
MGP proposals.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import requests
import torch
from click.testing import CliRunner
from labelstudio_server import FaultProxy, LabelStudioServer, label_studio_exe, start_server

from annotate.client import LabelStudioClient
from annotate.errors import LabelStudioAuthError, LabelStudioError
from annotate.extract import ExtractSpec, extract_frames
from annotate.lsformat import percent_to_xyxy, xyxy_to_percent
from annotate.manifest import read_manifest
from annotate.propose import MGP_MODEL_VERSION
from annotate.push import PushSpec, push_frames
from toolkit.cli.main import cli
from toolkit.detector import IMAGE_MEAN, IMAGE_STD, build_model, save_checkpoint
from toolkit.errors import UsageError
from toolkit.geometry import iou_matrix
from toolkit.sim.session import KinectRig, SimSpec, simulate_session
from toolkit.sim.world import CLASSES
from training.data import load_split


@pytest.fixture(scope="module")
def ls(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LabelStudioServer]:
    exe = label_studio_exe()
    server = start_server(exe, tmp_path_factory.mktemp("labelstudio"))
    try:
        yield server
    finally:
        server.stop()
    assert server.process.returncode is not None, "the Label Studio server is still running"


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    """90 frames (3 s) of the apartment at 320x180, turning in place then driving: the bag and its truth."""
    out = tmp_path_factory.mktemp("sim") / "apt.bag"
    spec = SimSpec(frames=90, rig=KinectRig(color_size=(320, 180), depth_size=(128, 106)), color_encoding="jpeg")
    res = simulate_session(out, "ros1", spec)
    return out, json.loads(Path(res.truth).read_text())


def truth_boxes(truth: dict[str, Any], stamp_ns: int) -> list[tuple[str, list[float]]]:
    frame = next(f for f in truth["frames"] if f["stamp_ns"] == stamp_ns)
    return [(o["label"], o["box"]) for o in frame["objects"] if o["visible_fraction"] >= 0.3 and o["pixels"] >= 150]


def labeller_result(boxes: list[tuple[str, list[float]]], w: int, h: int) -> list[dict[str, Any]]:
    """What Label Studio's editor submits for rectangles drawn on a w x h image."""
    return [
        {
            "id": f"lab{k}",
            "from_name": "label",
            "to_name": "image",
            "type": "rectanglelabels",
            "original_width": w,
            "original_height": h,
            "image_rotation": 0,
            "value": {**xyxy_to_percent(box, w, h), "rectanglelabels": [name]},
            "origin": "manual",
        }
        for k, (name, box) in enumerate(boxes)
    ]


def tiny_checkpoint(path: Path) -> Path:
    torch.manual_seed(0)
    meta = {
        "classes": list(CLASSES),
        "input_size": 300,
        "mean": IMAGE_MEAN,
        "std": IMAGE_STD,
        "base_net": "light_l",
        "command": "test",
    }
    save_checkpoint(path, build_model(len(CLASSES)), meta)
    return path


def run(args: list[str], key: str, **env: str) -> Any:
    return CliRunner().invoke(cli, args, env={"LABEL_STUDIO_API_KEY": key, **env}, catch_exceptions=False)


def test_both_key_kinds_work_and_bad_keys_give_one_line(ls: LabelStudioServer) -> None:
    with LabelStudioClient(ls.url, ls.legacy_token) as legacy, LabelStudioClient(ls.url, ls.personal_token) as pat:
        assert legacy.key_kind == "legacy" and pat.key_kind == "personal"
        assert legacy.whoami()["email"] == pat.whoami()["email"] == "labeller@example.com"
        assert legacy.version().startswith("1.23.")
        for key, what in (
            ("0" * 40, "the API key was refused (Invalid token.)"),
            (ls.personal_token[:-4] + "AAAA", "personal access token was refused"),
        ):
            r = run(["annotate", "pull", "--url", ls.url, "--project", "x", "--out", "unused"], key)
            assert r.exit_code == 2, r.output
            assert len(r.output.strip().splitlines()) == 1 and what in r.output and key not in r.output
        pat.request("POST", "/api/jwt/settings", json={"api_tokens_enabled": True, "legacy_api_tokens_enabled": False})
        try:
            with pytest.raises(LabelStudioAuthError, match="legacy token authentication has been disabled"):
                LabelStudioClient(ls.url, ls.legacy_token).whoami()
        finally:
            pat.request("POST", "/api/jwt/settings", json={"api_tokens_enabled": True, "legacy_api_tokens_enabled": True})
        assert legacy.whoami()["id"] == 1
    r = run(["annotate", "pull", "--url", ls.url, "--project", "no such project", "--out", "unused"], ls.personal_token)
    assert r.exit_code == 2
    assert len(r.output.strip().splitlines()) == 1
    assert r.output.startswith(f"Error: {ls.url}: no project titled 'no such project' (projects: ")


def test_push_is_idempotent_and_a_failure_half_way_loses_nothing(
    ls: LabelStudioServer, session: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    bag, _ = session
    frames = tmp_path / "frames"
    n = len(extract_frames(bag, frames, ExtractSpec(every_m=0.2, every_deg=10)).new)
    assert n >= 6
    spec = PushSpec("idempotent", labels=("sofa", "chair"), storage="upload", batch=2)
    imports = []

    def fail_second_task_import(method: str, path: str) -> int | None:
        if method == "POST" and path.endswith("/import?return_task_ids=true"):
            imports.append(path)
            return 500 if len(imports) == 2 else None
        return None

    failed = rf"HTTP 500 .*\[2 of {n} new tasks and 0 predictions were pushed before it; they are kept: rerun"
    with (
        FaultProxy(ls.url, fail_second_task_import) as proxy,
        LabelStudioClient(proxy.url, ls.legacy_token, retries=2, backoff_s=0.01) as c,
        pytest.raises(LabelStudioError, match=failed),
    ):
        push_frames(frames, c, spec)
    assert len(imports) == 2  # a failed create is not repeated blindly
    flaky = {"n": 0}

    def first_task_list_busy(method: str, path: str) -> int | None:
        if method == "GET" and path.startswith("/api/tasks/"):
            flaky["n"] += 1
            return 503 if flaky["n"] == 1 else None
        return None

    with FaultProxy(ls.url, first_task_list_busy) as proxy, LabelStudioClient(proxy.url, ls.personal_token, backoff_s=0.01) as c:
        rest = push_frames(frames, c, spec)  # the 503 on listing the tasks is retried
    assert (rest.tasks_new, rest.tasks_existing, rest.created_project) == (n - 2, 2, False)
    with LabelStudioClient(ls.url, ls.personal_token) as c:
        again = push_frames(frames, c, spec)
        assert (again.tasks_new, again.tasks_existing) == (0, n)
        pid = again.project_id
        tasks = list(c.tasks(pid, page_size=3))  # several pages
        assert len(tasks) == n and len({t["data"]["frame"] for t in tasks}) == n
        assert {t["data"]["frame"] for t in tasks} == {r.key for r in read_manifest(frames)}
        first = tasks[0]
        assert first["data"]["image"].startswith(f"/data/upload/{pid}/")
        c.create_annotation(int(first["id"]), labeller_result([("chair", [10, 20, 60, 90])], 320, 180))
        c.create_annotation(int(tasks[1]["id"]), [], was_cancelled=True)  # the labeller pressed Skip
        grown = push_frames(frames, c, PushSpec("idempotent", labels=("sofa", "chair", "lamp"), storage="upload"))
        assert grown.labels_added == ["lamp"] and grown.labels == ("sofa", "chair", "lamp") and grown.tasks_new == 0
    out = tmp_path / "voc"
    r = run(
        ["annotate", "pull", "--url", ls.url, "--project", "idempotent", "--out", str(out), "--format", "voc"], ls.legacy_token
    )
    assert r.exit_code == 0, r.output
    assert f"{n} tasks: 1 labelled (0 without boxes, kept as negatives), {n - 2} still unlabelled, 1 skipped" in r.output
    assert "not enough labelled frames for training yet" in r.output
    classes, samples, _ = load_split(out, "train")
    assert classes == ["sofa", "chair", "lamp"] and samples[0].labels.tolist() == [2]
    np.testing.assert_allclose(samples[0].boxes[0], [10, 20, 60, 90], atol=1.0)
    assert samples[0].image.read_bytes()[:3] == b"\xff\xd8\xff"  # downloaded from the server's uploads


def test_extract_push_label_pull_train_end_to_end(
    ls: LabelStudioServer, session: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    bag, truth = session
    frames = ls.document_root / "e2e"
    root = str(ls.document_root)
    r = CliRunner().invoke(cli, ["annotate", "extract", str(bag), "--out", str(frames), "--every-m", "0.2", "--every-deg", "10"])
    assert r.exit_code == 0, r.output
    records = read_manifest(frames)
    assert len(records) >= 6
    weights = tiny_checkpoint(tmp_path / "tiny.pt")

    r = run(
        ["annotate", "push", str(frames), "--url", ls.url, "--project", "e2e", "--weights", str(weights), "--score", "0.2"],
        ls.personal_token,
        LOCAL_FILES_DOCUMENT_ROOT=root,
    )
    assert r.exit_code == 0, r.output
    assert f"{len(records)} new tasks, 0 already there ({len(records)} frames; images via local)" in r.output
    with LabelStudioClient(ls.url, ls.legacy_token) as c:
        project = c.project("e2e")
        assert project["model_version"].startswith("tiny@")
        tasks = sorted(c.tasks(int(project["id"])), key=lambda t: t["data"]["stamp_ns"])
        assert len(tasks) == len(records)
        for t in tasks:
            (pred,) = t["predictions"]
            assert pred["model_version"] == project["model_version"]
            for region in pred["result"]:
                v = region["value"]
                assert 0 <= v["x"] <= 100 and 0 <= v["y"] <= 100 and v["x"] + v["width"] <= 100.001
                assert region["original_width"] == 320 and 0.2 <= region["score"] <= 1 and v["rectanglelabels"][0] in CLASSES
            if pred["result"]:
                assert pred["score"] == pytest.approx(np.mean([reg["score"] for reg in pred["result"]]), abs=1e-3)
        img = requests.get(ls.url + tasks[0]["data"]["image"], headers=ls.headers(), timeout=30)
        assert img.status_code == 200 and img.content == (frames / records[0].image).read_bytes()

        # the labeller: truth boxes on all but the last two frames, nothing on one, one left for later
        expected: dict[str, int] = {}
        for t in tasks[:-2]:
            boxes = truth_boxes(truth, t["data"]["stamp_ns"])
            for name, _ in boxes:
                expected[name] = expected.get(name, 0) + 1
            c.create_annotation(int(t["id"]), labeller_result(boxes, 320, 180), lead_time=4.0)
        c.create_annotation(int(tasks[-2]["id"]), [])
    assert expected, "the simulated frames show furniture"

    again = run(
        ["annotate", "push", str(frames), "--url", ls.url, "--project", "e2e", "--weights", str(weights)],
        ls.personal_token,
        LOCAL_FILES_DOCUMENT_ROOT=root,
    )
    assert (
        f"0 new tasks, {len(records)} already there" in again.output and f"0 new (0 boxes), {len(records)} kept" in again.output
    )

    ds = tmp_path / "ds"
    r = run(
        ["annotate", "pull", "--url", ls.url, "--project", "e2e", "--out", str(ds)],
        ls.personal_token,
        LOCAL_FILES_DOCUMENT_ROOT=root,
    )
    assert r.exit_code == 0, r.output
    n = len(records)
    assert f"{n} tasks: {n - 1} labelled (1 without boxes, kept as negatives), 1 still unlabelled, 0 skipped" in r.output
    for name, count in expected.items():
        assert any(line.split()[:2] == [name, str(count)] for line in r.output.splitlines()), (name, r.output)
    export = json.loads((ds / "labelstudio_export.json").read_text())
    assert len(export) == n and all(isinstance(p, dict) and "result" in p for t in export for p in t["predictions"])
    classes, train, _ = load_split(ds, "train")
    _, val, _ = load_split(ds, "val")
    assert classes == list(CLASSES) and train and val
    stamps = {s.image.stem: s for s in train + val}
    t0 = tasks[0]
    s0 = stamps[t0["data"]["frame"]]
    want = truth_boxes(truth, t0["data"]["stamp_ns"])
    np.testing.assert_allclose(s0.boxes, np.array([b for _, b in want], np.float32).reshape(-1, 4), atol=0.02)

    run_dir = tmp_path / "run"
    training = ["--epochs", "1", "--batch", "2", "--workers", "0", "--warmup-iters", "0"]
    train_args = ["train", "--data", str(ds), "--out", str(run_dir), *training]
    r = CliRunner().invoke(cli, train_args)
    assert r.exit_code == 0, r.output
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    assert len(rows) == 1 and np.isfinite(float(rows[0]["loss"])) and (run_dir / "best.pt").is_file()

    # the same conversion offline from the raw export
    off = tmp_path / "offline"
    r = CliRunner().invoke(
        cli,
        ["annotate", "convert", str(ds / "labelstudio_export.json"), "--out", str(off), "--labels", ",".join(CLASSES)],
        env={"LOCAL_FILES_DOCUMENT_ROOT": root},
    )
    assert r.exit_code == 0, r.output
    for split in ("train", "val", "test"):
        a = json.loads((ds / "coco" / f"instances_{split}.json").read_text())
        b = json.loads((off / "coco" / f"instances_{split}.json").read_text())
        assert a["images"] == b["images"] and a["annotations"] == b["annotations"] and a["categories"] == b["categories"]


def test_propose_carries_a_labelled_frame_to_its_neighbours(ls: LabelStudioServer, session: tuple[Path, dict[str, Any]]) -> None:
    bag, truth = session
    frames = ls.document_root / "propose"
    extract_frames(bag, frames, ExtractSpec(every_m=0, every_deg=30))
    records = read_manifest(frames)
    env = {"LOCAL_FILES_DOCUMENT_ROOT": str(ls.document_root)}
    r = run(["annotate", "push", str(frames), "--url", ls.url, "--project", "propose"], ls.personal_token, **env)
    assert r.exit_code == 0, r.output
    with LabelStudioClient(ls.url, ls.personal_token) as c:
        pid = int(c.project("propose")["id"])
        tasks = {t["data"]["frame"]: t for t in c.tasks(pid)}
        seed = records[0]
        seed_boxes = truth_boxes(truth, seed.stamp_ns)
        assert seed_boxes
        c.create_annotation(int(tasks[seed.key]["id"]), labeller_result(seed_boxes, seed.width, seed.height))
    r = run(
        ["annotate", "propose", str(bag), str(frames), "--url", ls.url, "--project", "propose", "--span", "6", "--every", "3"],
        ls.personal_token,
        **env,
    )
    assert r.exit_code == 0, r.output
    assert "1 labelled frames seeded 2 frames" in r.output  # the first frame has only later neighbours: +3, +6
    added = [rec for rec in read_manifest(frames) if rec.reason == "propose"]
    assert len(added) == 2 and {a.seed for a in added} == {seed.key}
    with LabelStudioClient(ls.url, ls.personal_token) as c:
        tasks = {t["data"]["frame"]: t for t in c.tasks(pid)}
        for rec in added:
            (pred,) = tasks[rec.key]["predictions"]
            assert pred["model_version"] == MGP_MODEL_VERSION
            got = [
                (reg["value"]["rectanglelabels"][0], percent_to_xyxy(reg["value"], rec.width, rec.height))
                for reg in pred["result"]
            ]
            want = truth_boxes(truth, rec.stamp_ns)
            assert got
            for name, box in got:
                same = [b for n, b in want if n == name]
                assert same and iou_matrix(np.array([box]), np.array(same)).max() > 0.6, (rec.key, name)
    again = run(
        ["annotate", "propose", str(bag), str(frames), "--url", ls.url, "--project", "propose", "--span", "6", "--every", "3"],
        ls.personal_token,
        **env,
    )
    assert "0 new tasks, 0 MGP predictions pushed; left alone: 0 labelled, 2 already proposed" in again.output


def test_push_names_a_missing_image_before_sending_anything(
    ls: LabelStudioServer, session: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    frames = tmp_path / "frames"
    extract_frames(session[0], frames, ExtractSpec(every_m=0, every_deg=30))
    lost = read_manifest(frames)[1]
    (frames / lost.image).unlink()
    with LabelStudioClient(ls.url, ls.legacy_token) as c:
        with pytest.raises(UsageError, match=rf"{lost.key}.jpg: listed in the manifest but missing \(1 images missing\)"):
            push_frames(frames, c, PushSpec("missing", storage="upload"))
        assert list(c.tasks(int(c.project("missing")["id"]))) == []
