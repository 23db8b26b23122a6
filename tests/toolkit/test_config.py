from __future__ import annotations

from pathlib import Path

import pytest

from toolkit.config import PipelineConfig, config_from_dict, config_hash, dump_config_yaml, load_config, write_config_file
from toolkit.errors import ConfigError


def test_dumped_defaults_load_back_equal(tmp_path: Path) -> None:
    path = write_config_file(tmp_path / "c.yaml")
    text = path.read_text()
    assert "# spatial Gaussian sigma" in text  # every key carries its comment
    assert load_config(path) == PipelineConfig()


def test_changed_values_survive_a_round_trip(tmp_path: Path) -> None:
    cfg = config_from_dict(
        {"repair": {"window_px": 7, "range_ref": "guide"}, "fusion": {"geometric_given_object": {"free": 0.3}}}
    )
    p = tmp_path / "x.yaml"
    p.write_text(dump_config_yaml(cfg))
    again = load_config(p)
    assert again.repair.window_px == 7 and again.repair.range_ref == "guide"
    assert again.fusion.geometric_given_object.free == 0.3
    assert config_hash(again) == config_hash(cfg) != config_hash(PipelineConfig())


def test_unknown_key_names_key_file_and_allowed_keys(tmp_path: Path) -> None:
    p = tmp_path / "bad.yaml"
    p.write_text("repair:\n  windw_px: 9\n")
    with pytest.raises(
        ConfigError, match=r"bad\.yaml: repair: unknown key 'windw_px'; allowed keys: enabled, at, backend, .*window_px"
    ):
        load_config(p)


def test_unknown_section(tmp_path: Path) -> None:
    p = tmp_path / "bad.yaml"
    p.write_text("detectr: {}\n")
    with pytest.raises(ConfigError, match=r"unknown key 'detectr'; allowed keys: session, camera, repair"):
        load_config(p)


@pytest.mark.parametrize(
    ("data", "pattern"),
    [
        ({"repair": {"window_px": 10}}, r"repair\.window_px: 10 must be odd"),
        ({"repair": {"window_px": 1}}, r"below the minimum 3"),
        ({"repair": {"window_px": "11"}}, r"expected an integer"),
        ({"repair": {"backend": "cupy"}}, r"'cupy' is not one of numba, torch"),
        ({"fusion": {"threshold": 1.5}}, r"above the maximum 1\.0"),
        ({"camera": {"translation_m": [0, 0]}}, r"expected 3 values, got 2"),
        ({"repair": {"enabled": "yes"}}, r"expected true or false"),
        ({"session": "x"}, r"expected a mapping"),
        # issue 16: NaN passed every range check (threshold: .nan gave an empty map)
        ({"fusion": {"threshold": float("nan")}}, r"fusion\.threshold: nan is not a finite number"),
        ({"mapping": {"grid_margin_m": float("inf")}}, r"mapping\.grid_margin_m: inf is not a finite number"),
        ({"camera": {"translation_m": [0, float("nan"), 0]}}, r"camera\.translation_m\[1\]: nan is not a finite number"),
    ],
)
def test_bad_values_are_rejected(data: dict, pattern: str) -> None:
    with pytest.raises(ConfigError, match=pattern):
        config_from_dict(data, source="cfg.yaml")


def test_ints_are_accepted_for_floats_and_null_for_optional() -> None:
    cfg = config_from_dict({"session": {"time_tolerance_ms": 30, "color_topic": None}})
    assert cfg.session.time_tolerance_ms == 30.0 and isinstance(cfg.session.time_tolerance_ms, float)


def test_missing_and_malformed_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "nope.yaml")
    p = tmp_path / "broken.yaml"
    p.write_text("repair: [1, 2\n")
    with pytest.raises(ConfigError, match=r"broken\.yaml: not valid YAML at line"):
        load_config(p)
    # issue 16: a YAML error over several lines, a non-UTF-8 file as exit 1 "internal error"
    from click.testing import CliRunner

    from toolkit.cli.main import cli

    (tmp_path / "nan.yaml").write_text("fusion:\n  threshold: .nan\n")
    (tmp_path / "latin1.yaml").write_bytes("# caf\xe9\nrepair: {}\n".encode("latin-1"))
    (tmp_path / "scan.yaml").write_text("repair:\n  window_px: 11\n bad: [\n")
    for name, pattern in (
        ("nan.yaml", "fusion.threshold: nan is not a finite number"),
        ("latin1.yaml", "not a UTF-8 text file (byte 5 is 0xe9); save the config as UTF-8"),
        ("scan.yaml", "not valid YAML at line"),
    ):
        r = CliRunner().invoke(cli, ["config", "show", "--config", str(tmp_path / name)])
        assert r.exit_code == 2, r.output
        lines = r.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"Error: {tmp_path / name}") and pattern in lines[0], r.output


def test_init_refuses_to_overwrite(tmp_path: Path) -> None:
    p = tmp_path / "c.yaml"
    p.write_text("keep me")
    with pytest.raises(ConfigError, match="file exists"):
        write_config_file(p)
    assert p.read_text() == "keep me"
