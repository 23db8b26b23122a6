"""Reading back the files a replay run wrote, checked where they are read.

A run folder may be damaged (a disk filled up, an editor saved half a file, someone tried a change
by hand); the commands that read one (``query``, ``eval map``, ``report``, ``replay --resume``) then
say which file, line or key is wrong and stop with one line, never with a traceback or a number made
up from a damaged value. Each reader returns plain data of the types its writer writes.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from toolkit.errors import InputError

__all__ = ["json_lines", "number", "read_detections_jsonl", "read_json", "read_json_object", "read_semantic_map"]


def read_json(path: str | Path, what: str = "JSON file") -> Any:
    """The JSON document in ``path``.

    Raises:
        InputError: unreadable, not UTF-8 text, or not JSON, naming the file, line and column.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as err:
        raise InputError(f"{p}: cannot read the {what} ({err.strerror or err})") from None
    except UnicodeDecodeError:
        raise InputError(f"{p}: not a text file (expected the {what}, JSON)") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise InputError(f"{p}: the {what} is not valid JSON (line {err.lineno}, column {err.colno}: {err.msg})") from None


def read_json_object(path: str | Path, what: str = "JSON file") -> dict[str, Any]:
    """:func:`read_json` of a document that must be a JSON object."""
    data = read_json(path, what)
    if not isinstance(data, dict):
        raise InputError(f"{path}: the {what} is a JSON {type(data).__name__}, not an object")
    return data


def number(value: Any, where: str, *, integer: bool = False) -> float:
    """``value`` as a finite number (an integer when ``integer``).

    Raises:
        InputError: not a number (booleans are not numbers), or NaN/infinite; ``where`` names the key.
    """
    ok = isinstance(value, int) if integer else isinstance(value, int | float)
    if isinstance(value, bool) or not ok or not math.isfinite(value):
        raise InputError(f"{where}: {value!r} is not a finite {'integer' if integer else 'number'}")
    return value


def _numbers(value: Any, n: int, where: str) -> list[float]:
    if not isinstance(value, list) or len(value) != n:
        raise InputError(f"{where}: {value!r} is not a list of {n} numbers")
    return [number(v, f"{where}[{i}]") for i, v in enumerate(value)]


def read_semantic_map(path: str | Path) -> dict[str, Any]:
    """A run's ``semantic_map.json``, every key its readers use checked for type and finiteness.

    Raises:
        InputError: naming the file, the object and the key.
    """
    p = Path(path)
    data = read_json_object(p, "semantic map")
    number(data.get("resolution_m"), f"{p}: resolution_m")
    if not data["resolution_m"] > 0:
        raise InputError(f"{p}: resolution_m {data['resolution_m']!r} is not positive")
    _numbers(data.get("origin"), 3, f"{p}: origin")
    size = data.get("size")
    if not isinstance(size, list) or len(size) != 2:
        raise InputError(f"{p}: size {size!r} is not [width, height]")
    for i, v in enumerate(size):
        number(v, f"{p}: size[{i}]", integer=True)
    objects = data.get("objects")
    if not isinstance(objects, list):
        raise InputError(f"{p}: 'objects' is {'missing' if objects is None else 'a ' + type(objects).__name__}, not a list")
    for k, o in enumerate(objects):
        where = f"{p}: objects[{k}]"
        if not isinstance(o, dict):
            raise InputError(f"{where} is a {type(o).__name__}, not an object")
        if not isinstance(o.get("label"), str) or not o["label"]:
            raise InputError(f"{where}.label {o.get('label')!r} is not a class name")
        for key in ("id", "cells", "evidence_detected", "evidence_propagated"):
            number(o.get(key), f"{where}.{key}", integer=True)
        number(o.get("probability"), f"{where}.probability")
        _numbers(o.get("cell_rect"), 4, f"{where}.cell_rect")
        _numbers(o.get("world_rect_m"), 4, f"{where}.world_rect_m")
        _numbers(o.get("centre_m"), 2, f"{where}.centre_m")
        for key in ("frames", "detections", "looked_at", "judged", "stood_out"):
            if key in o:
                number(o[key], f"{where}.{key}", integer=True)
        if "viewpoint_spread_m" in o:
            number(o["viewpoint_spread_m"], f"{where}.viewpoint_spread_m")
        for key in ("mean_score", "top_m"):
            if key in o:
                number(o[key], f"{where}.{key}")
    return data


def _boxes(items: Any, where: str, classes: tuple[str, ...]) -> list[dict[str, Any]]:
    if not isinstance(items, list):
        raise InputError(f"{where} is {'missing' if items is None else 'a ' + type(items).__name__}, not a list of boxes")
    for i, b in enumerate(items):
        w = f"{where}[{i}]"
        if not isinstance(b, dict):
            raise InputError(f"{w} is a {type(b).__name__}, not a box")
        _numbers(b.get("box"), 4, f"{w}.box")
        number(b.get("score"), f"{w}.score")
        if b.get("label") not in classes:
            raise InputError(f"{w}.label {b.get('label')!r} is not one of the classes {list(classes)}")
        if not isinstance(b.get("propagated", False), bool):
            raise InputError(f"{w}.propagated {b.get('propagated')!r} is not true or false")
    return items


def json_lines(path: str | Path, what: str = "frame record") -> Iterator[tuple[str, dict[str, Any]]]:
    """``("<file>: line <n>", record)`` for every non-empty line of a JSON-lines file.

    Raises:
        InputError: unreadable, not UTF-8, or a line that is not a JSON object, naming the file and line.
    """
    p = Path(path)
    try:
        with p.open(encoding="utf-8") as f:
            for n, line in enumerate(f, 1):
                if not line.strip():
                    continue
                where = f"{p}: line {n}"
                try:
                    r = json.loads(line)
                except json.JSONDecodeError as err:
                    raise InputError(f"{where} is not JSON ({err.msg}, column {err.colno})") from None
                if not isinstance(r, dict):
                    raise InputError(f"{where} is a JSON {type(r).__name__}, not a {what}")
                yield where, r
    except OSError as err:
        raise InputError(f"{p}: cannot read ({err.strerror or err})") from None
    except UnicodeDecodeError:
        raise InputError(f"{p}: not a text file (expected one JSON {what} per line)") from None


def read_detections_jsonl(path: str | Path, classes: tuple[str, ...]) -> list[dict[str, Any]]:
    """Every line of a run's ``detections.jsonl`` (``stamp_ns``, ``boxes``, ``fresh``), checked.

    Raises:
        InputError: naming the file, the line and the key.
    """
    out = []
    for where, r in json_lines(path):
        number(r.get("stamp_ns"), f"{where}: stamp_ns", integer=True)
        _boxes(r.get("boxes"), f"{where}: boxes", classes)
        _boxes(r.get("fresh"), f"{where}: fresh", classes)
        out.append(r)
    return out
