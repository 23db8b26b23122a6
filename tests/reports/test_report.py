"""semmap report: tables checked number by number against their source files, figures checked as PNGs
of the expected size, the HTML loaded in headless Chromium, bad inputs refused in one line.

One ``semmap report paper --quick`` run (module fixture) provides the replay runs, benchmarks and
evaluations; a tiny training run and an oracle ``bench replay`` are added for the inputs the paper
run does not make.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import time
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner
from report_helpers import (
    check_figures,
    check_in_chromium,
    check_markdown_matches_html,
    check_tables_against_sources,
    png_size,
)

from toolkit.cli.main import cli


def run(*args: str) -> Any:
    return CliRunner().invoke(cli, list(args), catch_exceptions=False)


# ------------------------------------------------------------------------------------------------ fixtures
def _realdata_env() -> None:
    root = Path(os.environ.get("SEMMAP_REALDATA", Path(__file__).resolve().parents[3] / "shared" / "realdata"))
    if root.is_dir():
        os.environ["SEMMAP_REALDATA"] = str(root)


def _has_realdata() -> bool:
    """Whether the real depth frames are there (CI always has them: .ci/run refuses to start without)."""
    root = os.environ.get("SEMMAP_REALDATA")
    return bool(root and Path(root).is_dir()) or bool(os.environ.get("CI"))


@pytest.fixture(scope="module")
def paper(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """One quick reproduction (the bundled weights when this checkout has them, else the oracle)."""
    _realdata_env()
    out = tmp_path_factory.mktemp("paper") / "report"
    t0 = time.perf_counter()
    r = run("report", "paper", "--out", str(out), "--quick")
    return {"out": out, "result": r, "seconds": time.perf_counter() - t0}


@pytest.fixture(scope="module")
def extra(paper: dict[str, Any], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Inputs the paper run does not make: a two-epoch training run and an oracle bench replay."""
    from replay.bench import bench_replay

    root = tmp_path_factory.mktemp("extra")
    data = paper["out"] / "work" / "dataset"
    tr = root / "train_tiny"
    r = run(
        "train",
        "--data",
        str(data),
        "--out",
        str(tr),
        "--epochs",
        "2",
        "--batch",
        "2",
        "--workers",
        "0",
        "--limit",
        "4",
        "--warmup-iters",
        "2",
    )
    assert r.exit_code == 0, r.output
    session = paper["out"] / "work" / "sessions" / "apartment.bag"
    bench = bench_replay(session, detector_kind="truth", cases=((1, "forward"), (3, "off")), limit=12)
    bpath = root / "bench_replay.json"
    bpath.write_text(json.dumps(bench))
    oracle = root / "oracle_every3"
    r = run("replay", str(session), "--detector", "truth", "--detect-every", "3", "--out", str(oracle))
    assert r.exit_code == 0, r.output
    return {"train": tr, "bench_replay": bpath, "oracle": oracle}


