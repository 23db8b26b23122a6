from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from toolkit.errors import DecodeError
from toolkit.session import decode as dec
from toolkit.session.writer import SessionWriter


def _img(arr: np.ndarray, encoding: str, *, big: bool = False, pad: int = 0) -> SimpleNamespace:
    arr = np.ascontiguousarray(arr)
    if big:
        arr = arr.astype(arr.dtype.newbyteorder(">"))
    h, w = arr.shape[:2]
    row = arr.reshape(h, -1).view(np.uint8).reshape(h, -1)
    data = np.concatenate([row, np.full((h, pad), 7, np.uint8)], axis=1).ravel()
    return SimpleNamespace(encoding=encoding, height=h, width=w, step=row.shape[1] + pad, is_bigendian=int(big), data=data)


def test_16uc1_millimetres_to_metres_with_padding_and_big_endian() -> None:
    mm = np.array([[0, 1000, 4500], [65535, 2, 1234]], np.uint16)
    for big in (False, True):
        depth = dec.decode_depth(_img(mm, "16UC1", big=big, pad=3))
        assert depth.dtype == np.float32
        assert np.allclose(depth, mm.astype(np.float32) / 1000)
        assert depth[0, 0] == 0.0


def test_32fc1_nan_inf_negative_become_invalid() -> None:
    m = np.array([[np.nan, 1.5, -1.0, np.inf]], np.float32)
    assert dec.decode_depth(_img(m, "32FC1")).tolist() == [[0.0, 1.5, 0.0, 0.0]]


def test_mono16_and_tum_scale() -> None:
    v = np.array([[5000, 10000]], np.uint16)
    assert np.allclose(dec.decode_depth(_img(v, "mono16"), depth_unit_m=1 / 5000), [[1.0, 2.0]])


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8", "mono8"])
def test_color_encodings_come_out_rgb(encoding: str) -> None:
    rgb = np.zeros((2, 3, 3), np.uint8)
    rgb[0, 0] = (255, 0, 0)  # red
    rgb[1, 2] = (0, 0, 255)  # blue
    src = {
        "rgb8": rgb,
        "bgr8": rgb[..., ::-1],
        "rgba8": np.dstack([rgb, np.full((2, 3), 9, np.uint8)]),
        "bgra8": np.dstack([rgb[..., ::-1], np.full((2, 3), 9, np.uint8)]),
        "mono8": rgb[..., 0],
    }[encoding]
    out = dec.decode_color(_img(src, encoding, pad=2))
    assert out.shape == (2, 3, 3) and out.dtype == np.uint8
    if encoding == "mono8":
        assert out[0, 0].tolist() == [255, 255, 255] and out[1, 2].tolist() == [0, 0, 0]
    else:
        assert out[0, 0].tolist() == [255, 0, 0] and out[1, 2].tolist() == [0, 0, 255]


def test_bad_images_are_refused() -> None:
    with pytest.raises(DecodeError, match="unsupported image encoding 'yuv422'"):
        dec.decode_image_array(
            SimpleNamespace(encoding="yuv422", height=1, width=1, step=2, is_bigendian=0, data=np.zeros(2, np.uint8))
        )
    short = _img(np.zeros((4, 4), np.uint16), "16UC1")
    short.data = short.data[:10]
    with pytest.raises(DecodeError, match="10 data bytes, expected 4 rows of step 8"):
        dec.decode_depth(short)
    with pytest.raises(DecodeError, match="not a depth encoding"):
        dec.decode_depth(_img(np.zeros((1, 1, 3), np.uint8), "rgb8"))


def test_compressed_depth_and_color_round_trip(tmp_path) -> None:
    w = SessionWriter(tmp_path / "x.bag", "ros1")
    mm = np.arange(12, dtype=np.uint16).reshape(3, 4) * 300
    msg = w.compressed_depth(5, "cam", mm)
    assert dec.is_compressed_depth(msg)
    assert np.allclose(dec.decode_compressed_depth(msg), mm / 1000.0)
    rgb = np.random.default_rng(1).integers(0, 255, (8, 8, 3), dtype=np.uint8)
    assert np.array_equal(dec.decode_compressed_color(w.compressed_image(5, "cam", rgb, "png")), rgb)
    # JPEG decodes straight to RGB: the very pixels of a BGR decode with its channels swapped afterwards.
    import cv2

    smooth = cv2.GaussianBlur(np.random.default_rng(2).integers(0, 255, (48, 64, 3), dtype=np.uint8), (7, 7), 2)
    jpg = w.compressed_image(5, "cam", smooth, "jpeg")
    bgr = cv2.imdecode(np.asarray(jpg.data, np.uint8), cv2.IMREAD_COLOR)
    got = dec.decode_compressed_color(jpg)
    assert got.shape == (48, 64, 3) and np.array_equal(got, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    assert np.abs(got.astype(int) - smooth).mean() < 8  # and it is the image, in RGB order
    bad = SimpleNamespace(format="jpeg", data=np.frombuffer(b"not an image", np.uint8))
    with pytest.raises(DecodeError, match="does not decode"):
        dec.decode_compressed_color(bad)
    w.abort()
    assert not (tmp_path / "x.bag").exists()


def test_camera_info_ros1_and_ros2_field_names(tmp_path) -> None:
    from toolkit.records import CameraIntrinsics

    cam = CameraIntrinsics(512, 424, np.array([[365.0, 0, 256], [0, 366.0, 212], [0, 0, 1]]), np.zeros(5), "plumb_bob", "ir")
    for fmt, name in (("ros1", "a.bag"), ("ros2-sqlite3", "b")):
        w = SessionWriter(tmp_path / name, fmt)
        msg = w.camera_info(0, cam)
        assert hasattr(msg, "K" if fmt == "ros1" else "k")
        got = dec.decode_camera_info(msg)
        assert np.array_equal(got.K, cam.K) and (got.width, got.height, got.frame_id) == (512, 424, "ir")
        w.abort()


def test_png_16bit_is_what_opencv_reads() -> None:
    ok, buf = cv2.imencode(".png", np.array([[1, 2]], np.uint16))
    assert ok and cv2.imdecode(buf, cv2.IMREAD_UNCHANGED).dtype == np.uint16
