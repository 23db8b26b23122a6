"""Detection metrics: Pascal VOC AP at IoU 0.5 (all-point and VOC07 11-point) and COCO mAP@[.5:.95].

VOC: per class, detections sorted by score are matched greedily to unmatched ground truth of their
image with IoU >= 0.5; a match to a ``difficult`` box counts neither way; AP is the area under the
interpolated precision-recall curve (all points), or the mean of the interpolated precision at
recall 0, 0.1, ..., 1 (VOC07). Boxes are in pixel-edge coordinates, IoU without VOC's +1.

COCO: the same greedy matching (ignored ground truth can absorb detections, which are then ignored)
at each IoU threshold 0.50:0.05:0.95, up to 100 detections per image, precision interpolated at 101
recall points; mAP is the mean over thresholds and classes with ground truth. This follows
pycocotools' ``COCOeval`` for ``iouType='bbox'``, area range ``all``; the tests check agreement.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toolkit.geometry import iou_matrix

__all__ = ["DetectionSet", "coco_map", "iou_matrix", "pr_curve", "voc_ap"]


@dataclass
class DetectionSet:
    """Per-image ground truth and detections for one evaluation.

    ``gt[i] = (boxes (G, 4), labels (G,), difficult (G,))``; ``det[i] = (boxes (D, 4), labels (D,), scores (D,))``.
    Labels are 1-based class indices.
    """

    gt: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
    det: list[tuple[np.ndarray, np.ndarray, np.ndarray]]


def pr_curve(ds: DetectionSet, label: int, iou_thr: float = 0.5) -> tuple[np.ndarray, np.ndarray, int]:
    """VOC-style ``(recall, precision, n_positive)`` for one class."""
    scores, tps, fps = [], [], []
    npos = 0
    for (gb, gl, gd), (db, dl, dsc) in zip(ds.gt, ds.det, strict=True):
        gm = gl == label
        g, gdiff = gb[gm], gd[gm]
        npos += int((~gdiff).sum())
        dm = dl == label
        d, s = db[dm], dsc[dm]
        order = np.argsort(-s, kind="stable")
        d, s = d[order], s[order]
        ious = iou_matrix(d, g)
        used = np.zeros(len(g), bool)
        for k in range(len(d)):
            scores.append(s[k])
            if len(g) == 0:
                tps.append(0)
                fps.append(1)
                continue
            j = int(np.argmax(ious[k]))
            if ious[k, j] >= iou_thr:
                if gdiff[j]:
                    tps.append(0)
                    fps.append(0)
                elif not used[j]:
                    used[j] = True
                    tps.append(1)
                    fps.append(0)
                else:
                    tps.append(0)
                    fps.append(1)
            else:
                tps.append(0)
                fps.append(1)
    if not scores:
        return np.zeros(0), np.zeros(0), npos
    order = np.argsort(-np.array(scores), kind="stable")
    tp = np.cumsum(np.array(tps)[order])
    fp = np.cumsum(np.array(fps)[order])
    rec = tp / max(npos, 1)
    prec = tp / np.maximum(tp + fp, np.finfo(float).eps)
    return rec, prec, npos


def voc_ap(rec: np.ndarray, prec: np.ndarray, use_07: bool = False) -> float:
    """Area under the interpolated PR curve (all points), or the VOC07 11-point mean."""
    if rec.size == 0:
        return 0.0
    if use_07:
        return float(np.mean([prec[rec >= t].max() if (rec >= t).any() else 0.0 for t in np.linspace(0, 1, 11)]))
    mrec = np.concatenate([[0.0], rec, [1.0]])
    mpre = np.concatenate([[0.0], prec, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    idx = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]))


def coco_map(ds: DetectionSet, labels: list[int], max_dets: int = 100) -> dict[str, float]:
    """COCO mAP@[.5:.95], AP50 and AP75 (bbox, all areas, ``max_dets`` per image)."""
    thrs = np.linspace(0.5, 0.95, 10)
    rec_pts = np.linspace(0, 1, 101)
    ap = np.full((len(thrs), len(labels)), np.nan)
    for ci, label in enumerate(labels):
        per_t: list[list[tuple[float, int, int]]] = [[] for _ in thrs]  # (score, tp, ignore)
        npos = 0
        for (gb, gl, gd), (db, dl, dsc) in zip(ds.gt, ds.det, strict=True):
            g, gi = gb[gl == label], gd[gl == label]
            npos += int((~gi).sum())
            # pycocotools keeps each image's top max_dets detections over all classes... per class and image
            dm = dl == label
            d, s = db[dm], dsc[dm]
            order = np.argsort(-s, kind="mergesort")[:max_dets]
            d, s = d[order], s[order]
            gorder = np.argsort(gi, kind="mergesort")  # not-ignored ground truth first
            g, gi = g[gorder], gi[gorder]
            ious = iou_matrix(d, g)
            for t, thr in enumerate(thrs):
                gm = np.zeros(len(g), bool)
                for k in range(len(d)):
                    best, m = min(thr, 1 - 1e-10), -1
                    for j in range(len(g)):
                        if gm[j]:
                            continue
                        if m > -1 and not gi[m] and gi[j]:
                            break
                        if ious[k, j] < best:
                            continue
                        best, m = ious[k, j], j
                    if m == -1:
                        per_t[t].append((float(s[k]), 0, 0))
                    else:
                        gm[m] = True
                        per_t[t].append((float(s[k]), 1, int(gi[m])))
        if npos == 0:
            continue
        for t in range(len(thrs)):
            rows = per_t[t]
            if not rows:
                ap[t, ci] = 0.0
                continue
            sc = np.array([r[0] for r in rows])
            order = np.argsort(-sc, kind="mergesort")
            tp = np.array([r[1] for r in rows])[order]
            ig = np.array([r[2] for r in rows])[order].astype(bool)
            tp_c = np.cumsum(tp & ~ig)
            fp_c = np.cumsum((tp == 0) & ~ig)
            rc = tp_c / npos
            pr = tp_c / np.maximum(tp_c + fp_c, np.spacing(1))
            pr = np.maximum.accumulate(pr[::-1])[::-1]
            inds = np.searchsorted(rc, rec_pts, side="left")
            q = np.array([pr[i] if i < len(pr) else 0.0 for i in inds])
            ap[t, ci] = float(q.mean())
    valid = ~np.isnan(ap)
    mean = float(ap[valid].mean()) if valid.any() else 0.0
    ap50 = ap[0][~np.isnan(ap[0])]
    ap75 = ap[5][~np.isnan(ap[5])]
    return {"map": mean, "ap50": float(ap50.mean()) if ap50.size else 0.0, "ap75": float(ap75.mean()) if ap75.size else 0.0}
