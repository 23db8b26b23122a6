"""The numba kernel of :mod:`toolkit.repair` (imported lazily: importing numba costs about half a second).

The kernel fills invalid pixels in groups of ``LANES`` at a time, each lane one pixel. Every loop
over the lanes runs the same operation on 64 independent pixels, so LLVM vectorises it (the loads
of the window's samples stay scalar gathers), and each pixel keeps its own running sums in the same
order as a pixel-by-pixel loop would. Two costs of the one-pixel-at-a-time form go away: the chain
of dependent additions into one ``num`` / ``den`` pair (121 adds of 4 cycles each for an 11-px
window), and the median's rank counting, replaced by a sorting network applied to all lanes at
once (data-independent, so it has no branches to mispredict).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

# TBB would be tried first and warns when the system's TBB is older than numba wants; OpenMP is fine.
nb.config.THREADING_LAYER = "omp"

__all__ = ["LANES", "fill", "holes", "median_network"]

#: Pixels filled together. 64 float32 make the lane loops long enough for LLVM's loop vectoriser
#: (with 8 or 16 it unrolls them fully and then leaves them scalar).
LANES = 64
_UL = np.uintp(LANES)
#: Stands for an invalid sample in the median's network: it sorts after every depth.
_BIG = np.float32(3.0e38)


def median_network(n: int) -> np.ndarray:
    """Comparators ``(i, j)``, ``i < j``, that put the ``(n + 1) // 2`` smallest of ``n`` values in
    order at positions ``0 .. (n - 1) // 2`` (Batcher's odd-even merge sort, padded to a power of
    two, with the comparators that cannot reach those positions removed). Enough for the lower
    median of any ``m <= n`` valid values when the invalid ones sort last."""
    size = 1
    while size < n:
        size *= 2
    pairs: list[tuple[int, int]] = []
    p = 1
    while p < size:
        k = p
        while k >= 1:
            for j in range(k % p, size - k, 2 * k):
                for i in range(min(k, size - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p) and i + j + k < n:
                        pairs.append((i + j, i + j + k))
            k //= 2
        p *= 2
    needed = set(range((n + 1) // 2))
    kept: list[tuple[int, int]] = []
    for a, b in reversed(pairs):
        if a in needed or b in needed:
            kept.append((a, b))
            needed |= {a, b}
    return np.array(kept[::-1], dtype=np.uintp).reshape(-1, 2)


@nb.njit(cache=True, nogil=True)
def holes(src, near, crop, out):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """Write into ``out`` the flat indices of the pixels to fill: ``src == 0`` where ``near`` (the
    valid pixels dilated by the reach) is set, outside ``crop`` rows at the top and bottom; return
    how many. One pass instead of numpy's three masks and ``flatnonzero``."""
    h, w = src.shape
    n = 0
    for y in range(crop, h - crop):
        for x in range(w):
            if src[y, x] == 0 and near[y, x]:
                out[n] = y * w + x
                n += 1
    return n


@nb.njit(cache=True, nogil=True)
def _lower_median(buf, m):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """The lower median of ``buf[:m]`` by counting ranks (for the rare pixel whose lattice holds no
    valid sample and whose whole window is searched instead)."""
    k = (m - 1) // 2
    for a in range(m):
        va = buf[a]
        cnt = 0
        for b in range(m):
            vb = buf[b]
            cnt += (vb < va) | ((vb == va) & (b < a))
        if cnt == k:
            return va
    return buf[0]


