"""Ground truth of simulated images: which objects a camera sees, their boxes and visible fractions.

Box convention (COCO's): ``[x0, y0, x1, y1]`` in pixel-edge coordinates, pixel ``u`` spanning
``[u, u + 1)``; a point projected to ``u_c`` (OpenCV/ROS convention, pixel centres at integers) lies at
edge coordinate ``u_c + 0.5``.

- ``box``: the tight box of the object's pixels in the rendered object-id image (its visible extent,
  what an annotator draws and what the detector is trained on);
- ``amodal_box``: the object's whole mesh projected (clipped at the near plane, then to the image), as
  if nothing occluded it;
- ``visible_fraction``: of the rays that would hit the object if it stood alone (over its full
  projection, inside the image or not), the share that reach it in the real scene inside the image.
  1.0 means unoccluded and untruncated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from toolkit.records import CameraIntrinsics
from toolkit.sim.render import CameraView, Renderer

__all__ = ["VisibleObject", "amodal_box", "visible_objects"]

NEAR_M = 0.05


@dataclass(frozen=True)
class VisibleObject:
    """One object seen in one image."""

    id: int
    label: str
    box: tuple[float, float, float, float]
    amodal_box: tuple[float, float, float, float]
    visible_fraction: float
    pixels: int
    distance_m: float

    def as_dict(self) -> dict[str, object]:
        return {
            "id": self.id,
            "label": self.label,
            "box": [round(v, 2) for v in self.box],
            "amodal_box": [round(v, 2) for v in self.amodal_box],
            "visible_fraction": round(self.visible_fraction, 4),
            "pixels": self.pixels,
            "distance_m": round(self.distance_m, 3),
        }


def _project_clipped(verts_map: np.ndarray, tris: np.ndarray, T_cam_map: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """Image points (centre convention) of the mesh clipped to ``z >= NEAR_M``; ``None`` if all is behind."""
    v = verts_map @ T_cam_map[:3, :3].T + T_cam_map[:3, 3]
    front = v[:, 2] >= NEAR_M
    pts = [v[front]]
    edges = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    a, b = v[edges[:, 0]], v[edges[:, 1]]
    cross = (a[:, 2] >= NEAR_M) != (b[:, 2] >= NEAR_M)
    if cross.any():
        a, b = a[cross], b[cross]
        f = (NEAR_M - a[:, 2]) / (b[:, 2] - a[:, 2])
        pts.append(a + (b - a) * f[:, None])
    p = np.concatenate(pts)
    if len(p) == 0:
        return None
    uv = p[:, :2] / p[:, 2:3]
    return np.stack([K[0, 0] * uv[:, 0] + K[0, 2], K[1, 1] * uv[:, 1] + K[1, 2]], 1)


def amodal_box(
    verts_map: np.ndarray, tris: np.ndarray, cam: CameraIntrinsics, T_map_cam: np.ndarray, clip: bool = True
) -> tuple[float, float, float, float] | None:
    """Edge-convention box of the whole mesh in ``cam``; ``None`` if it is behind or outside the image."""
    T_cam_map = np.linalg.inv(T_map_cam)
    uv = _project_clipped(verts_map, tris, T_cam_map, cam.K)
    if uv is None:
        return None
    x0, y0 = uv.min(0) + 0.5
    x1, y1 = uv.max(0) + 0.5
    if clip:
        x0, y0 = max(x0, 0.0), max(y0, 0.0)
        x1, y1 = min(x1, float(cam.width)), min(y1, float(cam.height))
        if x1 <= x0 or y1 <= y0:
            return None
    return (float(x0), float(y0), float(x1), float(y1))


def visible_objects(
    renderer: Renderer,
    view: CameraView,
    cam: CameraIntrinsics,
    T_map_cam: np.ndarray,
    min_pixels: int = 1,
    samples: int = 1600,
) -> list[VisibleObject]:
    """The labelled objects with at least ``min_pixels`` pixels in ``view`` (rendered with ``cam``)."""
    ids, counts = np.unique(view.object_id, return_counts=True)
    by_id = {o.id: o for o in renderer.world.objects}
    out = []
    T_cam_map = np.linalg.inv(T_map_cam)
    for oid, n in zip(ids.tolist(), counts.tolist(), strict=True):
        obj = by_id.get(oid)
        if oid == 0 or obj is None or obj.label is None or n < min_pixels:
            continue
        mask = view.object_id == oid
        rows = np.flatnonzero(mask.any(1))
        cols = np.flatnonzero(mask.any(0))
        box = (float(cols[0]), float(rows[0]), float(cols[-1] + 1), float(rows[-1] + 1))
        verts, tris = renderer.object_meshes[oid]
        full = amodal_box(verts, tris, cam, T_map_cam, clip=False)
        if full is None:  # cannot happen for an object with pixels; keep the visible box
            full = box
        fx0, fy0, fx1, fy1 = full
        # Sample the unclipped projection (bounded to a generous window around the image).
        w, h = cam.width, cam.height
        fx0, fx1 = max(fx0, -w), min(fx1, 2.0 * w)
        fy0, fy1 = max(fy0, -h), min(fy1, 2.0 * h)
        step = max(1.0, math.sqrt((fx1 - fx0) * (fy1 - fy0) / samples))
        us = np.arange(fx0 + step / 2, fx1, step) - 0.5
        vs = np.arange(fy0 + step / 2, fy1, step) - 0.5
        uu, vv = np.meshgrid(us, vs)
        uv = np.stack([uu.ravel(), vv.ravel()], 1)
        alone = renderer.isolated_hits(oid, cam, T_map_cam, uv)
        ui, vi = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
        inside = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
        seen = np.zeros(len(uv), bool)
        seen[inside] = view.object_id[vi[inside], ui[inside]] == oid
        n_alone = int(alone.sum())
        frac = float((seen & alone).sum() / n_alone) if n_alone else 0.0
        clipped = (max(full[0], 0.0), max(full[1], 0.0), min(full[2], float(w)), min(full[3], float(h)))
        centre = np.array([obj.xy[0], obj.xy[1], obj.z0 + obj.size[2] / 2])
        dist = float(np.linalg.norm(T_cam_map[:3, :3] @ centre + T_cam_map[:3, 3]))
        out.append(VisibleObject(oid, obj.label, box, clipped, min(frac, 1.0), int(n), dist))
    return out
