"""Training and evaluation of the detector: the evaluator against pycocotools, dataset reading, train/resume/eval from the CLI."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from toolkit.cli.main import cli
from toolkit.errors import UsageError
from training.data import load_split
from training.evaluate import DetectionSet, coco_map, iou_matrix, pr_curve, voc_ap


def _random_set(seed: int, n_img: int = 25, n_cls: int = 3) -> DetectionSet:
    rng = np.random.default_rng(seed)
    gts, dets = [], []
    for _ in range(n_img):
        g = rng.integers(0, 6)
        xy = rng.uniform(0, 400, (g, 2))
        wh = rng.uniform(10, 150, (g, 2))
        gb = np.concatenate([xy, xy + wh], 1)
        gl = rng.integers(1, n_cls + 1, g)
        db, dl, ds = [], [], []
        for b, lab in zip(gb, gl, strict=True):
            if rng.random() < 0.8:  # detected, with jitter
                db.append(b + rng.normal(0, 0.08, 4) * np.r_[wh[0], wh[0]].mean())
                dl.append(lab if rng.random() < 0.9 else rng.integers(1, n_cls + 1))
                ds.append(rng.uniform(0.3, 1.0))
        for _ in range(rng.integers(0, 4)):  # false positives
            p = rng.uniform(0, 400, 2)
            db.append(np.r_[p, p + rng.uniform(10, 100, 2)])
            dl.append(rng.integers(1, n_cls + 1))
            ds.append(rng.uniform(0.0, 0.7))
        gts.append((gb.reshape(-1, 4), gl, np.zeros(g, bool)))
        dets.append((np.array(db).reshape(-1, 4), np.array(dl, int), np.array(ds)))
    return DetectionSet(gts, dets)


def _pycocotools(ds: DetectionSet, n_cls: int) -> np.ndarray:
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    images, anns, res = [], [], []
    for i, ((gb, gl, _), (db, dl, dsc)) in enumerate(zip(ds.gt, ds.det, strict=True), 1):
        images.append({"id": i, "width": 600, "height": 600})
        for b, lab in zip(gb, gl, strict=True):
            w, h = b[2] - b[0], b[3] - b[1]
            anns.append(
                {
                    "id": len(anns) + 1,
                    "image_id": i,
                    "category_id": int(lab),
                    "bbox": [b[0], b[1], w, h],
                    "area": w * h,
                    "iscrowd": 0,
                }
            )
        for b, lab, s in zip(db, dl, dsc, strict=True):
            res.append(
                {"image_id": i, "category_id": int(lab), "bbox": [b[0], b[1], b[2] - b[0], b[3] - b[1]], "score": float(s)}
            )
    gt = COCO()
    gt.dataset = {"images": images, "annotations": anns, "categories": [{"id": k} for k in range(1, n_cls + 1)]}
    with contextlib.redirect_stdout(io.StringIO()):
        gt.createIndex()
        dt = gt.loadRes(res)
        ev = COCOeval(gt, dt, "bbox")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return ev.stats


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_coco_map_agrees_with_pycocotools(seed: int) -> None:
    ds = _random_set(seed)
    ours = coco_map(ds, [1, 2, 3])
    ref = _pycocotools(ds, 3)
    assert abs(ours["map"] - ref[0]) < 1e-3
    assert abs(ours["ap50"] - ref[1]) < 1e-3
    assert abs(ours["ap75"] - ref[2]) < 1e-3
    assert 0.05 < ours["map"] < 0.95  # a non-trivial case


def test_voc_ap_by_hand() -> None:
    g = np.array([[0, 0, 10, 10], [20, 20, 30, 30], [40, 40, 50, 50.0]])
    d = np.array([[0, 0, 10, 10], [50, 50, 60, 60], [20, 20, 30, 31.0], [40, 40, 50, 50.0]])
    ds = DetectionSet(
        [(g, np.ones(3, int), np.array([False, False, True]))], [(d, np.ones(4, int), np.array([0.9, 0.8, 0.7, 0.6]))]
    )
    rec, prec, npos = pr_curve(ds, 1)
    assert npos == 2  # the difficult box does not count
    # Order: TP, FP, TP, (difficult match: ignored) -> recall 0.5, 0.5, 1; precision 1, 0.5, 2/3.
    assert np.allclose(rec, [0.5, 0.5, 1.0, 1.0]) and np.allclose(prec[:3], [1.0, 0.5, 2 / 3])
    assert voc_ap(rec, prec) == pytest.approx(0.5 * 1.0 + 0.5 * 2 / 3)
    assert voc_ap(rec, prec, use_07=True) == pytest.approx((6 * 1.0 + 5 * 2 / 3) / 11)
    assert iou_matrix(g[:1], d[2:3])[0, 0] == 0.0


def test_dataset_reader_reads_coco_and_voc_alike(tmp_path: Path) -> None:
    from toolkit.sim.dataset import DatasetSpec, simulate_dataset

    root = simulate_dataset(tmp_path / "ds", DatasetSpec(images=9, per_world=3, size=(160, 90))).root
    classes, coco, fp = load_split(root, "train")
    import shutil

    shutil.rmtree(root / "coco")  # now only the VOC layout is left
    classes_v, voc, fp_v = load_split(root, "train")
    assert classes == classes_v
    assert fp != fp_v
    assert [s.image.name for s in coco] == [s.image.name for s in voc]
    for a, b in zip(coco, voc, strict=True):
        assert np.array_equal(a.labels, b.labels)
        assert np.abs(a.boxes - b.boxes).max() <= 1.0  # VOC stores whole pixels
        assert np.array_equal(a.difficult, b.difficult)
    with pytest.raises(UsageError, match="neither COCO"):
        load_split(tmp_path, "train")


def test_train_resume_and_eval_from_the_cli(tmp_path: Path) -> None:
    from toolkit.sim.dataset import DatasetSpec, simulate_dataset

    root = simulate_dataset(tmp_path / "ds", DatasetSpec(images=12, per_world=4, size=(160, 90))).root
    run = CliRunner().invoke
    base = ["train", "--data", str(root), "--out", str(tmp_path / "run"), "--batch", "4", "--workers", "0", "--warmup-iters", "2"]
    r = run(cli, [*base, "--epochs", "1"])
    assert r.exit_code == 0, r.output
    again = run(cli, [*base, "--epochs", "1"])
    assert again.exit_code == 2 and "--resume" in again.output
    r = run(cli, [*base, "--epochs", "2", "--resume"])
    assert r.exit_code == 0, r.output
    rows = (tmp_path / "run" / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 3 and rows[0].startswith("epoch,")
    assert [int(x.split(",")[0]) for x in rows[1:]] == [1, 2]
    r = run(
        cli, ["eval", "detect", "--weights", str(tmp_path / "run" / "last.pt"), "--data", str(root), "--split", "test", "--json"]
    )
    assert r.exit_code == 0, r.output
    rep = json.loads(r.output)
    assert set(rep["per_class"]) == {"sofa", "chair", "desk", "cabinet", "bed", "tv"}
    assert 0.0 <= rep["voc_map"] <= 1.0 and rep["flip_tta"] is False
    r = run(
        cli,
        [
            "eval",
            "detect",
            "--weights",
            str(tmp_path / "run" / "last.pt"),
            "--data",
            str(root),
            "--split",
            "test",
            "--json",
            "--flip-tta",
        ],
    )
    flipped = json.loads(r.output)
    assert r.exit_code == 0 and flipped["flip_tta"] is True and flipped["images"] == rep["images"]
    for name in ("losses.png", "pr_val.png", "confusion_val.png"):
        assert (tmp_path / "run" / "plots" / name).read_bytes()[:4] == b"\x89PNG"
    weights = str(tmp_path / "run" / "best.pt")
    pics = tmp_path / "pics"
    r = run(
        cli,
        [
            "eval",
            "detect",
            "--weights",
            weights,
            "--data",
            str(root),
            "--plots",
            str(pics),
            "--draw",
            str(pics / "d.png"),
            "--score",
            "0.05",
        ],
    )
    assert r.exit_code == 0, r.output
    assert "VOC mAP@0.5" in r.output
    assert sorted(p.name for p in pics.iterdir()) == ["confusion_test.png", "d.png", "pr_test.png"]
    r = run(
        cli, ["eval", "detect", "--weights", weights, "--images", str(root / "JPEGImages"), "--draw", str(tmp_path / "u.png")]
    )
    assert r.exit_code == 0, r.output
    assert (tmp_path / "u.png").exists()
    both = run(cli, ["eval", "detect", "--weights", weights, "--data", str(root), "--images", str(root)])
    assert both.exit_code == 2 and "exactly one of --data" in both.output


def test_confusion_counts() -> None:
    from training.plots import confusion

    g = np.array([[0, 0, 10, 10], [20, 20, 30, 30.0]])
    d = np.array([[0, 0, 10, 10], [50, 50, 60, 60.0]])
    ds = DetectionSet([(g, np.array([1, 2]), np.zeros(2, bool))], [(d, np.array([2, 1]), np.array([0.9, 0.8]))])
    m = confusion(ds, 2)
    assert m[0, 1] == 1  # a class-1 object detected as class 2
    assert m[2, 0] == 1  # a false positive of class 1 on background
    assert m[1, 2] == 1  # the class-2 object was missed
    assert m.sum() == 3


def test_bench_detect_times_a_checkpoint_at_its_own_input_size(tmp_path: Path) -> None:
    from toolkit.detector import build_model, save_checkpoint
    from training.bench import bench_detect

    meta = {"classes": ["sofa", "chair", "desk", "cabinet", "bed", "tv"], "input_size": 268, "base_net": "light_l"}
    save_checkpoint(tmp_path / "s268.pt", build_model(6, "light_l", 268), meta)
    small = bench_detect(tmp_path / "s268.pt", batch=1, min_s=0.01, vgg=False, rounds=3)
    full = bench_detect(None, batch=1, min_s=0.01, vgg=False)
    a, b = small["models"]["light_l"], full["models"]["light_l"]
    assert a["input_size"] == 268 and b["input_size"] == 300
    assert "268x268" in small["input"] and "300x300" in full["input"]
    # Convolution work scales with the input's area (the last maps are 1x1 at both sizes).
    assert a["gflops"] / b["gflops"] == pytest.approx((268 / 300) ** 2, rel=0.03)
    assert a["semmap_onnxruntime_cpu_batch1_fps"] > 0 and a["semmap_onnxruntime_int8_cpu_batch1_fps"] > 0
    assert any(name.startswith("Light_L ONNX Runtime (8-bit export)") for name in full["goals"])
    # three interleaved rounds: each figure is the median of its rounds, listed beside it
    for key in ("semmap_torch_cpu_batch1_fps", "semmap_onnxruntime_int8_cpu_batch1_fps"):
        values = a[f"{key}_rounds"]
        assert len(values) == 3 and a[key] == sorted(values)[1]
    assert "semmap_torch_cpu_batch1_fps_rounds" not in b  # one round: no list


def _sample(labels: list[int], difficult: list[bool] | None = None) -> object:
    from training.data import Sample

    n = len(labels)
    return Sample(
        Path("x.jpg"),
        np.zeros((n, 4), np.float32),
        np.array(labels, np.int64),
        np.array(difficult or [False] * n, bool),
        10,
        10,
    )


def test_repeat_factors_follow_the_lvis_rule() -> None:
    from training.data import repeat_factors

    # class 1 in 8 of 10 images, class 2 in 1 (and once only as difficult), class 3 in none
    samples = [_sample([1]) for _ in range(7)] + [_sample([1, 2]), _sample([2], [True]), _sample([])]
    factors, share, per_class = repeat_factors(samples, 3, 0.4)  # type: ignore[arg-type]
    np.testing.assert_allclose(share, [0.8, 0.1, 0.0])
    np.testing.assert_allclose(per_class, [1.0, 2.0, 1.0])  # sqrt(0.4 / 0.1) = 2; a common class never goes below 1
    np.testing.assert_allclose(factors, [1.0] * 7 + [2.0, 1.0, 1.0])  # the difficult-only and empty images stay at 1
    off, _, flat = repeat_factors(samples, 3, 0.0)  # type: ignore[arg-type]
    assert (off == 1).all() and (flat == 1).all()


def test_repeat_factor_sampler_repeats_rare_images_on_average_and_is_seeded() -> None:
    import torch

    from training.data import RepeatFactorSampler

    factors = np.array([1.0, 1.0, 2.5, 1.0])
    draws = []
    for seed in (0, 0, 1):
        s = RepeatFactorSampler(factors, torch.Generator().manual_seed(seed))
        epochs = []
        for _ in range(400):
            n = len(s)
            order = list(iter(s))
            assert len(order) == n  # the length asked first is the epoch that follows
            epochs.append(order)
        draws.append(epochs)
    assert draws[0] == draws[1] and draws[0] != draws[2]
    counts = np.array([[e.count(i) for i in range(4)] for e in draws[0]])
    assert set(counts[:, 0]) == {1} and set(counts[:, 2]) == {2, 3}  # floor 2, plus one more half of the time
    assert abs(counts[:, 2].mean() - 2.5) < 0.1


def test_train_with_repeat_factor_sampling_from_the_cli(tmp_path: Path) -> None:
    from toolkit.sim.dataset import DatasetSpec, simulate_dataset

    root = simulate_dataset(tmp_path / "ds", DatasetSpec(images=8, per_world=4, size=(160, 90))).root
    args = ["train", "--data", str(root), "--out", str(tmp_path / "run"), "--batch", "4", "--workers", "0"]
    r = CliRunner().invoke(cli, [*args, "--warmup-iters", "2", "--epochs", "1", "--repeat-threshold", "0.9"])
    assert r.exit_code == 0, r.output
    assert "repeat-factor sampling (threshold 0.9)" in r.output
    meta = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert meta["epochs"] == 1
    import torch

    ckpt = torch.load(tmp_path / "run" / "last.pt", weights_only=True)
    assert ckpt["meta"]["spec"]["repeat_threshold"] == 0.9


def test_training_in_a_log_prints_plain_progress_lines(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Not on a terminal (a log file, CI), an epoch shows as plain lines, not tqdm's carriage returns."""
    import training.train as tr
    from toolkit.sim.dataset import DatasetSpec, simulate_dataset

    monkeypatch.setattr(tr, "_LINE_EVERY_S", 0.0)
    root = simulate_dataset(tmp_path / "ds", DatasetSpec(images=20, per_world=4, size=(160, 90))).root
    args = ["train", "--data", str(root), "--out", str(tmp_path / "run"), "--batch", "2", "--workers", "0"]
    r = CliRunner().invoke(cli, [*args, "--warmup-iters", "2", "--epochs", "1"])
    assert r.exit_code == 0, r.output
    lines = [ln for ln in r.output.splitlines() if ln.startswith("epoch 1/1: batch ")]
    assert len(lines) >= 2 and lines[0].startswith("epoch 1/1: batch 1/") and "loss " in lines[0]
    assert "\r" not in r.output and "batch/s" not in r.output


