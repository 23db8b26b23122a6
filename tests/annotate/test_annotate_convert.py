"""Offline conversion of a Label Studio JSON export (built here in Label Studio's documented export
format) into COCO and VOC datasets that the training loader reads."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from annotate.convert import ConvertSpec, ImageMissingError, choose_annotation, convert_export, split_items
from annotate.lsformat import LabelConfig, xyxy_to_percent
from toolkit.cli.main import cli
from toolkit.errors import UsageError
from training.data import load_split

W, H = 160, 120
CLASSES = ("sofa", "chair", "tv")


def region(label: str, box: list[float], rid: str, rotation: float = 0.0) -> dict[str, Any]:
    v = {**xyxy_to_percent(box, W, H), "rectanglelabels": [label]}
    v["rotation"] = rotation
    return {
        "id": rid,
        "from_name": "label",
        "to_name": "image",
        "type": "rectanglelabels",
        "original_width": W,
        "original_height": H,
        "image_rotation": 0,
        "value": v,
    }


def annotation(aid: int, result: list[dict[str, Any]], updated: str, **kw: Any) -> dict[str, Any]:
    return {
        "id": aid,
        "completed_by": 1,
        "result": result,
        "was_cancelled": False,
        "ground_truth": False,
        "created_at": updated,
        "updated_at": updated,
        "lead_time": 3.2,
        **kw,
    }


def make_export(root: Path) -> list[dict[str, Any]]:
    """Twelve tasks: two sessions, local-files and uploaded images, every annotation case."""
    (root / "frames" / "images").mkdir(parents=True)
    (root / "upload" / "7").mkdir(parents=True)
    tasks = []
    for i in range(12):
        session = "a.bag" if i < 10 else "b.bag"
        stamp = 1000 + i
        img = np.random.default_rng(i).integers(0, 256, (H, W, 3), dtype=np.uint8)
        name = f"{session[0]}-{stamp}.jpg"
        if i == 11:
            cv2.imwrite(str(root / "upload" / "7" / f"0badc0de-{name}"), img)
            url = f"/data/upload/7/0badc0de-{name}"
        else:
            cv2.imwrite(str(root / "frames" / "images" / name), img)
            url = f"/data/local-files/?d=frames/images/{name}"
        tasks.append(
            {
                "id": 100 + i,
                "data": {"image": url, "frame": name[:-4], "session": session, "stamp_ns": stamp},
                "annotations": [annotation(i, [region("sofa", [10, 20, 50, 60], f"r{i}")], "2026-01-01T10:00:00Z")],
                "predictions": [],
                "meta": {},
                "project": 3,
            }
        )
    # task 100: a newer annotation replaces the older one; it has a chair and a tv rotated by 90 degrees
    tasks[0]["annotations"].append(
        annotation(
            50,
            [region("chair", [0, 0, 40, 30], "c"), region("tv", [100, 10, 140, 30], "t", rotation=90.0)],
            "2026-01-02T10:00:00Z",
        )
    )
    # task 101: the ground-truth annotation wins over a newer one
    tasks[1]["annotations"] = [
        annotation(51, [region("tv", [60, 60, 100, 100], "g")], "2026-01-01T09:00:00Z", ground_truth=True),
        annotation(52, [region("sofa", [1, 1, 9, 9], "n")], "2026-01-03T09:00:00Z"),
    ]
    tasks[2]["annotations"] = [annotation(53, [], "2026-01-01T10:00:00Z")]  # labelled: nothing there
    tasks[3]["annotations"] = []  # not labelled yet
    tasks[4]["annotations"] = [annotation(54, [], "2026-01-01T10:00:00Z", was_cancelled=True)]  # skipped
    return tasks


@pytest.fixture
def export(tmp_path: Path) -> Path:
    f = tmp_path / "export.json"
    f.write_text(json.dumps(make_export(tmp_path)))
    return f


def test_choose_annotation_prefers_ground_truth_then_the_latest() -> None:
    t = {"annotations": [annotation(1, [], "2026-01-01"), annotation(2, [], "2026-01-02")]}
    assert choose_annotation(t)[1]["id"] == 2
    t["annotations"].append(annotation(3, [], "2025-01-01", ground_truth=True))
    assert choose_annotation(t)[1]["id"] == 3
    assert choose_annotation({"annotations": []}) == ("unlabelled", None)
    assert choose_annotation({"annotations": [annotation(4, [], "x", was_cancelled=True)]}) == ("skipped", None)


def test_split_items_is_contiguous_per_session_and_always_has_val() -> None:
    s = split_items({"a": list(range(10)), "b": [100, 101]}, 0.1, 0.1)
    assert s == {"train": [0, 1, 2, 3, 4, 5, 6, 7, 100], "val": [8, 101], "test": [9]}
    tiny = split_items({"a": [1], "b": [2], "c": [3]}, 0.1, 0.1)
    assert tiny["val"] and tiny["train"] and not tiny["test"]
    assert split_items({"a": [1]}, 0.1, 0.1) == {"train": [1], "val": [], "test": []}


def test_convert_coco_reads_back_with_the_training_loader(tmp_path: Path, export: Path) -> None:
    out = tmp_path / "ds"
    res = convert_export(export, out, ConvertSpec("coco", classes=CLASSES), images_root=tmp_path)
    assert (res.tasks, res.images, res.negatives, res.unlabelled, res.skipped) == (12, 10, 1, 1, 1)
    assert res.boxes_per_class == {"chair": 1, "tv": 2, "sofa": 7}
    assert res.splits == {"train": 7, "val": 2, "test": 1}
    classes, train, _ = load_split(out, "train")
    assert classes == list(CLASSES)
    by_name = {s.image.name: s for s in train}
    first = by_name["a-1000.jpg"]
    assert first.labels.tolist() == [2, 3]  # chair, tv: 1-based in --labels order
    np.testing.assert_allclose(first.boxes[0], [0, 0, 40, 30], atol=0.01)
    np.testing.assert_allclose(first.boxes[1], [80, 10, 100, 50], atol=0.01)  # rotated 90 degrees about (100, 10)
    gt = by_name["a-1001.jpg"]
    assert gt.labels.tolist() == [3]
    np.testing.assert_allclose(gt.boxes[0], [60, 60, 100, 100], atol=0.01)
    negative = by_name["a-1002.jpg"]
    assert negative.boxes.shape == (0, 4) and negative.image.is_file()
    assert "a-1003.jpg" not in by_name and "a-1004.jpg" not in by_name  # unlabelled, skipped
    _, val, _ = load_split(out, "val")
    _, test, _ = load_split(out, "test")
    assert [s.image.name for s in val] == ["a-1008.jpg", "b-1011.jpg"] and [s.image.name for s in test] == ["a-1009.jpg"]
    assert (out / "JPEGImages" / "b-1011.jpg").read_bytes()[:3] == b"\xff\xd8\xff"  # the uploaded one, found under upload/7
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["classes"] == list(CLASSES) and meta["counts"]["unlabelled"] == 1
    assert json.loads((out / "labelstudio_export.json").read_text()) == json.loads(export.read_text())


def test_convert_voc_matches_coco(tmp_path: Path, export: Path) -> None:
    convert_export(export, tmp_path / "coco", ConvertSpec("coco", classes=CLASSES), images_root=tmp_path)
    res = convert_export(export, tmp_path / "voc", ConvertSpec("voc", classes=CLASSES), images_root=tmp_path)
    assert res.images == 10
    for split in ("train", "val", "test"):
        c_classes, coco, _ = load_split(tmp_path / "coco", split)
        v_classes, voc, _ = load_split(tmp_path / "voc", split)
        assert c_classes == v_classes == list(CLASSES)
        assert [s.image.name for s in coco] == [s.image.name for s in voc]
        for a, b in zip(coco, voc, strict=True):
            assert a.labels.tolist() == b.labels.tolist() and (a.width, a.height) == (b.width, b.height)
            np.testing.assert_allclose(a.boxes, b.boxes, atol=0.5)  # VOC keeps whole pixels


def test_convert_agrees_with_label_studio_sdk_converter(tmp_path: Path, export: Path) -> None:
    from label_studio_sdk.converter import Converter

    # the SDK emits one image per annotation and turns rotated boxes in percent space: compare on
    # the tasks with one unrotated annotation, with their images as plain paths
    tasks = [t for t in json.loads(export.read_text()) if len(t["annotations"]) == 1 and "upload" not in t["data"]["image"]]
    for t in tasks:
        assert all(r["value"]["rotation"] == 0 for r in t["annotations"][0]["result"])
        t["data"]["image"] = str(tmp_path / t["data"]["image"].split("?d=", 1)[1])
    f = tmp_path / "single.json"
    f.write_text(json.dumps(tasks))
    sdk = Converter(LabelConfig(CLASSES).xml(), str(tmp_path), download_resources=False)
    sdk.convert_to_coco(str(f), str(tmp_path / "sdk"), is_dir=False)
    convert_export(f, tmp_path / "mine", ConvertSpec("coco", val_fraction=0, test_fraction=0, classes=CLASSES))

    def boxes(doc: dict[str, Any]) -> dict[str, list[tuple[Any, ...]]]:
        names = {c["id"]: c["name"] for c in doc["categories"]}
        return {
            Path(im["file_name"]).name: sorted(
                (names[a["category_id"]], *np.round(a["bbox"], 2)) for a in doc["annotations"] if a["image_id"] == im["id"]
            )
            for im in doc["images"]
        }

    ref = boxes(json.loads((tmp_path / "sdk" / "result.json").read_text()))
    mine = boxes(json.loads((tmp_path / "mine" / "coco" / "instances_train.json").read_text()))
    assert len(mine) == len(tasks) - 1  # the skipped task is left out by both
    assert mine.keys() == ref.keys()
    for name, got in mine.items():
        assert got == ref[name], name
    assert mine["a-1002.jpg"] == []  # the negative is kept by both


def test_local_files_resolve_against_the_document_root_from_the_environment(
    tmp_path: Path, export: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("LOCAL_FILES_DOCUMENT_ROOT", raising=False)
    r = CliRunner().invoke(cli, ["annotate", "convert", str(export), "--out", str(tmp_path / "x")])
    assert r.exit_code == 1
    assert (
        r.output.strip()
        .splitlines()[-1]
        .startswith("Error: task 100: /data/local-files/?d=frames/images/a-1000.jpg is a local-files URL")
    )
    monkeypatch.setenv("LOCAL_FILES_DOCUMENT_ROOT", str(tmp_path))
    ok = CliRunner().invoke(
        cli, ["annotate", "convert", str(export), "--out", str(tmp_path / "x"), "--labels", "sofa,chair,tv", "--format", "voc"]
    )
    assert ok.exit_code == 0, ok.output
    assert "12 tasks: 10 labelled (1 without boxes, kept as negatives), 1 still unlabelled, 1 skipped" in ok.output
    assert "  sofa       7      7\n  chair      1      1\n  tv         2      2\n" in ok.output
    assert "wrote " + str(tmp_path / "x") + " (voc: train 7, val 2, test 1)" in ok.output


def test_missing_image_and_foreign_output_folder_are_one_line_errors(tmp_path: Path, export: Path) -> None:
    (tmp_path / "frames" / "images" / "a-1005.jpg").unlink()
    with pytest.raises(
        ImageMissingError, match=r"task 105: image /data/local-files/\?d=frames/images/a-1005.jpg not found \(tried "
    ):
        convert_export(export, tmp_path / "ds", ConvertSpec(), images_root=tmp_path)
    assert not (tmp_path / "ds").exists()  # nothing half-written
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(UsageError, match="exists and is not a dataset semmap annotate wrote"):
        convert_export(export, foreign, ConvertSpec(), images_root=tmp_path)
    bad = tmp_path / "bad.json"
    bad.write_text('{"not": "tasks"}')
    with pytest.raises(UsageError, match="not a Label Studio JSON export"):
        convert_export(bad, tmp_path / "ds", ConvertSpec())


def test_converting_again_replaces_the_dataset(tmp_path: Path, export: Path) -> None:
    out = tmp_path / "ds"
    convert_export(export, out, ConvertSpec("voc", classes=CLASSES), images_root=tmp_path)
    assert (out / "Annotations").is_dir()
    convert_export(export, out, ConvertSpec("coco", classes=CLASSES), images_root=tmp_path)
    assert not (out / "Annotations").exists() and (out / "coco" / "instances_train.json").is_file()


@pytest.mark.parametrize("fmt", ["coco", "voc"])
def test_task_frame_names_cannot_write_outside_the_dataset(tmp_path: Path, fmt: str) -> None:
    """Issue 16: a task's ``data.frame`` became a file name, so ``/tmp/x/ABSOLUTE_escape`` and
    ``../../../REL_escape`` wrote images (and VOC files) outside ``--out``. Now they are file names
    inside the dataset, and the COCO file names are those."""
    root = tmp_path / "deep" / "er" / "root"
    tasks = make_export(root)
    outside = tmp_path / "x"
    outside.mkdir()
    tasks[5]["data"]["frame"] = str(outside / "ABSOLUTE_escape")
    tasks[6]["data"]["frame"] = "../../../REL_escape"
    tasks[7]["data"]["frame"] = ".."
    tasks[8]["data"]["frame"] = tasks[9]["data"]["frame"]  # a name collision, resolved with the task id
    export = root / "export.json"
    export.write_text(json.dumps(tasks))
    before = set(tmp_path.rglob("*"))
    out = root / "ds"
    convert_export(export, out, ConvertSpec(fmt, classes=CLASSES), images_root=root)
    new = set(tmp_path.rglob("*")) - before
    assert new and all(p.is_relative_to(out) for p in new), sorted(str(p) for p in new if not p.is_relative_to(out))
    names = sorted(p.name for p in (out / "JPEGImages").iterdir())
    assert all("/" not in n and not n.startswith(".") for n in names) and len(names) == 10
    assert any("ABSOLUTE_escape" in n for n in names) and any("REL_escape" in n for n in names)
    assert "task107.jpg" in names  # ".." leaves nothing of a name: the task id instead
    if fmt == "coco":
        coco = sorted((out / "coco").glob("*.json"))
        files = [i["file_name"] for f in coco for i in json.loads(f.read_text())["images"]]
        assert coco and sorted(files) == names


def test_image_urls_cannot_read_outside_the_images_root(tmp_path: Path) -> None:
    root = tmp_path / "root"
    tasks = make_export(root)
    secret = tmp_path / "secret.png"
    cv2.imwrite(str(secret), np.zeros((8, 8, 3), np.uint8))
    tasks[5]["data"]["image"] = "/data/local-files/?d=../secret.png"
    export = root / "export.json"
    export.write_text(json.dumps(tasks))
    with pytest.raises(
        ImageMissingError, match=r"task 105: image /data/local-files/\?d=../secret.png points outside --images-root"
    ):
        convert_export(export, tmp_path / "ds", ConvertSpec(classes=CLASSES), images_root=root)
    tasks[5]["data"]["image"] = "/data/upload/../../secret.png"
    export.write_text(json.dumps(tasks))
    with pytest.raises(ImageMissingError, match="points outside --images-root"):
        convert_export(export, tmp_path / "ds", ConvertSpec(classes=CLASSES), images_root=root)
    assert not (tmp_path / "ds").exists()


def test_tasks_with_ids_or_stamps_of_the_wrong_type_are_one_line_errors(tmp_path: Path) -> None:
    for n, (edit, message) in enumerate(
        (
            (lambda ts: ts[3].update(id="../../ID_escape"), r"task #3: id '../../ID_escape' is not an integer"),
            (lambda ts: ts[2].update(data="frame"), r"task 102: 'data' is a str, not an object"),
            (lambda ts: ts[6]["data"].update(stamp_ns="soon"), r"task 106: data.stamp_ns 'soon' is not an integer"),
            (lambda ts: ts.append([1, 2]), r"export.json: not a Label Studio JSON export"),
        )
    ):
        root = tmp_path / f"root{n}"
        tasks = make_export(root)
        edit(tasks)
        export = root / "export.json"
        export.write_text(json.dumps(tasks))
        r = CliRunner().invoke(cli, ["annotate", "convert", str(export), "--out", str(tmp_path / "ds"), "--images-root", str(root)])  # fmt: skip
        assert r.exit_code in (1, 2) and "internal error" not in r.output, r.output
        last = r.output.strip().splitlines()[-1]
        assert last.startswith("Error: ") and __import__("re").search(message, last), last
        assert not (tmp_path / "ds").exists()
