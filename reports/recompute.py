"""What a report computes again instead of reading it: the repaired real depth frames of Fig. 8 (the
evaluation records their names and the repair config, not the pixels). The MGP strip's frames are
read back from the session in :mod:`reports.strip`."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.config import RepairConfig

__all__ = ["repaired_examples"]


def repaired_examples(
    eval_repair: dict[str, Any], root: Path | None, most: int = 4
) -> tuple[RepairConfig, list[tuple[str, np.ndarray, np.ndarray]]] | str:
    """Up to ``most`` of the masked real frames an ``eval repair`` document scored, as ``(name, raw,
    repaired)`` with the repair config it recorded; or why they cannot be drawn."""
    from toolkit.repair import repair_depth
    from toolkit.repair_eval import masked_real_samples

    names = (eval_repair.get("sources", {}).get("masked_real") or {}).get("samples") or []
    if root is None or not names:
        return "no real frames in this evaluation" if not names else "$SEMMAP_REALDATA is not set or absent"
    known = {f.name for f in dataclasses.fields(RepairConfig)}
    cfg = RepairConfig(**{k: v for k, v in (eval_repair.get("config") or {}).items() if k in known})
    samples = [s for s in masked_real_samples(root) if s[0] in names]
    if not samples:
        return f"the frames of the evaluation are not under {root}"
    pick = (
        sorted({round(i * (len(samples) - 1) / (most - 1)) for i in range(most)})
        if len(samples) > most
        else list(range(len(samples)))
    )
    rows = []
    for i in pick:
        name, _, raw, _, guide = samples[i]
        g = guide if cfg.range_ref == "guide" and guide is not None else None
        c = cfg if cfg.range_ref != "guide" or g is not None else dataclasses.replace(cfg, range_ref="median")
        rows.append((name, raw, repair_depth(raw, c, g).depth))
    return cfg, rows