# ------------------------------------------------------------------------------------------------ paper
def test_report_paper_quick_writes_every_section(paper: dict[str, Any]) -> None:
    from toolkit.detector import BUNDLED_WEIGHTS

    r = paper["result"]
    assert r.exit_code == 0, r.output
    out = paper["out"]
    md = (out / "report.md").read_text()
    for title in ("Reproduction setup", "Depth repair", "Detection", "Motion-guided propagation", "Semantic map", "Timing",
                  "Comparison of runs", "Environment and provenance"):  # fmt: skip
        assert f"## {title}" in md, title
    for caption in ("Table 2 analogue", "The paper's Table 2", "Table 3 analogue", "The paper's Table 3", "Table 4 analogue",
                    "The paper's Table 4", "Repair quality, simulated"):  # fmt: skip
        assert caption in md, caption
    # the map evaluation's note says which true objects count
    assert "True objects seen: in some frame within the depth range, at least 30 % of the object and 150 pixels in view" in md
    if _has_realdata():
        assert "Repair quality, masked_real" in md and "Repair quality, matterport" in md and "Fig. 8 analogue" in md
    else:
        assert "Before/after depth pictures (Fig. 8) not drawn" in md
    paper_json = json.loads((out / "paper.json").read_text())
    if BUNDLED_WEIGHTS.exists():
        assert paper_json["detector"]["kind"] == "model" and "detector: Light_L model" in r.output
        assert "Per-class average precision" in md and (out / "figures" / "pr_eval_detect.png").exists()
    else:  # a checkout without the bundled weights says so, and runs the oracle
        assert paper_json["detector"]["kind"] == "truth" and "detector: ground-truth oracle" in r.output
        assert "are not in this checkout" in md and paper_json["detect_every"] == 3
    # per MGP run, either the strip of a recovery or the note that MGP recovered nothing
    for name in ("apartment", "lab"):
        drawn = (out / "figures" / f"mgp_strip_{name}_mgp.png").exists()
        assert drawn == (f"Fig. 10 analogue, {name}_mgp" in md) != (f"{name}_mgp: MGP recovered no missed object" in md)
    if paper_json["detector"]["kind"] == "truth":  # the oracle skips two frames in three: MGP fills them
        assert (out / "figures" / "mgp_strip_apartment_mgp.png").exists()
    print(f"report paper --quick: {paper['seconds']:.1f} s")


def test_paper_tables_equal_their_sources(paper: dict[str, Any]) -> None:
    out = paper["out"]
    assert check_tables_against_sources(out) > 300
    check_markdown_matches_html(out)
    # and spot checks read straight from the files, row by row
    md = (out / "report.md").read_text()
    for name in ("apartment", "lab"):
        ev = json.loads((out / "work" / "replay" / f"{name}_mgp" / "evaluation.json").read_text())["frames"]
        a, b = ev["without_mgp"], ev["with_mgp"]
        row = next(line for line in md.splitlines() if line.startswith(f"| {name}_mgp | {name}.bag |"))
        cells = [c.strip() for c in row.split("|")[1:-1]]
        assert cells[5:10] == [f"{a['recall']:.3f}", f"{b['recall']:.3f}", f"{b['recall'] - a['recall']:+.3f}",
                               f"{a['precision']:.3f}", f"{b['precision']:.3f}"]  # fmt: skip
    # the map evaluation shows, per class, the map objects it ignored (on true objects the camera did not see)
    ev = json.loads((out / "work" / "replay" / "apartment_mgp" / "evaluation.json").read_text())
    assert any(line.startswith("| class | true objects seen | map objects | ignored | matched |") for line in md.splitlines())
    for c, v in ev["per_class"].items():
        if v["true_objects"] or v["map_objects"]:
            start = f"| {c} | {v['true_objects']} | {v['map_objects']} | {v['ignored']} | {v['matched']} |"
            assert any(line.startswith(start) for line in md.splitlines()), start
    # and, when it has any, what the map gets wrong, object by object, with the cause the evaluation found
    errs = ev["errors"]
    assert ("What the map of apartment_mgp gets wrong" in md) == bool(errs["missed"] or errs["false"])
    for kind in ("missed", "false"):
        for e in errs[kind]:
            assert f"| {kind} | {e['id']} | {e['label']} |" in md and e["cause"] in md
    bd = json.loads((out / "work" / "bench_detect.json").read_text())["models"]
    row = next(line for line in md.splitlines() if line.startswith("| Light_L · semmap torch · CPU |"))
    assert (
        f"| {bd['light_l']['params_total']:,d} | {bd['light_l']['gflops']:.2f} | {bd['light_l']['semmap_torch_cpu_batch1_fps']:.2f} |"
        in row
    )


