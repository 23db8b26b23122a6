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
def fill(src, guide, rows, cols, ws, mode, inv_g2, out):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """Fill ``out[rows[k], cols[k]]`` from the valid pixels of ``src`` around it (see :mod:`toolkit.repair`).

    ``mode``: 0 spatial only, 1 range term against the window's lower median depth, 2 against ``guide``.
    Work is split into chunks so that each chunk allocates its scratch buffer once.
    """
    h, w = src.shape
    win = ws.shape[0]
    r = win // 2
    n = rows.shape[0]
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
                m = 0
                for j in range(j0, j1):
                    for i in range(i0, i1):
                        v = src[j, i]
                        if v > 0:
                            buf[m] = v
                            m += 1
                if m == 0:
                    continue
                ref = _select(buf, m, (m - 1) // 2)  # the lower median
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
                        if mode == 1:
                            d = v - ref
                            wt *= math.exp(-d * d * inv_g2)
                        elif mode == 2:
                            d = guide[j, i] - ref
                            wt *= math.exp(-d * d * inv_g2)
                        num += wt * v
                        den += wt
            if den > 0:
                out[y, x] = num / den
