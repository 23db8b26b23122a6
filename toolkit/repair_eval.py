"""Depth repair quality against baselines (the speed benchmark is :mod:`toolkit.bench.repair`).

Quality (``semmap eval repair``) is scored on three sources, every method in the same run:

- ``matterport``: real structured-light depth with holes against depth rendered from the
  reconstructed mesh (``$SEMMAP_REALDATA/depth/matterport_depthcompletion_samples``, 0.25 mm units);
  scored on pixels invalid in the raw depth and valid in the mesh depth;
- ``masked_real``: real frames (TUM, slambook, Open3D) with valid pixels hidden under hole-shaped
  masks (dilated depth edges, blobs, border bands), scored on the hidden pixels;
- ``simulated``: Kinect v2 frames of the simulator, scored against the exact rendered depth on the
  pixels the sensor model invalidated inside the 0.5-4.5 m range.

Metrics over the pixels each method filled: RMSE and MAE (m), REL (mean |e| / truth), δ<1.25 and
δ<1.05 (shares with max(pred/truth, truth/pred) under 1.25 and 1.05: the tight one counts the
fills that land on a surface rather than between two), and the fraction filled; and the same on the pixels every
method filled (``common``), so methods that fill less are not flattered.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from toolkit.config import RepairConfig
from toolkit.depthio import load_depth
from toolkit.repair import repair_depth, spatial_kernel

__all__ = ["BASELINES", "evaluate_repair", "masked_real_samples", "matterport_samples", "metrics", "simulated_samples"]

Method = Callable[[np.ndarray, np.ndarray | None], np.ndarray]


# ------------------------------------------------------------------------------------------------ baselines
def _inpaint(flag: int) -> Method:
    def run(depth: np.ndarray, _guide: np.ndarray | None) -> np.ndarray:
        mm = np.clip(np.rint(depth * 1000), 0, 65535).astype(np.uint16)
        mask = (mm == 0).astype(np.uint8)
        return cv2.inpaint(mm, mask, 5, flag).astype(np.float32) / 1000.0

    return run


def nearest_fill(depth: np.ndarray, _guide: np.ndarray | None = None) -> np.ndarray:
    """Every invalid pixel takes the value of the nearest valid one."""
    invalid = (depth == 0).astype(np.uint8)
    if invalid.all():
        return depth.copy()
    _, labels = cv2.distanceTransformWithLabels(invalid, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    ys, xs = np.nonzero(invalid == 0)
    lut = np.zeros(labels.max() + 1, np.float32)
    lut[labels[ys, xs]] = depth[ys, xs]
    out = lut[labels]
    out[invalid == 0] = depth[invalid == 0]
    return out


def normalized_convolution(
    depth: np.ndarray, _guide: np.ndarray | None = None, window: int = 11, sigma: float = 3.0
) -> np.ndarray:
    """Two Gaussian blurs (masked depth, mask): the spatial-only fill written with OpenCV filters."""
    k = spatial_kernel(window, sigma)
    valid = (depth > 0).astype(np.float32)
    num = cv2.filter2D(depth * valid, -1, k, borderType=cv2.BORDER_CONSTANT)
    den = cv2.filter2D(valid, -1, k, borderType=cv2.BORDER_CONSTANT)
    out = np.where(den > 1e-6, num / np.maximum(den, 1e-6), 0).astype(np.float32)
    return np.where(depth > 0, depth, out)


BASELINES: dict[str, Method] = {
    "telea_r5": _inpaint(cv2.INPAINT_TELEA),
    "navier_stokes_r5": _inpaint(cv2.INPAINT_NS),
    "nearest": nearest_fill,
    "normalized_conv": normalized_convolution,
}


def _ours(cfg: RepairConfig) -> Method:
    def run(depth: np.ndarray, guide: np.ndarray | None) -> np.ndarray:
        return repair_depth(depth, cfg, guide if cfg.range_ref == "guide" else None).depth

    return run


# ------------------------------------------------------------------------------------------------ metrics
def metrics(pred: np.ndarray, truth: np.ndarray, score: np.ndarray) -> dict[str, float]:
    """RMSE, MAE, REL, δ<1.25 over ``score & pred > 0`` and the share of ``score`` filled."""
    filled = score & (pred > 0)
    n = int(score.sum())
    if not filled.any():
        return {
            "rmse_m": float("nan"),
            "mae_m": float("nan"),
            "rel": float("nan"),
            "delta_1.25": float("nan"),
            "filled": 0.0,
            "pixels": n,
        }
    p, t = pred[filled].astype(np.float64), truth[filled].astype(np.float64)
    e = p - t
    ratio = np.maximum(p / t, t / p)
    return {
        "rmse_m": float(np.sqrt(np.mean(e * e))),
        "mae_m": float(np.mean(np.abs(e))),
        "rel": float(np.mean(np.abs(e) / t)),
        "delta_1.25": float(np.mean(ratio < 1.25)),
        "delta_1.05": float(np.mean(ratio < 1.05)),
        "filled": float(filled.sum() / n) if n else 0.0,
        "pixels": n,
    }


# ------------------------------------------------------------------------------------------------ samples
Sample = tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]  # name, input, truth, score mask, guide


def _gray(path: Path, shape: tuple[int, int]) -> np.ndarray | None:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        return None
    if img.shape != shape:
        img = cv2.resize(img, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
    return img.astype(np.float32)


def matterport_samples(root: Path) -> list[Sample]:
    out: list[Sample] = []
    base = root / "depth" / "matterport_depthcompletion_samples"
    for raw in sorted(base.glob("*/undistorted_depth_images/*.png")):
        scene = raw.parent.parent
        ref = scene / "render_depth" / (raw.stem + "_mesh_depth.png")
        if not ref.exists():
            continue
        d = load_depth(raw, 4000.0)
        t = load_depth(ref, 4000.0)
        color = scene / "undistorted_color_images" / (raw.stem.replace("_d1_", "_i1_") + ".jpg")
        out.append((f"{scene.name}/{raw.stem}", d, t, (d == 0) & (t > 0), _gray(color, d.shape)))
    return out


def _hole_mask(depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Hole-shaped masks over valid pixels: dilated depth edges, blobs, a border band."""
    h, w = depth.shape
    valid = depth > 0
    d = np.where(valid, depth, 0).astype(np.float32)
    gx, gy = cv2.Sobel(d, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(d, cv2.CV_32F, 0, 1, ksize=3)
    edges = (np.hypot(gx, gy) > 0.25 * np.maximum(d, 0.3)) & valid
    edges = cv2.dilate(edges.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    noise = cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), 6)
    blobs = noise > float(np.quantile(np.asarray(noise, np.float64), 0.94))
    band = np.zeros((h, w), bool)
    side = int(rng.integers(4))
    width = max(3, w // 60)
    if side == 0:
        band[:, width : 2 * width] = True
    elif side == 1:
        band[:, w - 2 * width : w - width] = True
    elif side == 2:
        band[width : 2 * width, :] = True
    else:
        band[h - 2 * width : h - width, :] = True
    return (edges | blobs | band) & valid


def masked_real_samples(root: Path, seed: int = 0) -> list[Sample]:
    files: list[tuple[Path, float, Path | None]] = []
    d = root / "depth"
    for k in (1, 2):
        files.append((d / "slambook_ch7_tum" / f"{k}_depth.png", 5000.0, d / "slambook_ch7_tum" / f"{k}.png"))
    for k in range(1, 6):
        files.append((d / "slambook_joinmap" / "depth" / f"{k}.pgm", 1000.0, d / "slambook_joinmap" / "color" / f"{k}.png"))
    files.append((d / "open3d_testdata" / "depth.png", 1000.0, None))
    out: list[Sample] = []
    rng = np.random.default_rng(seed)
    for path, scale, color in files:
        if not path.exists():
            continue
        truth = load_depth(path, scale)
        hide = _hole_mask(truth, rng)
        inp = truth.copy()
        inp[hide] = 0
        guide = _gray(color, truth.shape) if color is not None and color.exists() else None
        out.append((str(path.relative_to(root)), inp, truth, hide, guide))
    return out


def simulated_samples(n: int = 6, seed: int = 0) -> list[Sample]:
    from toolkit.geometry import quat_from_yaw, transform_from_tq
    from toolkit.sim.render import Renderer, kinect_defects
    from toolkit.sim.robot import drive_route
    from toolkit.sim.session import KinectRig
    from toolkit.sim.world import make_world

    out: list[Sample] = []
    rig = KinectRig()
    cam = rig.depth_camera()
    for k, name in enumerate(("apartment", "lab", "random")):
        world = make_world(name, seed + k)
        r = Renderer(world)
        traj = drive_route(world, 40.0, seed + k)
        for i in range(max(1, n // 3)):
            x, y, yaw = traj.pose(3.0 + i * 12.0)
            T = transform_from_tq([x, y, 0.0], quat_from_yaw(yaw)) @ rig.T_base_color() @ rig.T_color_ir()
            view = r.view(cam, T)
            depth = kinect_defects(view, cam, T, r, np.random.default_rng([seed, k, i])).astype(np.float32) / 1000.0
            exact = np.where(np.isfinite(view.depth), view.depth, 0).astype(np.float32)
            score = (depth == 0) & (exact >= 0.5) & (exact <= 4.5)
            gray = r.shade(view, np.random.default_rng(i)).mean(2).astype(np.float32)  # the IR-like intensity guide
            out.append((f"{world.name}/{i}", depth, exact, score, gray))
    return out


# ------------------------------------------------------------------------------------------------ evaluation
def evaluate_repair(root: str | Path | None, cfg: RepairConfig | None = None, seed: int = 0) -> dict[str, Any]:
    """Quality of every range reference and every baseline on each source (see the module doc)."""
    base = cfg or RepairConfig()
    methods: dict[str, Method] = {}
    for ref in ("median", "guide", "none"):
        methods[f"bilateral_{ref}"] = _ours(dataclasses.replace(base, range_ref=ref))
    methods.update(BASELINES)
    sources: dict[str, list[Sample]] = {}
    if root is not None and Path(root).exists():
        sources["matterport"] = matterport_samples(Path(root))
        sources["masked_real"] = masked_real_samples(Path(root), seed)
    sources["simulated"] = simulated_samples(seed=seed)
    report: dict[str, Any] = {"config": dataclasses.asdict(base), "sources": {}}
    for src, samples in sources.items():
        if not samples:
            continue
        preds: dict[str, list[np.ndarray]] = {m: [] for m in methods}
        for _, inp, _, _, guide in samples:
            for m, fn in methods.items():
                g = guide if guide is not None else np.full(inp.shape, 128.0, np.float32)
                preds[m].append(fn(inp, g))
        truth = np.concatenate([s[2].ravel() for s in samples])
        score = np.concatenate([s[3].ravel() for s in samples])
        flat = {m: np.concatenate([p.ravel() for p in ps]) for m, ps in preds.items()}
        common = score.copy()
        for p in flat.values():
            common &= p > 0
        report["sources"][src] = {
            "samples": [s[0] for s in samples],
            "scored_pixels": int(score.sum()),
            "common_pixels": int(common.sum()),
            "guide": "registered gray color" if src != "simulated" else "rendered gray intensity",
            "methods": {m: {"own": metrics(p, truth, score), "common": metrics(p, truth, common)} for m, p in flat.items()},
        }
    return report
