"""Finding out what each report input is and loading it, without recomputing anything it recorded.

An input is one of:

- a replay run folder (``run.json`` and the map files ``semmap replay`` writes);
- a training run folder (``metrics.csv``, with ``best.pt``/``last.pt``, ``summary.json`` and ``plots/``
  when present);
- a ``semmap report paper`` folder (``paper.json``): everything that run produced;
- a JSON file written by ``semmap bench …`` (told by its ``benchmark`` or ``bench`` key) or by
  ``semmap eval repair`` / ``semmap eval detect`` (told by their structure).

Every file whose numbers reach a table becomes a :class:`Source` with a short id (``S1``, ``S2``…);
table cells point into it with a JSON pointer, so a reader (and the tests) can check every number.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from toolkit.errors import InputError, SemmapError, UsageError
from toolkit.runfiles import number, read_json, read_semantic_map
from toolkit.schema import check_read, shape_errors

__all__ = [
    "BENCH_KINDS",
    "Inputs",
    "ReplayRun",
    "ReportInputError",
    "Source",
    "SourceRegistry",
    "TrainRun",
    "collect_inputs",
    "pointer",
    "read_csv_rows",
    "resolve_pointer",
]

BENCH_KINDS = ("repair", "detect", "mgp", "fusion", "replay", "replay_scaling", "read", "simulate")


class ReportInputError(SemmapError):
    """A report input cannot be read or is not what it claims to be (exit code 1)."""


@dataclass
class Source:
    """A file the report takes numbers from.

    Attributes:
        id: short name cited by table cells (``S1``…).
        path: the file.
        kind: ``json``, ``csv`` (rows as a list of dicts), ``checkpoint`` (the checkpoint's ``meta``)
            or ``paper`` (:data:`reports.paper_values.PAPER`).
        data: the loaded content the pointers resolve in.
        label: what the file is, in words.
        doc: which semmap document it is, a key of :data:`toolkit.schema.DOCUMENTS` (``run``,
            ``bench/repair``, ...): every pointer the report reads in it must be declared there.
    """

    id: str
    path: Path
    kind: str
    data: Any
    label: str
    doc: str

    def get(self, pointer: str, default: Any = ...) -> Any:
        """The value at a JSON pointer; without a default, a missing key is a :class:`ReportInputError`.

        The pointer must be one :data:`toolkit.schema.DOCUMENTS` declares for this document: what the
        report reads is what its writer promises to write."""
        check_read(self.doc, pointer)
        try:
            return resolve_pointer(self.data, pointer)
        except KeyError:
            if default is not ...:
                return default
            raise ReportInputError(f"{self.path}: missing key {pointer!r} ({self.label})") from None


class SourceRegistry:
    """Numbered sources, one per file."""

    def __init__(self) -> None:
        self.sources: list[Source] = []
        self._by_path: dict[tuple[Path, str], Source] = {}

    def add(self, path: Path, kind: str, data: Any, label: str, doc: str) -> Source:
        """Number a source; a JSON document is checked for its shape first.

        Raises:
            ReportInputError: a JSON document that is not an object, or holds a plain value where its
                schema declares keys (:func:`toolkit.schema.shape_errors`)."""
        key = (path.resolve(), kind)
        if key in self._by_path:
            return self._by_path[key]
        if kind == "json":
            if not isinstance(data, dict):
                raise ReportInputError(f"{path}: a JSON {type(data).__name__}, not an object ({label})")
            wrong = shape_errors(doc, data)
            if wrong:
                raise ReportInputError(f"{path}: {wrong[0]} ({label})")
        src = Source(f"S{len(self.sources) + 1}", path, kind, data, label, doc)
        self.sources.append(src)
        self._by_path[key] = src
        return src


def _unescape(token: str) -> str:
    return token.replace("~1", "/").replace("~0", "~")


def resolve_pointer(data: Any, pointer: str) -> Any:
    """RFC 6901 JSON pointer lookup (``/a/0/b``); raises ``KeyError`` when a step is missing."""
    if pointer in ("", "/"):
        return data
    cur = data
    for raw in pointer.lstrip("/").split("/"):
        tok = _unescape(raw)
        if isinstance(cur, list):
            if not tok.isdigit() or int(tok) >= len(cur):
                raise KeyError(pointer)
            cur = cur[int(tok)]
        elif isinstance(cur, dict):
            if tok not in cur:
                raise KeyError(pointer)
            cur = cur[tok]
        else:
            raise KeyError(pointer)
    return cur


def pointer(*parts: str | int) -> str:
    """A JSON pointer from keys (escaping ``~`` and ``/``)."""
    return "".join("/" + str(p).replace("~", "~0").replace("/", "~1") for p in parts)


def read_csv_rows(path: Path) -> list[dict[str, Any]]:
    """Rows of a CSV file as dicts; integers and floats converted, other cells kept as text."""

    def conv(v: str) -> Any:
        if v.lstrip("-").isdigit():
            return int(v)
        try:
            return float(v)
        except ValueError:
            return v

    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        rows = []
        for row in reader:
            if None in row or any(v is None for v in row.values()):
                raise ReportInputError(
                    f"{path}: line {reader.line_num} has {len(row.get(None) or []) + sum(v is not None for v in row.values())} "
                    f"cells, the header {len(reader.fieldnames or [])}"
                )
            rows.append({k: conv(v) for k, v in row.items()})
        return rows


def _load_json(path: Path) -> Any:
    """:func:`toolkit.runfiles.read_json` (one wording for every JSON file semmap reads back), its
    error as a report input error."""
    try:
        return read_json(path, "file")
    except InputError as err:
        raise ReportInputError(str(err)) from None


# ------------------------------------------------------------------------------------------------ records
@dataclass
class ReplayRun:
    """A replay run folder."""

    dir: Path
    name: str
    run: Source
    evaluation: Source | None
    semantic_map: Source | None
    detections: Path | None
    map_png: Path | None
    raw_png: Path | None

    @property
    def mgp(self) -> str:
        """``forward``, ``backward``, ``both`` or ``off``."""
        m = self.run.data.get("mgp")
        return str(m.get("direction", "forward")) if isinstance(m, dict) else "off"

    @property
    def detector(self) -> str:
        """``truth`` for the ground-truth oracle, ``recorded`` for boxes an earlier run recorded
        (``semmap replay --detections``), else ``model``."""
        rec = self.run.data.get("detector")
        if isinstance(rec, dict) and rec.get("kind") == "recorded":
            return "recorded"
        dev = (self.run.data.get("device") or {}).get("detector")
        return "truth" if dev == "truth" else "model"

    @property
    def detect_every(self) -> int:
        return int(((self.run.data.get("config") or {}).get("detector") or {}).get("detect_every", 1))

    @property
    def session_key(self) -> str:
        return str(self.run.data.get("session_checksum") or self.run.data.get("session"))


@dataclass
class TrainRun:
    """A training run folder."""

    dir: Path
    name: str
    metrics: Source
    summary: Source | None
    checkpoint: Source | None
    plots: dict[str, Path] = field(default_factory=dict)


@dataclass
class Inputs:
    """Everything the report reads, by kind."""

    sources: SourceRegistry
    replays: list[ReplayRun] = field(default_factory=list)
    trains: list[TrainRun] = field(default_factory=list)
    benches: dict[str, list[Source]] = field(default_factory=dict)
    eval_repair: list[Source] = field(default_factory=list)
    eval_detect: list[Source] = field(default_factory=list)
    paper: Source | None = None

    @property
    def empty(self) -> bool:
        return not (self.replays or self.trains or self.benches or self.eval_repair or self.eval_detect)


def _unique(name: str, taken: set[str]) -> str:
    out, k = name, 2
    while out in taken:
        out, k = f"{name}-{k}", k + 1
    taken.add(out)
    return out


def _replay(folder: Path, reg: SourceRegistry, taken: set[str]) -> ReplayRun:
    run = _load_json(folder / "run.json")
    if not isinstance(run, dict) or "frames_used" not in run or "timings_ms_per_frame" not in run:
        raise ReportInputError(f"{folder / 'run.json'}: not a semmap replay record (no frames_used/timings_ms_per_frame)")
    name = _unique(folder.name, taken)
    src = reg.add(folder / "run.json", "json", run, f"replay run {name}: run.json", "run")
    found = {}
    for key, value in (run.get("timings_ms_per_frame") or {}).items():
        number(value, f"{folder / 'run.json'}: timings_ms_per_frame.{key}")
    for fname, what, doc in (("evaluation.json", "evaluation", "evaluation"), ("semantic_map.json", "map", "semantic_map")):
        if (folder / fname).exists():
            data = read_semantic_map(folder / fname) if doc == "semantic_map" else _load_json(folder / fname)
            found[doc] = reg.add(folder / fname, "json", data, f"replay run {name}: {what}", doc)
    ev, sm = found.get("evaluation"), found.get("semantic_map")

    def opt(n: str) -> Path | None:
        return folder / n if (folder / n).exists() else None

    return ReplayRun(folder, name, src, ev, sm, opt("detections.jsonl"), opt("semantic_map.png"), opt("semantic_map_raw.png"))


def _checkpoint_meta(path: Path) -> dict[str, Any] | None:
    """A checkpoint's ``meta`` (classes, base net, command, dataset…), or ``None`` when unreadable."""
    try:
        import torch

        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:
        return None
    meta = payload.get("meta") if isinstance(payload, dict) else None
    return json.loads(json.dumps(meta, default=str)) if isinstance(meta, dict) else None


#: the columns of a training run's metrics.csv that hold numbers (loss may be NaN: a run that diverged)
_TRAIN_NUMBERS = ("epoch", "iterations", "lr", "loss", "loss_cls", "loss_box", "val_voc_map", "val_coco_map", "seconds")


def _train(folder: Path, reg: SourceRegistry, taken: set[str]) -> TrainRun:
    csv_path = folder / "metrics.csv"
    try:
        rows = read_csv_rows(csv_path)
    except (OSError, csv.Error, UnicodeDecodeError) as e:
        raise ReportInputError(f"{csv_path}: cannot read as CSV ({e})") from None
    need = {"epoch", "loss", "val_voc_map"}
    if rows and not need <= set(rows[0]):
        raise ReportInputError(
            f"{csv_path}: not a semmap training log (columns {sorted(rows[0])} lack {sorted(need - set(rows[0]))})"
        )
    if not rows:
        raise ReportInputError(f"{csv_path}: no epoch finished yet (only the header)")
    for n, row in enumerate(rows, 2):  # line 1 is the header
        for col, v in row.items():
            if col in _TRAIN_NUMBERS and (isinstance(v, bool) or not isinstance(v, int | float)):
                raise ReportInputError(f"{csv_path}: line {n}, column {col}: {v!r} is not a number")
        if not (isinstance(row["epoch"], int) and row["epoch"] >= 1):
            raise ReportInputError(f"{csv_path}: line {n}: epoch {row['epoch']!r} is not an epoch number (1, 2, ...)")
    name = _unique(folder.name, taken)
    metrics = reg.add(csv_path, "csv", rows, f"training run {name}: metrics.csv", "train_metrics")
    summary = None
    if (folder / "summary.json").exists():
        summary = reg.add(
            folder / "summary.json", "json", _load_json(folder / "summary.json"), f"training run {name}: summary", "train_summary"
        )
    ckpt = None
    for n in ("best.pt", "last.pt"):
        if (folder / n).exists():
            meta = _checkpoint_meta(folder / n)
            if meta is not None:
                ckpt = reg.add(folder / n, "checkpoint", meta, f"training run {name}: {n} metadata", "checkpoint")
                break
    plots = {p.stem: p for p in sorted((folder / "plots").glob("*.png"))} if (folder / "plots").is_dir() else {}
    return TrainRun(folder, name, metrics, summary, ckpt, plots)


def _json_kind(path: Path, data: Any) -> str:
    if not isinstance(data, dict):
        raise ReportInputError(f"{path}: a JSON {type(data).__name__}, not a semmap benchmark or evaluation object")
    bench = data.get("benchmark", data.get("bench"))
    if isinstance(bench, str):
        if bench not in BENCH_KINDS:
            raise ReportInputError(f"{path}: unknown benchmark {bench!r} (known: {', '.join(BENCH_KINDS)})")
        return f"bench:{bench}"
    if isinstance(data.get("sources"), dict) and all(isinstance(v, dict) and "methods" in v for v in data["sources"].values()):
        return "eval:repair"
    if "voc_map" in data and isinstance(data.get("per_class"), dict):
        return "eval:detect"
    keys = ", ".join(sorted(data)[:8]) or "none"
    raise ReportInputError(
        f"{path}: not a semmap benchmark or evaluation (no 'benchmark' key, no eval repair 'sources', no eval detect 'voc_map'; keys: {keys})"
    )


def _add_json(path: Path, inputs: Inputs) -> None:
    data = _load_json(path)
    kind = _json_kind(path, data)
    if kind.startswith("bench:"):
        b = kind.split(":", 1)[1]
        inputs.benches.setdefault(b, []).append(
            inputs.sources.add(path, "json", data, f"semmap bench {b}: {path.name}", f"bench/{b}")
        )
    elif kind == "eval:repair":
        inputs.eval_repair.append(inputs.sources.add(path, "json", data, f"semmap eval repair: {path.name}", "eval_repair"))
    else:
        inputs.eval_detect.append(inputs.sources.add(path, "json", data, f"semmap eval detect: {path.name}", "eval_detect"))


PAPER_FILE = "paper.json"


def collect_inputs(paths: Sequence[str | Path]) -> Inputs:
    """Classify and load every input (see the module doc).

    Raises:
        UsageError: no inputs, or a path that does not exist.
        ReportInputError: an input of no known kind, unreadable, or missing what its kind needs.
    """
    if not paths:
        raise UsageError("give at least one input: replay or training run folders, bench or eval JSON files")
    inputs = Inputs(SourceRegistry())
    taken: set[str] = set()
    queue = [Path(p) for p in paths]
    seen: set[Path] = set()
    while queue:
        p = queue.pop(0)
        if not p.exists():
            raise UsageError(f"{p}: no such file or folder")
        if p.resolve() in seen:
            continue
        seen.add(p.resolve())
        if p.is_file() and p.name in ("run.json", "metrics.csv", PAPER_FILE):
            p = p.parent
        if p.is_dir():
            if (p / PAPER_FILE).exists():
                paper = _load_json(p / PAPER_FILE)
                if not isinstance(paper, dict) or not isinstance(paper.get("inputs"), list):
                    raise ReportInputError(f"{p / PAPER_FILE}: not a semmap report paper record (no 'inputs' list)")
                inputs.paper = inputs.sources.add(
                    p / PAPER_FILE, "json", paper, "semmap report paper: the reproduction's record", "paper"
                )
                queue.extend(p / str(i) for i in paper["inputs"])
            elif (p / "run.json").exists():
                inputs.replays.append(_replay(p, inputs.sources, taken))
            elif (p / "metrics.csv").exists():
                inputs.trains.append(_train(p, inputs.sources, taken))
            else:
                raise ReportInputError(
                    f"{p}: not a replay run (no run.json), a training run (no metrics.csv) or a report paper folder (no paper.json)"
                )
        elif p.suffix.lower() == ".json":
            _add_json(p, inputs)
        else:
            raise ReportInputError(f"{p}: not a JSON file, a replay run folder or a training run folder")
    return inputs
