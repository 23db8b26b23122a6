"""The numba kernel of :func:`toolkit.session.register.register_depth` (imported lazily, like the repair kernel).

One pass over the depth pixels: back-project, move into the color optical frame, project, keep the
nearest depth per target pixel. The arithmetic is the same float32 arithmetic as the numpy
reference (:func:`toolkit.session.register.register_depth_numpy`), in the same order; it runs
without the GIL, so a reader thread registering depth does not stop the other stages.
"""

from __future__ import annotations

import numba as nb
import numpy as np

nb.config.THREADING_LAYER = "omp"

__all__ = ["expand", "project"]


@nb.njit(cache=True, nogil=True, error_model="numpy")
def project(depth, filled, fx, fy, cx, cy, R, t, tfx, tfy, tcx, tcy, out, out_filled):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """Z-buffer ``depth`` (depth camera ``fx, fy, cx, cy``) into ``out`` (target camera ``tfx..tcy``)
    through ``R, t`` (float32, depth -> color); ``out`` holds +inf where nothing lands.

    When ``filled`` has the shape of ``depth`` (its repaired copy) it goes into ``out_filled`` in the
    same pass, its valid pixels included; pass ``(0, 0)`` arrays to skip it.

    ``out`` and ``out_filled`` must be C-contiguous, with fewer than 2^31 pixels.

    Row by row in two loops: the first projects every pixel without a data-dependent branch (so it
    vectorises) and notes its target pixel (a flat index), or -1; the second writes the z-buffer
    with a ``min`` on the flat index (no division back into row and column, no unpredictable
    branch on the depth)."""
    h, w = depth.shape
    gh, gw = out.shape
    both = filled.shape[0] == h and filled.shape[1] == w
    xn = np.empty(w, np.float32)
    for u in range(w):
        xn[u] = np.float32((u - cx) / fx)
    target = np.empty(w, np.int32)  # int32: AVX2 converts float32 to int32 in vectors, not to int64
    zs = np.empty(w, np.float32)
    fgw = np.float32(gw)
    fgh = np.float32(gh)
    zr = out.ravel()  # views: the caller's arrays are C-contiguous
    zf = out_filled.ravel()
    for v in range(h):
        yn = np.float32((v - cy) / fy)
        src = filled[v] if both else depth[v]
        for u in range(w):
            z = src[u]
            x = xn[u] * z
            y = yn * z
            xc = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + t[0]
            yc = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + t[1]
            zc = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + t[2]
            fu = np.rint(xc / zc * tfx + tcx)  # an LLVM intrinsic on float32: round half to even, as numpy's
            fv = np.rint(yc / zc * tfy + tcy)
            # NaN fails every comparison, so a NaN depth or projection lands nowhere
            ok = (z > 0) & (zc > np.float32(1e-6)) & (fu >= 0) & (fu < fgw) & (fv >= 0) & (fv < fgh)
            target[u] = np.int32(fv) * np.int32(gw) + np.int32(fu) if ok else np.int32(-1)
            zs[u] = zc
        for u in range(w):
            k = target[u]
            if k < 0:
                continue
            zc = zs[u]
            if both:
                zf[k] = min(zf[k], zc)
                if not depth[v, u] > 0:
                    continue
            zr[k] = min(zr[k], zc)


@nb.njit(cache=True, nogil=True)
def expand(grid, out):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """``out`` = ``grid`` enlarged with nearest-neighbour sampling, +inf (nothing landed) as 0.

    The same source pixel per target pixel as OpenCV's ``INTER_NEAREST`` (``floor(x * src / dst)``,
    in double, clamped to the last pixel), in one pass instead of a clean-up pass and a resize. A
    target row that samples the same source row as the one above it is a copy of it."""
    gh, gw = grid.shape
    oh, ow = out.shape
    ifx = 1.0 / (ow / gw)
    ify = 1.0 / (oh / gh)
    cols = np.empty(ow, np.int64)
    for x in range(ow):
        cols[x] = min(int(np.floor(x * ifx)), gw - 1)
    last = -1
    for y in range(oh):
        sy = min(int(np.floor(y * ify)), gh - 1)
        if sy == last:
            out[y, :] = out[y - 1, :]
            continue
        last = sy
        for x in range(ow):
            v = grid[sy, cols[x]]
            out[y, x] = np.float32(0.0) if v == np.inf else v
