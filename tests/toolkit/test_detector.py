"""The detector model: Light_L's size and outputs, checkpoints, ONNX Runtime, post-processing, BN folding."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from toolkit.cli.main import cli
from toolkit.detector import build_model, load_checkpoint, model_stats, save_checkpoint
from toolkit.errors import InputError, UsageError


def test_light_l_has_the_papers_size_and_ssd300_maps() -> None:
    model = build_model(6, "light_l")
    st = model_stats(model)
    assert 1.2e6 <= st["params_base"] <= 1.8e6
    assert st["params_total"] < 4e6
    with torch.no_grad():
        feats = model.eval().backbone(torch.zeros(1, 3, 300, 300))
    assert [f.shape[-1] for f in feats.values()] == [38, 19, 10, 5, 3, 1]
    assert model.anchor_generator.num_anchors_per_location() == [4, 6, 6, 6, 4, 4]
    vgg = model_stats(build_model(6, "vgg16"))
    assert vgg["params_total"] > 8 * st["params_total"]
    assert vgg["gflops"] > 20 * st["gflops"]


def test_default_boxes_follow_the_source_maps_at_another_input_size() -> None:
    """At 300 px the boxes are SSD300's (steps 8 ... 300); at 268 px (the smallest input whose last
    map is still 1x1) their centres sit on each source map's own grid, spread over the whole image."""
    from toolkit.detector import default_boxes

    for size, first in ((300, 38), (268, 34)):
        model = build_model(3, "light_l", size).eval()
        model.anchor_generator.clip = False  # centres as placed, not moved by clipping at the border
        boxes = default_boxes(model, size)
        with torch.no_grad():
            feats = [f.shape[-1] for f in model.backbone(torch.zeros(1, 3, size, size)).values()]
        assert feats[0] == first and feats[-1] == 1
        n0 = first * first * 4  # four boxes per cell on the first map
        cx = torch.round((boxes[:n0, 0] + boxes[:n0, 2]) / 2, decimals=2).unique()
        assert len(cx) == first
        step = 8.0 if size == 300 else size / first
        assert float(cx.min()) == pytest.approx(0.5 * step, abs=0.01)
        assert float(cx.max()) == pytest.approx((first - 0.5) * step, abs=0.01)


def test_inference_returns_boxes_in_input_pixels() -> None:
    model = build_model(3, "light_l", score_thresh=0.0).eval()
    with torch.inference_mode():
        out = model([torch.rand(3, 180, 320)])[0]
    assert out["boxes"].shape[1] == 4
    assert (out["boxes"][:, 2] <= 320 + 1e-3).all() and (out["boxes"][:, 3] <= 180 + 1e-3).all()
    assert set(out["labels"].tolist()) <= {1, 2, 3}


def test_checkpoint_round_trip_and_mismatch(tmp_path: Path) -> None:
    model = build_model(6, "light_l")
    meta = {"classes": list("abcdef"), "input_size": 300, "base_net": "light_l"}
    save_checkpoint(tmp_path / "m.pt", model, meta)
    back, m2, _ = load_checkpoint(tmp_path / "m.pt")
    assert m2["classes"] == list("abcdef") and m2["semmap"]
    for (k, a), (_, b) in zip(model.state_dict().items(), back.state_dict().items(), strict=True):
        assert torch.equal(a, b), k
    torch.load(tmp_path / "m.pt", weights_only=True)  # loadable without unpickling code
    save_checkpoint(tmp_path / "bad.pt", model, {**meta, "classes": list("abc")})
    with pytest.raises(InputError, match="weights do not match a light_l model with 3 classes"):
        load_checkpoint(tmp_path / "bad.pt")
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(InputError, match=r"junk\.pt: not a loadable checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")


