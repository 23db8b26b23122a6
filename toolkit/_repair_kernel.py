"""The numba kernel of :mod:`toolkit.repair` (imported lazily: importing numba costs about half a second)."""

from __future__ import annotations

import math

import numba as nb
import numpy as np

# TBB would be tried first and warns when the system's TBB is older than numba wants; OpenMP is fine.
nb.config.THREADING_LAYER = "omp"

__all__ = ["fill"]


@nb.njit(cache=True, nogil=True)
def _select(buf, m, k):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """The k-th smallest of ``buf[:m]`` (Hoare's quickselect, in place)."""
    lo, hi = 0, m - 1
    while lo < hi:
        pivot = buf[(lo + hi) // 2]
        i, j = lo, hi
        while i <= j:
            while buf[i] < pivot:
                i += 1
            while buf[j] > pivot:
                j -= 1
            if i <= j:
                buf[i], buf[j] = buf[j], buf[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            return buf[k]
    return buf[k]


@nb.njit(parallel=True, cache=True, nogil=True)
def fill(src, guide, rows, cols, ws, mode, lut, lut_scale, inv_2s2, out):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """Fill ``out[rows[k], cols[k]]`` from the valid pixels of ``src`` around it (see :mod:`toolkit.repair`).

    ``mode``: 0 spatial only, 1 range term against the window's lattice median depth, 2 against
    ``guide``. The range weight ``exp(-d^2 / 2 sigma^2)`` is read from ``lut`` at ``|d| * lut_scale``
    (computed exactly beyond its end). Work is split into chunks that allocate their scratch buffer once.
    """
    h, w = src.shape
    win = ws.shape[0]
    r = win // 2
    n = rows.shape[0]
    n_lut = lut.shape[0]
    n_chunks = min(n, 64)
    for c in nb.prange(n_chunks):
        buf = np.empty(win * win, np.float32)
        for k in range(c * n // n_chunks, (c + 1) * n // n_chunks):
            y = rows[k]
            x = cols[k]
            j0, j1 = max(0, y - r), min(h, y + r + 1)
            i0, i1 = max(0, x - r), min(w, x + r + 1)
            ref = 0.0
            if mode == 1:
                # Lower median over the lattice of odd offsets (every second row and column), or over
                # the whole window when the lattice holds no valid pixel.
                m = 0
                for j in range(y - r + ((r + 1) % 2), y + r + 1, 2):
                    if j < 0 or j >= h:
                        continue
                    for i in range(x - r + ((r + 1) % 2), x + r + 1, 2):
                        if i < 0 or i >= w:
                            continue
                        v = src[j, i]
                        if v > 0:
                            buf[m] = v
                            m += 1
                if m == 0:
                    for j in range(j0, j1):
                        for i in range(i0, i1):
                            v = src[j, i]
                            if v > 0:
                                buf[m] = v
                                m += 1
                if m == 0:
                    continue
                ref = _select(buf, m, (m - 1) // 2)
            elif mode == 2:
                ref = guide[y, x]
            num = 0.0
            den = 0.0
            for j in range(j0, j1):
                wrow = j - y + r
                for i in range(i0, i1):
                    v = src[j, i]
                    if v > 0:
                        wt = ws[wrow, i - x + r]
                        if mode != 0:
                            d = (v - ref) if mode == 1 else (guide[j, i] - ref)
                            q = int(abs(d) * lut_scale + 0.5)
                            wt = wt * lut[q] if q < n_lut else wt * math.exp(-d * d * inv_2s2)
                        num += wt * v
                        den += wt
            if den > 0:
                out[y, x] = num / den