def test_export_int8_calibrates_on_a_dataset_split(tmp_path: Path) -> None:
    import onnx

    from toolkit.detector import build_model, save_checkpoint
    from toolkit.sim.dataset import DatasetSpec, simulate_dataset

    root = simulate_dataset(tmp_path / "ds", DatasetSpec(images=12, per_world=4, size=(160, 90))).root
    classes, samples, _ = load_split(root, "train")
    save_checkpoint(
        tmp_path / "m.pt", build_model(len(classes), "light_l"), {"classes": classes, "input_size": 300, "base_net": "light_l"}
    )
    run = CliRunner().invoke
    args = ["export", "--weights", str(tmp_path / "m.pt"), "--int8", "--calibration", str(root), "--calibration-split", "train"]
    r = run(cli, [*args, "--calibration-images", "3"])
    assert r.exit_code == 0, r.output
    assert f"calibrated on 3 train images of {root}" in r.output and "float: 2 convolutions" in r.output
    meta = {p.key: p.value for p in onnx.load(str(tmp_path / "m.int8.onnx")).metadata_props}
    info = json.loads(meta["semmap"])
    assert info["precision"] == "int8" and info["quantization"]["calibration_images"] == 3 < len(samples)
    assert info["classes"] == classes
    # the bad asks, each refused in one line with exit code 2 and nothing written
    r = run(cli, [*args[:4], "--int8", "--out", str(tmp_path / "x.onnx")])
    assert r.exit_code == 2 and "--int8 needs --calibration" in r.output
    r = run(cli, [*args[:3], "--calibration", str(root), "--out", str(tmp_path / "x.onnx")])
    assert r.exit_code == 2 and "--calibration calibrates --int8" in r.output
    r = run(cli, [*args[:-1], "nosuch", "--out", str(tmp_path / "x.onnx")])
    assert r.exit_code == 2 and "nosuch" in r.output
    assert not (tmp_path / "x.onnx").exists()