def test_damaged_checkpoints_are_refused_in_one_line(tmp_path: Path) -> None:
    """Metadata of the wrong type, a pickle of Python objects, weights changed after saving."""
    import pickle

    model = build_model(3, "light_l")
    meta = {"classes": ["a", "b", "c"], "input_size": 300, "base_net": "light_l"}
    for key, value, said in (
        ("classes", 3, "'classes' is 3"),
        ("classes", [1, 2, 3], "not a list of class names"),
        ("input_size", "300", "'input_size' is '300'"),
        ("base_net", 7, "'base_net' is 7"),
        ("input_size", 200, "Light_L's source maps need an input of 268 to 331 pixels"),
        ("input_size", 512, "Light_L's source maps need an input of 268 to 331 pixels"),
    ):
        save_checkpoint(tmp_path / "m.pt", model, {**meta, key: value})
        with pytest.raises(InputError, match=said):
            load_checkpoint(tmp_path / "m.pt")

    with (tmp_path / "evil.pt").open("wb") as f:  # an object that is not plain data: a pickle that would call code
        torch.save({"meta": meta, "state_dict": {}, "x": Path("/etc")}, f, pickle_module=pickle)
    with pytest.raises(InputError) as err:
        load_checkpoint(tmp_path / "evil.pt")
    assert "refused: it holds Python objects" in str(err.value) and "\n" not in str(err.value)

    save_checkpoint(tmp_path / "ok.pt", model, meta)
    load_checkpoint(tmp_path / "ok.pt")
    payload = torch.load(tmp_path / "ok.pt", weights_only=True)
    name = next(k for k, v in payload["state_dict"].items() if v.dtype == torch.float32 and v.numel() > 8)
    payload["state_dict"][name].view(-1)[3] += 1e-3  # one weight changed, the stored checksum kept
    torch.save(payload, tmp_path / "ok.pt")
    with pytest.raises(InputError, match="do not match their checksum"):
        load_checkpoint(tmp_path / "ok.pt")


