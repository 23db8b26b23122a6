"""What the ``semmap annotate`` commands share: the server options, the client, class lists and the
dataset summary they print."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import click

from toolkit.cli.options import int_option

__all__ = ["nonnegative_option", "open_client", "parse_labels", "print_dataset", "server_options"]


def nonnegative_option(name: str, default: float, help: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """A float option of at least 0 with its default shown."""
    return click.option(name, default=default, show_default=True, type=click.FloatRange(min=0), help=help)


def parse_labels(value: str | None) -> tuple[str, ...] | None:
    if value is None:
        return None
    names = tuple(dict.fromkeys(n.strip() for n in value.split(",") if n.strip()))
    if not names:
        raise click.BadParameter("give at least one class name, e.g. sofa,chair,desk", param_hint="--labels")
    return names


def server_options(f: Callable[..., Any]) -> Callable[..., Any]:
    """``--url``, ``--project``, ``--api-key`` (or LABEL_STUDIO_API_KEY) and ``--retries``."""
    f = int_option("--retries", 4, "Retries of a transient failure (connection, timeout, HTTP 429/5xx), with back-off.", min=0)(f)
    for name, envvar, required, help_text in (
        (
            "--api-key",
            "LABEL_STUDIO_API_KEY",
            False,
            "Personal access token or legacy token. Prefer the environment variable: a command-line value shows in 'ps'.",
        ),
        ("--project", None, True, "Project title (exact)."),
        ("--url", "LABEL_STUDIO_URL", True, "Label Studio server, e.g. http://127.0.0.1:8080."),
    ):
        f = click.option(name, envvar=envvar, show_envvar=envvar is not None, required=required, default=None, help=help_text)(f)
    return f


def open_client(url: str, api_key: str | None, retries: int) -> Any:
    from annotate.client import LabelStudioClient
    from annotate.errors import LabelStudioAuthError

    if not api_key or not api_key.strip():
        raise LabelStudioAuthError(
            f"{url}: no API key: set LABEL_STUDIO_API_KEY (or pass --api-key) to a personal access token "
            "or legacy token (Label Studio: Account & Settings)"
        )
    return LabelStudioClient(url, api_key, retries=retries)


def print_dataset(res: Any) -> None:
    labelled = res.images
    click.echo(
        f"  {res.tasks} tasks: {labelled} labelled ({res.negatives} without boxes, kept as negatives), "
        f"{res.unlabelled} still unlabelled, {res.skipped} skipped"
    )
    if res.classes:
        width = max(5, *(len(c) for c in res.classes))
        click.echo(f"  {'class':{width}s} {'boxes':>6s} {'images':>6s}")
        for c in res.classes:
            click.echo(f"  {c:{width}s} {res.boxes_per_class.get(c, 0):6d} {res.images_per_class.get(c, 0):6d}")
    if res.unknown_labels:
        click.echo(f"  labels not in the config (appended): {', '.join(res.unknown_labels)}")
    if res.boxes_dropped:
        click.echo(f"  {res.boxes_dropped} boxes under 1 px dropped")
    splits = ", ".join(f"{k} {v}" for k, v in res.splits.items()) or "no images"
    click.echo(f"wrote {res.out} ({res.fmt}: {splits})")
