"""The fuzz suite: damaged sessions, exports, configs and run folders through the real commands.

Every case must end in exit 0 with a sane result, or exit 1/2 with one line that names the input:
never "internal error", never a traceback, never a file written outside the output folder, never a
map built silently from impossible values. The named cases are the ones a fuzz campaign found (each
a regression test); the random ones are seeded, so a failure names a seed that reproduces it.
"""

from __future__ import annotations

import copy
import json
import math
import shutil
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from click.testing import CliRunner, Result
from mutants import MUTATIONS, random_edit, rewrite

from annotate.convert import EXPORT_FILE
from toolkit.cli.main import cli
from toolkit.runfiles import read_semantic_map
from toolkit.session.reader import open_session
from toolkit.sim.session import KinectRig, SimSpec, simulate_session

FORMATS = ("ros1", "ros2-sqlite3", "ros2-mcap", "mcap")
SUFFIX = {"ros1": ".bag", "ros2-sqlite3": "", "ros2-mcap": "", "mcap": ".mcap"}
SPEC = SimSpec(frames=12, rate_hz=10.0, rig=KinectRig(color_size=(160, 90), depth_size=(128, 106)))


def invoke(*args: str) -> Result:
    return CliRunner().invoke(cli, list(args))


def assert_clean(r: Result, what: str) -> None:
    """Exit 0, 1 or 2, and on failure one line naming a cause: no internal error, no traceback."""
    out = r.output
    assert r.exit_code in (0, 1, 2), f"{what}: exit {r.exit_code}\n{out}"
    assert r.exception is None or isinstance(r.exception, SystemExit), f"{what}: raised {r.exception!r}"
    assert "internal error" not in out and "Traceback" not in out, f"{what}:\n{out}"
    if r.exit_code:
        errors = [line for line in out.splitlines() if line.startswith("Error:")]
        assert len(errors) == 1 and len(errors[0]) > 20, f"{what}: no one-line error\n{out}"


def files_under(root: Path, skip: Path) -> set[Path]:
    return {p for p in root.rglob("*") if not p.is_relative_to(skip)}


def strict_json(text: str) -> Any:
    def refuse(token: str) -> Any:
        raise ValueError(f"{token} is not JSON")

    return json.loads(text, parse_constant=refuse)


def check_run(out: Path) -> dict[str, Any]:
    """A finished run's files are sane: the map reads back, every JSON line is strict JSON."""
    read_semantic_map(out / "semantic_map.json")
    for line in (out / "detections.jsonl").read_text().splitlines():
        strict_json(line)
    return dict(strict_json((out / "run.json").read_text()))


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("fuzz_sessions")
    return {fmt: simulate_session(root / f"s_{fmt}{SUFFIX[fmt]}", fmt, SPEC).session for fmt in FORMATS}


#: what the session writer raises for a value its message type cannot hold (a negative uint, 2**31 in a byte)
UNSTORABLE = (OverflowError, ValueError, TypeError, KeyError, AttributeError, struct.error)


def run_mutant(mutant: Path, tmp_path: Path, what: str) -> tuple[Result, Result, Path]:
    """``inspect`` and ``replay --detector truth`` of a damaged session: both clean, and nothing
    written anywhere under ``tmp_path`` but the run folder."""
    out = mutant.parent / "out"
    before = files_under(tmp_path, out)
    ins = invoke("inspect", str(mutant))
    assert_clean(ins, f"{what}: inspect")
    rep = invoke("replay", str(mutant), "--detector", "truth", "--out", str(out))
    assert_clean(rep, f"{what}: replay")
    assert files_under(tmp_path, out) == before, f"{what}: wrote outside the output folder"
    return ins, rep, out