def test_onnx_runtime_matches_torch_and_export_cli(tmp_path: Path) -> None:
    from toolkit.detector import Detector

    torch.manual_seed(0)
    model = build_model(6, "light_l")
    with torch.no_grad():  # spread the class scores so that no two candidates tie within float noise
        for m in model.head.classification_head.modules():
            if isinstance(m, torch.nn.Conv2d):
                m.weight.mul_(20.0)
    save_checkpoint(tmp_path / "m.pt", model, {"classes": list("abcdef"), "input_size": 300, "base_net": "light_l"})
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (270, 480, 3), dtype=np.uint8), rng.integers(0, 256, (424, 512, 3), dtype=np.uint8)]
    a = Detector(tmp_path / "m.pt", "cpu", 0.0, "torch").candidates(images)
    b = Detector(tmp_path / "m.pt", "cpu", 0.0, "onnxruntime").candidates(images)
    for (ba, la, sa), (bb, lb, sb) in zip(a, b, strict=True):
        assert len(ba) > 10  # random weights still give candidates above 0.01
        assert np.array_equal(la, lb)
        assert np.abs(ba - bb).max() < 1e-3
        assert np.abs(sa - sb).max() < 1e-4
    # Filtering candidates at the score threshold before NMS keeps exactly the boxes above it (the
    # model with unscaled random weights has unsaturated scores).
    save_checkpoint(
        tmp_path / "u.pt", build_model(6, "light_l"), {"classes": list("abcdef"), "input_size": 300, "base_net": "light_l"}
    )
    a = Detector(tmp_path / "u.pt", "cpu", 0.0, "torch").candidates(images)
    thr = min(float(np.median(sa)) for _, _, sa in a)
    assert thr < 0.99
    fast = Detector(tmp_path / "u.pt", "cpu", thr, "torch")(images)
    for (ba, la, sa), d in zip(a, fast, strict=True):
        keep = sa >= thr
        assert 0 < len(d) == int(keep.sum())
        assert np.allclose(d.boxes_xyxy, ba[keep], atol=1e-4) and np.array_equal(d.labels, la[keep] - 1)
    few = Detector(tmp_path / "m.pt", "cpu", 0.0, "torch", nms_iou=0.3, max_detections=5).candidates(images)
    assert all(len(bx) == 5 for bx, _, _ in few)
    r = CliRunner().invoke(cli, ["export", "--weights", str(tmp_path / "m.pt"), "--out", str(tmp_path / "x.onnx")])
    assert r.exit_code == 0, r.output
    import onnx

    meta = {p.key: p.value for p in onnx.load(str(tmp_path / "x.onnx")).metadata_props}
    assert json.loads(meta["semmap"])["classes"] == list("abcdef")
    # The export carries the default boxes, so a later process runs it without torch or the checkpoint.
    from toolkit.detector import default_boxes
    from toolkit.detector.inference import read_onnx_export

    export = read_onnx_export(tmp_path / "m.onnx")  # written next to m.pt by the ONNX Runtime detector
    assert export is not None and export[0]["input_size"] == 300
    assert np.array_equal(export[1], default_boxes(load_checkpoint(tmp_path / "m.pt")[0], 300).numpy())
    np.save(tmp_path / "images.npy", np.stack([im[:270, :480] for im in images]))
    code = (
        "import sys, numpy as np\n"
        "from toolkit.detector import Detector\n"
        f"d = Detector({str(tmp_path / 'm.pt')!r}, 'cpu', 0.0, 'onnxruntime')\n"
        f"out = d.candidates(list(np.load({str(tmp_path / 'images.npy')!r})))\n"
        f"np.savez({str(tmp_path / 'fresh.npz')!r}, *[a for c in out for a in c])\n"
        "print('loaded:', sorted(m for m in ('torch', 'torchvision', 'onnx') if m in sys.modules))\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=False)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "loaded: []" in run.stdout  # nor the onnx package (over a second): the session's metadata is read
    got = np.load(tmp_path / "fresh.npz")
    want = Detector(tmp_path / "m.pt", "cpu", 0.0, "onnxruntime").candidates([im[:270, :480] for im in images])
    assert np.array_equal(got["arr_0"], want[0][0]) and np.array_equal(got["arr_4"], want[1][1])
    # an export without the default boxes (an older semmap's) is written again
    bare = onnx.load(str(tmp_path / "m.onnx"))
    keep = [p for p in bare.metadata_props if p.key != "semmap_default_boxes"]
    del bare.metadata_props[:]
    bare.metadata_props.extend(keep)
    onnx.save(bare, str(tmp_path / "m.onnx"))
    assert read_onnx_export(tmp_path / "m.onnx") is None
    Detector(tmp_path / "m.pt", "cpu", 0.0, "onnxruntime")
    assert read_onnx_export(tmp_path / "m.onnx") is not None
    # and so is one cut short
    (tmp_path / "m.onnx").write_bytes((tmp_path / "m.onnx").read_bytes()[:5000])
    assert read_onnx_export(tmp_path / "m.onnx") is None
    assert len(Detector(tmp_path / "m.pt", "cpu", 0.0, "onnxruntime").candidates(images[:1])[0][0]) > 10
    # an export left without its checkpoint is not run: the checkpoint is what was asked for
    (tmp_path / "gone.onnx").write_bytes((tmp_path / "m.onnx").read_bytes())
    with pytest.raises(UsageError, match="no such checkpoint"):
        Detector(tmp_path / "gone.pt", "cpu", 0.0, "onnxruntime")
    with pytest.raises(UsageError, match="not a device"):
        Detector(tmp_path / "m.pt", "gpu", 0.0, "onnxruntime")
    assert Detector(tmp_path / "m.pt", "auto", 0.0, "onnxruntime").device == "cpu"


@pytest.mark.parametrize(("score", "topk"), [(0.01, 200), (0.2, 3)])
def test_postprocess_agrees_with_torchvision_ssd(score: float, topk: int) -> None:
    """Our post-processing decodes only the candidates above the threshold; torchvision's SSD decodes
    every anchor. Same boxes, labels and scores."""
    from toolkit.detector import default_boxes, postprocess

    torch.manual_seed(1)
    model = build_model(4, "light_l").eval()
    model.score_thresh, model.nms_thresh, model.topk_candidates, model.detections_per_img = score, 0.45, topk, 50
    logits = torch.randn(2, 8732, 5) * 3
    regs = torch.randn(2, 8732, 4)
    anchors = default_boxes(model, 300)
    ref = model.postprocess_detections({"cls_logits": logits, "bbox_regression": regs}, [anchors, anchors], [(300, 300)] * 2)
    ours = postprocess(logits.numpy(), regs.numpy(), anchors.numpy(), [(300, 300)] * 2, 300, score, 0.45, topk, 50)

    def rows(scores: np.ndarray, labels: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        a = np.concatenate([scores[:, None], labels[:, None].astype(np.float32), boxes], 1).round(3)
        return a[np.lexsort(a.T[::-1])]  # order-free: equal scores may come in either order

    for r, (b, lab, sc) in zip(ref, ours, strict=True):
        assert len(b) == len(r["boxes"]) > 5
        want = rows(r["scores"].numpy(), r["labels"].numpy(), r["boxes"].numpy())
        assert np.allclose(want, rows(sc, lab, b), atol=2e-3)


def test_batchnorm_folding_keeps_the_outputs() -> None:
    from toolkit.detector import SSDCore, fuse_batchnorm

    model = build_model(6, "light_l")
    with torch.no_grad():  # non-trivial running statistics
        model.train()
        for _ in range(3):
            model.backbone(torch.rand(4, 3, 300, 300))
    core = SSDCore(model).eval()
    x = torch.rand(2, 3, 300, 300)
    with torch.no_grad():
        ref = core(x)
        fused = fuse_batchnorm(SSDCore(model).eval())
        got = fused(x)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fused.modules())
    for a, b in zip(ref, got, strict=True):
        assert (a - b).abs().max() < 1e-3


def test_int8_export_keeps_the_first_convolutions_float_and_runs_like_an_export(tmp_path: Path) -> None:
    import onnx

    from toolkit.detector import Detector, preprocess
    from toolkit.detector.quantize import quantize_onnx

    torch.manual_seed(0)
    model = build_model(6, "light_l")
    save_checkpoint(tmp_path / "m.pt", model, {"classes": list("abcdef"), "input_size": 300, "base_net": "light_l"})
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (270, 480, 3), dtype=np.uint8) for _ in range(6)]
    q = quantize_onnx(tmp_path / "m.pt", tmp_path / "m.int8.onnx", images[:4])
    convs = [m for m in model.modules() if isinstance(m, torch.nn.Conv2d)]
    assert len(q.float_convolutions) == sum(c.in_channels < 16 for c in convs) == 2  # over 3 and 8 channels
    assert q.integer_convolutions == len(convs) - 2 and q.calibration_images == 4
    graph = onnx.load(str(q.path)).graph
    made_by = {out: node.op_type for node in graph.node for out in node.output}
    conv_nodes = [n for n in graph.node if n.op_type == "Conv"]
    assert len(conv_nodes) == len(convs)
    for node in conv_nodes:  # an integer convolution's weights and input come through DequantizeLinear
        integer = made_by.get(node.input[1]) == "DequantizeLinear" and made_by.get(node.input[0]) == "DequantizeLinear"
        assert integer == (node.name not in q.float_convolutions), node.name
    det8 = Detector(q.path, "cpu", 0.0, "onnxruntime")
    det32 = Detector(tmp_path / "m.pt", "cpu", 0.0, "onnxruntime")
    assert (det8.precision, det32.precision) == ("int8", "float32")
    assert det8.classes == list("abcdef") and np.array_equal(det8.anchors, det32.anchors)
    assert det8.meta["quantization"]["float_convolutions"] == list(q.float_convolutions)
    x = preprocess(images[4:], 300, det32.mean, det32.std)  # images the calibration did not see
    (l8, r8), (l32, r32) = det8.session.run(None, {"images": x}), det32.session.run(None, {"images": x})
    assert not np.allclose(l8, l32, atol=1e-5)  # integer arithmetic, not the float network
    assert np.corrcoef(l8.ravel(), l32.ravel())[0, 1] > 0.98 and np.corrcoef(r8.ravel(), r32.ravel())[0, 1] > 0.98
    assert len(det8.candidates(images[4:5])[0][0]) > 10
    # refusals, each in one line naming the file
    with pytest.raises(UsageError, match="runs with --runtime onnxruntime"):
        Detector(q.path, "cpu", 0.0, "torch")
    with pytest.raises(UsageError, match="calibration needs at least one image"):
        quantize_onnx(tmp_path / "m.pt", tmp_path / "none.onnx", [])
    assert not (tmp_path / "none.onnx").exists()
    bare = onnx.load(str(q.path))
    del bare.metadata_props[:]
    onnx.save(bare, str(tmp_path / "bare.onnx"))
    with pytest.raises(UsageError, match=r"bare\.onnx: not a semmap export"):
        Detector(tmp_path / "bare.onnx", "cpu", 0.0, "onnxruntime")
    (tmp_path / "cut.onnx").write_bytes(q.path.read_bytes()[:3000])
    with pytest.raises(UsageError, match=r"cut\.onnx: ONNX Runtime cannot load it"):
        Detector(tmp_path / "cut.onnx", "cpu", 0.0, "onnxruntime")
    with pytest.raises(UsageError, match=r"gone\.onnx: no such export"):
        Detector(tmp_path / "gone.onnx", "cpu", 0.0, "onnxruntime")
    # --runtime onnxruntime-int8 on a checkpoint runs <weights>.int8.onnx, made from these very weights
    own = Detector(tmp_path / "m.pt", "cpu", 0.0, "onnxruntime-int8")
    assert (own.runtime, own.precision) == ("onnxruntime", "int8")
    assert all(np.array_equal(a, b) for a, b in zip(own.candidates(images[4:5])[0], det8.candidates(images[4:5])[0], strict=True))
    with pytest.raises(UsageError, match=r"a float32 export; the onnxruntime-int8 runtime runs 8-bit ones"):
        Detector(tmp_path / "m.onnx", "cpu", 0.0, "onnxruntime-int8")  # the float export written above
    save_checkpoint(
        tmp_path / "m.pt", build_model(6, "light_l"), {"classes": list("abcdef"), "input_size": 300, "base_net": "light_l"}
    )
    with pytest.raises(
        UsageError, match=r"m\.int8\.onnx: made from another checkpoint than .*m\.pt; make it again with: semmap export"
    ):
        Detector(tmp_path / "m.pt", "cpu", 0.0, "onnxruntime-int8")
    q.path.unlink()
    with pytest.raises(UsageError, match=r"m\.int8\.onnx: no 8-bit export of .*m\.pt; make one with: semmap export --weights"):
        Detector(tmp_path / "m.pt", "cpu", 0.0, "onnxruntime-int8")


