"""Label Studio formats: rectangles in percent <-> pixel boxes, labelling configs, key kinds, image URLs."""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest

from annotate.client import LabelStudioClient, key_kind
from annotate.errors import LabelStudioAuthError
from annotate.lsformat import (
    LabelConfig,
    image_url_kind,
    local_files_path,
    local_files_url,
    parse_label_config,
    percent_to_xyxy,
    prediction_result,
    rectangles_of,
    xyxy_to_percent,
)
from annotate.manifest import frame_key
from annotate.push import task_frame_key
from toolkit.errors import UsageError
from toolkit.records import Detections


def test_percent_box_round_trip_on_a_non_square_image() -> None:
    box = np.array([32.0, 18.0, 160.5, 90.25])
    v = xyxy_to_percent(box, 320, 180)
    assert v == pytest.approx({"x": 10.0, "y": 10.0, "width": 40.15625, "height": 40.138888, "rotation": 0.0}, rel=1e-6)
    np.testing.assert_allclose(percent_to_xyxy(v, 320, 180), box, atol=1e-9)


def test_percent_box_is_clipped_to_the_image() -> None:
    np.testing.assert_allclose(percent_to_xyxy({"x": 90, "y": -5, "width": 20, "height": 10}, 200, 100), [180, 0, 200, 5])


def test_rotated_rectangle_becomes_the_box_around_its_corners_in_pixels() -> None:
    # 90 degrees clockwise about the top-left corner (100, 50): a 40x20 px box turns into 20 wide, 40 high, left of x=100.
    v = {"x": 50.0, "y": 25.0, "width": 20.0, "height": 10.0, "rotation": 90.0}  # image 200x200: 40x20 px
    np.testing.assert_allclose(percent_to_xyxy(v, 200, 200), [80, 50, 100, 90], atol=1e-9)
    # the same percent box on a 400x100 image is 80x10 px; rotated 90 degrees: 10 wide, 80 high (clipped at the bottom)
    np.testing.assert_allclose(percent_to_xyxy(v, 400, 100), [190, 25, 200, 100], atol=1e-9)


def test_label_config_xml_parses_back_with_its_names() -> None:
    cfg = LabelConfig(("sofa", "tv & monitor", 'desk "big"'))
    back = parse_label_config(cfg.xml())
    assert back == cfg
    custom = parse_label_config(
        '<View><Image name="img" value="$photo"/><RectangleLabels name="boxes" toName="img">'
        '<Label value="chair"/></RectangleLabels></View>'
    )
    assert (custom.from_name, custom.to_name, custom.data_key, custom.labels) == ("boxes", "img", "photo", ("chair",))


def test_label_config_without_rectangles_is_refused() -> None:
    with pytest.raises(UsageError, match="has no RectangleLabels control"):
        parse_label_config('<View><Image name="i" value="$image"/><Choices name="c" toName="i"/></View>', "project x")
    with pytest.raises(UsageError, match="not XML"):
        parse_label_config("<View>", "project x")


def test_prediction_result_is_percent_with_scores_and_refuses_unknown_classes() -> None:
    cfg = LabelConfig(("sofa", "chair"))
    d = Detections(
        np.array([[0, 0, 32, 18], [160, 90, 320, 180]], np.float32),
        np.array([1, 0]),
        np.array([0.9, 0.25], np.float32),
        np.zeros(2, bool),
        ("sofa", "chair"),
    )
    res = prediction_result(d, cfg, 320, 180)
    assert [r["value"]["rectanglelabels"] for r in res] == [["chair"], ["sofa"]]
    assert res[1]["value"]["x"] == pytest.approx(50.0) and res[1]["value"]["height"] == pytest.approx(50.0)
    assert [r["score"] for r in res] == [0.9, 0.25]
    assert {r["original_width"] for r in res} == {320} and all(r["type"] == "rectanglelabels" for r in res)
    got = rectangles_of(res, 320, 180)
    assert [n for n, _ in got] == ["chair", "sofa"]
    np.testing.assert_allclose(got[1][1], [160, 90, 320, 180], atol=1e-3)
    with pytest.raises(UsageError, match="'chair' is not a label"):
        prediction_result(d, LabelConfig(("sofa",)), 320, 180)


def _jwt(payload: dict[str, object]) -> str:
    def enc(d: dict[str, object]) -> str:
        return base64.urlsafe_b64encode(json.dumps(d).encode()).decode().rstrip("=")

    return f"{enc({'alg': 'HS256', 'typ': 'JWT'})}.{enc(payload)}.signature"


def test_key_kinds_and_the_key_never_in_repr() -> None:
    pat = _jwt({"token_type": "refresh", "user_id": "1"})
    assert key_kind(pat) == "personal"
    assert key_kind(_jwt({"token_type": "access"})) == "legacy"
    assert key_kind("0123456789abcdef0123456789abcdef01234567") == "legacy"
    c = LabelStudioClient("http://127.0.0.1:9", pat)
    assert pat not in repr(c) and "personal" in repr(c)
    with pytest.raises(LabelStudioAuthError, match="no API key: give a personal access token"):
        LabelStudioClient("http://127.0.0.1:9", "  ")
    with pytest.raises(UsageError, match="not an http"):
        LabelStudioClient("127.0.0.1:8080", "k")


def test_local_files_urls_and_task_keys() -> None:
    url = local_files_url("frames dir/images/a+b.jpg")
    assert url == "/data/local-files/?d=frames%20dir/images/a%2Bb.jpg"
    assert local_files_path(url) == "frames dir/images/a+b.jpg"
    assert local_files_path("/data/upload/3/abc.jpg") is None
    assert [image_url_kind(u) for u in (url, "/data/upload/3/x.jpg", "https://x.org/a.jpg", "a/b.jpg")] == [
        "local-files",
        "upload",
        "http",
        "path",
    ]
    assert frame_key("runs/lab 2.bag", 17) == "lab_2-17"
    assert task_frame_key({"data": {"image": "/data/upload/3/5f6279cd-sim-12.jpg"}}) == "sim-12"
    assert task_frame_key({"data": {"image": url, "frame": "k"}}) == "k"
    assert task_frame_key({"data": {"image": "/data/local-files/?d=f/sim-5.jpg"}}) == "sim-5"
