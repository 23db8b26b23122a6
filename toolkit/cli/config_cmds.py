"""``semmap config``: write, show and check pipeline config files."""

from __future__ import annotations

import json

import click

from toolkit.cli.main import CONTEXT
from toolkit.cli.options import config_option, json_option
from toolkit.config import dump_config_yaml, load_config, write_config_file

__all__ = ["config_group"]


@click.group("config", context_settings=CONTEXT)
def config_group() -> None:
    """Write, show and check pipeline config files.

    \b
    Examples:
      semmap config init semmap.yaml
      semmap config show --config semmap.yaml
    """


@config_group.command("init", context_settings=CONTEXT)
@click.argument("file", type=click.Path(dir_okay=False), default="semmap.yaml", required=False)
@click.option("--force", is_flag=True, help="Overwrite an existing file.")
def config_init(file: str, force: bool) -> None:
    """Write every default, each with a comment, to FILE (default semmap.yaml).

    \b
    Example:
      semmap config init my_robot.yaml
    """
    path = write_config_file(file, overwrite=force)
    click.echo(f"wrote {path}")


@config_group.command("show", context_settings=CONTEXT)
@config_option
@json_option("Print JSON instead of commented YAML.")
def config_show(config_path: str | None, as_json: bool) -> None:
    """Print the effective config: the file's values over the defaults.

    \b
    Example:
      semmap config show --config my_robot.yaml
    """
    from toolkit.config import config_hash, config_to_dict

    cfg = load_config(config_path)
    if as_json:
        click.echo(json.dumps({"hash": config_hash(cfg), "config": config_to_dict(cfg)}, indent=2))
    else:
        click.echo(
            dump_config_yaml(cfg, header=f"effective config (hash {config_hash(cfg)}) from {config_path or 'defaults'}"), nl=False
        )