@pytest.mark.parametrize("name", list(MUTATIONS))
def test_named_session_damage_is_refused_or_dropped_never_silent(name: str, sessions: dict[str, Path], tmp_path: Path) -> None:
    edit, kind = MUTATIONS[name]
    (tmp_path / "work").mkdir()
    mutant = rewrite(sessions["ros1"], tmp_path / "work" / "m.bag", edit)
    ins, rep, out = run_mutant(mutant, tmp_path, name)
    run = check_run(out) if rep.exit_code == 0 else None
    said = bool(run and (run["dropped"] or run["skipped_messages"]))
    if kind == "impossible":
        assert "no problems found" not in ins.output, f"{name}: inspect saw nothing\n{ins.output}"
        assert rep.exit_code != 0 or said, f"{name}: replayed without a word\n{rep.output}"
    elif kind == "damaged":
        assert "no problems found" not in ins.output, f"{name}: inspect saw nothing\n{ins.output}"
        assert rep.exit_code == 0, f"{name}: one bad message stopped the replay\n{rep.output}"
        assert said and ("dropped" in rep.output or "left out" in rep.output), f"{name}: dropped silently\n{rep.output}"


def store_mutant(src: Path, dst: Path, seed: int, topics: list[str]) -> str:
    """Write the first damage drawn from ``seed`` (then ``seed`` + 1000, + 2000 ...) that the session
    writer can store; its description."""
    for k in range(8):
        what, edit = random_edit(seed + 1000 * k, topics)
        try:
            rewrite(src, dst, edit)
            return what
        except UNSTORABLE:
            continue
    raise AssertionError(f"seed {seed}: no storable damage in 8 draws")


@pytest.mark.parametrize("seed", range(40))
def test_random_session_damage(seed: int, sessions: dict[str, Path], tmp_path: Path) -> None:
    fmt = FORMATS[seed % len(FORMATS)]
    src = sessions[fmt]
    with open_session(src) as s:
        topics = sorted(s.topics)
    (tmp_path / "work").mkdir()
    mutant = tmp_path / "work" / f"m{src.suffix}"
    what = store_mutant(src, mutant, seed, topics)
    _, rep, out = run_mutant(mutant, tmp_path, f"{fmt} {what}")
    if rep.exit_code == 0:
        check_run(out)


# ------------------------------------------------------------------------------------------------ exports
def _export(tmp_path: Path) -> tuple[dict[str, Any], Path]:
    import cv2

    root = tmp_path / "root"
    (root / "img").mkdir(parents=True)
    cv2.imwrite(str(root / "img" / "a.jpg"), np.full((90, 160, 3), 128, np.uint8))
    task = {
        "id": 1,
        "data": {"image": "/data/local-files/?d=img/a.jpg", "frame": "f1", "session": "s", "stamp_ns": 1},
        "annotations": [
            {
                "id": 1,
                "result": [
                    {
                        "type": "rectanglelabels",
                        "value": {"x": 10, "y": 10, "width": 20, "height": 30, "rectanglelabels": ["sofa"]},
                        "original_width": 160,
                        "original_height": 90,
                    }
                ],
            }
        ],
    }
    return task, root


def _value(t: dict[str, Any]) -> dict[str, Any]:
    return t["annotations"][0]["result"][0]["value"]


EXPORT_CASES = {
    "labels a string": lambda t: _value(t).update(rectanglelabels="sofa"),
    "labels numbers": lambda t: _value(t).update(rectanglelabels=[3]),
    "x NaN": lambda t: _value(t).update(x=math.nan),
    "width infinite": lambda t: _value(t).update(width=math.inf),
    "x a string": lambda t: _value(t).update(x="10"),
    "x null": lambda t: _value(t).update(x=None),
    "value a list": lambda t: t["annotations"][0]["result"][0].update(value=[1]),
    "result an object": lambda t: t["annotations"][0].update(result={"a": 1}),
    "region a string": lambda t: t["annotations"][0].update(result=["x"]),
    "annotations an object": lambda t: t.update(annotations={"a": 1}),
    "annotation id a string": lambda t: t["annotations"][0].update(id="x"),
    "image a number": lambda t: t["data"].update(image=5),
    "session a list": lambda t: t["data"].update(session=[1]),
    "frame absolute path": lambda t: t["data"].update(frame="/tmp/x/ABSOLUTE_escape"),
    "frame climbs out": lambda t: t["data"].update(frame="../../../REL_escape"),
    "id a string": lambda t: t.update(id="7"),
    "stamp a float": lambda t: t["data"].update(stamp_ns=1.5),
}


def _convert(export: Path, out: Path, root: Path, fmt: str) -> Result:
    return invoke("annotate", "convert", str(export), "--out", str(out), "--images-root", str(root), "--format", fmt)