@nb.njit(parallel=True, cache=True, nogil=True, fastmath=True)
def fill(pad, gpad, flat, ws, mode, net, lut, lut_scale, inv_2s2, out):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """Fill the pixels ``flat`` (indices into ``out`` raveled) from the valid pixels around them (see
    :mod:`toolkit.repair`).

    ``pad`` is the depth with ``r = window // 2`` zero pixels added on every side (``gpad`` the
    guide, likewise, or a 1x1 dummy), so every window is whole and every sample of the pixel in lane ``ln`` at
    window offset ``(jj, ii)`` lies at ``base[ln] + jj * padded_width + ii``. ``mode``: 0 spatial
    only, 1 range term against the window's lattice median depth (``net`` is
    :func:`median_network` of the lattice's size), 2 against the guide. The range weight
    ``exp(-d^2 / 2 sigma^2)`` is read from ``lut`` at ``|d| * lut_scale``; the table's last entry is
    0 and takes every larger ``|d|`` (beyond 9 sigmas, a weight under 3e-18). In mode 1 the median
    sample itself weighs 1 x its spatial weight, so those dropped weights change nothing a float
    can hold; in mode 2 a pixel whose every weight fell beyond the table is computed exactly.
    ``pad`` and ``gpad`` must be finite (the caller maps NaN and infinities to 0).
    """
    win = ws.shape[0]
    r = win // 2
    pw = np.uintp(pad.shape[1])
    pf = pad.ravel()
    gf = gpad.ravel()
    of = out.ravel()
    n = flat.shape[0]
    width = np.uint32(out.shape[1])  # the image has fewer than 2^32 pixels (checked by the caller)
    topf = np.float32(lut.shape[0] - 1)
    lat0 = (r + 1) % 2
    nq = ((win - lat0 + 1) // 2) ** 2
    centre = np.uintp(r) * pw + np.uintp(r)
    n_groups = (n + LANES - 1) // LANES
    n_chunks = min(n_groups, 64)
    for c in nb.prange(n_chunks):
        srt = np.empty(nq * LANES, np.float32)
        buf = np.empty(win * win, np.float32)
        base = np.empty(LANES, np.uintp)
        nvalid = np.empty(LANES, np.int32)
        ref = np.zeros(LANES, np.float32)
        vv = np.empty(LANES, np.float32)
        ww = np.empty(LANES, np.float32)
        qq = np.empty(LANES, np.uintp)
        num = np.empty(LANES, np.float32)
        den = np.empty(LANES, np.float32)
        for g in range(c * n_groups // n_chunks, (c + 1) * n_groups // n_chunks):
            k0 = g * LANES
            cnt = min(LANES, n - k0)
            # Lanes past the last pixel repeat it; their results are not written.
            for ln in range(LANES):
                f = np.uint32(flat[k0 + min(ln, cnt - 1)])
                y = f // width
                base[ln] = np.uintp(y) * pw + np.uintp(f - y * width)
            if mode == 1:
                # Lower median over the lattice of odd offsets (every second row and column): each
                # lane's samples, invalid ones as _BIG, sorted by the network across all lanes.
                for ln in range(LANES):
                    nvalid[ln] = 0
                q = 0
                for jj in range(lat0, win, 2):
                    for ii in range(lat0, win, 2):
                        off = np.uintp(jj) * pw + np.uintp(ii)
                        row = np.uintp(q) * _UL
                        for ln in range(LANES):
                            vv[ln] = pf[base[ln] + off]
                        for ln in range(LANES):
                            v = vv[ln]
                            srt[row + np.uintp(ln)] = v if v > 0 else _BIG
                            nvalid[ln] += v > 0
                        q += 1
                for p in range(net.shape[0]):
                    i = net[p, 0] * _UL
                    j = net[p, 1] * _UL
                    for ln in range(LANES):
                        ul = np.uintp(ln)
                        a = srt[i + ul]
                        b = srt[j + ul]
                        srt[i + ul] = min(a, b)
                        srt[j + ul] = max(a, b)
                for ln in range(cnt):
                    m = nvalid[ln]
                    if m > 0:
                        ref[ln] = srt[np.uintp((m - 1) // 2) * _UL + np.uintp(ln)]
                        continue
                    # No valid lattice sample: the lower median of the whole window, if any.
                    for jj in range(win):
                        for ii in range(win):
                            v = pf[base[ln] + np.uintp(jj) * pw + np.uintp(ii)]
                            buf[m] = v
                            m += v > 0
                    # None at all: every weight is 0 below, so the pixel is not written.
                    ref[ln] = _lower_median(buf, m) if m > 0 else np.float32(0.0)
                for ln in range(cnt, LANES):
                    ref[ln] = ref[cnt - 1]
            elif mode == 2:
                for ln in range(LANES):
                    ref[ln] = gf[base[ln] + centre]
            for ln in range(LANES):
                num[ln] = np.float32(0.0)
                den[ln] = np.float32(0.0)
            for jj in range(win):
                for ii in range(win):
                    off = np.uintp(jj) * pw + np.uintp(ii)
                    w0 = ws[np.uintp(jj), np.uintp(ii)]
                    for ln in range(LANES):
                        vv[ln] = pf[base[ln] + off]
                    if mode == 0:
                        for ln in range(LANES):
                            v = vv[ln]
                            wt = w0 if v > 0 else np.float32(0.0)
                            num[ln] += wt * v
                            den[ln] += wt
                        continue
                    if mode == 1:
                        for ln in range(LANES):
                            d = vv[ln] - ref[ln]
                            qq[ln] = np.uintp(np.int32(min(abs(d) * lut_scale + np.float32(0.5), topf)))
                    else:
                        for ln in range(LANES):
                            d = gf[base[ln] + off] - ref[ln]
                            qq[ln] = np.uintp(np.int32(min(abs(d) * lut_scale + np.float32(0.5), topf)))
                    for ln in range(LANES):
                        ww[ln] = lut[qq[ln]]
                    for ln in range(LANES):
                        v = vv[ln]
                        wt = w0 * ww[ln]
                        wt = wt if v > 0 else np.float32(0.0)
                        num[ln] += wt * v
                        den[ln] += wt
            if mode == 2:
                for ln in range(cnt):
                    if den[ln] > 0:
                        continue
                    # Every neighbour's guide differs by more than 9 sigmas: the exact (tiny) weights,
                    # scaled by the largest so that they do not underflow (the fill is a ratio).
                    lo = np.float32(np.inf)
                    for jj in range(win):
                        for ii in range(win):
                            off = np.uintp(jj) * pw + np.uintp(ii)
                            if pf[base[ln] + off] > 0:
                                d = gf[base[ln] + off] - ref[ln]
                                lo = min(lo, d * d)
                    for jj in range(win):
                        for ii in range(win):
                            off = np.uintp(jj) * pw + np.uintp(ii)
                            v = pf[base[ln] + off]
                            if v > 0:
                                d = gf[base[ln] + off] - ref[ln]
                                wt = ws[np.uintp(jj), np.uintp(ii)] * math.exp(-(d * d - lo) * inv_2s2)
                                num[ln] += wt * v
                                den[ln] += wt
            for ln in range(cnt):
                if den[ln] > 0:
                    of[np.uint32(flat[k0 + ln])] = num[ln] / den[ln]