def test_the_bundled_8bit_export_is_made_from_the_bundled_weights() -> None:
    import hashlib

    from toolkit.detector import BUNDLED_WEIGHTS, Detector

    det = Detector(None, "cpu", 0.5, "onnxruntime-int8")  # refused if made from other weights
    quant = det.meta["quantization"]
    assert det.precision == "int8" and quant["checkpoint_sha256"] == hashlib.sha256(BUNDLED_WEIGHTS.read_bytes()).hexdigest()
    assert quant["calibration_images"] == 200 and len(quant["float_convolutions"]) == 2
    assert det.classes == Detector(BUNDLED_WEIGHTS, "cpu", 0.5, "torch").classes


def test_preprocess_is_the_plain_normalisation() -> None:
    """The per-plane normalisation gives the same floats as the one-line formula."""
    import cv2

    from toolkit.detector import IMAGE_MEAN, IMAGE_STD, preprocess

    rng = np.random.default_rng(3)
    images = [rng.integers(0, 256, (90, 160, 3), dtype=np.uint8), rng.integers(0, 256, (540, 960, 3), dtype=np.uint8)]
    got = preprocess(images, 300, IMAGE_MEAN, IMAGE_STD)
    m, sd = np.float32(255.0) * np.array(IMAGE_MEAN, np.float32), np.float32(255.0) * np.array(IMAGE_STD, np.float32)
    for k, im in enumerate(images):
        r = cv2.resize(im, (300, 300), interpolation=cv2.INTER_LINEAR).astype(np.float32)
        assert np.array_equal(got[k], ((r - m) / sd).transpose(2, 0, 1))


