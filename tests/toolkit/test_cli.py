from __future__ import annotations

import ast
import json
from collections.abc import Callable
from pathlib import Path

import click
from click.testing import CliRunner

from toolkit.cli.main import cli

ROOT = Path(__file__).resolve().parents[2]
TOP_COMMANDS = {
    "annotate",
    "train",
    "mine",
    "eval",
    "export",
    "replay",
    "query",
    "report",
    "bench",
    "repair",
    "inspect",
    "config",
    "simulate",
    "demo",
}


def run(*args: str) -> object:
    return CliRunner().invoke(cli, list(args), catch_exceptions=False)


def test_help_lists_every_group_and_version() -> None:
    r = run("--help")
    assert r.exit_code == 0
    listed = {line.split()[0] for line in r.output.split("Commands:")[1].strip().splitlines()}
    assert listed == TOP_COMMANDS
    assert run("-h").output == r.output
    v = run("--version")
    assert v.exit_code == 0 and "semmap, version 0.1.0" in v.output


def _walk(cmd: click.Command, path: str = "semmap") -> list[tuple[str, click.Command]]:
    out = [(path, cmd)]
    if isinstance(cmd, click.Group):
        ctx = click.Context(cmd)
        for name in cmd.list_commands(ctx):
            out.extend(_walk(cmd.get_command(ctx, name), f"{path} {name}"))  # type: ignore[arg-type]
    return out


def test_every_command_has_help_with_an_example() -> None:
    for path, cmd in _walk(cli):
        assert cmd.help and cmd.help.strip(), f"{path} has no help"
        assert "Example" in cmd.help and "semmap " in cmd.help.split("Example", 1)[1], f"{path} help lacks an example"


def test_inspect_human_and_json(make_session: Callable[..., Path]) -> None:
    path = make_session("ros2-sqlite3", frames=3)
    r = run("inspect", str(path))
    assert r.exit_code == 0, r.output
    assert "sync: 3 color-depth pairs" in r.output and "no problems found" in r.output
    j = run("inspect", str(path), "--json")
    data = json.loads(j.output)
    assert data["schema"] == 1 and data["format"] == "ros2-sqlite3" and data["sync"]["pairs"] == 3


def test_inspect_strict_fails_on_errors(make_session: Callable[..., Path]) -> None:
    path = make_session("ros1", frames=2, with_camera_info=False, registered=True)
    assert run("inspect", str(path)).exit_code == 0
    r = run("inspect", str(path), "--strict")
    assert r.exit_code == 1 and "[error] no CameraInfo" in r.output


def test_data_errors_exit_1_in_one_line(tmp_path: Path) -> None:
    r = run("inspect", str(tmp_path / "nope.bag"))
    assert r.exit_code == 1
    assert r.output.strip().splitlines() == [f"Error: {tmp_path / 'nope.bag'}: no such file or folder"]


def test_a_closed_pipe_ends_quietly() -> None:
    """``semmap ... | head`` closes stdout early: the command stops with SIGPIPE's shell status (141)
    and no "internal error" (it was one)."""
    import subprocess
    import sys

    prog = (
        "import click, sys\n"
        "from toolkit.cli.main import SemmapGroup\n"
        "@click.group(cls=SemmapGroup)\n"
        "def g():\n"
        "    pass\n"
        "@g.command()\n"
        "def talk():\n"
        "    for i in range(200000):\n"
        "        click.echo('line %d of many' % i)\n"
        "g(['talk'])\n"
    )
    p = subprocess.Popen([sys.executable, "-c", prog], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert p.stdout is not None and p.stderr is not None
    assert p.stdout.readline().startswith(b"line 0")
    p.stdout.close()  # the reader goes away while the command is still writing
    err = p.stderr.read().decode()
    assert p.wait(timeout=60) == 141 and err == ""


def test_debug_shows_the_traceback(tmp_path: Path) -> None:
    r = CliRunner().invoke(cli, ["--debug", "inspect", str(tmp_path / "nope.bag")])
    assert r.exit_code == 1 and type(r.exception).__name__ == "SessionError"


def test_config_init_show_and_bad_key(tmp_path: Path) -> None:
    f = tmp_path / "c.yaml"
    assert run("config", "init", str(f)).exit_code == 0
    assert run("config", "init", str(f)).exit_code == 2  # refuses to overwrite
    shown = run("config", "show", "--config", str(f))
    assert shown.exit_code == 0 and "window_px: 11" in shown.output
    f.write_text("mgp:\n  lk_windw: 3\n")
    bad = run("config", "show", "--config", str(f))
    assert bad.exit_code == 2
    assert f"Error: {f}: mgp: unknown key 'lk_windw'; allowed keys:" in bad.output


def test_demo_writes_picture_and_report(tmp_path: Path) -> None:
    r = run("demo", "--out", str(tmp_path / "d"), "--frames", "12")
    assert r.exit_code == 0, r.output
    png = tmp_path / "d" / "demo_overview.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "12 synchronised color+depth frames" in r.output
    assert "(simulated now;" in r.output
    assert json.loads((tmp_path / "d" / "inspect.json").read_text())["sync"]["pairs"] == 12
    assert (tmp_path / "d" / "replay" / "semantic_map.txt").read_text().startswith("# semmap semantic map")
    assert "detector:" in r.output and "semantic map:" in r.output
    again = run("demo", "--out", str(tmp_path / "d"), "--frames", "12")
    assert "(cached;" in again.output


def test_bench_read_writes_json(tmp_path: Path) -> None:
    out = tmp_path / "b.json"
    r = run("bench", "read", "--frames", "5", "--repeats", "1", "--all-cores", "--out", str(out))
    assert r.exit_code == 0, r.output
    data = json.loads(out.read_text())
    assert data["images"]["messages"] == 10 and data["frames"]["frames"] == 5
    assert data["baseline_anyreader"]["messages"] > 10 and data["images_vs_baseline"] > 0


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_toolkit_never_imports_the_feature_packages() -> None:
    for f in (ROOT / "toolkit").rglob("*.py"):
        bad = _imports(f) & {"annotate", "training", "replay", "reports"}
        assert not bad, f"{f.relative_to(ROOT)} imports {bad}"


def test_library_outside_cli_never_imports_click() -> None:
    for f in (ROOT / "toolkit").rglob("*.py"):
        if "cli" in f.relative_to(ROOT).parts:
            continue
        assert "click" not in _imports(f), f"{f.relative_to(ROOT)} imports click"


def test_running_one_command_imports_its_own_package_only() -> None:
    """``semmap replay`` loads the replay package, not annotate, training or reports (importing them
    all took about half a second of every command); ``--help`` and a misspelt command still see all."""
    from fresh_process import semmap_imports

    assert semmap_imports(["replay", "--help"], ("annotate", "training", "reports", "replay"), timeout=120) == ["replay"]
    run = CliRunner().invoke
    listed = run(cli, ["--help"])
    assert listed.exit_code == 0 and all(name in listed.output for name in ("annotate", "train", "replay", "report"))
    typo = run(cli, ["replai"])
    assert typo.exit_code == 2 and "replay" in typo.output
