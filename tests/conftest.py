"""Shared fixtures: sample sessions written with semmap's own writers, and the real-data folder."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import pytest

from toolkit.session.sample import SampleSpec, write_sample_session

SUFFIX = {"ros1": "s.bag", "ros2-sqlite3": "s_sqlite", "ros2-mcap": "s_mcap", "mcap": "s.mcap"}


@pytest.fixture
def make_session(tmp_path: Path) -> Callable[..., Path]:
    """Write a sample session: ``make_session("ros1", frames=5, registered=True)``."""
    counter = iter(range(1000))

    def make(fmt: str = "ros1", **spec: object) -> Path:
        folder = tmp_path / f"session{next(counter)}"
        folder.mkdir()
        return write_sample_session(folder / SUFFIX[fmt], fmt, SampleSpec(**spec))  # type: ignore[arg-type]

    return make


@pytest.fixture(scope="session")
def realdata() -> Path:
    """``$SEMMAP_REALDATA`` (default ../shared/realdata); skipped outside CI when absent."""
    root = Path(os.environ.get("SEMMAP_REALDATA", Path(__file__).resolve().parents[2] / "shared" / "realdata"))
    if not root.is_dir():
        if os.environ.get("CI"):
            pytest.fail(f"SEMMAP_REALDATA folder {root} is missing in CI")
        pytest.skip(f"real data folder {root} is absent (set SEMMAP_REALDATA)")
    return root
