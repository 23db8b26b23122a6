"""The numba kernel of :mod:`toolkit.repair` (imported lazily: importing numba costs about half a second)."""

from __future__ import annotations

import math

import numba as nb
import numpy as np

# TBB would be tried first and warns when the system's TBB is older than numba wants; OpenMP is fine.
nb.config.THREADING_LAYER = "omp"

__all__ = ["fill"]


@nb.njit(cache=True, nogil=True)
def _lower_median(buf, m):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """The lower median of ``buf[:m]`` by counting ranks (no data-dependent branches in the inner
    loop, so it vectorises; for the at most 36 lattice samples it beats quickselect's mispredictions).
    Ties are ranked by position, so exactly one sample has each rank."""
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
def fill(pad, gpad, flat, ws, mode, lut, lut_scale, inv_2s2, out):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """Fill the pixels ``flat`` (indices into ``out`` raveled) from the valid pixels around them (see
    :mod:`toolkit.repair`).

    ``pad`` is the depth with ``r = window // 2`` zero pixels added on every side (``gpad`` the
    guide, likewise, or a 1x1 dummy), so every window is whole: the loops have a fixed length and
    unsigned indices, which lets LLVM vectorise them. ``mode``: 0 spatial only, 1 range term
    against the window's lattice median depth, 2 against the guide. The range weight
    ``exp(-d^2 / 2 sigma^2)`` is read from ``lut`` at ``|d| * lut_scale``; the table's last entry is
    0 and takes every larger ``|d|`` (beyond 9 sigmas, a weight under 3e-18). In mode 1 the median
    sample itself weighs 1 x its spatial weight, so those dropped weights change nothing a float
    can hold; in mode 2 a pixel whose every weight fell beyond the table is computed exactly.
    Work is split into chunks that allocate their scratch buffer once.
    """
    win = ws.shape[0]
    r = win // 2
    n = flat.shape[0]
    width = out.shape[1]  # the image has fewer than 2^32 pixels (checked by the caller)
    top = np.int32(lut.shape[0] - 1)
    lat0 = (r + 1) % 2
    n_chunks = min(n, 64)
    for c in nb.prange(n_chunks):
        buf = np.empty(win * win, np.float32)
        for k in range(c * n // n_chunks, (c + 1) * n // n_chunks):
            f = np.uint32(flat[k])
            y = np.uintp(f // np.uint32(width))
            x = np.uintp(f - np.uint32(y) * np.uint32(width))
            ref = np.float32(0.0)
            if mode == 1:
                # Lower median over the lattice of odd offsets (every second row and column), or over
                # the whole window when the lattice holds no valid pixel. Padding is 0 (invalid).
                m = 0
                for jj in range(lat0, win, 2):
                    for ii in range(lat0, win, 2):
                        v = pad[y + np.uintp(jj), x + np.uintp(ii)]
                        buf[m] = v
                        m += v > 0
                if m == 0:
                    for jj in range(win):
                        for ii in range(win):
                            v = pad[y + np.uintp(jj), x + np.uintp(ii)]
                            buf[m] = v
                            m += v > 0
                if m == 0:
                    continue
                ref = _lower_median(buf, m)
            elif mode == 2:
                ref = gpad[y + np.uintp(r), x + np.uintp(r)]
            num = np.float32(0.0)
            den = np.float32(0.0)
            for jj in range(win):
                for ii in range(win):
                    v = pad[y + np.uintp(jj), x + np.uintp(ii)]
                    wt = ws[np.uintp(jj), np.uintp(ii)]
                    if mode != 0:
                        d = (v - ref) if mode == 1 else (gpad[y + np.uintp(jj), x + np.uintp(ii)] - ref)
                        q = min(np.int32(abs(d) * lut_scale + np.float32(0.5)), top)
                        wt = wt * lut[np.uintp(q)]
                    wt = wt if v > 0 else np.float32(0.0)
                    num += wt * v
                    den += wt
            if den == 0 and mode == 2:
                # Every neighbour's guide differs by more than 9 sigmas: the exact (tiny) weights,
                # scaled by the largest so that they do not underflow (the fill is a ratio).
                lo = np.float32(np.inf)
                for jj in range(win):
                    for ii in range(win):
                        if pad[y + np.uintp(jj), x + np.uintp(ii)] > 0:
                            d = gpad[y + np.uintp(jj), x + np.uintp(ii)] - ref
                            lo = min(lo, d * d)
                for jj in range(win):
                    for ii in range(win):
                        v = pad[y + np.uintp(jj), x + np.uintp(ii)]
                        if v > 0:
                            d = gpad[y + np.uintp(jj), x + np.uintp(ii)] - ref
                            wt = ws[np.uintp(jj), np.uintp(ii)] * math.exp(-(d * d - lo) * inv_2s2)
                            num += wt * v
                            den += wt
            if den > 0:
                out[y, x] = num / den
