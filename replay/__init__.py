"""Driving a logged session through the pipeline: the replay loop, its outputs, map evaluation and the demo."""

from replay.demo import DemoResult, run_demo

__all__ = ["DemoResult", "run_demo"]
