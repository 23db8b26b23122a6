"""The ``semmap`` command line: a thin layer over the library (the library never imports it)."""

from toolkit.cli.main import cli, main

__all__ = ["cli", "main"]