def _check_dataset(out: Path) -> None:
    """What convert wrote is strict JSON (the copy of the export it was given is kept as it came)."""
    for f in out.rglob("*.json"):
        if f.name != EXPORT_FILE:
            strict_json(f.read_text())


@pytest.mark.parametrize("name", list(EXPORT_CASES))
def test_named_export_damage(name: str, tmp_path: Path) -> None:
    task, root = _export(tmp_path)
    EXPORT_CASES[name](task)
    export = tmp_path / "export.json"
    export.write_text(json.dumps([task]))
    for fmt in ("coco", "voc"):
        out = tmp_path / f"out_{fmt}"
        before = files_under(tmp_path, out)
        r = _convert(export, out, root, fmt)
        assert_clean(r, f"{name} ({fmt})")
        assert files_under(tmp_path, out) == before, f"{name}: wrote outside --out"
        if r.exit_code == 0:
            _check_dataset(out)
            assert all(p.resolve().is_relative_to(out.resolve()) for p in out.rglob("*"))


_JSON_VALUES: tuple[Any, ...] = (
    None,
    True,
    -1,
    0,
    10**12,
    1.5,
    math.nan,
    math.inf,
    "",
    "../x",
    "x" * 200,
    [],
    [1, "a"],
    {},
    {"a": None},
)


