"""Where the real public data files live: one rule for every command, report and benchmark."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["DEFAULT_REALDATA", "realdata_root"]

DEFAULT_REALDATA = Path("../shared/realdata")
"""The folder looked in when ``$SEMMAP_REALDATA`` is not set (relative to the working directory)."""


def realdata_root(explicit: str | os.PathLike[str] | None = None) -> Path | None:
    """The real-data folder: ``explicit`` when given, else ``$SEMMAP_REALDATA``, else
    ``../shared/realdata`` from here or beside this checkout; ``None`` when none of them is a folder."""
    if explicit is not None:
        return Path(explicit) if Path(explicit).is_dir() else None
    env = os.environ.get("SEMMAP_REALDATA")
    cands = [Path(env)] if env else []
    cands += [DEFAULT_REALDATA, Path(__file__).resolve().parents[2] / "shared" / "realdata"]
    return next((c for c in cands if c.is_dir()), None)
