"""What a replay writes besides ``run.json``: the map's pictures, its description files, the SLAM map
in map_server format, the probability layers, and one ``detections.jsonl`` line per frame."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from toolkit.errors import UsageError
from toolkit.files import atomic_output, atomic_write_text
from toolkit.fusion import SemanticFusion
from toolkit.pipeline import FrameResult
from toolkit.records import OccupancyGrid
from toolkit.semantic_map import SemanticMap

__all__ = ["MAP_FILES", "draw_map", "frame_record", "write_outputs"]

MAP_FILES = (
    "semantic_map.txt",
    "semantic_map.json",
    "map.pgm",
    "map.yaml",
    "layers.npz",
    "semantic_map.png",
    "semantic_map_raw.png",
)


def _r(values: Any, nd: int) -> list[float]:
    return [round(float(v), nd) for v in values]


def _f32(v: Any) -> float:
    """``v`` as the shortest decimal that reads back as the same float32."""
    return float(np.format_float_positional(np.float32(v), unique=True, trim="-"))


def frame_record(res: FrameResult, classes: tuple[str, ...]) -> dict[str, Any]:
    """The ``detections.jsonl`` line of one frame: every box that reached the map with what it became
    (its point in the camera and map frames, cell, footprint size, instance, or why it was skipped),
    and the detector's own boxes (``fresh``, exact)."""
    boxes = []
    for b, o in zip(res.boxes.boxes_xyxy, res.observations.observations, strict=True):
        rec: dict[str, Any] = {
            "box": _r(b, 1),
            "label": classes[o.label],
            "score": round(o.score, 4),
            "propagated": o.propagated,
        }
        if o.point_cam is not None and o.point_map is not None:
            rec.update(point_cam=_r(o.point_cam, 4), point_map=_r(o.point_map, 4), cell=list(o.cell) if o.cell else None)
        if o.skipped is None:
            rec.update(footprint_cells=o.footprint_cells, instance=o.instance)
        else:
            rec["skipped"] = o.skipped
        boxes.append(rec)
    # The detector's own boxes keep every bit of their float32 values (9 significant digits), so that
    # replaying them (``semmap replay --detections``) gives the same map.
    fresh = [
        {"box": [_f32(v) for v in b], "label": classes[int(lab)], "score": _f32(sc)}
        for b, lab, sc in zip(res.fresh.boxes_xyxy, res.fresh.labels, res.fresh.scores, strict=True)
    ]
    return {"index": res.index, "stamp_ns": res.stamp_ns, "boxes": boxes, "fresh": fresh}


def write_outputs(
    out: Path, smap: SemanticMap, fusion: SemanticFusion, grid: OccupancyGrid, classes: tuple[str, ...]
) -> list[str]:
    """Write the map files (:data:`MAP_FILES`) into ``out``, each atomically; return their names."""
    import cv2

    atomic_write_text(out / "semantic_map.txt", smap.description())
    atomic_write_text(out / "semantic_map.json", smap.as_json() + "\n")
    # map_server format: PGM rows top-down (the grid's last row first), 254 free, 0 occupied, 205 unknown.
    pgm = np.where(grid.data < 0, 205, np.where(grid.data >= 65, 0, 254)).astype(np.uint8)[::-1]
    ok, buf = cv2.imencode(".pgm", pgm)
    if not ok:
        raise UsageError("cannot encode map.pgm")
    with atomic_output(out / "map.pgm") as tmp:
        tmp.write_bytes(buf.tobytes())
    ox, oy, oyaw = grid.origin_xy_yaw
    atomic_write_text(
        out / "map.yaml",
        f"image: map.pgm\nresolution: {grid.resolution_m}\norigin: [{ox}, {oy}, {oyaw}]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n",
    )
    with atomic_output(out / "layers.npz") as tmp, tmp.open("wb") as f:
        np.savez_compressed(
            f,
            probabilities=fusion.probabilities(),
            classes=np.array(classes),
            resolution=grid.resolution_m,
            origin=np.array(grid.origin_xy_yaw),
        )
    draw_map(out, smap, fusion, grid, classes)
    return list(MAP_FILES)


def draw_map(out: Path, smap: SemanticMap, fusion: SemanticFusion, grid: OccupancyGrid, classes: tuple[str, ...]) -> None:
    """``semantic_map.png`` (numbered rectangles over the grid) and ``semantic_map_raw.png`` (labelled cells)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch, Rectangle
    from matplotlib.transforms import Affine2D

    palette = plt.get_cmap("tab10")
    ox, oy, yaw = grid.origin_xy_yaw
    res = grid.resolution_m
    extent = (ox, ox + grid.width * res, oy, oy + grid.height * res)
    shade = np.where(grid.data < 0, 0.7, np.where(grid.data >= 65, 0.0, 1.0))
    lab = fusion.labelled()
    # One figure for both pictures: the grid, axes and legend are drawn and laid out once, and only
    # the layer on top changes (half the time of two figures).
    fig, ax = plt.subplots(figsize=(9, 9 * grid.height / max(grid.width, 1) + 0.8), dpi=_DPI)
    try:
        # Everything is drawn in the grid's own frame (cells as they lie from its origin) and, on a
        # map whose origin has a yaw, turned about the origin into the map frame.
        rot = Affine2D().rotate_around(ox, oy, yaw) + ax.transData if yaw else ax.transData
        ax.imshow(shade, cmap="gray", vmin=0, vmax=1, origin="lower", extent=extent, interpolation="nearest", transform=rot)
        if yaw:
            corners = grid.cell_to_world(np.array([[0, 0], [grid.width, 0], [grid.width, grid.height], [0, grid.height]]) - 0.5)
            ax.set_xlim(corners[:, 0].min(), corners[:, 0].max())
            ax.set_ylim(corners[:, 1].min(), corners[:, 1].max())
            ax.set_aspect("equal")
        ax.legend(
            handles=[Patch(color=palette(k % 10), label=c) for k, c in enumerate(classes)],
            loc="upper left",
            bbox_to_anchor=(1, 1),
            fontsize=8,
        )
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title("labelled cells before post-processing")
        fig.tight_layout()
        rgba = np.zeros((*grid.data.shape, 4))
        for k in range(len(classes)):
            rgba[lab[k]] = (*palette(k % 10)[:3], 1.0)
        cells = ax.imshow(rgba, origin="lower", extent=extent, interpolation="nearest", transform=rot)
        _save_canvas(fig, out / "semantic_map_raw.png")
        cells.remove()
        for o in smap.objects:
            c = palette(classes.index(o.label) % 10)
            x0, y0 = ox + o.x * res, oy + o.y * res
            ax.add_patch(Rectangle((x0, y0), o.w * res, o.h * res, fc=(*c[:3], 0.45), ec=c, lw=2, transform=rot))
            ax.text(x0, y0 + o.h * res, str(o.id), fontsize=7, color="black", va="bottom", transform=rot)
        ax.set_title("semantic map")
        _save_canvas(fig, out / "semantic_map.png")
    finally:
        plt.close(fig)


_DPI = 90


def _save_canvas(fig: Any, path: Path) -> None:
    """Render ``fig`` once on its Agg canvas and write the pixels as PNG (atomically). ``savefig``
    drew the figure and then encoded it through PIL at its slowest compression; OpenCV's encoder
    at level 3 writes the same pixels in a fraction of the time."""
    import cv2

    fig.canvas.draw()
    rgba = np.asarray(fig.canvas.buffer_rgba())
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise UsageError(f"cannot encode {path.name}")
    with atomic_output(path) as tmp:
        tmp.write_bytes(buf.tobytes())
