"""The bench wing: every benchmark is an entry point and writes the one envelope."""

from __future__ import annotations

import json
from importlib.metadata import entry_points
from pathlib import Path

import pytest
from click.testing import CliRunner

from toolkit.bench import Goal, envelope, set_thread_budget, thread_budget
from toolkit.bench.envelope import ENVELOPE_KEYS
from toolkit.cli.main import cli

BENCHES = {"read", "simulate", "repair", "mgp", "fusion", "detect", "replay"}


def test_bench_help_lists_every_benchmark_and_each_comes_from_an_entry_point() -> None:
    names = {ep.name for ep in entry_points(group="semmap.bench")}
    assert names == BENCHES
    r = CliRunner().invoke(cli, ["bench", "--help"])
    assert r.exit_code == 0
    listed = {line.split()[0] for line in r.output.split("Commands:")[1].strip().splitlines()}
    assert listed == BENCHES


def test_goals_are_met_by_direction_and_unknown_without_a_value() -> None:
    assert Goal("fast", 12.0, 10.0, "frames/s").met is True
    assert Goal("fast", 9.9, 10.0, "frames/s").met is False
    assert Goal("small", 2.5, 3.0, "ms", higher_is_better=False).met is True
    assert Goal("small", 3.5, 3.0, "ms", higher_is_better=False).met is False
    assert Goal("unknown", None, 3.0, "ms").met is None
    env = envelope("x", {"figure": 1}, [Goal("a", 1.0, 2.0, "x"), Goal("b", 3.0, 2.0, "x")])
    assert env["goals_met"] is False and env["goals"]["b"]["met"] is True and env["figure"] == 1
    assert envelope("x", {}, [Goal("a", 3.0, 2.0, "x")])["goals_met"] is True
    assert envelope("x", {}, [Goal("a", None, 2.0, "x")])["goals_met"] is None
    with pytest.raises(ValueError, match="envelope's keys"):
        envelope("x", {"goals": {}})


def test_thread_budget_is_set_and_recorded() -> None:
    before = thread_budget()
    try:
        now = set_thread_budget(1)
        assert now["torch"] == 1 and now["opencv"] == 1 and now["numba"] == 1
        assert envelope("x", {})["threads"]["torch"] == 1
    finally:
        set_thread_budget(int(before["torch"]))


def _check_envelope(data: dict, name: str) -> None:
    assert set(ENVELOPE_KEYS) <= set(data)
    assert data["benchmark"] == name and data["schema"] >= 1
    assert data["environment"]["cpu_count"] >= 1 and data["threads"]["usable_cpus"] >= 1
    for g in data["goals"].values():
        assert set(g) == {"value", "target", "unit", "higher_is_better", "met"}
        if g["value"] is not None:
            assert g["met"] == (g["value"] >= g["target"] if g["higher_is_better"] else g["value"] <= g["target"])


@pytest.mark.parametrize(
    ("name", "args"),
    [
        ("fusion", ["--size", "300", "--classes", "3", "--frames", "5"]),
        ("read", ["--frames", "5", "--repeats", "1", "--all-cores"]),
        ("repair", ["--batch", "2", "--min-seconds", "0.01", "--no-reference"]),
    ],
)
def test_core_benchmarks_write_the_envelope_to_out_and_stdout_with_json(name: str, args: list[str], tmp_path: Path) -> None:
    out = tmp_path / f"{name}.json"
    r = CliRunner().invoke(cli, ["bench", name, *args, "--out", str(out), "--json"])
    assert r.exit_code == 0, r.output
    data = json.loads(out.read_text())
    _check_envelope(data, name)
    if name != "read":
        assert data["goals"], f"bench {name} states its goals"
    # --json prints the same document as --out holds (the progress line goes to stderr)
    printed = r.output[r.output.index("{") :]
    assert json.loads(printed)["benchmark"] == name
