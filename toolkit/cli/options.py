"""The options and helpers every command group shares, written once.

A command group imports what it needs from here: the pipeline config (``--config``), the detector
(``--weights``, ``--detector``, ``--runtime``, ``--device``), JSON output (``--json``, ``--out``),
the real-data root (``--realdata``), progress bars and the command line recorded in provenance.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import click

from toolkit.config import PipelineConfig, load_config
from toolkit.files import atomic_write_text

__all__ = [
    "Progress",
    "command_line",
    "config_option",
    "detector_kind_option",
    "device_option",
    "fraction_option",
    "int_option",
    "json_option",
    "json_out_options",
    "load_effective_config",
    "min_seconds_option",
    "path_option",
    "realdata_option",
    "rounds_option",
    "runtime_option",
    "weights_option",
    "write_json_or_echo",
]

Decorator = Callable[[Callable[..., Any]], Callable[..., Any]]


def path_option(
    name: str,
    help: str,
    *,
    kind: str = "file",
    dest: str | None = None,
    exists: bool = False,
    required: bool = False,
    default: str | None = None,
) -> Decorator:
    """A file (``kind="file"``), folder (``kind="dir"``) or either (``kind="any"``) option; ``exists``
    makes Click refuse a missing path."""
    decls = (name, dest) if dest else (name,)
    ptype = click.Path(exists=exists, dir_okay=kind != "file", file_okay=kind != "dir")
    shown = default is not None
    return click.option(*decls, default=default, required=required, show_default=shown, type=ptype, help=help)


def config_option(f: Callable[..., Any]) -> Callable[..., Any]:
    """``--config FILE``: the pipeline config (defaults when omitted), passed as ``config_path``."""
    return click.option(
        "--config", "-c", "config_path", type=click.Path(dir_okay=False), help="Pipeline config YAML (see 'semmap config init')."
    )(f)


def load_effective_config(config_path: str | None, **session_overrides: Any) -> PipelineConfig:
    """The config file's values with command-line overrides of the ``session`` section applied."""
    cfg = load_config(config_path)
    overrides = {k: v for k, v in session_overrides.items() if v is not None}
    if overrides:
        cfg = dataclasses.replace(cfg, session=dataclasses.replace(cfg.session, **overrides))
    return cfg


def int_option(name: str, default: int, help: str, *, min: int = 1, dest: str | None = None) -> Decorator:
    """An integer option of at least ``min`` with its default shown."""
    decls = (name, dest) if dest else (name,)
    return click.option(*decls, default=default, show_default=True, type=click.IntRange(min=min), help=help)


def fraction_option(name: str, default: float, help: str, *, dest: str | None = None) -> Decorator:
    """A share in ``[0, 1)`` with its default shown."""
    decls = (name, dest) if dest else (name,)
    return click.option(*decls, default=default, show_default=True, type=click.FloatRange(0, 1, max_open=True), help=help)


def min_seconds_option(default: float) -> Decorator:
    """``--min-seconds``: how long a benchmark times each case, at least."""
    return click.option(
        "--min-seconds",
        default=default,
        show_default=True,
        type=click.FloatRange(min=0.01, max=3600.0),
        help="Time each case for at least this long.",
    )


def rounds_option(help: str) -> Decorator:
    """``--rounds N`` (default 1): how many interleaved rounds a benchmark runs, for a shared machine."""
    return click.option("--rounds", type=click.IntRange(min=1), default=1, show_default=True, help=help)


def json_option(help: str = "Print the summary as JSON.") -> Decorator:
    """``--json``, passed as ``as_json``."""
    return click.option("--json", "as_json", is_flag=True, help=help)


def json_out_options(f: Callable[..., Any]) -> Callable[..., Any]:
    """``--json`` and ``--out FILE`` of a command that writes one JSON document (a benchmark, an
    evaluation): it goes to ``--out``, and to stdout with ``--json`` or when ``--out`` is not given."""
    f = path_option("--out", "Write the JSON here.")(f)
    return click.option("--json", "as_json", is_flag=True, help="Print the JSON (also when --out is given).")(f)


def write_json_or_echo(data: dict[str, Any], out: str | None, as_json: bool = False) -> None:
    """Write ``data`` as JSON atomically to ``out`` when given; print it with ``as_json`` or without ``out``."""
    text = json.dumps(data, indent=2, sort_keys=False, default=str)
    if out:
        atomic_write_text(Path(out), text + "\n")
        click.echo(f"wrote {out}", err=True)
    if as_json or not out:
        click.echo(text)


def device_option(default: str | None = "auto", help: str | None = None) -> Decorator:
    """``--device auto|cpu|cuda`` (``None`` as default: keep the config's)."""
    return click.option(
        "--device",
        type=click.Choice(["auto", "cpu", "cuda"]),
        default=default,
        show_default=default is not None,
        help=help or ("Override detector.device." if default is None else "auto: CUDA when torch sees a GPU, else CPU."),
    )


def runtime_option(default: str | None = "torch", help: str | None = None) -> Decorator:
    """``--runtime torch|onnxruntime|onnxruntime-int8`` (``None`` as default: keep the config's)."""
    from toolkit.detector.constants import RUNTIMES

    return click.option(
        "--runtime",
        type=click.Choice(list(RUNTIMES)),
        default=default,
        show_default=default is not None,
        help=help or ("Override detector.runtime." if default is None else "Inference runtime."),
    )


def weights_option(
    help: str = "Detector checkpoint (default: the bundled model).", *, required: bool = False, exists: bool = True
) -> Decorator:
    """``--weights FILE``: a detector checkpoint."""
    return path_option("--weights", help, exists=exists, required=required)


def detector_kind_option(
    choices: Sequence[str] = ("model", "truth"),
    default: str = "model",
    help: str = "'truth' uses a simulated session's ground-truth boxes (an oracle that isolates the mapping stages).",
) -> Decorator:
    """``--detector model|truth[|auto]``, passed as ``detector_kind`` (see :func:`toolkit.pipeline.make_detector`)."""
    return click.option(
        "--detector", "detector_kind", type=click.Choice(list(choices)), default=default, show_default=True, help=help
    )


def realdata_option(help: str = "Real-data folder (default: $SEMMAP_REALDATA, then ../shared/realdata).") -> Decorator:
    """``--realdata DIR``: the real public data files (see :func:`toolkit.realdata.realdata_root`)."""
    return path_option("--realdata", help, kind="dir", exists=True)


def command_line() -> str:
    """The command as typed, for provenance records (``semmap train --data ...``)."""
    return " ".join(["semmap", *sys.argv[1:]])


class Progress:
    """Progress of a long job on stderr, driven by the library's ``progress(done, total)`` callback:
    a tqdm bar on a terminal, else one plain line at most every ``every_s`` seconds (and at the end),
    so that a log shows the job is alive."""

    def __init__(self, desc: str, unit: str, every_s: float = 5.0) -> None:
        self.desc, self.unit, self.every_s = desc, unit, every_s
        self.bar: Any = None
        self.tty = sys.stderr.isatty()
        self._last = 0.0
        self._done = -1

    def __call__(self, done: int, total: int) -> None:
        if self.tty:
            from tqdm import tqdm

            if self.bar is None:
                self.bar = tqdm(total=total, desc=self.desc, unit=self.unit, dynamic_ncols=True, leave=False)
            self.bar.n = done
            self.bar.refresh()
            return
        now = time.monotonic()
        if done != self._done and (now - self._last >= self.every_s or (total and done >= total)):
            self._last, self._done = now, done
            click.echo(f"{self.desc}: {done}/{total or '?'} {self.unit}", err=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
