"""Depth repair: every backend agrees with the literal formula; valid pixels are never touched; holes out of
reach stay 0 and are reported; the commands repair images, folders and sessions and evaluate quality."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from toolkit.cli.main import cli
from toolkit.config import RepairConfig
from toolkit.depthio import load_depth, save_depth_png
from toolkit.errors import UsageError
from toolkit.repair import repair_depth, repair_reference
from toolkit.repair_eval import metrics, nearest_fill, normalized_convolution


def _scene(seed: int = 0, h: int = 36, w: int = 44) -> tuple[np.ndarray, np.ndarray]:
    """Two planes (1 m left, 2.5 m right) with noise, random holes, a big hole and a dead top band."""
    rng = np.random.default_rng(seed)
    d = np.where(np.arange(w)[None, :] < w // 2, 1.0, 2.5) * np.ones((h, 1))
    d = (d + rng.normal(0, 0.004, (h, w))).astype(np.float32)
    guide = np.where(np.arange(w)[None, :] < w // 2, 60.0, 170.0) * np.ones((h, 1)) + rng.normal(0, 2, (h, w))
    d[rng.random((h, w)) < 0.2] = 0
    d[12:22, 16:30] = 0
    d[:3] = 0
    return d, guide.astype(np.float32)


CASES = [
    RepairConfig(range_ref="median"),
    RepairConfig(range_ref="guide"),
    RepairConfig(range_ref="none"),
    RepairConfig(range_ref="median", window_px=5, sigma_space_px=1.5, sigma_range=0.05),
    RepairConfig(range_ref="median", max_gap_px=16),
    RepairConfig(range_ref="none", crop_rows=4),
]


@pytest.mark.parametrize("cfg", CASES, ids=lambda c: f"{c.range_ref}-w{c.window_px}-gap{c.max_gap_px}-crop{c.crop_rows}")
@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_backends_match_the_reference_within_a_millimetre(cfg: RepairConfig, backend: str) -> None:
    d, g = _scene()
    guide = g if cfg.range_ref == "guide" else None
    ref = repair_reference(d, cfg, guide)
    got = repair_depth(d, dataclasses.replace(cfg, backend=backend, device="cpu"), guide)
    assert np.array_equal(got.filled, ref.filled)
    assert np.abs(got.depth - ref.depth).max() < 1e-3
    assert ref.filled.sum() > 100


def test_a_guide_far_from_every_neighbour_still_gets_the_exact_weighted_mean() -> None:
    """Where every neighbour's guide differs by more than the kernel's table reaches (9 sigmas),
    the numba kernel computes those tiny weights exactly instead of leaving the pixel unfilled."""
    d, g = _scene()
    g[20:36, 0:20] = 250.0  # far above the left plane's guide of about 60
    d[28, 9] = 0
    g[28, 9] = 0.0  # the hole's own guide: 250 away from every neighbour, 20 sigmas at sigma 12
    cfg = RepairConfig(range_ref="guide", sigma_guide=12.0)
    ref = repair_reference(d, cfg, g)
    got = repair_depth(d, cfg, g)
    assert ref.filled[28, 9] and got.filled[28, 9]
    assert abs(float(got.depth[28, 9]) - float(ref.depth[28, 9])) < 1e-3
    assert np.abs(got.depth - ref.depth).max() < 1e-3


def test_torch_batch_equals_frame_by_frame() -> None:
    frames = np.stack([_scene(s)[0] for s in range(3)])
    cfg = RepairConfig(range_ref="median", backend="torch", device="cpu")
    batch = repair_depth(frames, cfg).depth
    for k in range(3):
        assert np.abs(batch[k] - repair_reference(frames[k], cfg).depth).max() < 1e-3


def test_the_median_network_orders_the_lower_half_of_every_input() -> None:
    """The kernel's sorting network leaves the (n + 1) // 2 smallest values in order at the front,
    with ties and with the invalid marker (sorting last) among them: what the lower median of any
    m <= n valid samples needs."""
    from toolkit._repair_kernel import median_network

    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 9, 25, 36, 49):
        net = median_network(n)
        assert net.ndim == 2 and (net[:, 0] < net[:, 1]).all() and (net < n).all()
        for trial in range(300):
            v = rng.integers(0, 4, n).astype(np.float32) if trial % 2 else rng.random(n, dtype=np.float32)
            v[rng.random(n) < 0.3] = 3.0e38
            w = v.copy()
            for i, j in net:
                w[i], w[j] = min(w[i], w[j]), max(w[i], w[j])
            half = (n + 1) // 2
            assert np.array_equal(w[:half], np.sort(v)[:half]), (n, trial)


def test_a_hole_whose_lattice_holds_no_valid_pixel_uses_the_whole_window() -> None:
    """Valid depth only at even rows and columns: a hole at (even, odd) or (odd, even) finds nothing on
    its lattice of odd offsets and takes the lower median of its whole window, a hole at (odd, odd)
    the lattice's; both kinds share the kernel's groups of pixels."""
    rng = np.random.default_rng(5)
    h, w = 30, 34
    d = rng.uniform(1.0, 3.0, (h, w)).astype(np.float32)
    yy, xx = np.mgrid[:h, :w]
    d[(yy % 2 == 1) | (xx % 2 == 1)] = 0
    cfg = RepairConfig(range_ref="median", sigma_range=0.3)
    ref = repair_reference(d, cfg)
    got = repair_depth(d, cfg)
    assert np.array_equal(got.filled, ref.filled)
    assert got.filled[(yy % 2) != (xx % 2)].mean() > 0.9
    assert np.abs(got.depth - ref.depth).max() < 1e-3


def test_a_full_frame_agrees_between_the_numba_and_torch_backends() -> None:
    """A 512x424 frame: tens of thousands of holes, so the numba kernel runs many groups of pixels
    in every chunk, with a short last group."""
    d, _ = _scene(seed=4, h=424, w=512)
    for ref in ("median", "none"):
        cfg = RepairConfig(range_ref=ref)
        a = repair_depth(d, cfg)
        b = repair_depth(d, dataclasses.replace(cfg, backend="torch", device="cpu"))
        assert a.filled.sum() > 20000 and a.filled.sum() % 64
        assert np.array_equal(a.filled, b.filled)
        assert np.abs(a.depth - b.depth).max() < 1e-3


@pytest.mark.parametrize("backend", ["numba", "torch", "reference"])
def test_nan_infinite_and_negative_depths_are_invalid(backend: str) -> None:
    """Such values (a 32FC1 image marks missing depth with NaN) are filled like 0 and never spread."""
    d, _ = _scene()
    bad = d.copy()
    bad[5, 5], bad[6, 30], bad[25, 8], bad[30, 40] = np.nan, np.inf, -np.inf, -1.0
    clean = np.where(np.isfinite(bad) & (bad > 0), bad, 0).astype(np.float32)
    cfg = RepairConfig(range_ref="median", backend="torch" if backend == "torch" else "numba", device="cpu")
    run = repair_reference if backend == "reference" else repair_depth
    got, want = run(bad, cfg), run(clean, cfg)
    assert np.isfinite(got.depth).all()
    assert np.array_equal(got.depth, want.depth)
    assert got.filled[5, 5] and got.filled[30, 40]


def test_valid_pixels_are_untouched_and_out_of_reach_stays_zero() -> None:
    d, _ = _scene()
    d[:, :] = np.where(d > 0, d, 0)
    d[20:36, 0:20] = 0  # a hole 16 rows deep at the bottom-left corner
    res = repair_depth(d, RepairConfig(range_ref="median"))
    valid = d > 0
    assert np.array_equal(res.depth[valid], d[valid])
    assert not res.filled[valid].any()
    assert np.array_equal(res.filled | res.unfilled, ~valid)
    # One pass reaches 5 px from a valid pixel; the corner of the hole is farther and stays invalid.
    assert res.depth[35, 0] == 0 and res.unfilled[35, 0]
    more = repair_depth(d, RepairConfig(range_ref="median", max_gap_px=40))
    assert more.depth[35, 0] > 0
    assert more.unfilled.sum() < res.unfilled.sum()


def test_median_reference_fills_from_one_side_of_an_edge() -> None:
    d, _ = _scene()
    med = repair_depth(d, RepairConfig(range_ref="median", sigma_range=0.05)).depth
    plain = repair_depth(d, RepairConfig(range_ref="none")).depth
    edge = (slice(12, 22), slice(21, 23))  # hole pixels right at the 1 m / 2.5 m edge
    # The spatial mean puts points between the two surfaces; the median-referenced fill does not.
    between = lambda z: ((z > 1.15) & (z < 2.35)).mean()  # noqa: E731
    assert between(med[edge]) < between(plain[edge])
    assert between(med[edge]) < 0.2


def test_guide_is_required_and_checked() -> None:
    d, g = _scene()
    with pytest.raises(Exception, match="needs a guide"):
        repair_depth(d, RepairConfig(range_ref="guide"))
    with pytest.raises(Exception, match="guide shape"):
        repair_depth(d, RepairConfig(range_ref="guide"), g[:-1])


def test_baselines_and_metrics() -> None:
    d, _ = _scene()
    truth = np.where(np.arange(d.shape[1])[None, :] < d.shape[1] // 2, 1.0, 2.5) * np.ones((d.shape[0], 1))
    score = d == 0
    near = nearest_fill(d)
    assert (near[score] > 0).all()
    nc = normalized_convolution(d)
    ours = repair_depth(d, RepairConfig(range_ref="none")).depth
    assert np.abs(nc - ours).max() < 1e-4  # the OpenCV two-blur form equals our spatial-only fill
    m = metrics(ours, truth.astype(np.float32), score)
    assert 0.9 < m["filled"] <= 1
    assert m["rmse_m"] >= m["mae_m"] > 0
    exact = metrics(truth.astype(np.float32), truth.astype(np.float32), score)
    assert exact["rmse_m"] == 0 and exact["delta_1.25"] == 1.0


def test_depth_io_round_trip_and_scales(tmp_path: Path) -> None:
    d, _ = _scene()
    p = tmp_path / "d.png"
    save_depth_png(p, d)
    back = load_depth(p)
    assert np.abs(back - d).max() <= 0.0005 + 1e-6
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(tmp_path / "tum.png"), (raw.astype(np.uint32) * 5).astype(np.uint16))
    assert np.abs(load_depth(tmp_path / "tum.png", 5000.0) - back).max() < 1e-6
    np.save(tmp_path / "m.npy", d)
    assert np.array_equal(load_depth(tmp_path / "m.npy"), d)
    (tmp_path / "bad.png").write_bytes(b"not an image")
    r = CliRunner().invoke(cli, ["repair", str(tmp_path / "bad.png"), str(tmp_path / "o.png")])
    assert r.exit_code == 2 and "bad.png: cannot read as an image" in r.output
    # issue 16: an empty or garbage .npy was an internal error; --depth-scale 0 was silently 1000, -5 made
    # every pixel invalid; --limit 0 and -1 were taken
    (tmp_path / "empty.npy").write_bytes(b"")
    (tmp_path / "junk.npy").write_bytes(b"\x93NUMPY garbage" * 3)
    save_depth_png(tmp_path / "ok.png", d)
    for args, pattern in (
        (["empty.npy", "o.png"], "empty.npy: cannot read as a depth array"),
        (["junk.npy", "o.png"], "junk.npy: cannot read as a depth array"),
        (["ok.png", "o.png", "--depth-scale", "0"], "Invalid value for '--depth-scale'"),
        (["ok.png", "o.png", "--depth-scale", "-5"], "Invalid value for '--depth-scale'"),
        (["ok.png", "o.png", "--depth-scale", "nan"], "--depth-scale nan: must be a positive number"),
        ([".", "out", "--limit", "0"], "Invalid value for '--limit'"),
        ([".", "out", "--limit", "-1"], "Invalid value for '--limit'"),
    ):
        r = CliRunner().invoke(cli, ["repair", *[str(tmp_path / a) if k < 2 else a for k, a in enumerate(args)]])
        assert r.exit_code == 2 and "internal error" not in r.output and pattern in r.output, (args, r.output)
        assert "Traceback" not in r.output
    with pytest.raises(UsageError, match=r"--depth-scale 0\.0: must be a positive number"):
        load_depth(tmp_path / "ok.png", 0.0)


def test_cli_repairs_an_image_a_folder_and_a_session(tmp_path: Path) -> None:
    from toolkit.sim.session import KinectRig, SimSpec, simulate_session

    d, _ = _scene()
    src = tmp_path / "in"
    src.mkdir()
    for k in range(2):
        save_depth_png(src / f"f{k}.png", d)
    run = CliRunner().invoke
    r = run(cli, ["repair", str(src / "f0.png"), str(tmp_path / "one.png"), "--preview"])
    assert r.exit_code == 0, r.output
    assert (load_depth(tmp_path / "one.png") > 0).sum() > (d > 0).sum()
    assert (tmp_path / "one_preview.png").read_bytes()[:4] == b"\x89PNG"
    again = run(cli, ["repair", str(src / "f0.png"), str(tmp_path / "one.png")])
    assert again.exit_code == 2 and "already exists" in again.output
    r = run(cli, ["repair", str(src), str(tmp_path / "outdir"), "--range-ref", "none"])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in (tmp_path / "outdir").iterdir()) == ["f0.png", "f1.png"]
    bag = simulate_session(tmp_path / "s.bag", "ros1", SimSpec(frames=3, rig=KinectRig(color_size=(160, 90)))).session
    r = run(cli, ["repair", str(bag), str(tmp_path / "sess")])
    assert r.exit_code == 0, r.output
    outs = sorted((tmp_path / "sess").iterdir())
    assert len(outs) == 3
    rep = load_depth(outs[0])
    assert rep.shape == (424, 512)
    truth = json.loads((tmp_path / "s.bag.truth.json").read_text())
    assert outs[0].stem == str(truth["frames"][0]["depth_stamp_ns"])
    assert (rep == 0).mean() < truth["frames"][0]["invalid_depth_fraction"]
    g = run(cli, ["repair", str(src / "f0.png"), str(tmp_path / "g.png"), "--range-ref", "guide"])
    assert g.exit_code == 2 and "needs --guide" in g.output
    # Issue 16: frame.png and frame.npy both became frame.png (with --force: "wrote 2", one lost), and
    # --force onto a folder ended in IsADirectoryError.
    np.save(src / "f0.npy", d)
    r = run(cli, ["repair", str(src), str(tmp_path / "both"), "--force"])
    assert r.exit_code == 0 and "wrote 3 repaired depth images" in r.output, r.output
    assert sorted(p.name for p in (tmp_path / "both").iterdir()) == ["f0_npy.png", "f0_png.png", "f1.png"]
    r = run(cli, ["repair", str(src / "f0.png"), str(tmp_path / "both"), "--force"])
    assert r.exit_code == 2 and r.output.strip().splitlines()[-1].startswith(f"Error: {tmp_path / 'both'}: is a folder; give")


@pytest.mark.realdata
def test_eval_repair_reports_every_method_on_every_source(
    realdata: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("SEMMAP_REALDATA", str(realdata))
    out = tmp_path / "eval.json"
    r = CliRunner().invoke(cli, ["eval", "repair", "--out", str(out)])
    assert r.exit_code == 0, r.output
    rep = json.loads(out.read_text())
    assert set(rep["sources"]) == {"matterport", "masked_real", "simulated"}
    for src in rep["sources"].values():
        methods = src["methods"]
        assert {"bilateral_median", "bilateral_guide", "bilateral_none", "telea_r5", "navier_stokes_r5", "nearest"} <= set(
            methods
        )
        assert methods["telea_r5"]["own"]["filled"] > 0.99
        assert 0 < methods["bilateral_median"]["own"]["filled"] <= 1
        assert src["common_pixels"] > 1000
    mp = rep["sources"]["matterport"]["methods"]
    assert mp["bilateral_median"]["common"]["rmse_m"] < mp["telea_r5"]["common"]["rmse_m"]


def test_bench_repair_writes_json(tmp_path: Path) -> None:
    out = tmp_path / "b.json"
    r = CliRunner().invoke(cli, ["bench", "repair", "--batch", "2", "--min-seconds", "0.01", "--no-reference", "--out", str(out)])
    assert r.exit_code == 0, r.output
    data = json.loads(out.read_text())
    assert all(0.15 <= f <= 0.25 for f in data["invalid_fraction"])
    assert data["results"]["numba_median_batch1"]["frames_per_s"] > 0
    assert "torch_cpu_median" in data["results"]