def test_paper_figures_are_pngs_of_the_expected_size(paper: dict[str, Any]) -> None:
    from reports.figures import FIXED_SIZES

    out = paper["out"]
    sizes = check_figures(out)
    if _has_realdata():
        assert sizes["repair_before_after.png"] == FIXED_SIZES["repair"]
    for name in ("apartment_mgp", "lab_no_mgp"):
        src = out / "work" / "replay" / name
        assert sizes[f"map_{name}.png"] == png_size((src / "semantic_map.png").read_bytes())
        assert sizes[f"map_raw_{name}.png"] == png_size((src / "semantic_map_raw.png").read_bytes())
    for f, (w, h) in sizes.items():
        if f.startswith("mgp_strip_"):  # 5 frames of 320x180 at 300 px wide, two rows
            assert (w, h) == (22 + 5 * 308, 30 + 2 * 169 + 34 + 34), f
    assert sizes["timing_stages.png"] == (1100, 110 + 44 * 4)


def test_paper_report_loads_in_headless_chromium(paper: dict[str, Any], tmp_path: Path) -> None:
    res = check_in_chromium(paper["out"], tmp_path)
    assert res["height"] > 5000  # the whole report is there, not only its first screen


def test_paper_run_again_reuses_every_step(paper: dict[str, Any]) -> None:
    out = paper["out"]
    before = json.loads((out / "work" / "steps.json").read_text())
    r = run("report", "paper", "--out", str(out), "--quick")
    assert r.exit_code == 0, r.output
    n = len(before)
    assert f"({n} of {n} steps reused)" in r.output
    assert json.loads((out / "work" / "steps.json").read_text()) == before


# ------------------------------------------------------------------------------------------------ report INPUT...
def test_report_of_runs_training_and_benchmarks(paper: dict[str, Any], extra: dict[str, Path], tmp_path: Path) -> None:
    w = paper["out"] / "work"
    out = tmp_path / "rep"
    inputs = [
        w / "replay" / "lab_no_mgp",
        w / "replay" / "lab_mgp",
        extra["train"],
        extra["bench_replay"],
        w / "bench_fusion.json",
    ]
    r = run("report", *map(str, inputs), "--out", str(out), "--title", "two lab runs")
    assert r.exit_code == 0, r.output
    md = (out / "report.md").read_text()
    assert md.startswith("# two lab runs")
    assert "## Depth repair" not in md  # no repair input, no repair section
    assert "Training run train_tiny: metrics.csv" in md and "semmap bench replay" in md
    assert check_tables_against_sources(out) > 100
    check_markdown_matches_html(out)
    sizes = check_figures(out)
    from reports.figures import FIXED_SIZES

    assert sizes["training_train_tiny.png"] == FIXED_SIZES["training"]
    # the comparison shows what MGP changed, as the difference of the two evaluations
    a = json.loads((w / "replay" / "lab_no_mgp" / "evaluation.json").read_text())
    b = json.loads((w / "replay" / "lab_mgp" / "evaluation.json").read_text())
    row = next(line for line in md.splitlines() if line.startswith("| frame recall of the fused boxes |"))
    assert row.split("|")[-2].strip() == f"{b['frames']['with_mgp']['recall'] - a['frames']['with_mgp']['recall']:+.3f}"
    assert "| MGP (replay option) | off | " in md
    # 'report build' is the same command
    r2 = run("report", "build", *map(str, inputs), "--out", str(tmp_path / "rep2"), "--title", "two lab runs")
    assert r2.exit_code == 0
    strip = re.compile(r"Built .* UTC")
    assert strip.sub("", (tmp_path / "rep2" / "report.md").read_text()).replace(str(tmp_path / "rep2"), "X") == strip.sub(
        "", md
    ).replace(str(out), "X")


