"""The root ``semmap`` command.

Sub-commands come from the ``semmap.commands`` entry-point group (declared in ``setup.cfg``), so this
module imports nothing from the feature packages; they register themselves. Every
:class:`~toolkit.errors.SemmapError` becomes a one-line ``Error: ...`` and its exit code (1 for bad
data, 2 for bad usage); ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import logging
import os
import sys
from importlib.metadata import entry_points
from typing import Any

import click

from toolkit.errors import SemmapError
from toolkit.version import __version__

__all__ = ["SemmapGroup", "cli", "main"]

CONTEXT = {"help_option_names": ["-h", "--help"], "max_content_width": 100}


class SemmapFailure(click.ClickException):
    """A SemmapError on its way out of the CLI, with the error's exit code."""

    def __init__(self, message: str, exit_code: int) -> None:
        super().__init__(message)
        self.exit_code = exit_code  # type: ignore[misc]  # click reads it per instance


class PluginGroup(click.Group):
    """A group whose sub-commands are its own plus those of an entry-point group."""

    def __init__(self, *args: Any, entry_point_group: str | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.entry_point_group = entry_point_group
        self._loaded = False

    def _load(self, name: str | None = None) -> None:
        """Import the entry points' commands: all of them, or only those called ``name`` (running one
        command imports its package alone: the others take about a second to import)."""
        if self._loaded or not self.entry_point_group:
            return
        for ep in entry_points(group=self.entry_point_group):
            if ep.name not in self.commands and (name is None or ep.name == name):
                cmd = ep.load()
                self.add_command(cmd, ep.name)
        self._loaded = name is None

    def list_commands(self, ctx: click.Context) -> list[str]:
        self._load()
        return sorted(self.commands)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name not in self.commands:
            self._load(cmd_name)
        if cmd_name not in self.commands:  # not a command: all of them, for click's "did you mean"
            self._load()
        return self.commands.get(cmd_name)


class SemmapGroup(PluginGroup):
    """The root group: loads plugins and turns library errors into clean exits."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except SemmapError as err:
            if (ctx.obj or {}).get("debug"):
                raise
            raise SemmapFailure(str(err), err.exit_code) from err
        except (click.ClickException, click.exceptions.Exit, click.Abort, KeyboardInterrupt):
            raise
        except BrokenPipeError:
            # The reader of stdout went away (``semmap ... | head``): stop quietly, as a tool killed
            # by SIGPIPE would. Python's own flush at exit would fail again on the closed pipe, so
            # stdout is pointed at /dev/null first.
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            raise click.exceptions.Exit(128 + 13) from None
        except Exception as err:
            if (ctx.obj or {}).get("debug"):
                raise
            raise SemmapFailure(f"internal error: {type(err).__name__}: {err} (rerun with --debug for the traceback)", 1) from err


@click.group(cls=SemmapGroup, entry_point_group="semmap.commands", context_settings=CONTEXT)
@click.version_option(__version__, "--version", prog_name="semmap")
@click.option("-v", "--verbose", count=True, help="More log output (-vv for debug messages).")
@click.option("--debug", is_flag=True, help="Show tracebacks instead of one-line errors.")
@click.pass_context
def cli(ctx: click.Context, verbose: int, debug: bool) -> None:
    """semmap: semantic maps from logged mobile-robot sessions.

    \b
    Examples:
      semmap inspect run.bag
      semmap config init semmap.yaml
      semmap demo --out demo_out
    """
    ctx.ensure_object(dict)
    ctx.obj["debug"] = debug
    ctx.obj["verbose"] = verbose
    level = logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)


def main() -> None:
    """Console entry point."""
    cli(prog_name="semmap")