def test_flip_tta_merges_the_mirror_images_boxes_flipped_back(tmp_path: Path) -> None:
    from toolkit.detector import Detector
    from toolkit.geometry import iou_matrix

    torch.manual_seed(0)
    model = build_model(6, "light_l")
    with torch.no_grad():  # spread the class scores a little, so that some boxes pass the threshold
        for m in model.head.classification_head.modules():
            if isinstance(m, torch.nn.Conv2d):
                m.weight.mul_(4.0)
    save_checkpoint(tmp_path / "m.pt", model, {"classes": list("abcdef"), "input_size": 300, "base_net": "light_l"})
    im = np.random.default_rng(5).integers(0, 256, (270, 480, 3), dtype=np.uint8)
    mirror = np.ascontiguousarray(im[:, ::-1])

    def flip(boxes: np.ndarray) -> np.ndarray:
        return np.stack([480 - boxes[:, 2], boxes[:, 1], 480 - boxes[:, 0], boxes[:, 3]], 1)

    plain = Detector(tmp_path / "m.pt", "cpu", 0.995, "torch", max_detections=1000)
    tta = Detector(tmp_path / "m.pt", "cpu", 0.995, "torch", max_detections=1000, flip_tta=True)
    a, b = tta([im])[0], tta([mirror])[0]
    p0, p1 = plain([im])[0], plain([mirror])[0]
    assert 3 < len(p0) < len(a) < 300
    # the image's and the mirror's are mirror images of each other: each box has its twin
    twins = flip(b.boxes_xyxy)
    for box, lab, sc in zip(a.boxes_xyxy, a.labels, a.scores, strict=True):
        near = (b.labels == lab) & (np.abs(b.scores - sc) < 1e-4) & (np.abs(twins - box).max(1) < 0.05)
        assert near.any()
    assert len(a) == len(b)
    # every box of the plain pass, and of the mirror's flipped back, is kept or lies under a kept box of its class
    for boxes, labels in ((p0.boxes_xyxy, p0.labels), (flip(p1.boxes_xyxy), p1.labels)):
        for box, lab in zip(boxes, labels, strict=True):
            same = a.boxes_xyxy[a.labels == lab]
            assert len(same) and iou_matrix(box[None], same).max() > 0.45 - 1e-6