def test_a_rebuild_removes_only_the_figures_semmap_drew(paper: dict[str, Any], tmp_path: Path) -> None:
    """Issue 16: ``report --out DIR`` deleted ``DIR/figures/my_plot.png``, a file no build had drawn."""
    w = paper["out"] / "work"
    out = tmp_path / "rep"
    r = run("report", str(w / "replay" / "lab_mgp"), str(w / "bench_fusion.json"), "--out", str(out))
    assert r.exit_code == 0, r.output
    first = {p.name for p in (out / "figures").glob("*.png")}
    assert "timing_stages.png" in first
    (out / "figures" / "my_plot.png").write_bytes(b"\x89PNG mine")
    r = run("report", str(w / "bench_fusion.json"), "--out", str(out))  # no run: no stage figure this time
    assert r.exit_code == 0, r.output
    now = {p.name for p in (out / "figures").glob("*.png")}
    assert "my_plot.png" in now and (out / "figures" / "my_plot.png").read_bytes() == b"\x89PNG mine"
    assert "timing_stages.png" not in now  # drawn by the first build, not by this one: removed


def test_mgp_strip_shows_frames_where_the_detector_gave_nothing(extra: dict[str, Path], tmp_path: Path) -> None:
    from reports.strip import find_recovery, read_detections

    run_dir = extra["oracle"]
    out = tmp_path / "rep"
    r = run("report", str(run_dir), "--out", str(out))
    assert r.exit_code == 0, r.output
    run_json = json.loads((run_dir / "run.json").read_text())
    session = Path(run_json["session"])
    truth = json.loads(session.with_name(session.name + ".truth.json").read_text())
    records = read_detections(run_dir / "detections.jsonl")
    rec = find_recovery(records, truth)
    assert rec is not None and rec.confirmed and any(rec.recovered)
    for pos, recovered in zip(rec.window, rec.recovered, strict=True):
        if recovered:  # the oracle detects every third frame and never misses: a recovery is on a skipped frame
            assert records[pos]["index"] % 3 != 0 and records[pos]["fresh"] == []
            assert any(b["propagated"] for b in records[pos]["boxes"])
    sizes = check_figures(out)
    assert sizes["mgp_strip_oracle_every3.png"][0] == 22 + len(rec.window) * 308
    md = (out / "report.md").read_text()
    first, last = records[rec.window[0]]["index"], records[rec.window[-1]]["index"]
    assert f"Fig. 10 analogue, oracle_every3 ({session.name}): frames {first}-{last}." in md
    check_tables_against_sources(out)


