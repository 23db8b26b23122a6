"""Result dataclasses as plain JSON-ready dicts, written once instead of a key list per class."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from pathlib import PurePath
from typing import Any

__all__ = ["plain_fields"]


def _plain(v: Any) -> Any:
    if isinstance(v, PurePath):
        return str(v)
    if isinstance(v, (tuple, list)):
        return list(v)
    if isinstance(v, dict):
        return dict(v)
    return v


def plain_fields(obj: Any, *, drop: Iterable[str] = (), **replace: Any) -> dict[str, Any]:
    """The fields of the dataclass instance ``obj`` in declaration order, for JSON.

    Paths become strings, tuples lists, and lists and dicts (``Counter`` included) are copied one
    level deep. ``replace`` gives a field another value in its place (a count for a list, a rounded
    float); a ``replace`` key that is not a field is added at the end (a derived property); ``drop``
    leaves fields out.
    """
    skip = set(drop)
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        if f.name in skip:
            continue
        out[f.name] = replace.pop(f.name) if f.name in replace else _plain(getattr(obj, f.name))
    out.update(replace)
    return out
