"""The report's sections, one module each, built from the inputs they need and left out when those
are absent: setup, depth repair (Table 2, quality, Fig. 8), detection (Table 3, per-class AP, PR
curves, training curves), MGP (Table 4, Fig. 10), semantic map (Fig. 11, objects, evaluation),
timing, comparison of runs, environment. Tables are built only from :class:`~reports.document.Cell`
values that point into the sources; figures are written under ``figures/``.
"""

from __future__ import annotations

from reports.document import Section
from reports.sections.comparison import comparison_section
from reports.sections.context import BuildContext
from reports.sections.detection import detection_section
from reports.sections.environment import environment_section
from reports.sections.mgp import mgp_section
from reports.sections.repair import repair_section
from reports.sections.semantic_map import map_section
from reports.sections.setup import setup_section
from reports.sections.timing import timing_section

__all__ = ["BuildContext", "build_sections"]


def build_sections(ctx: BuildContext) -> list[Section]:
    """Every section the inputs allow, in the report's order."""
    out = []
    for fn in (
        setup_section,
        repair_section,
        detection_section,
        mgp_section,
        map_section,
        timing_section,
        comparison_section,
        environment_section,
    ):
        sec = fn(ctx)  # type: ignore[operator]
        if sec is not None:
            out.append(sec)
    return out