def test_small_report_loads_in_chromium(paper: dict[str, Any], extra: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "rep"
    assert run("report", str(extra["train"]), str(paper["out"] / "work" / "eval_repair.json"), "--out", str(out)).exit_code == 0
    check_in_chromium(out, tmp_path)


# ------------------------------------------------------------------------------------------------ bad inputs
def test_bad_inputs_fail_in_one_line_naming_the_file(tmp_path: Path) -> None:
    out = str(tmp_path / "out")
    cases: list[tuple[Path, int, str]] = []
    for name, content, why in [
        ("list.json", "[1, 2]", "a JSON list, not a semmap benchmark or evaluation object"),
        ("broken.json", '{"benchmark": ', "the file is not valid JSON (line 1, column 15: Expecting value)"),
        ("other.json", '{"benchmark": "teleport", "x": 1}', "unknown benchmark 'teleport' (known: repair, detect, mgp, fusion, replay, replay_scaling, read, simulate)"),
        ("plain.json", '{"a": 1}', "not a semmap benchmark or evaluation (no 'benchmark' key"),
    ]:  # fmt: skip
        f = tmp_path / name
        f.write_text(content)
        cases.append((f, 1, f"Error: {f}: {why}"))
    d = tmp_path / "empty_dir"
    d.mkdir()
    cases.append((d, 1, f"Error: {d}: not a replay run (no run.json), a training run (no metrics.csv) or a report paper folder"))
    d = tmp_path / "bad_run"
    d.mkdir()
    (d / "run.json").write_text('{"semmap": "0.1.0"}')
    cases.append((d, 1, f"Error: {d / 'run.json'}: not a semmap replay record (no frames_used/timings_ms_per_frame)"))
    d = tmp_path / "bad_train"
    d.mkdir()
    (d / "metrics.csv").write_text("epoch,loss\n1,2.5\n")
    cases.append((d, 1, f"Error: {d / 'metrics.csv'}: not a semmap training log"))
    f = tmp_path / "notes.txt"
    f.write_text("x")
    cases.append((f, 1, f"Error: {f}: not a JSON file, a replay run folder or a training run folder"))
    for path, code, message in cases:
        r = run("report", str(path), "--out", out)
        assert r.exit_code == code, (path, r.output)
        assert len(r.output.strip().splitlines()) == 1 and r.output.startswith(message), r.output
    r = run("report", str(tmp_path / "missing.json"), "--out", out)
    assert r.exit_code == 2 and "does not exist" in r.output
    assert not (tmp_path / "out" / "report.html").exists()


def test_a_missing_key_names_the_file_and_the_key(paper: dict[str, Any], tmp_path: Path) -> None:
    src = paper["out"] / "work" / "replay" / "lab_mgp"
    run_dir = tmp_path / "lab_mgp"
    shutil.copytree(src, run_dir)
    ev = json.loads((run_dir / "evaluation.json").read_text())
    del ev["frames"]["with_mgp"]["recall"]
    (run_dir / "evaluation.json").write_text(json.dumps(ev))
    r = run("report", str(run_dir), "--out", str(tmp_path / "out"))
    assert r.exit_code == 1
    assert (
        r.output.strip()
        == f"Error: {run_dir / 'evaluation.json'}: missing key '/frames/with_mgp/recall' (replay run lab_mgp: evaluation)"
    )


# ------------------------------------------------------------------------------------------------ units
def _rec(i: int, fresh: list[list[float]], boxes: list[tuple[list[float], bool]]) -> dict[str, Any]:
    return {
        "index": i,
        "stamp_ns": 1000 + i,
        "fresh": [{"box": b, "label": "desk", "score": 0.9} for b in fresh],
        "boxes": [{"box": b, "label": "desk", "score": 0.9, "propagated": p} for b, p in boxes],
    }


def test_find_recovery_picks_the_missed_frames_between_hits() -> None:
    from reports.strip import find_recovery

    box = [10.0, 10.0, 50.0, 50.0]
    far = [200.0, 200.0, 240.0, 240.0]
    records = [_rec(0, [box], [(box, False)]), _rec(1, [box], [(box, False)]), _rec(2, [], [(box, True)]),
               _rec(3, [], [(box, True)]), _rec(4, [box], [(box, False)]), _rec(5, [], [(far, True)]),
               _rec(6, [box], [(box, False)])]  # fmt: skip
    truth = {
        "classes": ["desk"],
        "frames": [{"stamp_ns": 1000 + i, "objects": [{"id": 7, "label": "desk", "box": box, "pixels": 5000, "visible_fraction": 1.0}]} for i in range(7)],
    }  # fmt: skip
    rec = find_recovery(records, truth)
    assert rec is not None and rec.confirmed and rec.object_id == 7
    assert (rec.run_start, rec.run_length) == (2, 2)
    assert rec.window == (1, 2, 3, 4, 5) and rec.recovered == (False, True, True, False, False)
    # frame 5's propagated box is elsewhere: the object counts as missed there, not recovered
    # without the truth, any propagated box with no fresh box beside it counts, unconfirmed
    rec2 = find_recovery(records, None)
    assert rec2 is not None and not rec2.confirmed and rec2.object_id is None
    assert (rec2.run_start, rec2.run_length) == (2, 2)
    # nothing propagated: nothing to show
    assert find_recovery([_rec(0, [box], [(box, False)])], truth) is None


# ------------------------------------------------------------------------------------------------ schema
def test_every_input_holds_what_its_schema_declares(paper: dict[str, Any], extra: dict[str, Path]) -> None:
    """The writers' side of toolkit.schema (the report's side: every read is checked as it happens)."""
    from reports.collect import collect_inputs
    from toolkit.schema import DOCUMENTS, missing_pointers

    w = paper["out"]
    inputs = collect_inputs([w, extra["train"], extra["bench_replay"], extra["oracle"]])
    docs = {s.doc for s in inputs.sources.sources}
    assert {"run", "evaluation", "semantic_map", "paper", "bench/replay", "bench/repair", "bench/detect"} <= docs
    assert {"train_metrics", "train_summary", "checkpoint", "eval_repair", "eval_detect"} <= docs
    for s in inputs.sources.sources:
        assert s.doc in DOCUMENTS, f"{s.path}: document {s.doc!r} has no schema"
        assert missing_pointers(s.doc, s.data) == [], f"{s.path} ({s.doc}) lacks what its schema declares"


def test_schema_matches_wildcards_and_refuses_undeclared_reads() -> None:
    from toolkit import schema

    assert schema.declared("run", "/timings_ms_per_frame/detect")
    assert schema.declared("evaluation", "/per_class/sofa/f1")
    assert schema.declared("bench/repair", "/environment/libraries/torch")  # under a declared pointer
    assert not schema.declared("run", "/timings_ms_per_frame/teleport")
    assert not schema.declared("no such document", "/x")
    with pytest.raises(schema.SchemaError, match="not declared"):
        schema.check_read("run", "/renamed_key")
    data = {"per_class": {"sofa": dict.fromkeys(schema._PRF, 1), "tv": {"f1": 1}}}
    missing = schema.missing_pointers("evaluation", data)
    assert "/per_class/*/precision" in missing  # the tv entry lacks it: every entry must have it
    assert "/mean_f1" in missing and "/frames" not in missing  # /frames is optional


def test_a_report_never_writes_into_a_folder_of_other_files_without_force(paper: dict[str, Any], tmp_path: Path) -> None:
    """Issue 16: output folders semmap did not create are not written into without --force."""
    w = paper["out"] / "work"
    out = tmp_path / "mine"
    out.mkdir()
    (out / "report.html").write_text("my own page")
    r = run("report", str(w / "bench_fusion.json"), "--out", str(out))
    assert r.exit_code == 2 and "holds files semmap did not write" in r.output
    assert (out / "report.html").read_text() == "my own page"
    r = run("report", "build", str(w / "bench_fusion.json"), "--out", str(out), "--force")
    assert r.exit_code == 0, r.output
    assert (out / ".semmap.json").is_file() and "my own page" not in (out / "report.html").read_text()
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    r = run("report", "paper", "--out", str(tmp_path / "other"), "--quick")
    assert r.exit_code == 2 and (tmp_path / "other" / "notes.txt").read_text() == "mine"
    assert not (tmp_path / "other" / "work").exists()


def test_runs_of_recorded_boxes_are_named_for_what_recorded_them(tmp_path: Path) -> None:
    from reports.collect import ReplayRun, Source
    from reports.sections.context import detector_name

    def run(data: dict[str, Any]) -> ReplayRun:
        return ReplayRun(
            tmp_path, "r", Source("S1", tmp_path / "run.json", "json", data, "replay record", "run"), None, None, None, None, None
        )

    oracle_rec = run(
        {
            "detector": {"kind": "recorded", "detections": "/x/lab_e1/detections.jsonl", "source": {"kind": "truth"}},
            "device": {"detector": "recorded"},
        }
    )
    model_rec = run(
        {
            "detector": {
                "kind": "recorded",
                "detections": "/x/a/detections.jsonl",
                "source": {"kind": "model", "runtime": "onnxruntime"},
            }
        }
    )
    model = run({"detector": {"kind": "model"}, "device": {"detector": "cpu", "runtime": "torch"}})
    assert (oracle_rec.detector, model_rec.detector, model.detector) == ("recorded", "recorded", "model")
    assert detector_name(oracle_rec) == "boxes recorded by the ground-truth oracle in lab_e1"
    assert detector_name(model_rec) == "boxes recorded by Light_L (onnxruntime) in a"
    assert detector_name(model) == "Light_L (torch, cpu)"
