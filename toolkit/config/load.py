"""Reading, checking, hashing and writing pipeline config files (YAML)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import types
import typing
from pathlib import Path
from typing import Any

import yaml

from toolkit.config.sections import PipelineConfig
from toolkit.errors import ConfigError
from toolkit.files import atomic_write_text

__all__ = ["config_from_dict", "config_hash", "config_to_dict", "dump_config_yaml", "load_config", "write_config_file"]


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if origin is list:
        return f"list of {_type_name(typing.get_args(tp)[0])}"
    if tp is type(None):
        return "null"
    return getattr(tp, "__name__", str(tp))


def _convert(value: Any, tp: Any, where: str, meta: dict[str, Any]) -> Any:
    """Check ``value`` against type ``tp`` and the field's checks; return the converted value."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        non_null = [a for a in args if a is not type(None)]
        return _convert(value, non_null[0], where, meta)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping of keys, got {type(value).__name__}")
        return _build(tp, value, where)
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if meta.get("length") is not None and len(value) != meta["length"]:
            raise ConfigError(f"{where}: expected {meta['length']} values, got {len(value)}")
        (item_tp,) = typing.get_args(tp)
        items = [_convert(v, item_tp, f"{where}[{i}]", meta) for i, v in enumerate(value)]
        if meta.get("quaternion") and math.fsum(v * v for v in items) < 1e-12:
            raise ConfigError(
                f"{where}: {value!r} is a zero quaternion, which is no rotation (level and forward: [-0.5, 0.5, -0.5, 0.5])"
            )
        return items
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        out: Any = value
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        out = value
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        out = float(value)
        if not math.isfinite(out):
            raise ConfigError(f"{where}: {value!r} is not a finite number")
    elif tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        out = value
    else:  # pragma: no cover - a field type this loader does not know is a programming error
        raise AssertionError(f"unsupported config type {tp!r} at {where}")
    choices = meta.get("choices")
    if choices is not None and out not in choices:
        raise ConfigError(f"{where}: {out!r} is not one of {', '.join(map(str, choices))}")
    lo, hi = meta.get("min"), meta.get("max")
    if lo is not None and out < lo:
        raise ConfigError(f"{where}: {out!r} is below the minimum {lo}")
    if hi is not None and out > hi:
        raise ConfigError(f"{where}: {out!r} is above the maximum {hi}")
    if meta.get("odd") and out % 2 == 0:
        raise ConfigError(f"{where}: {out!r} must be odd")
    return out


def _build(cls: type, data: dict[str, Any], where: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in data:
        if key not in fields:
            raise ConfigError(f"{where}: unknown key {key!r}; allowed keys: {', '.join(fields)}")
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _convert(value, hints[name], f"{where}.{name}" if where else name, dict(fields[name].metadata))
    return cls(**kwargs)


def config_from_dict(data: dict[str, Any] | None, source: str = "<config>") -> PipelineConfig:
    """Build and validate a :class:`PipelineConfig` from plain data.

    Args:
        data: nested mapping as read from YAML; ``None`` gives all defaults.
        source: name used in error messages (usually the file path).

    Raises:
        ConfigError: a key is unknown, or a value has the wrong type or lies out of range. The message
            starts with ``source`` and the dotted key.
    """
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: the top level must be a mapping of sections, got {type(data).__name__}")
    hints = typing.get_type_hints(PipelineConfig)
    fields = [f.name for f in dataclasses.fields(PipelineConfig)]
    kwargs = {}
    for key, value in data.items():
        if key not in fields:
            raise ConfigError(f"{source}: unknown key {key!r}; allowed keys: {', '.join(fields)}")
        if value is None:
            value = {}
        kwargs[key] = _convert(value, hints[key], f"{source}: {key}", {})
    return PipelineConfig(**kwargs)


def load_config(path: str | os.PathLike[str] | None) -> PipelineConfig:
    """Load a pipeline config from a YAML file; ``None`` gives the defaults.

    Raises:
        ConfigError: the file is missing, not YAML, or holds invalid keys or values.
    """
    if path is None:
        return PipelineConfig()
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError as err:
        raise ConfigError(f"{p}: config file not found") from err
    except UnicodeDecodeError as err:
        raise ConfigError(
            f"{p}: not a UTF-8 text file (byte {err.start} is {err.object[err.start]:#04x}); save the config as UTF-8"
        ) from None
    except OSError as err:
        raise ConfigError(f"{p}: cannot read config file: {err.strerror}") from err
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        line = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        why = " ".join(str(getattr(err, "problem", None) or err).split())  # one line, whatever YAML said
        raise ConfigError(f"{p}: not valid YAML{line}: {why}") from None
    return config_from_dict(data, source=str(p))


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dict of a config dataclass (JSON- and YAML-safe)."""
    return dataclasses.asdict(cfg)


def config_hash(cfg: PipelineConfig) -> str:
    """Stable short hash of the effective config (sha256 of its canonical JSON, 16 hex digits), without
    its ``compute`` section: how the machine is used does not change the result."""
    d = config_to_dict(cfg)
    d.pop("compute", None)
    blob = json.dumps(d, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def _yaml_scalar(value: Any) -> str:
    return (
        json.dumps(value)
        if isinstance(value, str)
        else yaml.safe_dump(value, default_flow_style=True).strip().removesuffix("...").strip()
    )


def _dump_section(obj: Any, indent: int, lines: list[str]) -> None:
    pad = "  " * indent
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        help_text = f.metadata.get("help", "")
        if dataclasses.is_dataclass(value):
            lines.append(f"{pad}# {help_text}")
            lines.append(f"{pad}{f.name}:")
            _dump_section(value, indent + 1, lines)
            continue
        extra = []
        if f.metadata.get("choices"):
            extra.append("one of " + ", ".join(map(str, f.metadata["choices"])))
        if f.metadata.get("min") is not None or f.metadata.get("max") is not None:
            extra.append(f"range [{f.metadata.get('min')}, {f.metadata.get('max')}]")
        comment = help_text + (f" ({'; '.join(extra)})" if extra else "")
        lines.append(f"{pad}{f.name}: {_yaml_scalar(value)}  # {comment}")


def dump_config_yaml(cfg: PipelineConfig, header: str | None = None) -> str:
    """YAML text of ``cfg`` with every key and a comment on each, loadable by :func:`load_config`."""
    lines: list[str] = []
    if header:
        lines.extend(f"# {h}" for h in header.splitlines())
    for f in dataclasses.fields(cfg):
        lines.append("")
        lines.append(f"# {f.metadata['help']}")
        lines.append(f"{f.name}:")
        _dump_section(getattr(cfg, f.name), 1, lines)
    return "\n".join(lines).lstrip("\n") + "\n"


def write_config_file(path: str | os.PathLike[str], cfg: PipelineConfig | None = None, *, overwrite: bool = False) -> Path:
    """Write a commented config file atomically (temp file, then rename).

    Raises:
        UsageError-derived ConfigError: the file exists and ``overwrite`` is false.
    """
    p = Path(path)
    if p.exists() and not overwrite:
        raise ConfigError(f"{p}: file exists; pass --force to overwrite it")
    text = dump_config_yaml(cfg or PipelineConfig(), header="semmap pipeline config; every key is optional.")
    atomic_write_text(p, text)
    return p
