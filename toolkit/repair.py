"""Depth repair: the paper's bilateral-style fill of invalid depth pixels, on CPU (numba) and torch (CPU/CUDA).

For every invalid pixel ``p = (x, y)`` (depth 0; NaN, infinite and negative depths count as 0) and
the **valid** pixels ``q = (i, j)`` of its ``window_px`` x ``window_px`` window::

    D(p) = sum_q w(q) D(q) / sum_q w(q),
    w(q) = exp(-((i - x)^2 + (j - y)^2) / (2 sigma_space^2)) * exp(-(R(q) - R_ref(p))^2 / (2 sigma_range^2))

Valid pixels are never changed. The range term needs a reference for a pixel that has no depth; the
paper leaves it undefined, so ``range_ref`` chooses:

- ``median``: ``R = D`` and ``R_ref(p)`` = the lower median of the valid depths (metres) on the
  window's lattice of odd offsets (every second row and column: 36 of the 121 pixels of an 11-px
  window; the whole window if none of them is valid). It is always one of the observed depths, so
  the window's dominant surface wins and a hole on a depth edge is filled from one side instead of
  being blurred across it; the lattice makes the median about four times cheaper than over the
  whole window;
- ``guide``: a joint bilateral filter, ``R`` = a registered guide image (gray color or IR, 0-255)
  and ``R_ref(p)`` = the guide at ``p`` itself;
- ``none``: spatial weights only (plain normalised convolution).

A pixel with no valid neighbour stays 0. With ``max_gap_px`` > 0 further passes (each using the
previous pass's fills) reach invalid pixels up to ``max_gap_px / 2`` (chessboard distance) from the
nearest valid pixel; what is still unreached stays 0 and is reported in the ``unfilled`` mask, never
invented. ``crop_rows`` leaves that many rows at the top and bottom untouched (the paper skips 12).

Backends: :func:`repair_reference` is the literal formula in plain Python (slow; the tests' yardstick);
``numba`` runs the same arithmetic compiled, 64 invalid pixels at a time in vector lanes (the median by
a sorting network) and parallel over groups of them; ``torch`` gathers the windows of all invalid
pixels of a batch ``(N, H, W)`` at once on CPU or CUDA.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from toolkit.config import RepairConfig
from toolkit.errors import UsageError

__all__ = ["RepairResult", "repair_depth", "repair_reference", "spatial_kernel"]

Depth = NDArray[np.float32]


@dataclass(frozen=True)
class RepairResult:
    """A repaired depth image or batch.

    Attributes:
        depth: repaired depth, metres, same shape as the input; 0 where still invalid.
        filled: pixels that were invalid and got a value.
        unfilled: pixels that were invalid and still are (no valid pixel close enough).
    """

    depth: Depth
    filled: NDArray[np.bool_]
    unfilled: NDArray[np.bool_]

    @property
    def fill_fraction(self) -> float:
        n = int(self.filled.sum() + self.unfilled.sum())
        return float(self.filled.sum() / n) if n else 1.0


def spatial_kernel(window_px: int, sigma_px: float) -> NDArray[np.float32]:
    """``(window, window)`` spatial Gaussian weights (not normalised: the fill divides by the weight sum)."""
    r = window_px // 2
    d = np.arange(-r, r + 1, dtype=np.float64)
    return np.exp(-(d[:, None] ** 2 + d[None, :] ** 2) / (2 * sigma_px**2)).astype(np.float32)


def _check(depth: np.ndarray, guide: np.ndarray | None, cfg: RepairConfig) -> None:
    if depth.ndim not in (2, 3):
        raise UsageError(f"depth must be (H, W) or (N, H, W), got shape {depth.shape}")
    if depth.shape[-1] * depth.shape[-2] >= 2**31:
        raise UsageError(
            f"a depth image of {depth.shape[-1]}x{depth.shape[-2]} pixels is too big to repair (2^31 pixels at most)"
        )
    if cfg.range_ref == "guide":
        if guide is None:
            raise UsageError("repair range_ref = guide needs a guide image (registered gray color or IR)")
        if guide.shape != depth.shape:
            raise UsageError(f"guide shape {guide.shape} differs from depth shape {depth.shape}")


def _finite(a: np.ndarray, *, nonnegative: bool) -> np.ndarray:
    """``a`` as float32 with NaN, infinities (and with ``nonnegative`` negative values) replaced by 0,
    the invalid depth; copied only when there is one."""
    a = np.asarray(a, dtype=np.float32)
    if a.size == 0:
        return a
    lo, hi = a.min(), a.max()  # NaN propagates into both: no temporary mask on the common path
    if np.isfinite(lo) and np.isfinite(hi) and (not nonnegative or lo >= 0):
        return a
    bad = ~np.isfinite(a)
    if nonnegative:
        bad |= a < 0
    return np.where(bad, np.float32(0.0), a)


def _sigma_r(cfg: RepairConfig) -> float:
    """The range sigma of the configured reference (metres for median, guide units for guide)."""
    return cfg.sigma_guide if cfg.range_ref == "guide" else cfg.sigma_range


def _passes(cfg: RepairConfig) -> int:
    half = cfg.window_px // 2
    return 1 if cfg.max_gap_px <= 0 else max(1, math.ceil((cfg.max_gap_px / 2) / half))


def _reach_limit(cfg: RepairConfig) -> int:
    """Largest chessboard distance to a valid pixel that may be filled."""
    return cfg.window_px // 2 if cfg.max_gap_px <= 0 else max(cfg.window_px // 2, cfg.max_gap_px // 2)


def _within_reach(valid: NDArray[np.bool_], cfg: RepairConfig) -> np.ndarray:
    """Pixels (1) within :func:`_reach_limit` of a valid one: the valid mask dilated."""
    import cv2

    lim = _reach_limit(cfg)
    k = np.ones((2 * lim + 1, 2 * lim + 1), np.uint8)
    return cv2.dilate(valid.view(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=0)


def _eligible(valid: np.ndarray, cfg: RepairConfig) -> np.ndarray:
    """Invalid pixels within reach of a valid one, outside the cropped rows."""
    out = _within_reach(valid, cfg).astype(bool) & ~valid
    if cfg.crop_rows:
        out[: cfg.crop_rows] = False
        out[out.shape[0] - cfg.crop_rows :] = False
    return out


# --------------------------------------------------------------------------------------------- reference
def _lattice(c: int, r: int, n: int) -> range:
    """Window positions at odd offsets from ``c`` (every second row or column), clipped to ``[0, n)``."""
    start = c - r + ((r + 1) % 2)
    lo = start if start >= 0 else start + 2 * ((-start + 1) // 2)
    return range(lo, min(n, c + r + 1), 2)


def repair_reference(depth_m: Depth, cfg: RepairConfig | None = None, guide: np.ndarray | None = None) -> RepairResult:
    """The formula, pixel by pixel in plain Python (for tests on small images; about 10 µs per neighbour)."""
    cfg = cfg or RepairConfig()
    depth_m = _finite(depth_m, nonnegative=True)
    guide = None if guide is None else _finite(guide, nonnegative=False)
    _check(depth_m, guide, cfg)
    if depth_m.ndim == 3:
        parts = [repair_reference(d, cfg, None if guide is None else guide[k]) for k, d in enumerate(depth_m)]
        return RepairResult(
            np.stack([p.depth for p in parts]), np.stack([p.filled for p in parts]), np.stack([p.unfilled for p in parts])
        )
    src = depth_m.astype(np.float64)
    h, w = src.shape
    r = cfg.window_px // 2
    s2 = 2 * cfg.sigma_space_px**2
    g2 = 2 * _sigma_r(cfg) ** 2
    g = None if guide is None else guide.astype(np.float64)
    orig_invalid = src == 0
    elig_all = _eligible(src > 0, cfg)
    for _ in range(_passes(cfg)):
        out = src.copy()
        for y in range(h):
            for x in range(w):
                if src[y, x] != 0 or not elig_all[y, x]:
                    continue
                vals, wsp, refs = [], [], []
                for j in range(max(0, y - r), min(h, y + r + 1)):
                    for i in range(max(0, x - r), min(w, x + r + 1)):
                        if src[j, i] > 0:
                            vals.append(src[j, i])
                            wsp.append(math.exp(-((i - x) ** 2 + (j - y) ** 2) / s2))
                            refs.append(g[j, i] if g is not None else src[j, i])
                if not vals:
                    continue
                if cfg.range_ref == "median":
                    lattice = [src[j, i] for j in _lattice(y, r, h) for i in _lattice(x, r, w) if src[j, i] > 0] or vals
                    ref = float(sorted(lattice)[(len(lattice) - 1) // 2])
                elif cfg.range_ref == "guide":
                    assert g is not None
                    ref = float(g[y, x])
                num = den = 0.0
                for v, ws, rv in zip(vals, wsp, refs, strict=True):
                    wr = 1.0 if cfg.range_ref == "none" else math.exp(-((rv - ref) ** 2) / g2)
                    num += ws * wr * v
                    den += ws * wr
                if den > 0:
                    out[y, x] = num / den
        src = out
    res = src.astype(np.float32)
    filled = orig_invalid & (res > 0)
    return RepairResult(res, filled, orig_invalid & ~filled)


# --------------------------------------------------------------------------------------------- numba
def _numba_kernel() -> Any:
    """The compiled per-pixel fill (numba compiles it on first use and caches it on disk)."""
    from toolkit import _repair_kernel

    return _repair_kernel.fill


@functools.lru_cache(maxsize=8)
def _range_lut(sigma: float, steps_per_sigma: int = 2000, extent: float = 9.0) -> tuple[NDArray[np.float32], float]:
    """``exp(-d^2 / 2 sigma^2)`` tabulated at ``sigma / steps_per_sigma`` steps out to ``extent`` sigmas
    and a 0 after it (the kernel's weight for every larger difference). Cached (read-only): making
    the 18,000 entries costs about 0.3 ms, 5 % of a frame's repair."""
    q = np.arange(int(extent * steps_per_sigma) + 1, dtype=np.float64) / steps_per_sigma
    # The last entry, 0, takes every |d| beyond the table (see the kernel).
    lut = np.append(np.exp(-0.5 * q * q), 0.0).astype(np.float32)
    lut.flags.writeable = False
    return lut, steps_per_sigma / sigma


@functools.lru_cache(maxsize=8)
def _spatial_kernel_cached(window_px: int, sigma_px: float) -> NDArray[np.float32]:
    ws = spatial_kernel(window_px, sigma_px)
    ws.flags.writeable = False
    return ws


_MODES = {"none": 0, "median": 1, "guide": 2}


@functools.lru_cache(maxsize=8)
def _median_network(window_px: int) -> NDArray[np.uintp]:
    """The kernel's sorting network for the lattice of a ``window_px`` window (cached, read-only)."""
    from toolkit import _repair_kernel

    lat0 = (window_px // 2 + 1) % 2
    net = _repair_kernel.median_network(((window_px - lat0 + 1) // 2) ** 2)
    net.flags.writeable = False
    return net


_NO_NETWORK = np.zeros((0, 2), np.uintp)


def _padded(a: np.ndarray, r: int) -> np.ndarray:
    """``a`` with ``r`` zero pixels on every side (``np.pad``'s result, without its Python overhead)."""
    h, w = a.shape
    out = np.zeros((h + 2 * r, w + 2 * r), a.dtype)
    out[r : r + h, r : r + w] = a
    return out


def _repair_numba(depth: Depth, guide: np.ndarray | None, cfg: RepairConfig) -> Depth:
    from toolkit._repair_kernel import holes

    kernel = _numba_kernel()
    ws = _spatial_kernel_cached(cfg.window_px, cfg.sigma_space_px)
    g = np.ascontiguousarray(guide, dtype=np.float32) if guide is not None else np.zeros((1, 1), np.float32)
    lut, lut_scale = _range_lut(_sigma_r(cfg))
    src = np.ascontiguousarray(depth, dtype=np.float32)  # finite and >= 0 (repair_depth's _finite)
    # The hole list of each pass comes from the pixels within reach (as _eligible's) in one compiled pass.
    near = _within_reach(src > 0, cfg)
    crop = min(cfg.crop_rows, src.shape[0])
    r = cfg.window_px // 2
    gpad = _padded(g, r) if guide is not None else g
    inv_2s2 = np.float32(1.0 / (2 * _sigma_r(cfg) ** 2))
    mode = _MODES[cfg.range_ref]
    net = _median_network(cfg.window_px) if mode == 1 else _NO_NETWORK
    idx = np.empty(src.size, np.int64)
    for _ in range(_passes(cfg)):
        flat = idx[: holes(src, near, crop, idx)]
        if flat.size == 0:
            break
        out = src.copy()
        kernel(_padded(src, r), gpad, flat, ws, mode, net, lut, np.float32(lut_scale), inv_2s2, out)
        src = out
    return src


# --------------------------------------------------------------------------------------------- torch
def _torch_device(cfg: RepairConfig) -> Any:
    import torch

    from toolkit.devices import resolve_device

    return torch.device(resolve_device(cfg.device, "repair.device"))


def _stable_weights(ws: Any, valid: Any, expo: Any) -> Any:
    """``ws * exp(-expo)`` over the valid entries, scaled by a per-row constant so that float32 never
    underflows to an all-zero row (the fill is a ratio, so the scale cancels)."""
    import torch

    logw = torch.where(valid, torch.log(ws)[None, :] - expo, torch.full_like(expo, float("-inf")))
    top = logw.max(1, keepdim=True).values
    top = torch.where(torch.isfinite(top), top, torch.zeros_like(top))
    return torch.exp(logw - top)


def repair_torch(depth: Any, cfg: RepairConfig, guide: Any = None, chunk: int | None = None) -> Any:
    """Repair a torch tensor ``(N, H, W)`` or ``(H, W)`` (metres) on its own device; returns a tensor.

    The windows of all invalid pixels of the batch are gathered at once (in chunks of ``chunk``
    pixels: 2^20 on CUDA, 2^14 on the CPU where smaller blocks stay in cache), so this is the batched
    GPU path. Same arithmetic as the other backends.
    """
    import torch
    import torch.nn.functional as F  # noqa: N812 - the usual alias

    squeeze = depth.dim() == 2
    if chunk is None:
        chunk = 1 << 20 if depth.device.type == "cuda" else 1 << 14
    d = depth[None] if squeeze else depth
    gd = None if guide is None else (guide[None] if squeeze else guide).to(d.device, torch.float32)
    d = d.to(torch.float32)
    _n, h, _w = d.shape
    win = cfg.window_px
    r = win // 2
    ws = torch.from_numpy(spatial_kernel(win, cfg.sigma_space_px)).to(d.device).reshape(-1)
    dy, dx = torch.meshgrid(torch.arange(-r, r + 1, device=d.device), torch.arange(-r, r + 1, device=d.device), indexing="ij")
    dy, dx = dy.reshape(-1), dx.reshape(-1)
    lattice = (dy.abs() % 2 == 1) & (dx.abs() % 2 == 1)  # odd offsets: the median's sample lattice
    inv_g2 = 1.0 / (2 * _sigma_r(cfg) ** 2)
    lim = _reach_limit(cfg)
    valid0 = d > 0
    near = F.max_pool2d(valid0[:, None].float(), 2 * lim + 1, stride=1, padding=lim)[:, 0] > 0
    elig = near & ~valid0
    if cfg.crop_rows:
        elig[:, : cfg.crop_rows] = False
        elig[:, h - cfg.crop_rows :] = False
    src = d
    for _ in range(_passes(cfg)):
        idx = torch.nonzero(elig & (src == 0), as_tuple=False)
        if idx.shape[0] == 0:
            break
        padded = F.pad(src, (r, r, r, r))
        gpad = F.pad(gd, (r, r, r, r)) if gd is not None else None
        out = src.clone()
        for start in range(0, idx.shape[0], chunk):
            b, y, x = idx[start : start + chunk].unbind(1)
            yy = (y[:, None] + r + dy[None, :]).reshape(-1)
            xx = (x[:, None] + r + dx[None, :]).reshape(-1)
            bb = b[:, None].expand(-1, win * win).reshape(-1)
            vals = padded[bb, yy, xx].reshape(-1, win * win)
            valid = vals > 0
            wt = ws[None, :] * valid
            if cfg.range_ref == "median":  # lower median over the odd-offset lattice, else the whole window
                lat = valid & lattice[None, :]
                use = torch.where(lat.any(1, keepdim=True), lat, valid)
                srt = torch.sort(torch.where(use, vals, torch.full_like(vals, float("inf"))), dim=1).values
                m = use.sum(1)
                ref = srt.gather(1, ((m - 1).clamp(min=0) // 2)[:, None])[:, 0]
                diff = torch.where(valid, vals - ref[:, None], torch.zeros_like(vals))
                wt = _stable_weights(ws, valid, diff * diff * inv_g2)
            elif cfg.range_ref == "guide":
                assert gpad is not None
                gv = gpad[bb, yy, xx].reshape(-1, win * win)
                gref = gd[b, y, x]  # type: ignore[index]
                diff = gv - gref[:, None]
                wt = _stable_weights(ws, valid, diff * diff * inv_g2)
            den = wt.sum(1)
            num = (wt * vals).sum(1)
            fill = torch.where(den > 0, num / torch.where(den > 0, den, torch.ones_like(den)), torch.zeros_like(den))
            out[b, y, x] = fill
        src = out
    return src[0] if squeeze else src


# --------------------------------------------------------------------------------------------- entry
def repair_depth(depth_m: Depth, cfg: RepairConfig | None = None, guide: np.ndarray | None = None) -> RepairResult:
    """Repair ``(H, W)`` or ``(N, H, W)`` float32 metres (0 = invalid) with ``cfg.backend``.

    Args:
        depth_m: depth in metres; 0 marks invalid pixels, and so do NaN, infinities and negative
            values (the result holds 0 or a fill there).
        cfg: window, sigmas, range reference, passes, cropped rows, backend and device.
        guide: for ``range_ref = guide``, a registered gray image (0-255) of the same shape.

    Raises:
        UsageError: bad shapes, a missing guide, or CUDA asked for and absent.
    """
    cfg = cfg or RepairConfig()
    depth_m = _finite(depth_m, nonnegative=True)
    guide = None if guide is None else _finite(guide, nonnegative=False)
    _check(depth_m, guide, cfg)
    invalid = depth_m == 0
    if cfg.backend == "torch":
        import torch

        dev = _torch_device(cfg)
        t = torch.from_numpy(np.ascontiguousarray(depth_m)).to(dev)
        gt = None if guide is None else torch.from_numpy(np.ascontiguousarray(guide, dtype=np.float32)).to(dev)
        out = repair_torch(t, cfg, gt).cpu().numpy()
    elif depth_m.ndim == 3:
        out = np.stack([_repair_numba(d, None if guide is None else guide[k], cfg) for k, d in enumerate(depth_m)])
    else:
        out = _repair_numba(depth_m, guide, cfg)
    filled = invalid & (out > 0)
    return RepairResult(out.astype(np.float32, copy=False), filled, invalid & ~filled)
