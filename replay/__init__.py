"""Driving a logged session through the pipeline; the demo (replay itself is planned)."""

from replay.demo import DemoResult, run_demo

__all__ = ["DemoResult", "run_demo"]
