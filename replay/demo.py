"""``semmap demo``: the main job on the embedded default input, a simulated session, as far as it is built.

The input is the simulator's ``apartment`` world toured room by room: ``frames`` frames at
:data:`DEMO_RATE_HZ` (JPEG color, 16UC1 depth; 1,000 frames at 5 Hz are the whole 200 s tour, every
room and every object), written once into the output folder and reused on later runs. The demo runs the session
doctor on it, draws the session picture (a frame with its ground-truth boxes, its raw depth, the map
with the true objects and paths), and replays it into a semantic map with its evaluation. The
detector is the bundled Light_L model when this checkout has it; until then the replay uses the
simulator's ground-truth boxes (the oracle detector) and says so.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from toolkit.config import PipelineConfig
from toolkit.files import atomic_write_text
from toolkit.session.inspect import inspect_session
from toolkit.session.reader import open_session
from toolkit.session.sync import FrameIterator
from toolkit.sim.preview import draw_session_preview
from toolkit.sim.session import SimSpec, simulate_session, truth_path

__all__ = ["DEMO_FRAMES", "DemoResult", "run_demo"]

DEMO_FRAMES = 1000
DEMO_RATE_HZ = 5.0
"""The demo tour's camera rate: the robot visits every room of the apartment in about 200 s."""


@dataclass(frozen=True)
class DemoResult:
    """Where the demo put things, and what it read."""

    session: Path
    generated: bool
    inspect_json: Path
    picture: Path
    frames: int
    dropped: dict[str, int]
    problems: int
    replay_dir: Path | None = None
    detector: str = ""
    evaluation: dict[str, object] | None = None


def run_demo(
    out_dir: str | Path,
    config: PipelineConfig | None = None,
    frames: int = DEMO_FRAMES,
    progress: Callable[[int, int], None] | None = None,
    replay_progress: Callable[[int, int], None] | None = None,
) -> DemoResult:
    """Run the demo into ``out_dir`` (created; the simulated session is reused when present).
    ``progress`` / ``replay_progress``: ``(done, total)`` callbacks of the simulation and the replay."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = config or PipelineConfig()
    session_path = out / f"sim_apartment_tour_{frames}.bag"
    generated = False
    if not (session_path.exists() and truth_path(session_path).exists()):
        spec = SimSpec(world="apartment", frames=frames, rate_hz=DEMO_RATE_HZ, color_encoding="jpeg")
        simulate_session(session_path, "ros1", spec, overwrite=True, progress=progress)
        generated = True
    report = inspect_session(session_path, cfg)
    inspect_json = out / "inspect.json"
    atomic_write_text(inspect_json, json.dumps(report.as_dict(), indent=2) + "\n")
    with open_session(session_path) as s:
        it = FrameIterator(s, cfg)
        for _ in it:
            pass
        stats = it.stats
    picture = draw_session_preview(session_path, truth_path(session_path), out / "demo_overview.png")
    from replay.run import replay
    from toolkit.detector import BUNDLED_WEIGHTS
    from toolkit.pipeline import make_detector
    from toolkit.pipelined import thread_budget

    truth = json.loads(truth_path(session_path).read_text())
    det, _ = make_detector("auto", cfg.detector, BUNDLED_WEIGHTS, truth, threads=thread_budget(cfg.compute).detector)
    classes = tuple(det.classes)
    kind = (
        "bundled Light_L model" if BUNDLED_WEIGHTS.exists() else "ground-truth oracle (no bundled weights in this checkout yet)"
    )
    res = replay(session_path, out / "replay", cfg, det, classes, truth=truth, progress=replay_progress)
    return DemoResult(
        session_path,
        generated,
        inspect_json,
        picture,
        stats.frames,
        dict(stats.dropped),
        len(report.problems),
        res.out,
        kind,
        res.evaluation,
    )
