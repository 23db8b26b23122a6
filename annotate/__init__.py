"""Labelling robot-view images with Label Studio: extract, push, pull, convert (planned)."""

__all__: list[str] = []