def _json_leaves(obj: Any, path: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    yield path
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _json_leaves(v, (*path, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _json_leaves(v, (*path, i))


def mutate_json(doc: Any, rng: np.random.Generator) -> Any:
    """A copy of ``doc`` with one value (anywhere, the whole document included) replaced, or one key dropped."""
    doc = copy.deepcopy(doc)
    paths = list(_json_leaves(doc))
    path = paths[int(rng.integers(0, len(paths)))]
    value = _JSON_VALUES[int(rng.integers(0, len(_JSON_VALUES)))]
    if not path:
        return value
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    if isinstance(parent, dict) and rng.random() < 0.25:
        del parent[path[-1]]
    else:
        parent[path[-1]] = value
    return doc


@pytest.mark.parametrize("seed", range(100))
def test_random_export_damage(seed: int, tmp_path: Path) -> None:
    task, root = _export(tmp_path)
    doc = mutate_json([task, {**copy.deepcopy(task), "id": 2}], np.random.default_rng(seed))
    export = tmp_path / "export.json"
    export.write_text(json.dumps(doc))
    out = tmp_path / "out"
    before = files_under(tmp_path, out)
    r = _convert(export, out, root, "coco" if seed % 2 else "voc")
    assert_clean(r, f"export seed {seed}")
    assert files_under(tmp_path, out) == before, f"export seed {seed}: wrote outside --out"
    if r.exit_code == 0:
        _check_dataset(out)


# ------------------------------------------------------------------------------------------------ configs
@pytest.mark.parametrize("seed", range(100))
def test_random_config_damage(seed: int, tmp_path: Path) -> None:
    cfg_file = tmp_path / "c.yaml"
    assert invoke("config", "init", str(cfg_file)).exit_code == 0
    doc = yaml.safe_load(cfg_file.read_text())
    rng = np.random.default_rng(seed)
    bad = mutate_json(doc, rng)
    text = yaml.safe_dump(bad) if seed % 5 else cfg_file.read_text()[: int(rng.integers(0, 400))] + "\n  : [\n"
    cfg_file.write_text(text)
    r = invoke("config", "show", "--config", str(cfg_file))
    assert_clean(r, f"config seed {seed}")
    if r.exit_code:
        assert r.exit_code == 2, f"config seed {seed}: a bad config is a usage error\n{r.output}"
    else:
        assert isinstance(yaml.safe_load(r.output), dict), f"config seed {seed}: the effective config is not YAML"


# ------------------------------------------------------------------------------------------------ run folders
@pytest.fixture(scope="module")
def run_dir(sessions: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("fuzz_run") / "run"
    r = invoke("replay", str(sessions["ros1"]), "--detector", "truth", "--out", str(out))
    assert r.exit_code == 0, r.output
    return out


def _set_json(name: str, change: Any) -> Any:
    def apply(folder: Path) -> None:
        p = folder / name
        doc = json.loads(p.read_text())
        change(doc)
        p.write_text(json.dumps(doc))

    return apply


def _write(name: str, data: bytes) -> Any:
    def apply(folder: Path) -> None:
        (folder / name).write_bytes(data)

    return apply


RUN_CASES = {
    "map cut short": _write("semantic_map.json", b'{"objects": ['),
    "map a list": _write("semantic_map.json", b"[1, 2]"),
    "map objects a string": _set_json("semantic_map.json", lambda d: d.update(objects="a")),
    "map centre NaN": _set_json("semantic_map.json", lambda d: d["objects"][0].update(centre_m=[math.nan, 0])),
    "map probability a string": _set_json("semantic_map.json", lambda d: d["objects"][0].update(probability="x")),
    "map not text": _write("semantic_map.json", bytes(range(256))),
    "run a list": _write("run.json", b"[]"),
    "run config a list": _set_json("run.json", lambda d: d.update(config=[1])),
    "run timings a string": _set_json("run.json", lambda d: d.update(timings_ms_per_frame="fast")),
    "run timing a string": _set_json("run.json", lambda d: d.update(timings_ms_per_frame={"read": "x"})),
    "run truth file a number": _set_json("run.json", lambda d: d.update(truth_file=5)),
    "detections not JSON": _write("detections.jsonl", b'{"x": 1}\nnot json\n'),
    "detections without keys": _write("detections.jsonl", b'{"stamp_ns": 1}\n'),
    "detections of an unknown class": _write(
        "detections.jsonl", b'{"stamp_ns": 1, "fresh": [{"label": "zebra", "score": 1, "box": [0, 0, 1, 1]}], "boxes": []}\n'
    ),
    "evaluation per class a number": _write("evaluation.json", b'{"per_class": 5}'),
}


@pytest.mark.parametrize("name", list(RUN_CASES))
def test_named_run_folder_damage(name: str, run_dir: Path, tmp_path: Path) -> None:
    folder = tmp_path / "run"
    shutil.copytree(run_dir, folder)
    RUN_CASES[name](folder)
    r = invoke("query", str(folder), "sofa")
    assert_clean(r, f"{name}: query")
    r = invoke("eval", "map", str(folder))
    assert_clean(r, f"{name}: eval map")
    if name.startswith(("map", "run timing", "detections not", "evaluation")):
        assert r.exit_code != 0 or not name.startswith("map"), f"{name}: eval map read a damaged map"
        rep = invoke("report", "build", str(folder), "--out", str(tmp_path / "report"))
        assert_clean(rep, f"{name}: report")
        assert rep.exit_code != 0, f"{name}: the report used a damaged file\n{rep.output}"


@pytest.mark.parametrize("damage", ["not a zip", "pickled", "empty zip"])
def test_damaged_resume_state_is_one_line(damage: str, run_dir: Path, sessions: dict[str, Path], tmp_path: Path) -> None:
    import zipfile

    folder = tmp_path / "run"
    shutil.copytree(run_dir, folder)
    state = folder / "state.npz"
    if damage == "not a zip":
        state.write_bytes(b"PK\x03\x04garbage")
    elif damage == "pickled":
        np.save(state.with_suffix(""), np.array([{"a": 1}], dtype=object), allow_pickle=True)
        state.with_suffix(".npy").rename(state)  # an object array: a pickle inside .npy
    else:
        zipfile.ZipFile(state, "w").close()
    r = invoke("replay", str(sessions["ros1"]), "--detector", "truth", "--out", str(folder), "--resume")
    assert_clean(r, damage)
    assert r.exit_code == 1 and "resume state is damaged" in r.output and "without --resume" in r.output


# ------------------------------------------------------------------------------------------------ MCAP files
def _summary_start(data: bytes) -> int:
    # the footer: opcode 0x02, length, summary_start, summary_offset_start, summary_crc; then the magic
    op, _, start, _, _ = struct.unpack("<BQQQI", data[-8 - 29 : -8])
    assert op == 2 and 0 < start < len(data)
    return int(start)


@pytest.mark.parametrize("damage", ["summary zeroed", "summary bit-flipped", "chunk bit-flipped"])
def test_damaged_mcap(damage: str, sessions: dict[str, Path], tmp_path: Path) -> None:
    data = bytearray(sessions["mcap"].read_bytes())
    start = _summary_start(bytes(data))
    rng = np.random.default_rng(5)
    if damage == "summary zeroed":
        data[start : len(data) - 37] = bytes(len(data) - 37 - start)
    elif damage == "summary bit-flipped":
        for i in rng.integers(start, len(data) - 37, 20):
            data[i] ^= 0xFF
    else:
        for i in rng.integers(200, start - 200, 5):
            data[i] ^= 0x55
    f = tmp_path / "d.mcap"
    f.write_bytes(bytes(data))
    shutil.copy(f"{sessions['mcap']}.truth.json", f"{f}.truth.json")
    ins = invoke("inspect", str(f))
    assert_clean(ins, damage)
    rep = invoke("replay", str(f), "--detector", "truth", "--out", str(tmp_path / "out"))
    assert_clean(rep, damage)
    if damage.startswith("summary"):  # the data section is intact: read by a scan, and said so
        assert ins.exit_code == 0 and "summary section unreadable" in ins.output and "scanned the data section" in ins.output
        assert rep.exit_code == 0 and check_run(tmp_path / "out")["frames_used"] == SPEC.frames
    else:
        assert rep.exit_code == 1 and "d.mcap" in rep.output


# ------------------------------------------------------------------------------------------------ training logs
_METRICS = (
    "epoch,iterations,lr,loss,loss_cls,loss_box,val_voc_map,val_coco_map,seconds\n"
    "1,334,0.001,2.27642,1.67752,0.59890,0.93468,0.64859,1235.6\n"
    "2,668,0.001,2.26998,1.66604,0.60394,0.93518,0.64523,2669.8\n"
)
METRICS_CASES = {
    "a word for a number": _METRICS.replace("0.93468", "abc"),
    "a row cut short": _METRICS + "3,5\n",
    "a row too long": _METRICS + "3,1,2,3,4,5,6,7,8,9,10\n",
    "epoch a word": _METRICS.replace("\n2,", "\nx,"),
    "epoch negative": _METRICS.replace("\n2,", "\n-2,"),
    "header only": _METRICS.splitlines()[0] + "\n",
}


@pytest.mark.parametrize("name", list(METRICS_CASES))
def test_damaged_training_log_in_a_report(name: str, tmp_path: Path) -> None:
    run = tmp_path / "train"
    run.mkdir()
    (run / "metrics.csv").write_text(METRICS_CASES[name])
    r = invoke("report", "build", str(run), "--out", str(tmp_path / "report"))
    assert_clean(r, name)
    assert r.exit_code == 1 and "metrics.csv" in r.output, r.output


# ------------------------------------------------------------------------------------------------ intrinsics files
@pytest.mark.parametrize("seed", range(8))
def test_random_intrinsics_file_damage(seed: int, sessions: dict[str, Path], tmp_path: Path) -> None:
    from toolkit.session.intrinsics import write_camera_yaml

    cam = SPEC.rig.color_camera()
    f = tmp_path / "cam.yaml"
    write_camera_yaml(f, cam)
    f.write_text(yaml.safe_dump(mutate_json(yaml.safe_load(f.read_text()), np.random.default_rng(seed))))
    r = invoke("inspect", str(sessions["ros1"]), "--intrinsics", str(f))
    assert_clean(r, f"intrinsics seed {seed}")
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump({"session": {"intrinsics_file": str(f)}}))
    r = invoke("replay", str(sessions["ros1"]), "-c", str(cfg), "--detector", "truth", "--out", str(tmp_path / "o"))
    assert_clean(r, f"intrinsics seed {seed}")
    if r.exit_code == 0:
        check_run(tmp_path / "o")


def test_shape_errors_name_the_pointer_and_take_null_as_absent() -> None:
    from toolkit.schema import shape_errors

    assert shape_errors("evaluation", {"per_class": 5}) == ["/per_class is a int, not an object or list"]
    assert shape_errors("semantic_map", {"objects": [{"centre_m": "ab"}, 3]}) == [
        "/objects/0/centre_m is a str, not an object or list",
        "/objects/1 is a int, not an object or list",
    ]
    assert shape_errors("run", {"mgp_stats": None, "timings_ms_per_frame": {"read": 1.0}}) == []
