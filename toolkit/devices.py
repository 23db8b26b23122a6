"""The one rule that turns a device name (``auto``, ``cpu``, ``cuda``, ``cuda:N``) into a torch device."""

from __future__ import annotations

from toolkit.errors import UsageError

__all__ = ["resolve_device"]


def resolve_device(name: str, what: str = "device") -> str:
    """``auto`` is ``cuda`` when torch sees a GPU, else ``cpu``; asking for CUDA without one is a
    :class:`UsageError` that names ``what`` (the option or config key the name came from)."""
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise UsageError(f"{what} {name}: torch sees no CUDA device")
    if name != "cpu" and not name.startswith("cuda"):
        raise UsageError(f"{what} {name!r}: not a device (auto, cpu, cuda or cuda:N)")
    return name
